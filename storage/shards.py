"""Scene shards: one immutable folder per (scene content, full pipeline config, schema version).

A shard is written in a temporary folder next to its final place, ``_SUCCESS.json`` (counts, sha256
of every file, config, code version) is written last, and the folder is renamed into place. A
folder without ``_SUCCESS.json`` does not exist for readers; ``gc`` removes leftovers of crashed writers.

    <root>/scenes/<scene_id>/<shard_id>/
        arrays.zarr/      landmarks/{xyz,rgb,error,track_len,point3D_id}, cameras/{qvec,tvec,center},
                          waypoints/xyz, viewpoints/{t_err_m,r_err_deg,n_inliers,status} shaped
                          (level, waypoint, roll, row, col), sparsity/<level>/{landmark_index,camera_index},
                          with paths: paths/{path,step,xyz,tangent}, path_viewpoints/* (level, path waypoint, ...)
        scenes.parquet  map_images.parquet  waypoints.parquet  viewpoints.parquet  (paths.parquet)
        colmap/           the SfM model (COLMAP binary)
        _SUCCESS.json
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from pipeline.contract import PATHS_DIR, PATHS_FILE, STATUSES, THRESHOLDS, WAYPOINTS_FILE, success, threshold_key, viewpoint_files
from pipeline.errors import InputError
from pipeline.maps.capture import load_capture
from pipeline.maps.map_files import check_map, load_cameras, load_landmarks

from .layout import SCHEMA_VERSION, SUCCESS, TMP_PREFIX, code_version, content_id, scenes_dir, sha256_file


def scene_id_of(scene_path: Path) -> str:
    """Content address of a scene: the sha256 of its file (first 16 hex digits)."""
    return sha256_file(Path(scene_path))[:16]


def shard_id_of(scene_id: str, config: dict) -> str:
    return content_id({"scene": scene_id, "config": config, "schema": SCHEMA_VERSION})


def shard_path(root: Path, scene_id: str, shard_id: str) -> Path:
    return scenes_dir(root) / scene_id / shard_id


def existing_shard(root: Path, scene_id: str, config: dict) -> Path | None:
    """The complete shard of this scene and config if one was written (the build skips the scene)."""
    d = shard_path(root, scene_id, shard_id_of(scene_id, config))
    return d if (d / SUCCESS).exists() else None


def _array(g: zarr.Group, name: str, data: np.ndarray, chunk_rows: int = 65536) -> None:
    data = np.ascontiguousarray(data)
    chunks = (min(max(len(data), 1), chunk_rows), *data.shape[1:]) if data.ndim else ()
    g.create_array(name, data=data, chunks=chunks, fill_value=_fill(data))


def _fill(data: np.ndarray):
    """What a chunk that is not on disk reads as: NaN for floats (a lost label reads as a failure, never as 0 m
    error), -1 for signed integers (no status, no index), 0 otherwise. The readers refuse a shard with a listed
    chunk missing anyway (storage.reader.check_arrays)."""
    if np.issubdtype(data.dtype, np.floating):
        return np.nan
    return -1 if np.issubdtype(data.dtype, np.signedinteger) else 0


def _viewpoint_arrays(vp: pa.Table, n_wp: int, levels: list[int], rolls: list[float], rows: int, cols: int) -> dict[str, np.ndarray]:
    shape = (len(levels), n_wp, len(rolls), rows, cols)
    out = {
        "t_err_m": np.full(shape, np.nan, np.float32),
        "r_err_deg": np.full(shape, np.nan, np.float32),
        "n_inliers": np.zeros(shape, np.int32),
        "status": np.full(shape, -1, np.int8),
    }
    names = ("sparsity", "waypoint", "roll_deg", "row", "col", "t_err_m", "r_err_deg", "n_inliers", "status")
    c = {k: vp.column(k).to_numpy(zero_copy_only=False) for k in names}
    idx = (
        np.searchsorted(levels, c["sparsity"]),
        c["waypoint"],
        np.searchsorted(rolls, c["roll_deg"]),
        c["row"].astype(int),
        c["col"].astype(int),
    )
    out["t_err_m"][idx], out["r_err_deg"][idx], out["n_inliers"][idx] = c["t_err_m"], c["r_err_deg"], c["n_inliers"]
    out["status"][idx] = np.array([STATUSES.index(s) for s in c["status"]], np.int8)
    return out


def _label_stats(vp: pa.Table, base_level: int) -> dict:
    """Success counts per threshold at the base level: exact to aggregate across shards."""
    m = (vp.column("sparsity").to_numpy() == base_level) & (vp.column("roll_deg").to_numpy() == 0)
    t, r, w = vp.column("t_err_m").to_numpy()[m], vp.column("r_err_deg").to_numpy()[m], vp.column("waypoint").to_numpy()[m]
    ok = {threshold_key(*th): success(t, r, *th) for th in THRESHOLDS}
    return {
        "viewpoints": int(m.sum()),
        "successes": {k: int(s.sum()) for k, s in ok.items()},
        "waypoints": len(np.unique(w)),
        "waypoints_any_success": {k: len(np.unique(w[s])) for k, s in ok.items()},  # -> the upper bound
    }


def write_shard(root: Path, scene_path: Path, map_dir: Path, labels_dir: Path, config: dict, check_scene: bool = True) -> Path:
    """Write (or find) the shard of one labelled scene; returns its folder. Idempotent and crash-safe.

    ``check_scene=False`` files the labels under another scene file's address on purpose (tests that need several
    scenes of one labelled folder)."""
    scene_path, map_dir, labels_dir = Path(scene_path), Path(map_dir), Path(labels_dir)
    check_map(map_dir)
    if not (labels_dir / "summary.json").exists():
        raise InputError(labels_dir, "is not a finished label folder (no summary.json)", "Run `actloc label` to completion first.")
    scene_id = scene_id_of(scene_path)
    if check_scene:
        _check_same_scene(scene_path, scene_id, labels_dir)
    shard_id = shard_id_of(scene_id, config)
    final = shard_path(root, scene_id, shard_id)
    if (final / SUCCESS).exists():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f"{TMP_PREFIX}{shard_id}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        _write_contents(tmp, scene_id, shard_id, scene_path, map_dir, labels_dir, config)
        try:
            os.rename(tmp, final)
        except OSError:  # another writer finished the same shard first: same content by construction
            if not (final / SUCCESS).exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _check_same_scene(scene_path: Path, scene_id: str, labels_dir: Path) -> None:
    """The labels were made of this scene (their config names the scene file; where it is still there, its content
    must be this one): labels filed under another scene's id would train on the wrong map."""
    cfg = labels_dir / "config.json"
    made_of = Path(json.loads(cfg.read_text()).get("scene", "")) if cfg.exists() else None
    if made_of and made_of.is_file() and scene_id_of(made_of) != scene_id:
        raise InputError(scene_path, f"is not the scene {labels_dir} was labelled in ({made_of})", f"Pass --scene {made_of}, or label this scene first.")


