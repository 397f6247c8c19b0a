"""The ActLoc challenge's layout (rvp-group/actloc_benchmark) in and out of our shards.

Its training data splits each scene in two halves of one folder: ``raw_images/<scene>/`` holds the views (per
waypoint ``waypoint_<n>/`` with the images, ``img_name_to_colmap_Tcw.txt`` (``name qw qx qy qz tx ty tz``, the view's
cam_from_world) and ``img_nm_to_colmap_cam.txt`` (``name PINHOLE w h fx fy cx cy``)), ``sampled_viewpoints.txt`` and the
mesh; ``sfm_and_localization_results/<scene>/`` the reference SfM (``scene_reconstruction/reference_sfm/``, a COLMAP
model, with its ``database.db``) and per waypoint ``waypoint_<n>/scene_reconstruction/pose_errors.txt`` (``#
image_name trans_e_m rot_e_deg``). ``export`` writes that layout; ``import_scenes`` reads it, and one scene folder
holding both halves' files flat (the files one level up) as well.

A view's yaw and pitch come from its pose (after the import turns the model upright), its LocMap cell is the grid's
cell there (the grid itself from the views: 6 x 18 at the challenge's -60..40 degrees); a view that is not in
``pose_errors.txt``, or whose errors are not finite, failed. Level 0 is the challenge's own ``pose_errors.txt``. The
other sparsity levels need the views localized again against each sparsified map: our sparsifier and localizer do it
where the scene has the SfM database with the model's descriptors (one COLMAP's SIFT wrote; hloc's databases hold
none) and every view's image; without them level 0 comes in alone, and the import says why.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import tempfile
from dataclasses import asdict, dataclass
from itertools import groupby
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.contract import MAPS_DIR, STATUS_OK, STATUS_PNP_FAILED, VIEWPOINTS_DIR, WAYPOINTS_FILE, chunk_name
from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics, camera_center, pose_from_view, rotation_from_quat, view_angles
from pipeline.maps import colmap_import

log = logging.getLogger(__name__)

POSES, CAMERAS, ERRORS, WAYPOINTS = "img_name_to_colmap_Tcw.txt", "img_nm_to_colmap_cam.txt", "pose_errors.txt", "sampled_viewpoints.txt"
SFM, REFERENCE = "scene_reconstruction", "reference_sfm"
RAW, RESULTS = "raw_images", "sfm_and_localization_results"  # the training data's two halves
DATABASE = "database.db"
FEATURES = "features.json"  # ours, beside an exported model: the SIFT its descriptors came from (COLMAP's without it)
RELOCALIZED_LEVELS = (0, 30, 60, 90)  # what ``sparsity="auto"`` imports where the views can be localized again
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


EXPORT_RECORD = "actloc_export.json"  # ours, at an export's top: what it holds (version, split, level, scenes)


def _check_export_folder(out: Path, record: dict) -> None:
    """An export folder holds one version's split at one level: writing another into it would mix them silently
    (the challenge's scripts read every scene there)."""
    f = Path(out) / EXPORT_RECORD
    if not f.is_file():
        return
    try:
        old = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError):
        old = {}
    held = {k: old.get(k) for k in ("version", "split", "level")}
    if held != {k: record[k] for k in held}:
        what = f"holds an export of version {held['version']!r} (split {held['split'] or 'all'}, sparsity {held['level']} %)"
        ask = f"version {record['version']!r} (split {record['split'] or 'all'}, sparsity {record['level']} %)"
        raise InputError(f"--out {out}", f"{what}; writing {ask} into it would mix them", "Pass another --out folder, or remove that one first.")


def _level_model(shard: Path, a, level: int, dst: Path) -> None:
    """The map at one sparsity level as a COLMAP model: the level's landmarks and cameras of the shard's model (the
    full model at level 0), written to ``dst``."""
    from pipeline.maps.observations import registered_names

    rec = colmap_import.read_model(shard / "colmap")
    li, ci = a.subsets(level)
    names = registered_names(rec)
    keep_images = {names[i] for i in ci}
    keep_points = set(a.point3D_id[li].tolist())
    for pid in list(rec.point3D_ids()):
        if pid not in keep_points:
            rec.delete_point3D(pid)
    for im in list(rec.images.values()):  # pycolmap 4: an image's pose is its frame's (one image per frame here)
        if im.has_pose and im.name not in keep_images:
            rec.deregister_frame(im.frame_id)
    rec.write(str(dst))


