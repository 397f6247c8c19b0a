"""Stage: per-viewpoint localization labels. Waypoints in free space (0.4-2.0 m), every cell of the
LocMap grid (optionally with roll variants) rendered and localized against the map at each sparsity
level. Continuous errors are stored; binary labels are derived at read time for any threshold.

Work is split into chunks of waypoints, each written to its own Parquet file (atomically), so memory
stays flat, both cores work (a process pool, one EGL context and map index per worker) and a killed
run resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.atomic import replacing, write_json, write_text, write_with
from pipeline.contract import (
    FEATURES_DIR,
    HEADLINE,
    LEVELS_FILE,
    MAPS_DIR,
    PATHS_FILE,
    THRESHOLDS,
    TIMING_DIR,
    VIEWPOINTS_DIR,
    WAYPOINTS_FILE,
    chunk_name,
    read_waypoints,
    success,
    threshold_key,
    viewpoint_files,
)
from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics, pose_from_view
from pipeline.labelling import sparsify
from pipeline.malloc import keep_freed_memory
from pipeline.maps import features
from pipeline.maps.capture import load_capture
from pipeline.maps.map_files import DESCRIPTOR_DIM, LANDMARKS_FILE, check_map
from pipeline.scenes.freespace import WAYPOINTS, FreeSpace, FreeSpaceConfig
from pipeline.scenes.meshes import load_scene

from .localize import LocalizeConfig, MapIndex, pose_errors, solve_pnp

log = logging.getLogger(__name__)

SCHEMA = pa.schema(
    [
        ("waypoint", pa.int32()),
        ("row", pa.int16()),
        ("col", pa.int16()),
        ("yaw_deg", pa.float32()),
        ("pitch_deg", pa.float32()),
        ("roll_deg", pa.float32()),
        ("sparsity", pa.int16()),
        ("status", pa.string()),
        ("n_features", pa.int32()),
        ("n_matches", pa.int32()),
        ("n_inliers", pa.int32()),
        ("t_err_m", pa.float32()),
        ("r_err_deg", pa.float32()),
    ]
)


@dataclass(frozen=True)
class LabelConfig:
    waypoints: int = 40
    seed: int = 0
    min_spacing: float = 0.3  # metres between waypoints
    grid: Grid = Grid()
    rolls: tuple[float, ...] = (0.0,)  # (0, 90, -90, 180) for the paper's roll experiment
    sparsity: tuple[int, ...] = (0,)
    workers: int = 2
    chunk: int = 2  # waypoints per task and per Parquet file
    render_samples: int = 0  # MSAA for label views: it costs render time and moves no label (benchmarks.labels measures both)
    up: str = "auto"
    unit_scale: float = 1.0
    free_space: FreeSpaceConfig = WAYPOINTS
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)


# ------------------------------------------------------------------------------------------- worker side
_W: dict = {}


def _stamp(path: Path) -> tuple:
    """A file as a cache key: its path, modification time and size (a map rebuilt in the same folder is another map)."""
    st = os.stat(path)
    return str(path), st.st_mtime_ns, st.st_size


@lru_cache(maxsize=8)
def _intrinsics(capture_file: tuple) -> Intrinsics:
    """The map's capture intrinsics, read once per capture file (``_stamp``), not once per chunk."""
    return load_capture(Path(capture_file[0]).parent)[0]


def _scene_state(scene_path: str, K: Intrinsics, cfg: LabelConfig) -> None:
    """This process's renderer of the scene, kept while the scene file, the intrinsics and the config stay the same: a
    build's Dask worker describes and labels chunk after chunk of a home without loading the scene and making a GL
    context again for each (1.3 s a chunk on a catalog home: benchmarks.build_profile)."""
    import torch

    from pipeline.rendering.render import Renderer

    key = (_stamp(Path(scene_path)), K, repr(cfg))
    if _W.get("key") != key:
        torch.set_num_threads(1)  # one core per worker; the pool supplies the parallelism
        cv2.setNumThreads(1)
        keep_freed_memory()  # every view's SIFT scale space reuses the last one's pages
        release_worker()  # another scene or config: free the previous GL context
        _W["renderer"] = Renderer(load_scene(scene_path, up=cfg.up, unit_scale=cfg.unit_scale), K, samples=cfg.render_samples)
        _W.update(key=key, K=K, cfg=cfg, by_dir={}, sift={})


