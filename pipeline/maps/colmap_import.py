"""Stage: any COLMAP sparse model (made from photos, no mesh, no ground truth) -> a map folder ActLoc predicts on.

The map folder is the one ``sfm.build_map`` writes (landmarks.npz, cameras.npz, summary.json), in our world frame:
z up, metres. A photo model's frame is arbitrary, so the import rotates it: ``up='auto'`` takes up as the opposite of
the mean image-down direction of the cameras (people and robots hold cameras upright), or an axis is named (``z``,
``-y``, ...); ``scale`` turns model units into metres. ``summary.json`` keeps ``world_from_colmap`` (scale times the
rotation), so waypoints given in the model's frame and poses written back for it (``to_colmap``) meet the model.
Descriptors (for localizing against the map) come only with the SfM database that holds them.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np

from pipeline.atomic import building, swap_in, write_json
from pipeline.errors import InputError
from pipeline.geometry import camera_center, quat_from_rotation, up_axis_to_z

from .map_files import DESCRIPTOR_DIM

log = logging.getLogger(__name__)

MODEL_FILES = ("cameras", "images", "points3D")
MIN_UPRIGHT = 0.5  # |mean image-down vector| below this: the cameras do not agree on up (auto refuses)
SNAP_DEG = 2.0  # an estimated up this close to an axis of the model is that axis (models are often axis-aligned)


def find_model(path: Path) -> tuple[Path, str]:
    """The folder holding cameras/images/points3D (.bin or .txt): ``path`` itself, its ``sparse/0`` (COLMAP's) or its
    ``reference_sfm`` (hloc's, the ActLoc challenge's); and the format."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "is not a folder", "Pass the COLMAP model folder (with cameras, images and points3D .bin or .txt).")
    for d in (path, path / "sparse" / "0", path / "sparse", path / "0", path / "reference_sfm"):
        for ext in (".bin", ".txt"):
            if all((d / f"{n}{ext}").is_file() for n in MODEL_FILES):
                return d, ext[1:]
    have = sorted(p.name for p in path.iterdir())[:8]
    missing = [f"{n}.bin/.txt" for n in MODEL_FILES if not any((path / f"{n}{e}").is_file() for e in (".bin", ".txt"))]
    raise InputError(
        path, f"holds no complete COLMAP model (missing {', '.join(missing)}; has {', '.join(have) or 'nothing'})", "Pass the folder of a COLMAP sparse model."
    )


def read_model(path: Path):
    """The pycolmap Reconstruction of a model folder, with errors that name the file and what is wrong."""
    import pycolmap

    folder, fmt = find_model(path)
    for n in MODEL_FILES:
        f = folder / f"{n}.{fmt}"
        if f.stat().st_size == 0:
            raise InputError(f, "is empty", "Export the model again (COLMAP: File > Export model).")
    if fmt == "bin":
        check_points_file(folder / "points3D.bin")
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as e:  # pycolmap raises on unknown camera models, truncated or damaged files
        raise InputError(
            folder, f"cannot be read as a COLMAP model ({type(e).__name__}: {str(e).strip()[:300]})", "Check the model in COLMAP's GUI, or export it again."
        ) from None
    check_model(rec, folder)
    return rec


def check_points_file(path: Path) -> None:
    """Walk a binary points3D.bin's records (id, xyz, rgb, error, track length, track) to its end: a truncated or
    damaged file is named here, where pycolmap would read a garbage track length and allocate gigabytes for it."""
    import mmap
    import struct

    size, at = Path(path).stat().st_size, 8
    if size < 8:
        raise InputError(path, f"is {size} bytes: too short for a COLMAP points3D.bin", "Export the model again (COLMAP: File > Export model).")
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:  # paged in, never held whole
        (n,) = struct.unpack_from("<Q", data, 0)
        k = 0
        while k < n and at + 51 <= size:
            (track,) = struct.unpack_from("<Q", data, at + 43)
            at += 51 + 8 * track
            k += 1
    if k == n and at == size:
        return
    fix = "Copy or export the model again (COLMAP: File > Export model); the file is cut short or damaged."
    raise InputError(path, f"is truncated or damaged: its header promises {n} points, and record {min(k, n)} runs past its {size} bytes", fix)


def check_model(rec, folder: Path) -> None:
    if not rec.num_reg_images():
        raise InputError(folder, "has no registered images", "Import a reconstruction that registered images (a model, not just a database).")
    if not rec.num_points3D():
        raise InputError(folder, "has no 3D points", "Import a model with triangulated points (COLMAP: point_triangulator).")
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    if bad := int((~np.isfinite(xyz).all(axis=1)).sum()):
        raise InputError(folder, f"has {bad} 3D points with non-finite coordinates", "Clean the model (COLMAP: point_filtering) and export it again.")
    for im in rec.images.values():
        if im.has_pose and not np.isfinite(np.asarray(im.cam_from_world().matrix())).all():
            raise InputError(folder, f"image {im.name!r} has a non-finite pose", "Deregister or fix it, then export again.")


def check_database(rec, database: Path) -> None:
    """The database made this model: each registered image is in it under its id and name, with a descriptor for
    every 2D point the model has (else the landmarks would take other images' descriptors)."""
    import pycolmap

    try:
        db = pycolmap.Database.open(str(database))
    except Exception as e:
        raise InputError(database, f"cannot be opened as a COLMAP database ({e})", "Pass the database.db the model was made from.") from None
    try:
        for im in rec.images.values():
            if not im.has_pose:
                continue
            ok = db.exists_image(im.image_id) and db.read_image(im.image_id).name == im.name
            if not ok or not db.exists_descriptors(im.image_id) or db.num_descriptors_for_image(im.image_id) < im.num_points2D():
                what = f"does not hold the descriptors of the model's image {im.name!r} (id {im.image_id})"
                raise InputError(database, what, "Pass the database.db this model was reconstructed from, or leave --database out.")
    finally:
        db.close()


def up_rotation(rec, up: str) -> np.ndarray:
    """The rotation taking the model's up to +z (the least rotation doing so, for ``auto``)."""
    if up != "auto":
        try:
            return up_axis_to_z(up)[:3, :3]
        except ValueError as e:
            raise InputError("--up", str(e), "Pass auto, or the model's up axis: x, y, z with an optional '-'.") from None
    downs = np.array([np.asarray(im.cam_from_world().rotation.matrix())[1] for im in rec.images.values() if im.has_pose])  # image y (down) in the model
    mean = downs.mean(axis=0)
    if np.linalg.norm(mean) < MIN_UPRIGHT:
        what = f"its cameras do not agree on which way is up (mean image-down vector length {np.linalg.norm(mean):.2f} < {MIN_UPRIGHT})"
        raise InputError("--up auto", what, "Pass the model's up axis with --up (e.g. --up -y for a y-down model).")
    u = -mean / np.linalg.norm(mean)
    k = int(np.argmax(np.abs(u)))
    if np.degrees(np.arccos(min(1.0, abs(u[k])))) < SNAP_DEG:  # pitched views tilt the mean a little off a true axis
        axis = ("-" if u[k] < 0 else "") + "xyz"[k]
        log.info("auto up: %s (the cameras' estimate is within %g degrees of it)", axis, SNAP_DEG)
        return up_axis_to_z(axis)[:3, :3]
    log.info("auto up: (%.3f, %.3f, %.3f) in the model's frame", *u)
    return _rotation_to_z(u)


def _rotation_to_z(u: np.ndarray) -> np.ndarray:
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(u, z), float(u @ z)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    V = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + V + V @ V / (1.0 + c)


def landmark_arrays(rec, database: Path | None) -> dict[str, np.ndarray]:
    """Per-landmark arrays, with the mean (L2-normalised) descriptor of its track for 2D-3D matching when the
    ``database`` holding the tracks' descriptors is given."""
    import pycolmap

    ids = np.array(sorted(rec.points3D), dtype=np.int64)
    db = pycolmap.Database.open(database) if database is not None else None
    try:
        desc_cache: dict[int, np.ndarray] = {}

        def desc(image_id: int) -> np.ndarray:
            if image_id not in desc_cache:
                d = np.asarray(db.read_descriptors(image_id).data, dtype=np.float32)
                desc_cache[image_id] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            return desc_cache[image_id]

        xyz = np.zeros((len(ids), 3), np.float32)
        rgb = np.zeros((len(ids), 3), np.uint8)
        err = np.zeros(len(ids), np.float32)
        tl = np.zeros(len(ids), np.int32)
        D = np.zeros((len(ids), DESCRIPTOR_DIM), np.float32)
        for k, pid in enumerate(ids):
            p = rec.points3D[int(pid)]
            xyz[k], rgb[k], err[k] = p.xyz, p.color, p.error
            els = p.track.elements
            tl[k] = len(els)
            if db is not None:
                m = np.mean([desc(e.image_id)[e.point2D_idx] for e in els], axis=0)
                D[k] = m / max(np.linalg.norm(m), 1e-12)
    finally:
        if db is not None:
            db.close()
    out = {"xyz": xyz, "rgb": rgb, "error": err, "track_len": tl, "point3D_id": ids}
    return out | ({"descriptor": D.astype(np.float16)} if db is not None else {})


def import_colmap(colmap_dir: Path, out: Path, database: Path | None = None, up: str = "auto", scale: float = 1.0, write_model: bool = False) -> dict:
    """Write the map folder ``out`` from a COLMAP model (atomically: a killed import leaves the old map or none);
    ``write_model``: also the model itself, turned into the world frame, as ``colmap/`` (binary), as a built map has."""
    t0 = time.perf_counter()
    if not np.isfinite(scale) or scale <= 0:
        raise InputError("--scale", f"must be a positive number, got {scale}", "Give the factor from model units to metres (1 if metric).")
    if database is not None and not Path(database).is_file():
        raise InputError(database, "does not exist", "Pass the SfM database.db that made the model, or leave --database out.")
    rec = read_model(colmap_dir)
    if database is not None:
        check_database(rec, Path(database))
    R = up_rotation(rec, up)
    world_from_colmap = np.eye(4)
    world_from_colmap[:3, :3] = scale * R
    lm = landmark_arrays(rec, database)
    lm["xyz"] = to_world(lm["xyz"], world_from_colmap).astype(np.float32)
    ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    poses = [from_colmap(np.asarray(im.cam_from_world().rotation.matrix()), np.asarray(im.cam_from_world().translation), world_from_colmap) for im in ims]
    cams = {
        "name": np.array([im.name for im in ims]),
        "qvec": np.array([quat_from_rotation(Rc) for Rc, _ in poses]).reshape(-1, 4),
        "tvec": np.array([tc for _, tc in poses]).reshape(-1, 3),
        "gt_center": np.array([camera_center(Rc, tc) for Rc, tc in poses]).reshape(-1, 3),
    }
    err = lm["error"]
    summary = {
        "passed": True,
        "reason": "",
        "mapper": "import",
        "mapper_reason": f"imported from {Path(colmap_dir).resolve()}",
        "source_model": str(find_model(Path(colmap_dir))[0].resolve()),  # its tracks: pipeline.maps.observations reads them
        "images": rec.num_images(),
        "registered": len(ims),
        "landmarks": len(lm["xyz"]),
        "mean_reproj_error_px": float(np.mean(err)) if len(err) else float("nan"),
        "mean_track_length": float(np.mean(lm["track_len"])) if len(err) else 0.0,
        "camera_models": sorted({str(c.model.name) for c in rec.cameras.values()}),
        "descriptors": "descriptor" in lm,
        "up": up,
        "scale": scale,
        "world_from_colmap": world_from_colmap.tolist(),
        "seconds": 0.0,
    }
    out = Path(out)
    tmp = building(out)
    try:
        np.savez(tmp / "landmarks.npz", **lm)
        np.savez(tmp / "cameras.npz", **cams)
        if write_model:
            import pycolmap

            rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), np.zeros(3)))
            (tmp / "colmap").mkdir()
            rec.write(str(tmp / "colmap"))
        summary["seconds"] = round(time.perf_counter() - t0, 2)
        write_json(tmp / "summary.json", summary, indent=1)
        swap_in(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("imported %s: %d images, %d landmarks, up %s, in %.1f s", colmap_dir, len(ims), len(lm["xyz"]), up, summary["seconds"])
    return summary


def world_from_colmap(map_dir: Path) -> np.ndarray:
    """The similarity from the map's source model frame to its world frame (identity for maps built here)."""
    s = json.loads((Path(map_dir) / "summary.json").read_text())
    return np.asarray(s.get("world_from_colmap", np.eye(4)), np.float64)


def to_world(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


def _similarity(T: np.ndarray) -> tuple[float, np.ndarray]:
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    return s, T[:3, :3] / s


def to_colmap(R: np.ndarray, t: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A cam_from_world pose in the map's world frame as cam_from_world of the source model (its units)."""
    s, Rm = _similarity(T)
    return R @ Rm, (t + R @ T[:3, 3]) / s


def from_colmap(R: np.ndarray, t: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A cam_from_world pose of the source model as cam_from_world in the map's world frame (``to_colmap``'s inverse)."""
    s, Rm = _similarity(T)
    Rw = R @ Rm.T
    return Rw, s * t - Rw @ T[:3, 3]


def pose_line(name: str, R: np.ndarray, t: np.ndarray) -> str:
    """``name qw qx qy qz tx ty tz``: a cam_from_world pose as COLMAP's text files and the ActLoc challenge write it."""
    return " ".join([name, *(f"{v:.9g}" for v in (*quat_from_rotation(R), *t))])