def _source_mesh(shard: Path):
    """The scene's mesh as the build loaded it (z-up, metric, any source), or None where its source is not on this
    machine."""
    from pipeline.scenes.meshes import load_scene
    from storage.reader import read_success

    src = Path(pq.read_table(shard / "scenes.parquet", columns=["source"]).column("source")[0].as_py())
    if not src.is_file():
        return None
    m = read_success(shard).get("config", {}).get("map", {})
    kw = {} if src.suffix.lower() == ".sh3d" else {"up": m.get("up", "auto"), "unit_scale": m.get("unit_scale", 1.0)}
    return load_scene(src, **kw)


def _export_mesh(mesh, shard: Path, dst: Path) -> None:
    """The scene's mesh as a GLB in the frame of the exported poses and model, where the source is still on disk: the
    challenge's capture script reads a GLB's coordinates as they are, so a y-up GLB beside z-up poses would put its
    cameras metres off (a waypoint 8 m up in a 2.7 m room)."""
    from pipeline.scenes.meshes import scene_glb

    if mesh is None:
        log.warning("%s: its mesh is not on this machine; exported without one", shard.name)
        return
    dst.write_bytes(scene_glb(mesh))


def _mapping_views(shard: Path) -> list:
    """The mapping images at their ground-truth poses (map_images.parquet), in the order the build captured them."""
    from pipeline.geometry import pose_from_view, quat_from_rotation
    from pipeline.maps.capture import CapturedImage

    rows = pq.read_table(shard / "map_images.parquet").to_pylist()
    out = []
    for r in rows:
        c = [r["x"], r["y"], r["z"]]
        R, t = pose_from_view(np.array(c), r["yaw_deg"], r["pitch_deg"])
        out.append(CapturedImage(r["name"], c, r["yaw_deg"], r["pitch_deg"], list(map(float, quat_from_rotation(R))), list(map(float, t))))
    return out


