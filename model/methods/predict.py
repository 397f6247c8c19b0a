"""Stage: LocMaps for waypoints of a map with a trained checkpoint -> probabilities (npy + zarr) and heatmap PNGs."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from model import registry
from pipeline.atomic import write_json
from pipeline.contract import read_waypoint_ids
from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics
from pipeline.maps.map_files import check_map, load_cameras, load_landmarks

from .metrics import argmax_cells


class Predictor:
    """A checkpoint (model.methods.methods.ActLocMethod) plus one map's arrays; predicts LocMaps for batches of waypoints."""

    def __init__(self, checkpoint: Path, map_dir: Path, device: str = "cpu", max_landmarks: int | None = None, count_weight: float | None = None):
        from dataclasses import replace

        from .methods import ActLocMethod

        self.actloc = ActLocMethod.load(Path(checkpoint), device)
        # the test-time count weight (model.methods.methods.count_weighted); None: the checkpoint's own (registry.count_weight_of)
        self.actloc.count_weight = registry.count_weight_of(checkpoint, count_weight)
        if max_landmarks is not None:
            self.actloc.sample = replace(self.actloc.sample, max_landmarks=max_landmarks)
        self.model, self.train_cfg, self.sample = self.actloc.model, self.actloc.cfg, self.actloc.sample
        lm, cams = load_landmarks(Path(map_dir)), load_cameras(Path(map_dir))
        self.xyz, self.rgb, self.err, self.track = lm["xyz"], lm["rgb"], lm["error"], lm["track_len"]
        self.center, self.q = cams["center"], cams["qvec"]
        self.grid, self.camera = self.actloc.view
        self.tracks = None  # a model that reads the map's tracks gets them from the map's SfM model (InputError without)
        if self.actloc.reads_tracks:
            from model.inputs import MapTracks

            self.tracks = MapTracks.of(self.xyz, _tracks(Path(map_dir), lm["point3D_id"], cams["name"]))

    def inputs(self, waypoints: np.ndarray) -> dict:
        """One batch's model inputs (no test-time averaging), each waypoint's landmark subsample seeded by where it is."""
        return self.actloc.batch(self.xyz, self.rgb, self.err, self.center, self.q, waypoints, waypoint_keys(waypoints), self.track, tracks=self.tracks)

    def __call__(self, waypoints: np.ndarray, batch_size: int = 16, progress=None) -> np.ndarray:
        """LocMaps of ``waypoints``; a waypoint's answer is the same alone, in any row and any batch. ``progress``:
        wraps the batches' starts (a bar over waypoints)."""
        a, out = self.actloc, []
        starts = range(0, len(waypoints), batch_size)
        for s in progress(starts, len(starts)) if progress else starts:
            part = waypoints[s : s + batch_size]
            out.append(a.predict(self.xyz, self.rgb, self.err, self.center, self.q, part, waypoint_keys(part), self.track, tracks=self.tracks))
        return np.concatenate(out).astype(np.float32)


def waypoint_keys(waypoints: np.ndarray) -> list[tuple[int, ...]]:
    """A seed per waypoint from its coordinates (their float32 bits), not its row: the subsample a waypoint's answer
    rests on depends on where it is, never on what else the file holds."""
    return [tuple(int(v) for v in np.asarray(x, np.float32).view(np.uint32)) for x in np.asarray(waypoints).reshape(-1, 3)]


