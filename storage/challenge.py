"""The ActLoc challenge's layout (rvp-group/actloc_benchmark) in and out of our shards.

Per scene, the challenge ships a reference SfM (``scene_reconstruction/``: a COLMAP model, with its ``database.db``)
and per waypoint the views it localized: ``img_name_to_colmap_Tcw.txt`` (``name qw qx qy qz tx ty tz``, the view's
cam_from_world), ``img_nm_to_colmap_cam.txt`` (``name PINHOLE w h fx fy cx cy``) and ``pose_errors.txt`` (``#
image_name trans_e_m rot_e_deg``); ``sampled_waypoints.txt`` lists the waypoints. Its training data splits the files
into ``raw_images/<scene>/...`` and ``sfm_and_localization_results/<scene>/...``; ``export`` writes both into one
scene folder, and ``import_scenes`` reads either.

A view's yaw and pitch come from its pose (after the import turns the model upright), its LocMap cell is the grid's
cell there (the grid itself from the views: 6 x 18 at the challenge's -60..40 degrees); a view that is not in
``pose_errors.txt``, or whose errors are not finite, failed. Only sparsity level 0 comes in: the other levels' labels
would need the query images localized again against each sparsified map.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import colmap_import
from pipeline.contract import STATUS_OK, STATUS_PNP_FAILED, VIEWPOINTS_DIR, WAYPOINTS_FILE, chunk_name
from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics, camera_center, pose_from_view, rotation_from_quat, view_angles

log = logging.getLogger(__name__)

POSES, CAMERAS, ERRORS, WAYPOINTS = "img_name_to_colmap_Tcw.txt", "img_nm_to_colmap_cam.txt", "pose_errors.txt", "sampled_waypoints.txt"
SFM = "scene_reconstruction"
RESULTS = "sfm_and_localization_results"  # the training data's second half, beside raw_images/
ON_GRID_DEG = 1.0  # a view's yaw/pitch must be this close to its cell's


def _rows(path: Path, n: int) -> list[list[str]]:
    rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if bad := [r for r in rows if len(r) != n]:
        raise InputError(path, f"has rows of {len(bad[0])} fields, not {n}: {' '.join(bad[0])[:80]}", "Use the challenge's files as written by its scripts.")
    return rows


def _waypoint_index(name: str) -> int:
    m = re.search(r"(\d+)$", name)
    if m is None:
        raise InputError(name, "is not a waypoint folder (waypoint_<n>)", "Keep the challenge's folder names.")
    return int(m.group(1))


# --- export -----------------------------------------------------------------------------------------------------


def export(root: Path, version: str, out: Path, split: str | None = None, level: int = 0) -> list[Path]:
    """Write each scene of ``version`` (or of one split) in the challenge's layout: our ground-truth view poses,
    intrinsics and errors at one sparsity level (a failed view: ``inf inf``). Returns the scene folders."""
    from .reader import ShardArrays
    from .versions import load_version, shard_dirs

    manifest = load_version(Path(root), version)
    written = []
    for shard in shard_dirs(Path(root), manifest, split):
        a = ShardArrays(shard)
        k = a.level_index(level)
        scene = Path(out) / a.scene_id
        if scene.exists():
            shutil.rmtree(scene)
        (scene / SFM).mkdir(parents=True)
        for f in (shard / "colmap").iterdir():
            shutil.copy(f, scene / SFM / f.name)
        wp = a.waypoints
        (scene / WAYPOINTS).write_text("# id x y z\n" + "".join(f"{i + 1} {x:.6f} {y:.6f} {z:.6f}\n" for i, (x, y, z) in enumerate(wp)))
        K, g = a.intrinsics, a.grid
        t_err, r_err = a.t_err[k, :, a.roll0], a.r_err[k, :, a.roll0]
        for i, w in enumerate(wp):
            d = scene / f"waypoint_{i + 1}"
            d.mkdir()
            poses, cams, errs = [], [], ["# image_name trans_e_m rot_e_deg"]
            for r, c, yaw, pitch in g.cells():
                name = f"waypoint_{i + 1:05d}_x{pitch:g}_y{yaw:g}.jpg"
                poses.append(colmap_import.pose_line(name, *pose_from_view(w, yaw, pitch)))
                cams.append(f"{name} PINHOLE {K.width} {K.height} " + " ".join(f"{v:.9g}" for v in K.colmap_params()))
                te, re_ = float(t_err[i, r, c]), float(r_err[i, r, c])
                errs.append(f"{name} {te:.9g} {re_:.9g}" if np.isfinite(te) and np.isfinite(re_) else f"{name} inf inf")
            (d / POSES).write_text("\n".join(poses) + "\n")
            (d / CAMERAS).write_text("\n".join(cams) + "\n")
            (d / ERRORS).write_text("\n".join(errs) + "\n")
        written.append(scene)
        log.info("exported %s: %d waypoints x %d views", a.scene_id, len(wp), g.rows * g.cols)
    return written


# --- import -----------------------------------------------------------------------------------------------------


def scene_folders(folder: Path) -> list[Path]:
    """The scenes under ``folder``: folders holding scene_reconstruction/ (the challenge's raw_images/ and
    sfm_and_localization_results/ halves are found by name)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "is not a folder", "Pass the challenge's training_data folder (or one scene folder).")
    if (folder / SFM).is_dir():
        return [folder]
    base = folder / RESULTS if (folder / RESULTS).is_dir() else folder
    found = sorted(p for p in base.iterdir() if (p / SFM).is_dir())
    if not found:
        raise InputError(folder, f"holds no scene folder with a {SFM}/", "Pass the challenge's training_data (or formatted_training_data) folder.")
    return found