def _write_pose_files(folder: Path, poses: list[tuple[str, np.ndarray, np.ndarray]], K: Intrinsics) -> None:
    """A folder's img_name_to_colmap_Tcw.txt (``name`` and cam_from_world) and img_nm_to_colmap_cam.txt (its PINHOLE)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / POSES).write_text("".join(colmap_import.pose_line(n, R, t) + "\n" for n, R, t in poses))
    cam = f" PINHOLE {K.width} {K.height} " + " ".join(f"{v:.9g}" for v in K.colmap_params())
    (folder / CAMERAS).write_text("".join(f"{n}{cam}\n" for n, _, _ in poses))


def export(root: Path, version: str, out: Path, split: str | None = None, level: int = 0, images: bool = False, progress=None) -> list[Path]:
    """Write each scene of ``version`` (or of one split) in the challenge's layout under ``out``: raw_images/ (our
    ground-truth poses and intrinsics of the mapping images and of every view, the waypoints, the mesh in their frame
    where its source is still on disk) and sfm_and_localization_results/ (the map's model at that sparsity level, its
    errors there; a failed view: ``inf inf``). ``images``: also the images themselves, rendered again from the mesh,
    the model's ``database.db`` and each waypoint's ``results.txt`` (see ``_export_images``). ``out`` records what it
    holds (``EXPORT_RECORD``): another version, split or level is refused there, before anything is written. Returns
    the scenes' results folders."""
    from pipeline.atomic import write_json
    from storage.reader import ShardArrays
    from storage.versions import load_version, shard_dirs

    manifest = load_version(Path(root), version)
    shards = shard_dirs(Path(root), manifest, split)
    record = {"version": manifest["name"], "split": split, "level": int(level), "scenes": [], "images": {}}
    _check_export_folder(Path(out), record)
    for shard in shards:  # every scene has the level (and, for images, its mesh and mapping images), before any is written
        if level not in (have := ShardArrays(shard).levels):
            raise InputError("--level", f"is {level}, which {shard.name} is not labelled at (has {have})", "Export a level it has.")
        if images:
            src = pq.read_table(shard / "scenes.parquet", columns=["source"]).column("source")[0].as_py()
            if not Path(src).is_file() or not (shard / "map_images.parquet").is_file() or _model_intrinsics(shard / "colmap") is None:
                raise InputError(
                    "--images", f"needs each scene's mesh to render its images again, and {shard.name}'s ({src}) is not on this machine",
                    "Export without --images, or put the mesh back where the build read it.",
                )  # fmt: skip
    written = []
    for shard in shards:
        a = ShardArrays(shard)
        k = a.level_index(level)
        raw, res = Path(out) / RAW / a.scene_id, Path(out) / RESULTS / a.scene_id
        for d in (raw, res):
            if d.exists():
                shutil.rmtree(d)
        model = res / SFM / REFERENCE
        model.mkdir(parents=True)
        raw.mkdir(parents=True)
        if level == 0:
            for f in (shard / "colmap").iterdir():
                shutil.copy(f, model / f.name)
        else:
            _level_model(shard, a, level, model)
        if (shard / FEATURES).exists():
            shutil.copy(shard / FEATURES, model / FEATURES)
        mesh = _source_mesh(shard)
        _export_mesh(mesh, shard, raw / f"{a.scene_id.split('-', 1)[-1]}.glb")  # its parser finds <name after the first dash>.glb
        wp = a.waypoints
        (raw / WAYPOINTS).write_text("# id x y z\n" + "".join(f"{i + 1} {x:.6f} {y:.6f} {z:.6f}\n" for i, (x, y, z) in enumerate(wp)))
        map_K = _model_intrinsics(shard / "colmap")
        mapping = _mapping_views(shard) if (shard / "map_images.parquet").is_file() and map_K else []
        if mapping:  # the mapping images' poses and camera, as the challenge's scene_reconstruction/ holds them
            _write_pose_files(raw / SFM, [(v.name, rotation_from_quat(np.array(v.qvec)), np.array(v.tvec)) for v in mapping], map_K)
        K, g = a.intrinsics, a.grid
        t_err, r_err = a.t_err[k, :, a.roll0], a.r_err[k, :, a.roll0]
        for i, w in enumerate(wp):
            views, errors = raw / f"waypoint_{i + 1}", res / f"waypoint_{i + 1}" / SFM
            errors.mkdir(parents=True)
            _write_pose_files(views, [(view_name(i + 1, yaw, pitch), *pose_from_view(w, yaw, pitch)) for _, _, yaw, pitch in g.cells()], K)
            errs = ["# image_name trans_e_m rot_e_deg"]
            for r, c, yaw, pitch in g.cells():
                te, re_ = float(t_err[i, r, c]), float(r_err[i, r, c])
                ok = np.isfinite(te) and np.isfinite(re_)
                errs.append(f"{view_name(i + 1, yaw, pitch)} " + (f"{te:.9g} {re_:.9g}" if ok else "inf inf"))
            (errors / ERRORS).write_text("\n".join(errs) + "\n")
        if images:
            record["images"][a.scene_id] = _export_images(shard, a, mesh, mapping, map_K, raw, res, t_err, r_err, progress)
        written.append(res)
        record["scenes"].append(a.scene_id)
        write_json(Path(out) / EXPORT_RECORD, record, indent=1)
        log.info("exported %s: %d waypoints x %d views at sparsity %d %%%s", a.scene_id, len(wp), g.rows * g.cols, level, " with images" if images else "")
    return written


def _model_intrinsics(model: Path) -> Intrinsics | None:
    """The intrinsics of a built map's one PINHOLE camera (ours: COLMAP's principal point less 0.5); None for a model
    of other cameras (an imported one: its own files say them)."""
    cams = list(colmap_import.read_model(model).cameras.values())
    if len(cams) != 1 or cams[0].model.name != "PINHOLE":
        return None
    cam = cams[0]
    fx, fy, cx, cy = (float(v) for v in cam.params[:4])
    return Intrinsics(int(cam.width), int(cam.height), fx, fy, cx - 0.5, cy - 0.5)