def _write_paths(g: zarr.Group, tmp: Path, scene_id: str, paths_dir: Path, levels: list[int], rolls: list[float], rows: int, cols: int) -> int:
    """paths/{path,step,xyz,tangent} and path_viewpoints/* (level, path waypoint, roll, row, col); paths.parquet."""
    t = pq.read_table(paths_dir / PATHS_FILE)
    P = g.create_group("paths")
    _array(P, "path", t.column("path").to_numpy().astype(np.int32))
    _array(P, "step", t.column("step").to_numpy().astype(np.int32))
    _array(P, "xyz", np.column_stack([t.column(c).to_numpy() for c in ("x", "y", "z")]).astype(np.float32))
    _array(P, "tangent", np.column_stack([t.column(c).to_numpy() for c in ("tx", "ty", "tz")]).astype(np.float32))
    vp = pq.read_table(viewpoint_files(paths_dir))
    V = g.create_group("path_viewpoints")
    for k, a in _viewpoint_arrays(vp, t.num_rows, levels, rolls, rows, cols).items():
        V.create_array(k, data=a, chunks=(1, min(max(t.num_rows, 1), 64), *a.shape[2:]), fill_value=_fill(a))
    pq.write_table(t.append_column("scene_id", pa.array([scene_id] * t.num_rows)), tmp / PATHS_FILE)
    return t.num_rows