def _halves(scene: Path) -> list[Path]:
    """A scene's folders: itself, and its twin in the other half of the training data (raw_images/ holds the view
    poses, sfm_and_localization_results/ the errors)."""
    data = scene.parent.parent
    return [scene, *(p for p in (data / "raw_images" / scene.name, data / RESULTS / scene.name) if p.is_dir() and p != scene)]


def _find(scene: Path, rel: str) -> Path | None:
    return next((h / rel for h in _halves(scene) if (h / rel).exists()), None)


def waypoint_folders(scene: Path) -> list[str]:
    names = sorted({p.name for h in _halves(scene) for p in h.glob("waypoint_*") if p.is_dir()}, key=_waypoint_index)
    if not names or not all(_find(scene, f"{n}/{POSES}") for n in names):
        raise InputError(scene, f"has no waypoint_*/ folders with {POSES}", "Pass a scene of the challenge's training data with viewpoints.")
    return names


def import_scenes(folder: Path, root: Path, version: str, up: str = "auto", split=(0.8, 0.1, 0.1), seed: int = 0) -> dict:
    """Every scene under ``folder`` as a shard of ``root``, published as ``version``."""
    from .layout import sha256_file
    from .shards import write_shard
    from .versions import publish

    shards = []
    for scene in scene_folders(folder):
        names = waypoint_folders(scene)  # before any work: a scene without views is named, not half imported
        model, fmt = colmap_import.find_model(scene / SFM)
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            summary = colmap_import.import_colmap(model, tmp / "map", database=_find(scene, f"{SFM}/database.db"), up=up, write_model=True)
            grid, K = _labels(scene, names, np.asarray(summary["world_from_colmap"]), tmp / "labels")
            _capture(tmp / "map", K)
            config = {"source": "actloc-challenge", "scene": scene.name, "grid": asdict(grid), "intrinsics": K.to_dict(), "levels": [0]}
            # the scene's address: its name and the content of its model and view files (a shared model stays two scenes)
            files = [model / f"{n}.{fmt}" for n in colmap_import.MODEL_FILES] + [_find(scene, f"{n}/{f}") for n in names for f in (POSES, ERRORS)]
            ident = tmp / "scene.json"
            ident.write_text(json.dumps({"scene": scene.name, "files": [sha256_file(f) for f in files if f is not None]}))
            shards.append(write_shard(Path(root), ident, tmp / "map", tmp / "labels", config, check_scene=False))
        log.info("imported %s: %d waypoints (sparsity level 0 only: other levels need the query images localized again)", scene.name, len(names))
    m = publish(
        Path(root), version, shards, split=split, seed=seed, notes=f"imported from the ActLoc challenge layout at {Path(folder).resolve()} (level 0 only)"
    )
    return {"version": m["name"], "scenes": len(shards), "splits": {k: len(v) for k, v in m["splits"].items()}}


def _capture(map_dir: Path, K: Intrinsics) -> None:
    """capture/capture.json for an imported map: its registered images as the mapping views (no images on disk), and
    the intrinsics of the labelled views."""
    from pipeline.capture import CapturedImage
    from pipeline.map_files import load_cameras

    cams = load_cameras(map_dir)
    views = [
        asdict(CapturedImage(str(name), c.tolist(), *view_angles(rotation_from_quat(q)), list(map(float, q)), list(map(float, t))))
        for name, q, t, c in zip(cams["name"], cams["qvec"], cams["tvec"], cams["center"], strict=True)
    ]
    (map_dir / "capture").mkdir(exist_ok=True)
    (map_dir / "capture" / "capture.json").write_text(json.dumps({"intrinsics": K.to_dict(), "images": views}))