def _extractor(fcfg: features.FeatureConfig) -> features.Extractor:
    held = _W["sift"]
    if fcfg not in held:
        held[fcfg] = features.Extractor(fcfg)
    return held[fcfg]


def _init_worker(scene_path: str, map_dirs: dict[int, str], cfg: LabelConfig) -> None:
    """This process's renderer, the map's SIFT and the maps' indexes (each kept while its files stay the same): a pool
    worker sets up the scene and level 0 while the driver still sparsifies, and adds the levels after."""
    K = _intrinsics(_stamp(Path(map_dirs[0]) / "capture" / "capture.json"))
    _scene_state(scene_path, K, cfg)
    _W["features"] = features.load(map_dirs[0])  # the map's SIFT, its options
    loc, held = cfg.localize, _W["by_dir"]
    for d in map_dirs.values():
        k = _stamp(Path(d) / LANDMARKS_FILE)
        if k not in held:
            held[k] = MapIndex.load(Path(d), K, loc.device, loc.clusters, loc.cluster_scale)
    _W["index"] = {lvl: held[_stamp(Path(d) / LANDMARKS_FILE)] for lvl, d in map_dirs.items()}


def release_worker() -> None:
    """Free this process's renderer (its GL context) and map indexes; the next chunk sets them up again."""
    if "renderer" in _W:
        _W.pop("renderer").release()
    _W.clear()


def _describe(points: np.ndarray, fcfg: features.FeatureConfig, t: dict) -> list[tuple[list, list]]:
    """Each waypoint's views per roll, rendered and described: [(poses, [(xy float32, stored descriptors)])]."""
    cfg: LabelConfig = _W["cfg"]
    r, sift, cells = _W["renderer"], _extractor(fcfg), cfg.grid.cells()
    out = []
    for p in points:
        for roll in cfg.rolls:  # a waypoint's views in phases (render, describe): each keeps its caches warm
            t0 = time.perf_counter()
            poses = [pose_from_view(p, yaw, pitch, roll) for _, _, yaw, pitch in cells]
            frames = r.render_many(poses)
            t1 = time.perf_counter()
            out.append((poses, [sift.describe(rgb) for rgb, _ in frames]))
            t["render"] += t1 - t0
            t["extract"] += time.perf_counter() - t1
    return out


def _features_file(out: Path, chunk_id: int) -> Path:
    return Path(out) / FEATURES_DIR / chunk_name(chunk_id, ".npz")


def _features_meta(points: np.ndarray, cfg: LabelConfig, fcfg: features.FeatureConfig, K: Intrinsics) -> dict:
    """What a chunk's described views depend on: a file whose meta differs is not used."""
    return {
        "points": np.asarray(points, np.float64).tolist(),
        "rolls": list(cfg.rolls),
        "grid": [cfg.grid.rows, cfg.grid.cols],
        "features": asdict(fcfg),
        "K": asdict(K),
    }


def _save_described(path: Path, described: list, meta: dict, t: dict) -> None:
    views = [v for _, feats in described for v in feats]
    counts = np.array([len(xy) for xy, _ in views], np.int32)
    xy = np.concatenate([xy for xy, _ in views]) if views else np.zeros((0, 2), np.float32)
    desc = np.concatenate([d for _, d in views]) if views else np.zeros((0, DESCRIPTOR_DIM), np.uint8)
    blob = json.dumps(meta | {"render": t["render"], "extract": t["extract"]})
    write_with(path, lambda f: np.savez(f, counts=counts, xy=xy, desc=desc, meta=np.array(blob)))