def _export_images(shard: Path, a, mesh, mapping: list, map_K: Intrinsics, raw: Path, res: Path, t_err, r_err, progress=None) -> dict:
    """The scene's images rendered again from its mesh: the mapping images in raw_images/<scene>/scene_reconstruction/
    images/, a ``database.db`` of their SIFT beside the model (checked to hold the model's own keypoints; left out,
    and said, where it does not), and per waypoint its views as ``waypoint_<n>/images/<name>.png`` and, localized by
    our localizer against the exported model, ``results.txt`` (``name`` and the estimated cam_from_world, the views it
    localized, as the challenge's match_and_localize.py writes its estimates). Returns what was written and how often
    the views' successes agree with the labels'."""
    from pipeline.contract import HEADLINE_THRESHOLD, success
    from pipeline.labelling import challenge_images
    from pipeline.labelling.localize import LocalizeConfig, pose_errors
    from pipeline.maps import features
    from pipeline.rendering.render import Renderer
    from storage.reader import read_success

    model = res / SFM / REFERENCE
    cfg, fcfg = read_success(shard).get("config", {}).get("labels", {}).get("localize", {}), features.load(shard)
    lcfg = LocalizeConfig(**cfg)
    with Renderer(mesh, map_K) as r:
        challenge_images.render_mapping(r, mapping, raw / SFM / "images")
    why = challenge_images.write_database(
        model / DATABASE, raw / SFM / "images", [v.name for v in mapping], map_K, fcfg, colmap_import.read_model(shard / "colmap")
    )
    out = {"mapping_images": len(mapping), "views": 0, "database": not why}
    if why:
        log.warning("%s: no %s in the export: the mapping images rendered here do not give the model's keypoints (%s)", a.scene_id, DATABASE, why)
        out["why"] = why
    index = None if why else challenge_images.map_index(colmap_import.read_model(model), model / DATABASE, a.intrinsics, lcfg)
    sift, g, agree = features.Extractor(fcfg), a.grid, []
    cells = list(g.cells())
    with Renderer(mesh, a.intrinsics) as r:
        for i, w in enumerate(progress(a.waypoints, len(a.waypoints)) if progress else a.waypoints):
            names = [view_name(i + 1, yaw, pitch) for _, _, yaw, pitch in cells]
            poses = [pose_from_view(w, yaw, pitch) for _, _, yaw, pitch in cells]
            (raw / f"waypoint_{i + 1}" / "images").mkdir()
            frames = challenge_images.render_to(r, poses, [raw / f"waypoint_{i + 1}" / "images" / f"{n}.png" for n in names])
            out["views"] += len(frames)
            if index is None:
                continue
            found = challenge_images.localize(index, [sift.extract(rgb) for rgb in frames], lcfg)
            lines = [colmap_import.pose_line(n, f.R, f.t) for n, f in zip(names, found, strict=True) if f.R is not None]
            (res / f"waypoint_{i + 1}" / SFM / "results.txt").write_text("# id qw qx qy qz tx ty tz\n" + "".join(x + "\n" for x in lines))
            errs = [pose_errors(f, *p) for f, p in zip(found, poses, strict=True)]
            ours = success(np.array([e[0] for e in errs]), np.array([e[1] for e in errs]), *HEADLINE_THRESHOLD)
            labels = success(np.array([t_err[i, r_, c] for r_, c, _, _ in cells]), np.array([r_err[i, r_, c] for r_, c, _, _ in cells]), *HEADLINE_THRESHOLD)
            agree.append(ours == labels)
    if agree:
        out["agree_with_labels"] = float(np.mean(np.concatenate(agree)))
    return out


def view_name(waypoint: int, yaw: float, pitch: float) -> str:
    """An exported view's name (the challenge's: its pitch and yaw in the name; no suffix, as its scripts add ``.png``)."""
    return f"waypoint_{waypoint:05d}_x{pitch:g}_y{yaw:g}"


# --- import -----------------------------------------------------------------------------------------------------


def scene_folders(folder: Path) -> list[Path]:
    """The scenes under ``folder``: folders holding scene_reconstruction/ (the challenge's raw_images/ and
    sfm_and_localization_results/ halves are found by name)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "is not a folder", "Pass the challenge's training_data folder (or one scene folder).")
    if _has_model(folder):
        return [folder]
    if (folder / WAYPOINTS).is_file() or any(folder.glob(f"waypoint_*/{POSES}")):  # the views' half of one scene
        twin = folder.parent.parent / RESULTS / folder.name
        if _has_model(twin):
            return [twin]  # its raw_images twin is found again by name
        raise InputError(
            folder, f"is the {RAW}/ half of a challenge scene (its views and poses): the SfM model and the errors are in {RESULTS}/{folder.name}/",
            f"Pass the training_data folder holding both halves, or the scene's {RESULTS}/{folder.name}/ folder beside this one.",
        )  # fmt: skip
    if (folder / SFM).is_dir():
        colmap_import.find_model(folder / SFM)  # a scene whose model is incomplete: its files named
    base = folder / RESULTS if (folder / RESULTS).is_dir() else folder
    found = sorted(p for p in base.iterdir() if (p / SFM).is_dir())
    if not found:
        raise InputError(folder, f"holds no scene folder with a {SFM}/", "Pass the challenge's training_data (or formatted_training_data) folder.")
    return found


def _has_model(scene: Path) -> bool:
    """The folder is a scene's results half (or a flat scene): its scene_reconstruction/ holds a COLMAP model (the
    views' half has one too, holding the mapping images and their poses)."""
    try:
        colmap_import.find_model(scene / SFM)
    except InputError:
        return False
    return True


