"""Which map camera observed which landmark: a COLMAP model's tracks as index pairs into a map's arrays.

A map's ``landmarks.npz`` and ``cameras.npz`` keep positions only; the tracks stay in the SfM model (``colmap/`` of a
built map, a sparsified level and a shard, or the user's own model folder for an imported map). They are matched to
the arrays by point3D id and image name, so they hold in any frame the model is in: only the pairs are read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError


def registered_names(rec) -> list[str]:
    """The model's registered images by name: the order of every map's ``cameras.npz`` (sfm and import sort so)."""
    return sorted(im.name for im in rec.images.values() if im.has_pose)


def observation_pairs(rec, point3D_ids: np.ndarray, camera_names: list[str] | np.ndarray, source: Path | str = "the model") -> tuple[np.ndarray, np.ndarray]:
    """(landmark, camera) int64 index pairs, sorted by landmark: camera ``c`` observed landmark ``l`` (indices into
    ``point3D_ids`` and ``camera_names``). Observations by images not in ``camera_names`` (unregistered, or removed
    at a sparsity level) are left out; a landmark id the model does not hold means the model is not the map's."""
    cam_of = {n: k for k, n in enumerate(np.asarray(camera_names).tolist())}
    image_cam = {im.image_id: cam_of[im.name] for im in rec.images.values() if im.name in cam_of}
    points = rec.points3D
    lm: list[int] = []
    cam: list[int] = []
    missing = 0
    for k, pid in enumerate(np.asarray(point3D_ids, np.int64).tolist()):
        if pid not in points:
            missing += 1
            continue
        cams = sorted({image_cam[e.image_id] for e in points[pid].track.elements if e.image_id in image_cam})
        lm += [k] * len(cams)
        cam += cams
    if missing:
        fix = "Pass the COLMAP model the map was built or imported from."
        raise InputError(source, f"lacks {missing} of the map's {len(point3D_ids)} landmarks (point3D ids)", fix)
    return np.asarray(lm, np.int64), np.asarray(cam, np.int64)


def read_observations(colmap_dir: Path, point3D_ids: np.ndarray, camera_names: list[str] | np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``observation_pairs`` of the model in ``colmap_dir``; ``camera_names`` None: its registered images by name."""
    from .colmap_import import read_model

    rec = read_model(Path(colmap_dir))
    names = registered_names(rec) if camera_names is None else camera_names
    return observation_pairs(rec, point3D_ids, names, colmap_dir)


def map_model(map_dir: Path) -> Path:
    """The COLMAP model holding a map folder's tracks: its ``colmap/``, else the model an import read (summary.json's
    ``source_model``)."""
    import json

    map_dir = Path(map_dir)
    if (map_dir / "colmap").is_dir():
        return map_dir / "colmap"
    s = json.loads((map_dir / "summary.json").read_text()) if (map_dir / "summary.json").exists() else {}
    src = s.get("source_model")
    if src and Path(src).is_dir():
        return Path(src)
    why = f"names its source model {src}, which is not on this machine" if src else "has no colmap/ model and names no source model"
    fix = "Import the map again with `actloc map import --colmap MODEL` (or pass --colmap MODEL), or use a method that reads no tracks."
    raise InputError(map_dir, f"{why}: the map's tracks (which camera saw which landmark) are not available", fix)


def restrict(landmark: np.ndarray, camera: np.ndarray, li: np.ndarray, ci: np.ndarray, n_landmarks: int, n_cameras: int) -> tuple[np.ndarray, np.ndarray]:
    """The pairs of a subset (a sparsity level's landmarks ``li`` and cameras ``ci`` of ``n_landmarks`` /
    ``n_cameras``), re-indexed into the subset, still sorted by landmark."""
    lmap = np.full(n_landmarks, -1, np.int64)
    lmap[np.asarray(li, np.int64)] = np.arange(len(li))
    cmap = np.full(n_cameras, -1, np.int64)
    cmap[np.asarray(ci, np.int64)] = np.arange(len(ci))
    lo, co = lmap[landmark], cmap[camera]
    keep = (lo >= 0) & (co >= 0)
    lo, co = lo[keep], co[keep]
    order = np.argsort(lo, kind="stable")
    return lo[order], co[order]