def _described_meta(path: Path, want: dict) -> dict | None:
    """The meta of a chunk's described views, or None when the file is missing, unreadable or made for other inputs
    than ``want`` (``_features_meta``)."""
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
    except Exception:  # a file cut short by a killed worker was never renamed into place; anything else: describe again
        log.warning("%s cannot be read; describing its views again", path)
        return None
    if {k: meta.get(k) for k in want} != want:
        log.warning("%s was described for other inputs; describing its views again", path)
        return None
    return meta


def _load_described(path: Path, points: np.ndarray, cfg: LabelConfig, fcfg: features.FeatureConfig, K: Intrinsics, t: dict) -> list | None:
    """The chunk's views as ``_describe`` gave them, or None when the file is missing or was made for other inputs."""
    meta = _described_meta(path, _features_meta(points, cfg, fcfg, K))
    if meta is None:
        return None
    with np.load(path) as z:
        counts, xy, desc = z["counts"], z["xy"], z["desc"]
    t["render"] += meta["render"]
    t["extract"] += meta["extract"]
    ends = np.cumsum(counts)
    views = [(xy[e - n : e], desc[e - n : e]) for n, e in zip(counts, ends, strict=True)]
    cells, out = cfg.grid.cells(), []
    for k, p in enumerate(points):
        for m, roll in enumerate(cfg.rolls):
            first = (k * len(cfg.rolls) + m) * len(cells)
            out.append(([pose_from_view(p, yaw, pitch, roll) for _, _, yaw, pitch in cells], views[first : first + len(cells)]))
    return out


def _label_chunk(chunk_id: int, first: int, points: np.ndarray, out_dir: str) -> dict:
    """Label the waypoints of one chunk; writes chunk-XXXXX.parquet and returns its timings. Views a describe task
    rendered and described already (``features/``) are read, not made again; that file goes once the chunk is written."""
    cfg: LabelConfig = _W["cfg"]
    indexes, fcfg = _W["index"], _W["features"]
    t = dict(render=0.0, extract=0.0, match=0.0, pnp=0.0)
    cols: dict[str, list] = {f.name: [] for f in SCHEMA}
    t_start = time.perf_counter()
    ready = _features_file(Path(out_dir).parent, chunk_id)
    described = _load_described(ready, points, cfg, fcfg, _W["K"], t)
    cells = cfg.grid.cells()
    n_rolls = len(cfg.rolls)
    for k, w in enumerate(range(first, first + len(points))):
        views = described[k * n_rolls : (k + 1) * n_rolls] if described else _describe(points[k : k + 1], fcfg, t)
        for (poses, stored), roll in zip(views, cfg.rolls, strict=True):
            feats = [(xy.astype(np.float64), features.unit(d)) for xy, d in stored]
            results = []
            for index in indexes.values():  # the levels in phases (match, PnP): each keeps its caches warm
                t3 = time.perf_counter()
                matches = index.match_many([desc for _, desc in feats], cfg.localize.ratio, cfg.localize.probes)
                t4 = time.perf_counter()
                results.append([solve_pnp(index, kp, qi, li, cfg.localize) for (kp, _), (qi, li) in zip(feats, matches, strict=True)])
                t["match"] += t4 - t3
                t["pnp"] += time.perf_counter() - t4
            for v, ((i, j, yaw, pitch), (R, tt)) in enumerate(zip(cells, poses, strict=True)):
                for lvl, res in zip(indexes, (level[v] for level in results), strict=True):
                    dt, dr = pose_errors(res, R, tt)
                    for key, val in (
                        ("waypoint", w), ("row", i), ("col", j), ("yaw_deg", yaw), ("pitch_deg", pitch), ("roll_deg", roll), ("sparsity", lvl),
                        ("status", res.status), ("n_features", res.n_features), ("n_matches", res.n_matches), ("n_inliers", res.n_inliers),
                        ("t_err_m", dt), ("r_err_deg", dr),
                    ):  # fmt: skip
                        cols[key].append(val)
    t["total"] = time.perf_counter() - t_start + (t["render"] + t["extract"] if described else 0.0)
    path = Path(out_dir) / chunk_name(chunk_id)
    for d in (path.parent, path.parent.parent / TIMING_DIR):
        d.mkdir(parents=True, exist_ok=True)
    write_with(path, lambda f: pq.write_table(pa.table(cols, schema=SCHEMA), f))
    write_json(path.parent.parent / TIMING_DIR / chunk_name(chunk_id, ".json"), t)
    ready.unlink(missing_ok=True)  # labelled: its described views are of no more use
    return t


