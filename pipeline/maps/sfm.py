"""SfM with pycolmap: SIFT (features.py), pairs from the capture (pairs.py) matched (matching.py), then one of two
mappers to the same contract: incremental mapping with fixed intrinsics, Sim3-aligned to the ground-truth frame (misplaced images dropped), or
triangulation from the capture's ground-truth poses (hloc's way with reference poses; immune to repeated textures
folding the map). ``auto`` runs incremental and falls back to triangulation when the incremental map fails its gate.

Outputs in the map folder (the contract with later stages):
  features.json    the extractor and its options; every query localized against this map uses the same
  colmap/          the model, COLMAP binary format
  landmarks.npz    xyz f32, rgb u8, error f32 (px), track_len i32, point3D_id i64,
                   descriptor f16 (L2-normalised mean RootSIFT over the track)
  cameras.npz      registered map cameras: name, qvec (w,x,y,z) and tvec of cam_from_world, gt centre
  summary.json     images, registered, landmarks, mean_reproj_error_px, align_median_m, align_max_m, seconds,
                   mapper (what made the map), mapper_reason (why), passed, reason
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.errors import InputError, StageFailed
from pipeline.geometry import Intrinsics, quat_from_rotation

from . import features, matching
from .capture import CapturedImage
from .colmap_import import landmark_arrays
from .sfm_config import MAPPERS, SfMConfig  # the stage's settings (importers of pipeline.sfm find them here too)

log = logging.getLogger(__name__)


@dataclass
class SfMSummary:
    images: int
    registered: int
    landmarks: int
    mean_reproj_error_px: float
    align_median_m: float
    align_max_m: float
    seconds: float
    models: int = 1
    pairs: int = 0
    stage_seconds: dict | None = None
    passed: bool = True
    reason: str = ""
    mapper: str = "incremental"  # what made the map
    mapper_reason: str = ""  # why that mapper (the setting, or the fallback's cause)
    dropped_images: int = 0  # incremental: registered but farther off than max_image_error_m
    mean_track_length: float = 0.0
    observed_fraction: float = 0.0  # share of the mapping images with features that observe >= min_image_observations landmarks
    textured_images: int = 0  # mapping images with >= min_image_features keypoints
    incremental: dict | None = None  # auto's failed incremental attempt, when it fell back


def extract_features(database: Path, image_dir: Path, names: list[str], K: Intrinsics, cfg: SfMConfig) -> None:
    features.extract_to_database(database, image_dir, names, K, cfg.features, cfg.num_threads)


def reconstruct(database: Path, image_dir: Path, work: Path, cfg: SfMConfig) -> tuple[pycolmap.Reconstruction, int]:
    """Incremental mapping with the known intrinsics held fixed; the largest model is kept."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.num_threads
    opts.random_seed = cfg.seed
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
    opts.mapper.abs_pose_min_num_inliers = cfg.min_pose_inliers
    (work / "models").mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, work / "models", options=opts)
    if not models:
        raise StageFailed("sfm", "incremental mapping produced no model (too few matches between mapping images)")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    return best, len(models)


def align_to_ground_truth(rec: pycolmap.Reconstruction, views: list[CapturedImage]) -> np.ndarray:
    """Sim3 from the SfM frame to the world frame using the known camera centres; returns per-image centre errors."""
    gt = {v.name: np.array(v.position) for v in views}
    names = [im.name for im in rec.images.values() if im.has_pose]
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = 0.05
    sim3 = pycolmap.align_reconstruction_to_locations(rec, names, np.array([gt[n] for n in names]), 3, ransac)
    if sim3 is None:
        raise StageFailed("sfm", "Sim3 alignment to the ground-truth camera centres failed")
    rec.transform(sim3)
    return np.array([np.linalg.norm(rec.find_image_with_name(n).projection_center() - gt[n]) for n in names])


