"""The images of a scene made again from its mesh, for the ActLoc challenge's layout: the mapping images with a COLMAP
database of their SIFT, every waypoint's views, and where our localizer puts each view (its ``results.txt``).

Shards keep no images (a home's would be ~100x its labels). Rendering and SIFT are deterministic on one machine, so
the mapping images rendered again at their ground-truth poses give back the keypoints the model was built from, and
with them a database whose keypoint ``i`` is each image's 2D point ``i``: that is checked against the model, never
assumed (another GPU driver or OpenCV build may move a keypoint)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry import Intrinsics, pose_from_view
from pipeline.maps import features
from pipeline.maps.capture import CapturedImage
from pipeline.rendering.render import Renderer, write_image

from .localize import LocalizeConfig, MapIndex, Result, solve_pnp

KEYPOINT_TOLERANCE_PX = 0.01  # a database keypoint this close to the model's 2D point is the same keypoint


def render_to(r: Renderer, poses: list[tuple[np.ndarray, np.ndarray]], paths: list[Path]) -> list[np.ndarray]:
    """Render each (R, t) cam_from_world pose and write it as ``paths``' PNG; returns the frames (RGB)."""
    frames = [rgb for rgb, _ in r.render_many(poses)]
    for rgb, path in zip(frames, paths, strict=True):
        write_image(path, rgb)
    return frames


def render_mapping(r: Renderer, views: list[CapturedImage], images: Path) -> None:
    """The mapping images at their ground-truth poses, named as the model names them."""
    images.mkdir(parents=True, exist_ok=True)
    for s in range(0, len(views), r.batch):
        part = views[s : s + r.batch]
        render_to(r, [pose_from_view(np.asarray(v.position), v.yaw_deg, v.pitch_deg) for v in part], [images / v.name for v in part])


def keypoints_differ(rec, database: Path) -> str:
    """Why ``database`` does not hold the model's keypoints ('' when it does): every registered image under its id and
    name, with a keypoint at each of its 2D points, in order."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        for im in rec.images.values():
            if not im.has_pose:
                continue
            if not db.exists_image(im.image_id) or db.read_image(im.image_id).name != im.name:
                return f"the model's image {im.name!r} (id {im.image_id}) is not in it under that id"
            kp = np.asarray(db.read_keypoints(im.image_id))[:, :2]
            xy = np.array([p.xy for p in im.points2D], np.float64).reshape(-1, 2)
            if len(kp) != len(xy) or (len(xy) and np.abs(kp - xy).max() > KEYPOINT_TOLERANCE_PX):
                return f"the image {im.name!r} gave {len(kp)} keypoints where the model has {len(xy)} 2D points, or others"
    finally:
        db.close()
    return ""


def write_database(database: Path, images: Path, names: list[str], K: Intrinsics, cfg: features.FeatureConfig, rec) -> str:
    """A COLMAP database of the mapping images' SIFT (ids in ``names``' order, as the build gave them); returns why it
    is not the model's ('' when it is), and then removes it."""
    database = Path(database)
    database.unlink(missing_ok=True)
    features.extract_to_database(database, images, names, K, cfg)
    why = keypoints_differ(rec, database)
    if why:
        database.unlink()
    return why


def map_index(rec, database: Path, K: Intrinsics, cfg: LocalizeConfig) -> MapIndex:
    """The model's landmarks with their tracks' mean descriptors, ready to match views of intrinsics ``K``."""
    from pipeline.maps.colmap_import import landmark_arrays

    lm = landmark_arrays(rec, database)
    if "descriptor" not in lm or not len(lm["xyz"]):
        raise InputError(database, "gives the model no landmark descriptors", "Export without --images, or rebuild the scene.")
    return MapIndex(lm["xyz"], lm["descriptor"], K, cfg.device, cfg.clusters, cluster_scale=cfg.cluster_scale)  # as labels load a level's


def localize(index: MapIndex, feats: list[tuple[np.ndarray, np.ndarray]], cfg: LocalizeConfig) -> list[Result]:
    """Each view's SIFT (``features.Extractor.extract``: described once, matched against every level's index)
    localized against ``index`` as our labels localize a view: matched in one batch, then PnP."""
    matches = index.match_many([d for _, d in feats], cfg.ratio, cfg.probes)
    return [solve_pnp(index, kp, qi, li, cfg) for (kp, _), (qi, li) in zip(feats, matches, strict=True)]