def _halves(scene: Path) -> list[Path]:
    """A scene's folders: itself, and its twin in the other half of the training data (raw_images/ holds the views,
    sfm_and_localization_results/ the model and the errors)."""
    data = scene.parent.parent
    return [scene, *(p for p in (data / RAW / scene.name, data / RESULTS / scene.name) if p.is_dir() and p != scene)]


def _find(scene: Path, *rels: str) -> Path | None:
    """The first of ``rels`` that exists in either half of the scene."""
    return next((h / r for r in rels for h in _halves(scene) if (h / r).exists()), None)


def waypoint_folders(scene: Path) -> list[str]:
    names = sorted({p.name for h in _halves(scene) for p in h.glob("waypoint_*") if p.is_dir()}, key=_waypoint_index)
    if not names or not all(_find(scene, f"{n}/{POSES}") for n in names):
        raise InputError(scene, f"has no waypoint_*/ folders with {POSES}", "Pass a scene of the challenge's training data with viewpoints.")
    return names


def check_errors(scene: Path, names: list[str]) -> None:
    """Every waypoint has its pose_errors.txt and it lists every view of its waypoint: the challenge's
    match_and_localize.py writes a row for each (``nan nan`` when it fails; ours ``inf inf``), so a half-copied tree or
    a file cut short is named here, never read as failed views."""
    missing, short = [], []
    for n in names:
        f = _find(scene, f"{n}/{SFM}/{ERRORS}", f"{n}/{ERRORS}")
        if f is None:
            missing.append(n)
            continue
        listed = {_stem(r[0]) for r in _rows(f, 3)}  # its script writes names without .png
        gone = {_stem(v) for v in _view_names(scene, n)} - listed
        if gone:
            short.append(f"{n} ({len(gone)} of {len(gone) + len(listed)} views missing)")
    fix = "Copy the scene's sfm_and_localization_results/ half whole (every waypoint's pose_errors.txt, a row per view), then import again."
    if missing:
        raise InputError(scene, f"has no {ERRORS} for {len(missing)} of its {len(names)} waypoints ({', '.join(missing[:5])}), as a half-copied tree has", fix)
    if short:
        raise InputError(scene, f"has a {ERRORS} that leaves views out (cut short?): {', '.join(short[:3])}", fix)


@dataclass
class _View:
    waypoint: int  # 0-based, in folder order
    folder: str  # its waypoint folder's name
    name: str  # its image's name
    R: np.ndarray  # cam_from_world in our upright frame
    t: np.ndarray
    t_err: float  # the challenge's errors (NaN: failed)
    r_err: float


@dataclass
class _Plan:
    """What one scene's import reads, decided before any scene is imported."""

    scene: Path
    names: list[str]
    model: Path
    fmt: str
    database: Path | None  # only one holding the model's descriptors
    levels: tuple[int, ...]
    why_level_0: str  # why only level 0 comes in ('' when the others do)


def plan_scene(scene: Path, sparsity: str | tuple[int, ...] = "auto") -> _Plan:
    """The scene's files and the levels it can give: ``auto`` gives RELOCALIZED_LEVELS where the views can be
    localized again, else level 0; levels asked for that cannot be made are an error (before any work)."""
    names = waypoint_folders(scene)  # a scene without views is named, not half imported
    check_errors(scene, names)
    model, fmt = colmap_import.find_model(scene / SFM)
    database, why = _find(scene, f"{SFM}/{REFERENCE}/{DATABASE}", f"{SFM}/{DATABASE}"), ""
    if database is None:
        why = f"no {DATABASE} beside its model"
    else:
        try:
            colmap_import.check_database(colmap_import.read_model(model), database)
        except InputError as e:  # hloc's databases hold keypoints and matches, no descriptors
            database, why = None, f"its {DATABASE} does not hold the model's descriptors ({e.problem})"
    if not why:
        missing = next((f"{n}/{v}" for n in names for v in _view_names(scene, n) if _view_image(scene, n, v) is None), None)
        why = f"the view image {missing} is not there" if missing else ""
    levels = tuple(sorted(set(RELOCALIZED_LEVELS if sparsity == "auto" else sparsity) | {0}))
    if why and sparsity != "auto" and levels != (0,):
        raise InputError(
            scene, f"cannot give sparsity levels {', '.join(map(str, levels[1:]))}: {why}",
            "Those levels need the SfM database with the model's SIFT descriptors and every view's image; import level 0 alone (--sparsity 0).",
        )  # fmt: skip
    return _Plan(scene, names, model, fmt, database, (0,) if why else levels, why)


