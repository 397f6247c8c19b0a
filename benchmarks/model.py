"""ActLoc inference and training speed on this machine, side by side in one run (paper: 108 ms per waypoint on
an RTX 4090, preprocessing included).

    .venv/bin/python -m benchmarks.model [--cap 1024] [--max-cameras 64] [--size full] [--model CKPT --root ROOT --version NAME]
    .venv/bin/python -m benchmarks.model --recipe benchmarks/results/catalog/recipe.json  # the chosen model end to end

Synthetic scenes (landmarks uniform in a 30 x 30 x 3 m floor, 300 map cameras) stand in for scene size; with
--model/--root/--version the landmark cap's effect on validation selection success is measured on real data.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from model.actloc import ActLoc, ActLocConfig, parameter_count
from model.inputs import SampleConfig, collate, model_inputs
from model.reports.tables import print_table
from model.train import MODEL_SIZES


def _scene(n: int, m: int = 300, seed: int = 0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([0, 0, 0], [30, 30, 3], (n, 3)).astype(np.float32)
    return xyz, rng.integers(0, 255, (n, 3)), rng.uniform(0, 0.6, n), rng.uniform([0, 0, 1.5], [30, 30, 2], (m, 3)), rng.normal(size=(m, 4))


def _observations(xyz: np.ndarray, centers: np.ndarray, per: int = 4):
    """Synthetic tracks: each landmark observed by its ``per`` nearest map cameras (a real map's tracks are ~4-6 long)."""
    from scipy.spatial import cKDTree

    from model.observations import Observations

    _, cam = cKDTree(centers).query(xyz, k=per)
    return Observations(np.repeat(np.arange(len(xyz)), per), cam.reshape(-1).astype(np.int64))


def _time(fn, repeat: int) -> float:
    fn()  # warm
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def _median_time(fn, repeat: int) -> float:
    """The median of ``repeat`` calls: on a shared machine a neighbour's burst moves the mean, not the median."""
    fn()  # warm
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def latency(model: ActLoc, scene, cap: int | None, batch: int = 1, repeat: int = 10, cameras: int | None = None) -> float:
    """Seconds for preprocessing + forward of `batch` waypoints (``cameras``: the camera cap)."""
    xyz, rgb, err, c, q = scene
    cfg = SampleConfig(max_landmarks=cap, max_cameras=cameras)
    xs = np.random.default_rng(1).uniform([8, 8, 0.5], [22, 22, 2.0], (batch, 3))

    def run():
        items = []
        for x in xs:
            lm, cams = model_inputs(xyz, rgb, err, c, q, x, cfg)
            items.append({"landmarks": torch.from_numpy(lm), "cameras": torch.from_numpy(cams)})
        b = collate(items)
        with torch.inference_mode():
            model(b)

    return _time(run, repeat)


def train_speed(size: str, n: int, grid=(6, 18), batch: int = 8, steps: int = 5) -> float:
    m = ActLoc(ActLocConfig(rows=grid[0], cols=grid[1], **MODEL_SIZES[size]))
    opt = torch.optim.AdamW(m.parameters(), 1e-4)
    lm, cam = torch.randn(batch, n, 6), torch.randn(batch, 300, 7)
    lmm, camm = torch.ones(batch, n, dtype=torch.bool), torch.ones(batch, 300, dtype=torch.bool)
    y = torch.randint(0, 2, (batch, *grid))

    def step():
        loss = torch.nn.functional.cross_entropy(m({"landmarks": lm, "landmark_mask": lmm, "cameras": cam, "camera_mask": camm}), y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return batch / _time(step, steps)


def camera_cap_effect(ckpt: str, root: str, version: str, caps: list[int | None]) -> list[tuple[str, float, str]]:
    """Selection success on the held-out scenes (val and test) with the map's cameras capped at inference."""
    from model import registry
    from model.inputs import VersionDataset
    from model.train import sample_config, train_config, validate

    model, ck = registry.load(ckpt)
    tc = train_config(**ck["train_config"])
    rows = []
    for cap in caps:
        sc = sample_config(tc, max_cameras=cap)
        ds = torch.utils.data.ConcatDataset([VersionDataset(root, version, split, sc) for split in ("val", "test")])
        r = validate(model, torch.utils.data.DataLoader(ds, batch_size=8, collate_fn=collate), tc, torch.ones(tc.classes), torch.device("cpu"))
        label = f"camera cap {cap}" if cap else "all cameras"
        rows.append((f"held-out selection success, {label}", 100 * r["selection_success"], f"% ({len(ds)} samples; trained with {tc.max_cameras or 'all'})"))
    return rows


def cap_effect(ckpt: str, root: str, version: str, caps: list[tuple[int | None, str]]) -> list[tuple[str, float, str]]:
    from model import registry
    from model.inputs import VersionDataset
    from model.train import sample_config, train_config, validate

    model, ck = registry.load(ckpt)
    tc = train_config(**ck["train_config"])
    rows = []
    for cap, how in caps:
        sc = sample_config(tc, max_landmarks=cap, subsample=how)
        ds = torch.utils.data.ConcatDataset([VersionDataset(root, version, split, sc) for split in ("val", "test")])  # all held-out scenes
        loader = torch.utils.data.DataLoader(ds, batch_size=8, collate_fn=collate)
        r = validate(model, loader, tc, torch.ones(tc.classes), torch.device("cpu"))
        label = f"cap {cap} ({how})" if cap else "no cap"
        rows.append((f"val selection success, {label}", 100 * r["selection_success"], f"% ({len(ds)} samples, cell acc {r['accuracy']:.3f})"))
    return rows


def recipe_latency(settings: dict, turns: tuple[int, ...] = (1, 3), n: int = 150_000, cameras: int = 300, repeat: int = 15) -> list[tuple[str, float, str]]:
    """A recipe's model end to end, as evaluation, planning and predict run it (``ActLocMethod.predict``: the crop and
    cap, the nearest cameras, the visibility input's frustum counts over every landmark, the forward pass, the
    test-time turns; with the track inputs, each waypoint's occlusion test and matchable counts over every landmark), one
    waypoint per call, at the paper's three grids, the median of ``repeat`` calls; untrained weights time the same. A
    map's one-off work (the tracks' footprints) is timed on a row of its own. Beside each grid's one-turn row, the same
    answer made the plain way in the same run (every input from the whole map, the eager network): the ratio is what
    the waypoint's reach and the traced network buy."""
    from model.inputs import MapTracks
    from model.methods.methods import ActLocMethod
    from model.train import model_config, train_config

    cfg = train_config(**settings)
    xyz, rgb, err, c, q = _scene(n, cameras)
    x = np.array([[15.0, 15.0, 1.2]])
    rows, tracks = [], None
    obs = _observations(xyz, c)
    track = np.bincount(obs.landmark, minlength=n) if cfg.reliability else None
    if cfg.tracks or cfg.matchable:
        t0 = time.perf_counter()
        tracks = MapTracks.of(xyz, obs)
        rows.append((f"recipe's per-map work (footprints of {n // 1000}k landmarks), once per map", 1000 * (time.perf_counter() - t0), "ms"))
    note = (f"({cfg.size}, cap {cfg.max_landmarks}, {cfg.max_cameras or 'all'} cameras, visibility {cfg.visibility}, "
            f"tracks {cfg.tracks}, matchable {cfg.matchable})")  # fmt: skip
    for grid in ((6, 18), (12, 36), (24, 72)):
        m = ActLocMethod(ActLoc(model_config(cfg, *grid)).eval(), cfg)
        name = f"recipe, 1 waypoint, {grid[0]}x{grid[1]}, {n // 1000}k landmarks, {cameras} cameras"
        for k in turns:
            m.turns = k
            ms = 1000 * _median_time(lambda m=m: m.predict(xyz, rgb, err, c, q, x, [0], track, tracks=tracks), repeat)
            rows.append((f"{name}, {k} turns", ms, f"ms {note}"))
            if k == 1:
                fast = ms
                plain = ActLocMethod(m.model, cfg)
                plain.trace, plain.reaches = False, lambda xyz, ws: [np.arange(len(xyz))] * len(ws)
                ms = 1000 * _median_time(lambda p=plain: p.predict(xyz, rgb, err, c, q, x, [0], track, tracks=tracks), max(repeat // 3, 1))
                rows.append((f"{name}, 1 turns, the plain way", ms, f"ms: inputs from the whole map, eager network ({ms / fast:.2f}x the row above)"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--recipe", help="a recipe file: time only its model end to end (ActLocMethod.predict) at the three grids")
    ap.add_argument("--cap", type=int, default=128, help="landmark cap per waypoint (0: none); the training default")
    ap.add_argument("--cameras", type=int, default=80, help="map cameras (80: a default one-room scene)")
    ap.add_argument("--max-cameras", type=int, default=64, help="camera cap for the 300-camera rows (0: none)")
    ap.add_argument("--size", default="full", choices=sorted(MODEL_SIZES))
    ap.add_argument("--model")
    ap.add_argument("--root")
    ap.add_argument("--version")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (with --recipe: also timed with one, side by side)")
    args = ap.parse_args()
    cap = args.cap or None
    torch.set_num_threads(args.threads)
    if args.recipe:
        from model.train import read_recipe

        rows = []
        for threads in dict.fromkeys((1, args.threads)):  # one thread first: torch's idle workers would spin beside it
            torch.set_num_threads(threads)
            rows += [(f"{name}, {threads} torch thread{'s' * (threads > 1)}", ms, note) for name, ms, note in recipe_latency(read_recipe(args.recipe)[0])]
        print_table(rows, f"ActLoc's recipe {args.recipe} on this CPU", digits=1)
        return
    rows = []
    base = _scene(50_000, args.cameras)
    for grid in ((6, 18), (12, 36), (24, 72)):
        m = ActLoc(ActLocConfig(rows=grid[0], cols=grid[1], **MODEL_SIZES[args.size])).eval()
        note = f"ms ({parameter_count(m) / 1e6:.2f} M params, cap {cap})"
        rows.append((f"1 waypoint, {grid[0]}x{grid[1]}, 50k landmarks", 1000 * latency(m, base, cap), note))
    m = ActLoc(ActLocConfig(**MODEL_SIZES[args.size])).eval()
    for n in (10_000, 50_000, 150_000):
        rows.append((f"1 waypoint, 6x18, {n // 1000}k landmarks", 1000 * latency(m, _scene(n, args.cameras), cap), f"ms ({args.cameras} cameras)"))
    for c in (256, 512):
        rows.append((f"1 waypoint, 6x18, 50k landmarks, cap {c}", 1000 * latency(m, base, c), "ms"))
    rows.append(("1 waypoint, 6x18, 50k landmarks, 300 cameras", 1000 * latency(m, _scene(50_000, 300), cap), "ms (the camera stream grows with the map)"))
    big, cc = _scene(150_000, 300), args.max_cameras or None
    for grid in ((6, 18), (12, 36), (24, 72)):
        g = ActLoc(ActLocConfig(rows=grid[0], cols=grid[1], **MODEL_SIZES[args.size])).eval()
        for cams, note in ((None, "all 300 cameras"), (cc, f"camera cap {cc}")):
            rows.append((f"1 waypoint, {grid[0]}x{grid[1]}, 150k landmarks, 300 cameras", 1000 * latency(g, big, cap, cameras=cams), f"ms ({note})"))
    rows.append(("1 waypoint, 6x18, 50k landmarks, no cap", 1000 * latency(m, base, None, repeat=3), "ms (for the cap's cost)"))
    for b in (8, 32):
        rows.append((f"batched {b}, 6x18, 50k landmarks", b / latency(m, base, cap, batch=b, repeat=3), "waypoints/s"))
    for size in ("small", "full"):
        rows.append((f"training, {size}, batch 8, {cap or 1024} landmarks", train_speed(size, cap or 1024), "samples/s (synthetic batch)"))
    if args.model and args.root and args.version:
        caps = [(64, "voxel"), (128, "voxel"), (128, "random"), (256, "voxel"), (512, "voxel"), (None, "voxel")]
        rows += cap_effect(args.model, args.root, args.version, caps)
        rows += camera_cap_effect(args.model, args.root, args.version, [None, 128, 64, 32])
    print_table(rows, "ActLoc on this CPU (2 threads)", digits=1)


if __name__ == "__main__":
    main()