def draw_locmap(
    ax, fig, values: np.ndarray, grid: Grid, title: str = "", label: str = "P(localizes well)", mark_argmax: bool = True, pick: tuple[int, int] | None = None
) -> None:
    """One LocMap on matplotlib axes: yaw and pitch in degrees, a colour bar, the argmax marked (or ``pick``, the cell
    a method chose, marked on another map such as the ground truth)."""
    pitch, yaw = grid.pitches(), grid.yaws()
    hy, hp = grid.yaw_step_deg / 2, grid.pitch_step_deg / 2
    im = ax.imshow(values, vmin=0, vmax=1, cmap="viridis", aspect="auto", extent=(yaw[0] - hy, yaw[-1] + hy, pitch[-1] - hp, pitch[0] + hp))
    marks = []
    if mark_argmax:
        marks.append((np.unravel_index(int(np.argmax(values)), values.shape), "argmax"))
    if pick is not None:
        marks.append((pick, "ActLoc's pick"))
    for (r, c), name in marks:
        ax.plot(yaw[c], pitch[r], "r*", ms=12, label=name, markeredgecolor="white")
    if marks:
        ax.legend(loc="upper left", bbox_to_anchor=(1.25, 1.0), fontsize=7, frameon=False)  # beside the colour bar, never over a cell
    ax.set(xlabel="yaw (deg, 0 = +x)", ylabel="pitch (deg)", title=title)
    fig.colorbar(im, ax=ax, label=label)


def heatmap_png(prob: np.ndarray, grid: Grid, path: Path, title: str = "", label: str = "P(localizes well)") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 2.9))
    draw_locmap(ax, fig, prob, grid, title, label)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


MAP_MARGIN_M = 1.0  # how far past the map's landmarks (their 1st-99th percentile box) a waypoint may lie


def off_map(waypoints: np.ndarray, landmarks: np.ndarray, margin_m: float = MAP_MARGIN_M) -> np.ndarray:
    """Waypoints outside the map: beyond the box of its landmarks (stray points trimmed) by more than ``margin_m``.
    The model was never shown such inputs; its LocMap there is a guess, however confident."""
    lo, hi = np.percentile(landmarks, 1, axis=0) - margin_m, np.percentile(landmarks, 99, axis=0) + margin_m
    return ((waypoints < lo) | (waypoints > hi)).any(axis=1)


def refuse_off_map(waypoints_file: Path, wp: np.ndarray, map_dir: Path, allow: bool = False) -> np.ndarray:
    """Which waypoints (world frame) lie off the map; InputError naming their rows unless ``allow``."""
    outside = off_map(wp, load_landmarks(Path(map_dir))["xyz"])
    if outside.any() and not allow:
        rows = np.flatnonzero(outside).tolist()
        what = f"{len(rows)} of {len(wp)} waypoints lie off the map (more than {MAP_MARGIN_M:g} m outside its landmarks' box): rows {rows[:10]}"
        fix = "Give waypoints inside the mapped space (same frame and units as the map), or pass --allow-off-map to flag them."
        raise InputError(waypoints_file, what, fix)
    return outside


class MethodPredictor:
    """A registered method that needs no training data (model.methods.methods; max_visibility, fif) on one map's arrays: the
    same LocMap files as a checkpoint's, its scores scaled per waypoint to [0, 1] in the pictures only."""

    def __init__(self, name: str, map_dir: Path, grid: Grid | None = None, camera: Intrinsics | None = None):
        from . import methods

        [self.method] = methods.baselines((name,))
        if self.method.learns:
            fix = f"Use `actloc evaluate` (it fits {name} on a version's train split), or a method that needs no data: {', '.join(methods.model_free())}."
            raise InputError("--method", f"{name} learns from a dataset version, which predict does not have", fix)
        lm, cams = load_landmarks(Path(map_dir)), load_cameras(Path(map_dir))
        keep = lm["error"] < methods.MAX_REPROJ_ERROR_PX  # the landmark filter every method shares
        self.grid, self.camera = grid or Grid(), camera or Intrinsics()
        self.xyz = lm["xyz"]
        self.level = methods.MapLevel("map", 0, lm["xyz"][keep], lm["rgb"][keep], lm["error"][keep], cams["center"], cams["qvec"],
                                      np.zeros((0, 3)), np.zeros(0), np.zeros(0), self.grid, self.camera, Path(map_dir).name,
                                      lm["track_len"][keep], lambda: _tracks(Path(map_dir), lm["point3D_id"][keep], cams["name"]))  # fmt: skip
        self.row = next(iter(self.method.reported().values()))

    def __call__(self, waypoints: np.ndarray, batch_size: int = 16, progress=None) -> np.ndarray:
        from dataclasses import replace

        L = replace(self.level, waypoints=np.asarray(waypoints, np.float64))
        ws = range(len(L.waypoints))
        return np.stack([self.method.score(L, w)[self.row] for w in (progress(ws, len(ws)) if progress else ws)]).astype(np.float32)