def _view_names(scene: Path, folder: str) -> list[str]:
    return [r[0] for r in _rows(_find(scene, f"{folder}/{POSES}"), 8)]


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tiff")  # what the challenge's scripts read as images


def _stem(name: str) -> str:
    """A view's name without an image suffix (the challenge's files name a view with or without ``.png``)."""
    p = Path(name)
    return p.stem if p.suffix.lower() in IMAGE_SUFFIXES else name


def _view_image(scene: Path, folder: str, name: str) -> Path | None:
    """A view's image: in its waypoint folder or its images/ (the challenge's README), by its name or its name with an
    image suffix (its pose files name views without one)."""
    rels = [f"{folder}/{d}{_stem(name)}{x}" for d in ("", "images/") for x in ("", *IMAGE_SUFFIXES)]
    return _find(scene, *([f"{folder}/{name}", f"{folder}/images/{name}"] + rels))


def import_scenes(folder: Path, root: Path, version: str, up: str = "auto", split=(0.8, 0.1, 0.1), seed: int = 0, sparsity="auto") -> dict:
    """Every scene under ``folder`` as a shard of ``root``, published as ``version``; ``sparsity``: ``auto`` or the
    levels (see ``plan_scene``)."""
    from storage.layout import sha256_file
    from storage.shards import write_shard
    from storage.versions import list_versions, publish

    if version in list_versions(Path(root)):  # before any work: versions are immutable, a clash would orphan the shards
        raise InputError(f"--name {version}", f"is already a published version of {root}", "Pick a new --name (versions are immutable).")
    plans = [plan_scene(s, sparsity) for s in scene_folders(folder)]
    shards, levels = [], {}
    for p in plans:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            summary = colmap_import.import_colmap(p.model, tmp / "map", database=p.database, up=up, write_model=True)
            T = np.asarray(summary["world_from_colmap"])
            waypoints, views, K = _read_views(p.scene, p.names, T)
            _capture(tmp / "map", K)
            errors = {0: _challenge_errors(views)}
            if len(p.levels) > 1:
                errors |= _relocalize(p, views, tmp / "map", K, tmp / "labels" / MAPS_DIR)  # where a label folder keeps them
            grid = _labels(p.scene, waypoints, views, errors, tmp / "labels")
            config = {"source": "actloc-challenge", "scene": p.scene.name, "grid": asdict(grid), "intrinsics": K.to_dict(), "levels": list(p.levels)}
            # the scene's address: its name and the content of its model and view files (a shared model stays two scenes)
            files = [p.model / f"{n}.{p.fmt}" for n in colmap_import.MODEL_FILES] + [_find(p.scene, f"{n}/{POSES}") for n in p.names]
            files += [_find(p.scene, f"{n}/{SFM}/{ERRORS}", f"{n}/{ERRORS}") for n in p.names]
            ident = tmp / "scene.json"
            ident.write_text(json.dumps({"scene": p.scene.name, "files": [sha256_file(f) for f in files if f is not None]}))
            shards.append(write_shard(Path(root), ident, tmp / "map", tmp / "labels", config, check_scene=False))
        levels[p.scene.name] = list(p.levels)
        if p.why_level_0:
            log.info("imported %s: %d waypoints, sparsity level 0 only: %s", p.scene.name, len(p.names), p.why_level_0)
        else:
            log.info("imported %s: %d waypoints, sparsity levels %s (levels > 0 localized again here)", p.scene.name, len(p.names), p.levels)
    notes = f"imported from the ActLoc challenge layout at {Path(folder).resolve()}; levels: " + ", ".join(f"{k} {v}" for k, v in levels.items())
    m = publish(Path(root), version, shards, split=split, seed=seed, notes=notes)
    why = {p.scene.name: p.why_level_0 for p in plans if p.why_level_0}
    return {"version": m["name"], "scenes": len(shards), "splits": {k: len(v) for k, v in m["splits"].items()}, "levels": levels, "level_0_only": why}