def _labels(scene: Path, wp_dirs: list[str], T: np.ndarray, out: Path) -> tuple[Grid, Intrinsics]:
    """A label folder (waypoints.parquet, one viewpoint chunk, summary.json, config.json) from the scene's files."""
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    waypoints, views, K = [], [], None
    for w, name in enumerate(wp_dirs):
        pose_file = _find(scene, f"{name}/{POSES}")
        poses = {r[0]: (np.array(r[1:5], float), np.array(r[5:8], float)) for r in _rows(pose_file, 8)}
        errs_file = _find(scene, f"{name}/{ERRORS}")
        errs = {r[0]: (float(r[1]), float(r[2])) for r in _rows(errs_file, 3)} if errs_file else {}  # a view not listed failed
        if K is None and (cams := _find(scene, f"{name}/{CAMERAS}")):
            _, _, width, height, fx, fy, cx, cy = _rows(cams, 8)[0]
            K = Intrinsics(int(width), int(height), float(fx), float(fy), float(cx) - 0.5, float(cy) - 0.5)  # COLMAP's centre is ours + 0.5
        centers = []
        for img, (q, t) in poses.items():
            R, tw = colmap_import.from_colmap(rotation_from_quat(q / np.linalg.norm(q)), t, T)  # cam_from_world in our upright frame
            centers.append(camera_center(R, tw))
            te, re_ = errs.get(img, (np.nan, np.nan))
            views.append((w, *view_angles(R), te, re_))
        c = np.array(centers)
        if np.ptp(c, axis=0).max() > 1e-3 * max(1.0, s):
            raise InputError(pose_file, "holds views at different positions", "A waypoint's views share one camera centre.")
        waypoints.append(c.mean(axis=0))
    v = np.array(views, dtype=np.float64)
    v[:, 1] = (np.round(v[:, 1], 6) + 180.0) % 360.0 - 180.0  # yaw in [-180, 180): atan2's +180 is the grid's -180
    pitches, yaws = np.unique(np.round(v[:, 2], 3)), np.unique(np.round(v[:, 1], 3))
    rows = len(np.unique(np.round(pitches)))
    grid = Grid(
        rows, int(round(360.0 / np.median(np.diff(np.sort(yaws))))) if len(yaws) > 1 else 1, float(np.round(pitches.max())), float(np.round(yaws.min()))
    )
    row = np.rint((grid.pitch_top_deg - v[:, 2]) / grid.pitch_step_deg).astype(int)
    col = np.rint(((v[:, 1] - grid.yaw_start_deg) % 360.0) / grid.yaw_step_deg).astype(int) % grid.cols
    off = np.abs(grid.pitches()[np.clip(row, 0, grid.rows - 1)] - v[:, 2]) + np.abs((grid.yaws()[col] - v[:, 1] + 180) % 360 - 180)
    if (off > ON_GRID_DEG).any() or (row < 0).any() or (row >= grid.rows).any():
        raise InputError(
            scene, f"has views off a regular yaw x pitch grid (by up to {off.max():.1f} degrees)", "Import views taken on the challenge's 20 degree grid."
        )
    te, re_ = v[:, 3], v[:, 4]
    ok = np.isfinite(te) & np.isfinite(re_)
    out.mkdir(parents=True)
    (out / VIEWPOINTS_DIR).mkdir()
    wpa = np.array(waypoints)
    pq.write_table(pa.table({"waypoint": np.arange(len(wpa), dtype=np.int32), "x": wpa[:, 0], "y": wpa[:, 1], "z": wpa[:, 2]}), out / WAYPOINTS_FILE)
    n = len(v)
    pq.write_table(
        pa.table({
            "waypoint": v[:, 0].astype(np.int32), "row": row.astype(np.int16), "col": col.astype(np.int16),
            "yaw_deg": grid.yaws()[col].astype(np.float32), "pitch_deg": grid.pitches()[row].astype(np.float32),
            "roll_deg": np.zeros(n, np.float32), "sparsity": np.zeros(n, np.int16),
            "status": np.where(ok, STATUS_OK, STATUS_PNP_FAILED), "n_features": np.full(n, -1, np.int32), "n_matches": np.full(n, -1, np.int32),
            "n_inliers": np.full(n, -1, np.int32),
            "t_err_m": np.where(ok, te, np.nan).astype(np.float32), "r_err_deg": np.where(ok, re_, np.nan).astype(np.float32),
        }),
        out / VIEWPOINTS_DIR / chunk_name(0),
    )  # fmt: skip
    (out / "summary.json").write_text(json.dumps({"grid": [grid.rows, grid.cols], "sparsity_levels": [0], "waypoints": len(wpa), "source": str(scene)}))
    (out / "config.json").write_text(json.dumps({"scene": "", "rolls": [0.0], "grid": asdict(grid)}))
    return grid, K or Intrinsics()