def _tracks(map_dir: Path, point3D_ids: np.ndarray, names: np.ndarray):
    """The map's tracks (its own colmap/ model or the one it was imported from), for methods that read them."""
    from model.observations import Observations
    from pipeline.maps.observations import map_model, read_observations

    return Observations(*read_observations(map_model(map_dir), point3D_ids, names))


ESTIMATE = "estimate.txt"  # the ActLoc challenge's pose file: one chosen pose per waypoint, its inference.py's output


def check_source(map_dir: Path | None, colmap: Path | None) -> None:
    if (map_dir is None) == (colmap is None):
        raise InputError("--map/--colmap", "give exactly one of them", "Pass a map folder (--map) or a COLMAP model folder (--colmap).")


def source_map(map_dir: Path | None, colmap: Path | None, out: Path, up: str = "auto", scale: float = 1.0) -> tuple[Path, np.ndarray]:
    """The map folder to predict on (a COLMAP model is imported into OUT/map first; ``check_source`` first), checked,
    and its ``world_from_colmap``: waypoints come in and poses go out in the frame of the map's source model."""
    from pipeline.maps import colmap_import

    if colmap is not None:
        map_dir = Path(out) / "map"
        colmap_import.import_colmap(colmap, map_dir, up=up, scale=scale)
    check_map(map_dir)
    return Path(map_dir), colmap_import.world_from_colmap(map_dir)


def write_estimate(path: Path, ids: list[str], xyz: np.ndarray, yaw_deg, pitch_deg, frame: np.ndarray) -> None:
    """``# id qw qx qy qz tx ty tz``: each waypoint's chosen view as cam_from_world in COLMAP's convention (x right,
    y down, z forward), no roll, in the frame (``world_from_colmap``) of the map's source model."""
    from pipeline.atomic import write_text
    from pipeline.geometry import pose_from_view
    from pipeline.maps.colmap_import import pose_line, to_colmap

    lines = ["# id qw qx qy qz tx ty tz"]
    for i, x, y, p in zip(ids, xyz, yaw_deg, pitch_deg, strict=True):
        lines.append(pose_line(i, *to_colmap(*pose_from_view(x, y, p), frame)))
    write_text(path, "\n".join(lines) + "\n")