def _capture(map_dir: Path, K: Intrinsics) -> None:
    """capture/capture.json for an imported map: its registered images as the mapping views (no images on disk), and
    the intrinsics of the labelled views."""
    from pipeline.maps.capture import CapturedImage
    from pipeline.maps.map_files import load_cameras

    cams = load_cameras(map_dir)
    views = [
        asdict(CapturedImage(str(name), c.tolist(), *view_angles(rotation_from_quat(q)), list(map(float, q)), list(map(float, t))))
        for name, q, t, c in zip(cams["name"], cams["qvec"], cams["tvec"], cams["center"], strict=True)
    ]
    (map_dir / "capture").mkdir(exist_ok=True)
    (map_dir / "capture" / "capture.json").write_text(json.dumps({"intrinsics": K.to_dict(), "images": views}))


def _read_views(scene: Path, wp_dirs: list[str], T: np.ndarray) -> tuple[np.ndarray, list[_View], Intrinsics]:
    """The waypoints (their views' common centre), every view with its pose and the challenge's errors, and the
    views' intrinsics."""
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    waypoints, views, K = [], [], None
    for w, name in enumerate(wp_dirs):
        pose_file = _find(scene, f"{name}/{POSES}")
        poses = {r[0]: (np.array(r[1:5], float), np.array(r[5:8], float)) for r in _rows(pose_file, 8)}
        errs_file = _find(scene, f"{name}/{SFM}/{ERRORS}", f"{name}/{ERRORS}")
        errs = {_stem(r[0]): (float(r[1]), float(r[2])) for r in _rows(errs_file, 3)} if errs_file else {}  # a view not listed failed
        if K is None and (cams := _find(scene, f"{name}/{CAMERAS}")):
            _, _, width, height, fx, fy, cx, cy = _rows(cams, 8)[0]
            K = Intrinsics(int(width), int(height), float(fx), float(fy), float(cx) - 0.5, float(cy) - 0.5)  # COLMAP's centre is ours + 0.5
        centers = []
        for img, (q, t) in poses.items():
            R, tw = colmap_import.from_colmap(rotation_from_quat(q / np.linalg.norm(q)), t, T)  # cam_from_world in our upright frame
            centers.append(camera_center(R, tw))
            views.append(_View(w, name, img, R, tw, *errs.get(_stem(img), (np.nan, np.nan))))
        c = np.array(centers)
        if np.ptp(c, axis=0).max() > 1e-3 * max(1.0, s):
            raise InputError(pose_file, "holds views at different positions", "A waypoint's views share one camera centre.")
        waypoints.append(c.mean(axis=0))
    return np.array(waypoints), views, K or Intrinsics()


def _challenge_errors(views: list[_View]) -> dict[str, np.ndarray]:
    te, re_ = np.array([v.t_err for v in views], np.float64), np.array([v.r_err for v in views], np.float64)
    ok = np.isfinite(te) & np.isfinite(re_)
    n = np.full(len(views), -1, np.int32)
    return {"status": np.where(ok, STATUS_OK, STATUS_PNP_FAILED), "t_err_m": np.where(ok, te, np.nan), "r_err_deg": np.where(ok, re_, np.nan),
            "n_features": n, "n_matches": n, "n_inliers": n}  # fmt: skip


def _relocalize(p: _Plan, views: list[_View], map_dir: Path, K: Intrinsics, maps: Path) -> dict[int, dict[str, np.ndarray]]:
    """Each level > 0: the map sparsified as our builds do (its database beside it), every view's image localized
    against it as our labels are."""
    import cv2

    from pipeline.labelling import challenge_images, sparsify
    from pipeline.labelling.localize import LocalizeConfig, MapIndex, pose_errors
    from pipeline.maps import features

    (map_dir / "sfm_work").mkdir(exist_ok=True)
    shutil.copy(p.database, map_dir / "sfm_work" / DATABASE)
    if (p.model / FEATURES).exists():
        shutil.copy(p.model / FEATURES, map_dir / FEATURES)
    cfg, levels = LocalizeConfig(), [lvl for lvl in p.levels if lvl]
    indexes = {}
    for lvl in levels:
        d = maps / f"sparsity-{lvl:02d}"
        sparsify.main(map_dir, lvl, d)
        indexes[lvl] = MapIndex.load(d, K, cfg.device, cfg.clusters, cfg.cluster_scale)
    sift = features.Extractor(features.load(map_dir))
    cols = {lvl: {k: [] for k in ("status", "t_err_m", "r_err_deg", "n_features", "n_matches", "n_inliers")} for lvl in levels}
    for _, same in groupby(views, key=lambda v: v.waypoint):  # a waypoint's images at a time (views come in waypoint order)
        group = list(same)
        feats = []
        for v in group:
            path = _view_image(p.scene, v.folder, v.name)
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None or bgr.shape[:2] != (K.height, K.width):
                got = "unreadable" if bgr is None else f"{bgr.shape[1]} x {bgr.shape[0]}"
                raise InputError(path, f"is {got}, not a {K.width} x {K.height} image as {CAMERAS} says", "Import the views as the challenge ships them.")
            feats.append(sift.extract(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))  # once per view, matched at every level
        for lvl, index in indexes.items():
            for v, res in zip(group, challenge_images.localize(index, feats, cfg), strict=True):
                dt, dr = pose_errors(res, v.R, v.t)
                for k, val in (("status", res.status), ("t_err_m", dt), ("r_err_deg", dr), ("n_features", res.n_features),
                               ("n_matches", res.n_matches), ("n_inliers", res.n_inliers)):  # fmt: skip
                    cols[lvl][k].append(val)
    return {lvl: {k: np.asarray(v) for k, v in c.items()} for lvl, c in cols.items()}