def camera_arrays(rec: pycolmap.Reconstruction, views: list[CapturedImage]) -> dict[str, np.ndarray]:
    gt = {v.name: v for v in views}
    ims = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    q, t = [], []
    for im in ims:
        T = im.cam_from_world()
        q.append(quat_from_rotation(T.rotation.matrix()))
        t.append(np.asarray(T.translation))
    return {
        "name": np.array([im.name for im in ims]),
        "qvec": np.array(q, np.float64).reshape(-1, 4),
        "tvec": np.array(t, np.float64).reshape(-1, 3),
        "gt_center": np.array([gt[im.name].position for im in ims], np.float64).reshape(-1, 3),
    }


def drop_misplaced(rec: pycolmap.Reconstruction, views: list[CapturedImage], max_error_m: float) -> int:
    """Deregister images whose aligned centre is more than ``max_error_m`` off, and the points only they saw.

    Incremental SfM on repeated textures registers some images onto the wrong wall; keeping them puts
    landmarks where there is nothing, and every later label would localize against them.
    """
    gt = {v.name: np.array(v.position) for v in views}
    bad = [im for im in rec.images.values() if im.has_pose and np.linalg.norm(im.projection_center() - gt[im.name]) > max_error_m]
    for im in bad:
        rec.deregister_frame(im.frame_id)
    for pid in [pid for pid, p in rec.points3D.items() if p.track.length() < 2]:
        rec.delete_point3D(pid)
    return len(bad)


def known_pose_model(database: Path, views: list[CapturedImage]) -> pycolmap.Reconstruction:
    """An empty model holding the database's cameras and images at the capture's ground-truth poses."""
    gt = {v.name: v for v in views}
    db = pycolmap.Database.open(database)
    try:
        cameras, rigs, frames, images = db.read_all_cameras(), db.read_all_rigs(), db.read_all_frames(), db.read_all_images()
    finally:
        db.close()
    rec = pycolmap.Reconstruction()
    for c in cameras:
        rec.add_camera(c)
    for r in rigs:
        rec.add_rig(r)
    name_of_frame = {im.frame_id: im.name for im in images}
    for f in frames:
        v = gt[name_of_frame[f.frame_id]]
        w, x, y, z = v.qvec
        f.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([x, y, z, w])), np.asarray(v.tvec, float))  # Eigen order xyzw
        rec.add_frame(f)
    for im in images:
        rec.add_image(im)
    for f in frames:
        rec.register_frame(f.frame_id)
    return rec


def triangulate(database: Path, image_dir: Path, work: Path, views: list[CapturedImage], cfg: SfMConfig) -> pycolmap.Reconstruction:
    """hloc's way for data with reference poses: verify the matches against the known two-view geometry, then
    triangulate and refine the points with the poses held fixed. The map's frame is the world frame exactly."""
    rec = known_pose_model(database, views)
    tv = pycolmap.TwoViewGeometryOptions()
    tv.min_num_inliers = cfg.min_known_pose_inliers
    tv.detect_watermark = False
    pycolmap.guided_geometric_verification(rec, database, two_view_geometry_options=tv, num_threads=cfg.num_threads)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.num_threads
    opts.random_seed = cfg.seed
    opts.triangulation.ignore_two_view_tracks = not cfg.two_view_tracks
    out = work / "triangulated"
    out.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(rec, database, image_dir, out, options=opts)


def _stats(rec: pycolmap.Reconstruction, n_images: int, cfg: SfMConfig, database: Path) -> dict:
    """Model statistics; ``observed_fraction`` is over the images that have features (blank walls have none)."""
    db = pycolmap.Database.open(database)
    try:
        textured = {im.name for im in db.read_all_images() if db.num_keypoints_for_image(im.image_id) >= cfg.min_image_features}
    finally:
        db.close()
    seen = sum(im.num_points3D >= cfg.min_image_observations for im in rec.images.values() if im.has_pose and im.name in textured)
    return {
        "registered": rec.num_reg_images(),
        "landmarks": rec.num_points3D(),
        "mean_reproj_error_px": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan"),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "observed_fraction": seen / max(len(textured), 1),
        "textured_images": len(textured),
    }