def _write_contents(tmp: Path, scene_id: str, shard_id: str, scene_path: Path, map_dir: Path, labels_dir: Path, config: dict) -> None:
    label_summary = json.loads((labels_dir / "summary.json").read_text())
    label_cfg = json.loads((labels_dir / "config.json").read_text())
    K, views = load_capture(map_dir / "capture")
    lm, cams = load_landmarks(map_dir), load_cameras(map_dir)
    wp = pq.read_table(labels_dir / WAYPOINTS_FILE)
    vp = pq.read_table(viewpoint_files(labels_dir))
    levels = sorted(int(x) for x in label_summary["sparsity_levels"])
    rolls = sorted(float(x) for x in label_cfg["rolls"])
    rows, cols = label_summary["grid"]
    grid = label_cfg["grid"]

    g = zarr.open_group(tmp / "arrays.zarr", mode="w", zarr_format=3)
    attrs = {"schema_version": SCHEMA_VERSION, "scene_id": scene_id, "shard_id": shard_id, "grid": grid, "intrinsics": K.to_dict()}
    g.attrs.update(attrs | {"levels": levels, "rolls": rolls, "config": config})
    L = g.create_group("landmarks")
    for k in ("xyz", "rgb", "error", "track_len", "point3D_id"):
        _array(L, k, lm[k])
    C = g.create_group("cameras")
    for k in ("qvec", "tvec", "center"):
        _array(C, k, cams[k])
    xyz = np.column_stack([wp.column(c).to_numpy() for c in ("x", "y", "z")]).astype(np.float32)
    _array(g.create_group("waypoints"), "xyz", xyz)
    V = g.create_group("viewpoints")
    for k, a in _viewpoint_arrays(vp, len(xyz), levels, rolls, rows, cols).items():
        V.create_array(k, data=a, chunks=(1, min(len(xyz), 64), *a.shape[2:]), fill_value=_fill(a))
    S = g.create_group("sparsity")
    pid_index = {int(p): i for i, p in enumerate(lm["point3D_id"])}
    name_index = {str(n): i for i, n in enumerate(cams["name"])}
    for lvl in levels:
        sub = map_dir if lvl == 0 else labels_dir / "maps" / f"sparsity-{lvl:02d}"
        G = S.create_group(str(lvl))
        _array(G, "landmark_index", np.array([pid_index[int(p)] for p in load_landmarks(sub)["point3D_id"]], np.int64))
        _array(G, "camera_index", np.array([name_index[str(n)] for n in load_cameras(sub)["name"]], np.int64))

    counts = {}
    if (labels_dir / PATHS_DIR / "summary.json").exists():  # the scene's paths, every waypoint labelled like the waypoints
        counts["path_waypoints"] = _write_paths(g, tmp, scene_id, labels_dir / PATHS_DIR, levels, rolls, rows, cols)
    pq.write_table(vp.append_column("scene_id", pa.array([scene_id] * vp.num_rows)), tmp / "viewpoints.parquet")
    pq.write_table(wp.append_column("scene_id", pa.array([scene_id] * wp.num_rows)), tmp / "waypoints.parquet")
    registered = set(cams["name"].tolist())
    pq.write_table(
        pa.table({
            "scene_id": [scene_id] * len(views), "name": [v.name for v in views], "registered": [v.name in registered for v in views],
            "x": [v.position[0] for v in views], "y": [v.position[1] for v in views], "z": [v.position[2] for v in views],
            "yaw_deg": [v.yaw_deg for v in views], "pitch_deg": [v.pitch_deg for v in views],
        }),
        tmp / "map_images.parquet",
    )  # fmt: skip
    counts = {"landmarks": len(lm["xyz"]), "cameras": len(cams["name"]), "map_images": len(views), "waypoints": len(xyz), **counts}
    counts["viewpoints_rows"] = vp.num_rows
    map_summary = json.loads((map_dir / "summary.json").read_text())
    mapper = {"mapper": map_summary.get("mapper", "incremental"), "mapper_reason": map_summary.get("mapper_reason", "")}  # older maps: incremental
    scene_row = {
        "scene_id": [scene_id],
        "shard_id": [shard_id],
        "source": [str(scene_path)],
        **{k: [v] for k, v in counts.items()},
        "mapper": [mapper["mapper"]],
    }
    pq.write_table(pa.table(scene_row), tmp / "scenes.parquet")
    shutil.copytree(map_dir / "colmap", tmp / "colmap")
    shutil.copy(map_dir / "summary.json", tmp / "map_summary.json")  # which mapper made the map and why, its gate figures
    if (map_dir / "features.json").exists():
        shutil.copy(map_dir / "features.json", tmp / "features.json")

    files = sorted(p for p in tmp.rglob("*") if p.is_file())
    success_doc = {
        "schema_version": SCHEMA_VERSION,
        "scene_id": scene_id,
        "shard_id": shard_id,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "code_version": code_version(),
        "config": config,
        "counts": counts,
        "map": mapper,
        "labels": _label_stats(vp, levels[0]),
        "files": {str(p.relative_to(tmp)): sha256_file(p) for p in files},
    }
    (tmp / SUCCESS).write_text(json.dumps(success_doc, indent=1))  # last: the shard exists from here on