def describe_chunk(scene_path: Path, out: Path, chunk_id: int, cfg: LabelConfig, fcfg: features.FeatureConfig, K: Intrinsics) -> dict:
    """Render and describe one chunk's views into ``features/`` (the map's SIFT, ``fcfg``) before the map exists: a
    build does this beside the map's SfM, and the chunk's labelling then only matches and solves. Skips a chunk that
    is labelled or described already; returns the seconds it took."""
    out = Path(out)
    path = _features_file(out, chunk_id)
    first = chunk_id * cfg.chunk
    points = _waypoints(out)[first : first + cfg.chunk]
    if _chunk_file(out, chunk_id).exists() or _described_meta(path, _features_meta(points, cfg, fcfg, K)) is not None:
        return {"render": 0.0, "extract": 0.0}
    t = dict(render=0.0, extract=0.0)
    _scene_state(str(scene_path), K, cfg)
    try:
        described = _describe(points, fcfg, t)
    except BaseException:
        release_worker()  # a failed chunk leaves nothing half-made for the next
        raise
    path.parent.mkdir(parents=True, exist_ok=True)
    _save_described(path, described, _features_meta(points, cfg, fcfg, K), t)
    return t


# ------------------------------------------------------------------------------------------ driver side


def summarize(out: Path, n_waypoints: int, levels: tuple[int, ...]) -> dict:
    """Success rate, upper bound and mixed fraction per threshold and sparsity level, read back from disk."""
    tab = pq.read_table(viewpoint_files(out), columns=["waypoint", "sparsity", "roll_deg", "t_err_m", "r_err_deg", "status"])
    d = {c: tab.column(c).to_numpy(zero_copy_only=False) for c in tab.column_names}
    per_level = {}
    for lvl in levels:
        m = (d["sparsity"] == lvl) & (d["roll_deg"] == 0)
        w = d["waypoint"][m]
        stats = {"success_rate": {}, "upper_bound": {}, "mixed_waypoints_fraction": {}, "per_waypoint_success": {}}
        for t_m, r_deg in THRESHOLDS:
            s = success(d["t_err_m"][m], d["r_err_deg"][m], t_m, r_deg)
            per_wp = np.bincount(w, weights=s, minlength=n_waypoints)
            count = np.bincount(w, minlength=n_waypoints)
            frac = per_wp[count > 0] / count[count > 0]
            key = threshold_key(t_m, r_deg)
            stats["success_rate"][key] = float(s.mean()) if len(s) else float("nan")
            stats["upper_bound"][key] = float((frac > 0).mean()) if len(frac) else float("nan")
            stats["mixed_waypoints_fraction"][key] = float(((frac > 0) & (frac < 1)).mean()) if len(frac) else float("nan")
            stats["per_waypoint_success"][key] = frac.tolist()
        stats["status"] = {k: int(v) for k, v in zip(*np.unique(d["status"][m], return_counts=True), strict=True)}
        per_level[lvl] = stats
    return per_level