def _labels(scene: Path, waypoints: np.ndarray, views: list[_View], errors: dict[int, dict[str, np.ndarray]], out: Path) -> Grid:
    """A label folder (waypoints.parquet, one viewpoint chunk, summary.json, config.json): every view at every level."""
    from pipeline.labelling.labels import SCHEMA

    yaw_pitch = np.array([view_angles(v.R) for v in views], dtype=np.float64)
    yaw = (np.round(yaw_pitch[:, 0], 6) + 180.0) % 360.0 - 180.0  # yaw in [-180, 180): atan2's +180 is the grid's -180
    pitch = yaw_pitch[:, 1]
    pitches, yaws = np.unique(np.round(pitch, 3)), np.unique(np.round(yaw, 3))
    rows = len(np.unique(np.round(pitches)))
    grid = Grid(
        rows, int(round(360.0 / np.median(np.diff(np.sort(yaws))))) if len(yaws) > 1 else 1, float(np.round(pitches.max())), float(np.round(yaws.min()))
    )
    row = np.rint((grid.pitch_top_deg - pitch) / grid.pitch_step_deg).astype(int)
    col = np.rint(((yaw - grid.yaw_start_deg) % 360.0) / grid.yaw_step_deg).astype(int) % grid.cols
    off = np.abs(grid.pitches()[np.clip(row, 0, grid.rows - 1)] - pitch) + np.abs((grid.yaws()[col] - yaw + 180) % 360 - 180)
    if (off > ON_GRID_DEG).any() or (row < 0).any() or (row >= grid.rows).any():
        raise InputError(
            scene, f"has views off a regular yaw x pitch grid (by up to {off.max():.1f} degrees)", "Import views taken on the challenge's 20 degree grid."
        )
    (out / VIEWPOINTS_DIR).mkdir(parents=True)
    pq.write_table(pa.table({"waypoint": np.arange(len(waypoints), dtype=np.int32), **dict(zip("xyz", waypoints.T, strict=True))}), out / WAYPOINTS_FILE)
    n, levels = len(views), sorted(errors)
    rep = lambda a: np.tile(a, len(levels))  # noqa: E731  one block of rows per level
    pq.write_table(
        pa.table({
            "waypoint": rep(np.array([v.waypoint for v in views], np.int32)), "row": rep(row.astype(np.int16)), "col": rep(col.astype(np.int16)),
            "yaw_deg": rep(grid.yaws()[col].astype(np.float32)), "pitch_deg": rep(grid.pitches()[row].astype(np.float32)),
            "roll_deg": np.zeros(n * len(levels), np.float32), "sparsity": np.repeat(np.array(levels, np.int16), n),
            **{k: np.concatenate([np.asarray(errors[lvl][k]) for lvl in levels]).astype(dt)
               for k, dt in (("status", object), ("n_features", np.int32), ("n_matches", np.int32), ("n_inliers", np.int32),
                             ("t_err_m", np.float32), ("r_err_deg", np.float32))},
        }, schema=SCHEMA),
        out / VIEWPOINTS_DIR / chunk_name(0),
    )  # fmt: skip
    summary = {"grid": [grid.rows, grid.cols], "sparsity_levels": levels, "waypoints": len(waypoints), "source": str(scene)}
    (out / "summary.json").write_text(json.dumps(summary))
    (out / "config.json").write_text(json.dumps({"scene": "", "rolls": [0.0], "grid": asdict(grid)}))
    return grid