def main(
    checkpoint: Path | None,
    map_dir: Path | None,
    waypoints_file: Path,
    out: Path,
    batch_size: int = 16,
    pngs: int = 100,
    device: str = "cpu",
    allow_off_map: bool = False,
    method: str | None = None,
    colmap: Path | None = None,
    up: str = "auto",
    scale: float = 1.0,
    count_weight: float | None = None,
    progress=None,
) -> dict:
    """Predict and write the LocMaps (of a checkpoint, the pretrained one by default, or of a registered ``method``
    that needs no training data) and the challenge's estimate file; waypoints off the map are refused unless
    ``allow_off_map`` (then flagged). ``colmap``: a COLMAP model instead of a map folder, imported into OUT/map.
    Waypoints (and the estimate's poses) are in the frame of the map's source model. ``count_weight``: ActLoc's
    test-time count weight (model.methods.methods.count_weighted); None or 0: the network's own answer (then its LocMaps are
    probabilities; weighted, they are scores and named ``actloc_counted``)."""
    from pipeline.maps.colmap_import import to_world

    out = Path(out)
    if checkpoint is not None and method is not None:
        raise InputError("--model/--method", "give at most one of them", "Pass --model CKPT (ActLoc) or --method NAME (e.g. max_visibility).")
    if method is not None and count_weight is not None:
        raise InputError("--count-weight", f"weighs ActLoc's answer; --method {method} has none", "Drop --count-weight, or pass --model CKPT.")
    check_source(map_dir, colmap)
    if checkpoint is None and method is None:
        checkpoint = registry.pretrained()
    ids, wp = read_waypoint_ids(waypoints_file, np.float64)
    if checkpoint is not None:
        registry.read(Path(checkpoint))  # a file that is no checkpoint is named before the map is looked at
    map_dir, frame = source_map(map_dir, colmap, out, up, scale)
    wp = to_world(wp, frame).astype(np.float32)
    outside = refuse_off_map(waypoints_file, wp, map_dir, allow_off_map)
    pred = Predictor(checkpoint, map_dir, device, count_weight=count_weight) if checkpoint is not None else MethodPredictor(method, map_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    prob = pred(wp, batch_size, progress)
    seconds = time.perf_counter() - t0
    counted = checkpoint is not None and bool(pred.actloc.count_weight)
    name = method or ("actloc_counted" if counted else "actloc")
    _write(out, prob, wp, outside, pred.grid, {"checkpoint": str(checkpoint) if checkpoint else None, "method": name, "map": str(map_dir)})
    if pngs:
        if checkpoint is not None and not counted:
            t_m, r_deg = pred.train_cfg.threshold
            label, shown = f"P(within {t_m:g} m and {r_deg:g}°)", prob
        elif counted:  # weighted odds are a score: never drawn or named as the network's probability
            label, shown = f"count-weighted score (w {pred.actloc.count_weight:g}), not a probability", prob
        else:
            lo, hi = prob.min(axis=(1, 2), keepdims=True), prob.max(axis=(1, 2), keepdims=True)
            label, shown = f"{method} score (scaled to [0, 1])", (prob - lo) / np.where(hi > lo, hi - lo, 1.0)
        (out / "png").mkdir(exist_ok=True)
        for i, p in enumerate(shown[:pngs]):  # the first ``pngs`` waypoints: 10k pictures would take half an hour
            where = f"waypoint {i} at ({wp[i, 0]:.2f}, {wp[i, 1]:.2f}, {wp[i, 2]:.2f})" + (" OFF THE MAP" if outside[i] else "")
            heatmap_png(p, pred.grid, out / "png" / f"waypoint-{i:04d}.png", where, label=label)
    best = [np.unravel_index(int(c), prob.shape[1:]) for c in argmax_cells(prob)]  # ties: one of the tied cells, never a fixed one
    yaws, pitches = pred.grid.yaws(), pred.grid.pitches()
    write_estimate(out / ESTIMATE, ids, wp, [yaws[c] for _, c in best], [pitches[r] for r, _ in best], frame)
    summary = {
        "waypoints": len(wp),
        "grid": [pred.grid.rows, pred.grid.cols],
        "method": name,
        "out": str(out),
        "best_viewpoint": [
            {"yaw_deg": float(yaws[c]), "pitch_deg": float(pitches[r]), "score" if counted else "p": float(prob[i][r, c]), "off_map": bool(outside[i])}
            for i, (r, c) in enumerate(best)
        ],
        "off_map": int(outside.sum()),
        "pngs": min(int(pngs), len(wp)),
        "ms_per_waypoint": round(1000 * seconds / len(wp), 2),
        "estimate": str(out / ESTIMATE),
        "checkpoint": str(checkpoint) if checkpoint else None,
        "count_weight": pred.actloc.count_weight if checkpoint is not None else None,
    }
    write_json(out / "summary.json", summary, indent=1, allow_nan=False)
    return summary


def _write(out: Path, prob: np.ndarray, wp: np.ndarray, outside: np.ndarray, grid: Grid, attrs: dict) -> None:
    import zarr

    np.save(out / "locmaps.npy", prob)
    np.save(out / "waypoints.npy", wp)
    g = zarr.open_group(out / "locmaps.zarr", mode="w", zarr_format=3)
    g.create_array("p_good", data=prob, chunks=(min(len(prob), 256), *prob.shape[1:]))
    g.create_array("waypoints", data=wp)
    g.attrs.update({"grid": [grid.rows, grid.cols], "off_map": outside.tolist(), **attrs})
