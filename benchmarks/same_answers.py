"""Whether a change to ActLoc's inference path changed its answers: the pretrained model's LocMaps on a version's val
homes (every waypoint, at two sparsity levels, with one and three test-time turns) and an untrained recipe model's on
the latency benchmark's synthetic 150k-landmark map at the three grids, written by one checkout and compared with
another's, bit for bit.

    PYTHONPATH=OLD_CHECKOUT .venv/bin/python -m benchmarks.same_answers --write before.npz [--threads 1]
    .venv/bin/python -m benchmarks.same_answers --write after.npz [--threads 1]
    .venv/bin/python -m benchmarks.same_answers --compare before.npz after.npz

The synthetic grids finer than 6 x 18 differ by design when the readout's architecture at those grids changed
(``ActLocConfig.query_cells``): their rows say so.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def answers(model: Path, root: Path, version: str, homes: int = 4, levels: tuple[int, ...] = (0, 60)) -> dict[str, np.ndarray]:
    import torch

    from benchmarks.model import _observations, _scene
    from model.actloc import ActLoc
    from model.inputs import MapTracks
    from model.methods.levels import split_levels
    from model.methods.methods import ActLocMethod
    from model.train import model_config, read_recipe, train_config
    from storage.versions import open_version

    out: dict[str, np.ndarray] = {}
    m = ActLocMethod.load(model)
    v = open_version(root, version)
    for i, L in enumerate(split_levels(v.root, v.manifest, "val", levels)):
        if i >= homes * len(levels):
            break
        m.turns = 1
        out[f"val {L.scene_id} level {L.level}, 1 turn"] = m.on(L, range(len(L.waypoints)))
        m.turns = 3
        out[f"val {L.scene_id} level {L.level}, 3 turns"] = m.on(L, range(min(5, len(L.waypoints))))
    cfg = train_config(**read_recipe(Path("benchmarks/results/catalog14/recipe.json"))[0])
    n = 150_000
    xyz, rgb, err, c, q = _scene(n, 300)
    obs = _observations(xyz, c)
    track, tracks = np.bincount(obs.landmark, minlength=n), MapTracks.of(xyz, obs)
    xs = np.array([[15.0, 15.0, 1.2], [3.0, 27.0, 0.4], [0.5, 0.5, 2.8]])
    for grid in ((6, 18), (12, 36), (24, 72)):
        torch.manual_seed(0)
        s = ActLocMethod(ActLoc(model_config(cfg, *grid)).eval(), cfg)
        for k in (1, 3):
            s.turns = k
            out[f"synthetic {grid[0]}x{grid[1]}, {k} turns"] = s.predict(xyz, rgb, err, c, q, xs, [0, 1, 2], track, tracks=tracks)
    return out


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[tuple[str, float, str]]:
    rows = []
    for k in a:
        if k not in b:
            rows.append((k, float("nan"), "missing in the second"))
            continue
        same = np.array_equal(a[k], b[k])
        pick = (a[k].reshape(len(a[k]), -1).argmax(1) == b[k].reshape(len(b[k]), -1).argmax(1)).mean()
        d = float(np.abs(a[k] - b[k]).max())
        rows.append((k, d, f"max |difference| {d:.1e} ({'identical' if same else 'differ'}; same chosen cell {100 * pick:.0f} %)"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--write", type=Path, help="write this checkout's answers here (.npz)")
    ap.add_argument("--compare", type=Path, nargs=2, metavar=("A", "B"))
    ap.add_argument("--model", type=Path, default=Path("models/pretrained/actloc.pt"))
    ap.add_argument("--root", type=Path, default=Path("data/catalog"))
    ap.add_argument("--version", default="catalog14")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if args.write:
        import torch

        torch.set_num_threads(args.threads)
        np.savez(args.write, **answers(args.model, args.root, args.version))
        print(f"wrote {args.write}")
    if args.compare:
        from model.reports.tables import print_table

        a, b = (dict(np.load(p)) for p in args.compare)
        rows = compare(a, b)
        print_table(rows, f"{args.compare[0].name} against {args.compare[1].name}", digits=3)
        same = sum(np.array_equal(a[k], b[k]) for k in a if k in b)
        print(f"{same} of {len(a)} identical")


if __name__ == "__main__":
    main()