def incremental_gate(s: dict, n_images: int, cfg: SfMConfig) -> list[str]:
    reasons = []
    if s["registered"] < cfg.min_registered_fraction * n_images:
        reasons.append(f"only {s['registered']}/{n_images} mapping images registered within {cfg.max_image_error_m} m (gate {cfg.min_registered_fraction:.0%})")
    if s["align_median_m"] > cfg.max_align_median_m:
        reasons.append(f"median camera-centre error {s['align_median_m']:.3f} m after alignment (gate {cfg.max_align_median_m} m)")
    return reasons


def triangulated_gate(s: dict, cfg: SfMConfig) -> list[str]:
    reasons = []
    if s["landmarks"] < cfg.min_landmarks:
        reasons.append(f"only {s['landmarks']} landmarks triangulated (gate {cfg.min_landmarks})")
    if s["mean_track_length"] < cfg.min_mean_track_length:
        reasons.append(f"mean track length {s['mean_track_length']:.2f} (gate {cfg.min_mean_track_length})")
    if not s["mean_reproj_error_px"] <= cfg.max_mean_reproj_error_px:
        reasons.append(f"mean reprojection error {s['mean_reproj_error_px']:.2f} px (gate {cfg.max_mean_reproj_error_px} px)")
    if s["observed_fraction"] < cfg.min_observed_fraction:
        reasons.append(
            f"only {s['observed_fraction']:.0%} of the {s['textured_images']} mapping images with >= {cfg.min_image_features} features observe"
            f" >= {cfg.min_image_observations} landmarks (gate {cfg.min_observed_fraction:.0%})"
        )
    return reasons


def _incremental(database: Path, image_dir: Path, work: Path, views: list[CapturedImage], cfg: SfMConfig) -> tuple[pycolmap.Reconstruction | None, dict]:
    """Incremental SfM aligned to the ground truth, misplaced images dropped; (model or None, summary with gate reasons)."""
    try:
        rec, n_models = reconstruct(database, image_dir, work, cfg)
        residual = align_to_ground_truth(rec, views)
    except StageFailed as e:
        return None, {"registered": 0, "reasons": [e.reason]}
    dropped = drop_misplaced(rec, views, cfg.max_image_error_m)
    kept = residual[residual <= cfg.max_image_error_m]
    s = _stats(rec, len(views), cfg, database) | {
        "models": n_models,
        "registered_before_drop": int(len(residual)),
        "dropped_images": dropped,
        "align_median_m": float(np.median(residual)),
        "align_max_m": float(np.max(residual)),
        "kept_align_max_m": float(kept.max()) if len(kept) else float("nan"),
    }
    s["reasons"] = incremental_gate(s, len(views), cfg)
    return rec, s


def check_config(cfg: SfMConfig) -> None:
    """Settings that would fail only after the capture: checked before it."""
    if cfg.mapper not in MAPPERS:
        raise InputError("map.sfm.mapper", f"is {cfg.mapper!r}", f"Use one of {', '.join(MAPPERS)} (--mapper on the command line).")
    cfg.features.check()