TIMING_KEYS = ("seconds", "stage_seconds")  # how long a map took: a rebuilt identical map keeps its labels


def _without_timings(d):
    if isinstance(d, dict):
        return {k: _without_timings(v) for k, v in d.items() if k not in TIMING_KEYS}
    return d


def _inputs_key(scene_path: Path, cfg: LabelConfig, map_dir: Path | None = None, extra: dict | None = None) -> str:
    h = hashlib.sha256(scene_path.read_bytes())
    if extra:
        h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    if map_dir is not None:
        h.update(json.dumps(_without_timings(json.loads((map_dir / "summary.json").read_text())), sort_keys=True).encode())
        h.update(hashlib.sha256((map_dir / LANDMARKS_FILE).read_bytes()).digest())
    h.update(json.dumps(asdict(cfg) | {"workers": 0, "chunk": cfg.chunk}, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _reset_if_changed(out: Path, stamp_name: str, key: str, dirs: tuple[str, ...], files: tuple[str, ...] = ()) -> None:
    """Resume only over identical inputs: what was made from other inputs (``dirs``, ``files``) is discarded."""
    stamp = out / stamp_name
    if stamp.exists() and stamp.read_text() != key:
        log.warning("%s holds labels of other inputs; starting afresh", out)
        for d in dirs:
            shutil.rmtree(out / d, ignore_errors=True)
        for f in files:
            (out / f).unlink(missing_ok=True)
    write_text(stamp, key)


def _reset_if_inputs_changed(out: Path, scene_path: Path, map_dir: Path, cfg: LabelConfig, extra: dict | None = None) -> None:
    """Chunks labelled with another scene, map or config are discarded (a folder whose waypoints depend on the map)."""
    key = _inputs_key(scene_path, cfg, map_dir, extra)
    _reset_if_changed(out, MAP_INPUTS, key, (VIEWPOINTS_DIR, TIMING_DIR, MAPS_DIR, FEATURES_DIR), (WAYPOINTS_FILE,))


def check_scene_inputs(scene_path: Path, cfg: LabelConfig) -> None:
    """What sampling waypoints needs, checked before any work: a scene file, sane settings."""
    if not Path(scene_path).is_file():
        raise InputError(scene_path, "is not a scene file", "Pass the mesh the map was built from (--scene).")
    if cfg.waypoints < 1:
        raise InputError("--waypoints", f"must be >= 1, got {cfg.waypoints}", "Ask for at least one waypoint.")
    if bad := [s for s in cfg.sparsity if not 0 <= s < 100]:
        raise InputError("--sparsity", f"has levels {bad} outside 0..99 %", "Give percentages of the map to remove, e.g. 0,30,60.")


def check_inputs(scene_path: Path, map_dir: Path, cfg: LabelConfig) -> None:
    """What labelling needs, checked before any work: a scene file, a map that passed its gate, sane settings."""
    check_map(map_dir)
    check_scene_inputs(scene_path, cfg)


SCENE_INPUTS, MAP_INPUTS = "waypoints.sha256", "inputs.sha256"  # what a label folder's parts were made from


def plan_waypoints(scene_path: Path, out: Path, cfg: LabelConfig = LabelConfig()) -> list[int]:
    """Sample the waypoints into ``out`` (from the scene alone: a build does it beside the map); returns the chunk ids.

    Idempotent: over identical inputs finished chunks are kept, over another scene or config the folder starts afresh.
    """
    scene_path, out = Path(scene_path), Path(out)
    check_scene_inputs(scene_path, cfg)
    scene = load_scene(scene_path, up=cfg.up, unit_scale=cfg.unit_scale)  # a broken scene fails before anything is made
    out.mkdir(parents=True, exist_ok=True)
    _reset_if_changed(out, SCENE_INPUTS, _inputs_key(scene_path, cfg), (FEATURES_DIR, VIEWPOINTS_DIR, TIMING_DIR), (WAYPOINTS_FILE,))
    fs_cfg = FreeSpaceConfig(**{**asdict(cfg.free_space), "min_spacing": cfg.min_spacing})
    points = FreeSpace(scene).sample(cfg.waypoints, fs_cfg, seed=cfg.seed)
    wp = {"waypoint": np.arange(len(points), dtype=np.int32), "x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    with replacing(out / WAYPOINTS_FILE) as tmp:  # the resume trusts it: whole or not at all
        pq.write_table(pa.table(wp), tmp)
    return chunk_ids(out, cfg)


def sparsify_levels(scene_path: Path, map_dir: Path, out: Path, cfg: LabelConfig = LabelConfig()) -> dict[int, str]:
    """Build the sparsified maps of ``cfg.sparsity`` into ``out``; returns {level: map folder} (level 0: the map).

    Chunks labelled against another map are discarded first; described views (``describe_chunk``) do not depend on
    the map and are kept."""
    scene_path, map_dir, out = Path(scene_path), Path(map_dir), Path(out)
    check_inputs(scene_path, map_dir, cfg)
    out.mkdir(parents=True, exist_ok=True)
    _reset_if_changed(out, MAP_INPUTS, _inputs_key(scene_path, cfg, map_dir), (VIEWPOINTS_DIR, TIMING_DIR, MAPS_DIR))
    (out / VIEWPOINTS_DIR).mkdir(exist_ok=True)
    (out / TIMING_DIR).mkdir(exist_ok=True)
    map_dirs = {0: str(map_dir)}  # level 0, the map itself, is always labelled
    for lvl in cfg.sparsity:
        if lvl:
            d = out / MAPS_DIR / f"sparsity-{lvl:02d}"
            if not (d / "summary.json").exists():
                sparsify.main(map_dir, lvl, d, seed=cfg.seed)
            map_dirs[lvl] = str(d)
    (out / MAPS_DIR).mkdir(exist_ok=True)
    write_json(out / MAPS_DIR / LEVELS_FILE, {str(k): v for k, v in map_dirs.items()})
    return map_dirs


def sample_and_sparsify(scene_path: Path, map_dir: Path, out: Path, cfg: LabelConfig = LabelConfig()) -> dict[int, str]:
    """Sample the waypoints and build the sparsified maps into ``out``; returns {level: map folder}.

    Idempotent: a rerun over identical inputs keeps finished chunks, over other inputs it starts afresh.
    """
    check_inputs(scene_path, map_dir, cfg)
    plan_waypoints(scene_path, out, cfg)
    return sparsify_levels(scene_path, map_dir, out, cfg)


def sample_path_waypoints(scene_path: Path, map_dir: Path, out: Path, cfg: LabelConfig, path_cfg) -> list[int]:
    """Plan the scene's paths (pipeline.labelling.trajectories) into ``out`` and make their points the folder's waypoints, labelled
    like any other (every cell, every level, the maps of the scene's label folder); returns its chunk ids."""
    from . import trajectories

    scene_path, out = Path(scene_path), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _reset_if_inputs_changed(out, scene_path, Path(map_dir), cfg, extra={"paths": asdict(path_cfg)})
    (out / VIEWPOINTS_DIR).mkdir(exist_ok=True)
    (out / TIMING_DIR).mkdir(exist_ok=True)
    if not (out / WAYPOINTS_FILE).exists():
        report = trajectories.main(scene_path, out, path_cfg, up=cfg.up, unit_scale=cfg.unit_scale)
        t = pq.read_table(out / PATHS_FILE)
        if t.num_rows == 0:
            why = "; ".join(p.get("failed", "") for p in report["paths"])
            raise InputError(scene_path, f"has no path through its free space ({why})", "Lower paths.clearance_m or paths.min_length_m, or set paths=0.")
        wp = {"waypoint": np.arange(t.num_rows, dtype=np.int32), **{k: t.column(k).to_numpy() for k in ("x", "y", "z")}}
        with replacing(out / WAYPOINTS_FILE) as tmp:
            pq.write_table(pa.table(wp), tmp)
    return chunk_ids(out, cfg)


def _waypoints(out: Path) -> np.ndarray:
    return read_waypoints(Path(out) / WAYPOINTS_FILE)


def _chunk_file(out: Path, chunk_id: int) -> Path:
    return Path(out) / VIEWPOINTS_DIR / chunk_name(chunk_id)


def _chunk_ids(out: Path, n_waypoints: int, cfg: LabelConfig, pending_only: bool) -> list[int]:
    return [c for c in range(-(-n_waypoints // cfg.chunk)) if not (pending_only and _chunk_file(out, c).exists())]


def chunk_ids(out: Path, cfg: LabelConfig, pending_only: bool = False) -> list[int]:
    """The chunks of a planned label folder (only those without a file with ``pending_only``)."""
    return _chunk_ids(out, len(_waypoints(out)), cfg, pending_only)


def label_chunk(scene_path: Path, map_dirs: dict[int, str], out: Path, chunk_id: int, cfg: LabelConfig = LabelConfig()) -> dict:
    """Label one chunk of a planned folder in this process; skips a finished chunk. The renderer and map indexes are
    kept for the process's next chunk of the same scene and maps (``release_worker`` frees them)."""
    out = Path(out)
    timing = out / TIMING_DIR / chunk_name(chunk_id, ".json")
    if _chunk_file(out, chunk_id).exists() and timing.exists():
        return json.loads(timing.read_text())
    first = chunk_id * cfg.chunk
    _init_worker(str(scene_path), {int(k): str(v) for k, v in map_dirs.items()}, cfg)
    try:
        return _label_chunk(chunk_id, first, _waypoints(out)[first : first + cfg.chunk], str(out / VIEWPOINTS_DIR))
    except BaseException:
        release_worker()  # a failed chunk leaves nothing half-made for the next
        raise


def finish(scene_path: Path, map_dirs: dict[int, str], out: Path, cfg: LabelConfig = LabelConfig()) -> dict:
    """Summarize a folder whose chunks are all labelled: waypoint_success.parquet, summary.json, config.json."""
    out = Path(out)
    n = len(_waypoints(out))
    missing = _chunk_ids(out, n, cfg, pending_only=True)
    if missing:
        raise InputError(out, f"has {len(missing)} unlabelled chunks", "Label every chunk (label_chunk) before finishing.")
    timing = {k: 0.0 for k in ("render", "extract", "match", "pnp", "total")}
    for c in _chunk_ids(out, n, cfg, pending_only=False):
        for k, v in json.loads((out / TIMING_DIR / chunk_name(c, ".json")).read_text()).items():
            timing[k] += v
    levels = tuple(sorted(int(k) for k in map_dirs))
    per_level = summarize(out, n, levels)
    base = per_level[min(levels)]
    fractions = {f"success_{k}": np.asarray(v, np.float32) for k, v in base["per_waypoint_success"].items()}
    pq.write_table(pa.table({"waypoint": np.arange(n, dtype=np.int32), **fractions}), out / "waypoint_success.parquet")
    frac = np.asarray(base["per_waypoint_success"][HEADLINE])
    summary = {
        "waypoints": n,
        "viewpoints": n * len(cfg.rolls) * cfg.grid.rows * cfg.grid.cols,
        "grid": [cfg.grid.rows, cfg.grid.cols],
        "sparsity_levels": list(levels),
        "success_rate": base["success_rate"],
        "upper_bound": base["upper_bound"],
        "mixed_waypoints_fraction": base["mixed_waypoints_fraction"][HEADLINE],
        "status": base["status"],
        f"per_waypoint_success_{HEADLINE}": {"mean": float(frac.mean()), "median": float(np.median(frac)), "min": float(frac.min()), "max": float(frac.max())},
        "by_sparsity": {str(k): {"success_rate": v["success_rate"], "upper_bound": v["upper_bound"]} for k, v in per_level.items()},
        "worker_seconds_per_waypoint": {k: round(v / n, 4) for k, v in timing.items()},
    }
    write_json(out / "config.json", {"scene": str(scene_path), "map": str(map_dirs[0]), **asdict(cfg)}, indent=1, default=str)
    write_json(out / "summary.json", summary, indent=1)  # last: a finished folder from here on
    return summary


def _warm_worker(scene_path: str, map_dir: str, cfg: LabelConfig) -> None:
    """Pool initializer: the scene's renderer and the level-0 index, built while the driver samples waypoints and
    sparsifies (with spawn, the heavy imports too). A failure here is left for the first chunk to raise with its
    message: a failing initializer would only break the pool."""
    try:
        _init_worker(scene_path, {0: map_dir}, cfg)
    except Exception:
        release_worker()


def _noop() -> None:
    pass


def _pool_context():
    """Fork on Linux while this process has no GL context: the workers start with the driver's imports done (~2.5 s
    per run sooner than spawn, which re-imports torch, pycolmap and moderngl); spawn elsewhere."""
    import sys

    from pipeline.rendering.render import has_started_gl

    return get_context("fork" if sys.platform == "linux" and not has_started_gl() else "spawn")


def _pool_chunk(scene_path: str, map_dirs: dict[int, str], cfg: LabelConfig, chunk_id: int, first: int, points: np.ndarray, out_dir: str) -> dict:
    """A chunk in a pool worker: its renderer and map indexes are built once and kept for the rest."""
    _init_worker(scene_path, map_dirs, cfg)
    return _label_chunk(chunk_id, first, points, out_dir)


def main(scene_path: Path, map_dir: Path, out: Path, cfg: LabelConfig = LabelConfig(), progress=None) -> dict:
    """Label ``cfg.waypoints`` waypoints of a scene against its map (and sparsified variants) into ``out``."""
    t0 = time.perf_counter()
    check_inputs(scene_path, map_dir, cfg)  # before any worker starts
    pool = None
    if cfg.workers > 1:  # start the workers first: their imports overlap the planning below
        warm = (str(scene_path), str(map_dir), cfg)
        pool = ProcessPoolExecutor(cfg.workers, mp_context=_pool_context(), initializer=_warm_worker, initargs=warm)
        for _ in range(cfg.workers):
            pool.submit(_noop)
    try:
        map_dirs = sample_and_sparsify(scene_path, map_dir, out, cfg)
        points = _waypoints(out)
        todo = _chunk_ids(out, len(points), cfg, pending_only=True)  # resume
        n_todo = sum(len(points[c * cfg.chunk : (c + 1) * cfg.chunk]) for c in todo)
        if pool is None:
            results = (label_chunk(scene_path, map_dirs, out, c, cfg) for c in todo)
            try:
                for _ in progress(results, len(todo)) if progress else results:
                    pass
            finally:
                release_worker()
        else:
            vp = str(Path(out) / VIEWPOINTS_DIR)
            futs = [pool.submit(_pool_chunk, str(scene_path), map_dirs, cfg, c, c * cfg.chunk, points[c * cfg.chunk : (c + 1) * cfg.chunk], vp) for c in todo]
            for f in progress(futs, len(todo)) if progress else futs:
                f.result()
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    summary = finish(scene_path, map_dirs, out, cfg)
    wall = time.perf_counter() - t0
    per_wp = round(wall / n_todo, 3) if n_todo else 0.0  # counts waypoints, not chunks: the last chunk may be short
    summary |= {"seconds": round(wall, 2), "seconds_per_waypoint": per_wp, "workers": cfg.workers}
    write_json(Path(out) / "summary.json", summary, indent=1)
    return summary