def build_map(
    image_dir: Path, views: list[CapturedImage], K: Intrinsics, out: Path, cfg: SfMConfig = SfMConfig(), depths: tuple[np.ndarray, int] | None = None
) -> SfMSummary:
    """Run the whole SfM stage into ``out``; writes summary.json even when a quality gate fails (then raises StageFailed).

    ``cfg.mapper``: incremental SfM (the paper's way), triangulation from the capture's poses, or auto (incremental,
    and triangulation when the incremental map fails its gate). The summary says which made the map and why.
    """
    check_config(cfg)
    out = Path(out)
    work = out / "sfm_work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    database = work / "database.db"
    times: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        times[name] = time.perf_counter() - t0 - sum(times.values())

    names = [v.name for v in views]
    log.info("SIFT extraction (%s): %d images", cfg.extractor, len(names))
    extract_features(database, image_dir, names, K, cfg)
    features.save(out, cfg.features)
    lap("extract")
    log.info("matching (%s pairing)", cfg.pairing)
    n_pairs = matching.match(database, work, views, cfg, None if depths is None else (*depths, K), verify=cfg.mapper != "triangulate")
    lap("match")
    rec, attempt, mapper = None, None, cfg.mapper
    why = f"map.sfm.mapper={cfg.mapper}"
    if cfg.mapper in ("incremental", "auto"):
        log.info("incremental mapping over %d pairs", n_pairs)
        rec, attempt = _incremental(database, image_dir, work, views, cfg)
        lap("map")
        if cfg.mapper == "auto":
            if attempt["reasons"]:
                mapper, rec = "triangulate", None
                why = f"auto: incremental SfM failed its gate ({'; '.join(attempt['reasons'])}); triangulated from the capture's poses instead"
                log.warning("%s", why)
                matching.clear_matches(database)  # match again as triangulate does: the same map as mapper=triangulate
                matching.match(database, work, views, cfg, None if depths is None else (*depths, K), verify=False)
                lap("rematch")
            else:
                mapper, why = "incremental", "auto: incremental SfM passed its gate"
    if mapper == "triangulate":
        log.info("triangulating from the capture's poses over %d pairs", n_pairs)
        rec = triangulate(database, image_dir, work, views, cfg)
        lap("triangulate")
    if rec is None:  # incremental mode, no model at all
        reason = "; ".join(attempt["reasons"])
        s = SfMSummary(len(views), 0, 0, float("nan"), float("nan"), float("nan"), round(time.perf_counter() - t0, 2), 0, n_pairs, passed=False, reason=reason)
        (out / "summary.json").write_text(json.dumps(asdict(s), indent=1))
        raise StageFailed("sfm", reason)
    (out / "colmap").mkdir(exist_ok=True)
    rec.write(out / "colmap")
    np.savez(out / "landmarks.npz", **landmark_arrays(rec, database))
    np.savez(out / "cameras.npz", **camera_arrays(rec, views))
    lap("export")
    s = _summary(rec, views, cfg, database, mapper, why, attempt, n_pairs, times, time.perf_counter() - t0)
    (out / "summary.json").write_text(json.dumps(asdict(s), indent=1))
    shutil.rmtree(work / "models", ignore_errors=True)
    shutil.rmtree(work / "triangulated", ignore_errors=True)
    if not s.passed:
        raise StageFailed("sfm", f"{mapper} map: {s.reason}")
    return s


def _summary(rec, views, cfg: SfMConfig, database: Path, mapper: str, why: str, attempt: dict | None, n_pairs: int, times: dict, seconds: float) -> SfMSummary:
    """The map's summary and its gate: incremental's own gate for an incremental map, the triangulated gate else."""
    st = _stats(rec, len(views), cfg, database)
    inc = mapper == "incremental"
    s = SfMSummary(
        images=len(views),
        registered=st["registered"],
        landmarks=st["landmarks"],
        mean_reproj_error_px=st["mean_reproj_error_px"],
        align_median_m=attempt["align_median_m"] if inc else 0.0,
        align_max_m=attempt["kept_align_max_m"] if inc else 0.0,
        seconds=round(seconds, 2),
        models=attempt["models"] if inc else 1,
        pairs=n_pairs,
        stage_seconds={k: round(v, 2) for k, v in times.items()},
        mapper=mapper,
        mapper_reason=why,
        dropped_images=attempt["dropped_images"] if inc else 0,
        mean_track_length=st["mean_track_length"],
        observed_fraction=st["observed_fraction"],
        textured_images=st["textured_images"],
        incremental=None if inc or attempt is None else {k: v for k, v in attempt.items() if k != "reasons"} | {"reason": "; ".join(attempt["reasons"])},
    )
    reasons = attempt["reasons"] if inc else triangulated_gate(st, cfg)
    s.passed, s.reason = not reasons, "; ".join(reasons)
    return s
