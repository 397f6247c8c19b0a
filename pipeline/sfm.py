"""SfM with pycolmap: SIFT, pairing from the capture, incremental mapping with fixed intrinsics,
Sim3 alignment to the ground-truth frame, and the map arrays later stages localize against.

Outputs in the map folder (the contract with later stages):
  colmap/          the model, COLMAP binary format
  landmarks.npz    xyz f32, rgb u8, error f32 (px), track_len i32, point3D_id i64,
                   descriptor f16 (L2-normalised mean RootSIFT over the track)
  cameras.npz      registered map cameras: name, qvec (w,x,y,z) and tvec of cam_from_world, gt centre
  summary.json     images, registered, landmarks, mean_reproj_error_px, align_median_m, align_max_m, seconds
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

from .capture import CapturedImage
from .errors import StageFailed
from .geometry import Intrinsics, camera_center, quat_from_rotation, rotation_from_quat

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SfMConfig:
    pairing: str = "covisibility"  # covisibility (capture poses + depth) | spatial (poses only) | sequential | exhaustive
    spatial_neighbors: int = 24  # per image, for covisibility and spatial pairing
    spatial_max_distance_m: float = 6.0
    min_covisibility: float = 0.03  # fraction of an image's surface points seen by the other
    spatial_max_angle_deg: float = 80.0  # between viewing directions
    sequential_overlap: int = 10
    max_features: int = 4096
    min_pair_inliers: int = 30  # two-view verification; periodic textures give small wrong inlier sets
    min_pose_inliers: int = 30  # registering an image into the model
    peak_threshold: float = 0.004  # SIFT; below COLMAP's 0.0067 to find features on weak texture
    num_threads: int = -1
    seed: int = 0
    min_registered_fraction: float = 0.9  # quality gate
    max_align_median_m: float = 0.02  # quality gate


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


def spatial_pairs(views: list[CapturedImage], cfg: SfMConfig) -> list[tuple[str, str]]:
    """Pairs of views that can overlap: near in space, looking in similar directions; the k best per image."""
    C = np.array([v.position for v in views])
    F = np.array([rotation_from_quat(v.qvec)[2] for v in views])  # forward axis in world = row 2 of cam_from_world
    pairs = set()
    cos_max = np.cos(np.radians(cfg.spatial_max_angle_deg))
    for i in range(len(views)):
        d = np.linalg.norm(C - C[i], axis=1)
        cos = F @ F[i]
        ok = (d <= cfg.spatial_max_distance_m) & (cos >= cos_max)
        ok[i] = False
        idx = np.flatnonzero(ok)
        score = d[idx] + 2.0 * (1 - cos[idx])  # metres plus a penalty for turning away
        for j in idx[np.argsort(score)[: cfg.spatial_neighbors]]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return [(views[i].name, views[j].name) for i, j in sorted(pairs)]


def covisibility_pairs(views: list[CapturedImage], depths: np.ndarray, stride: int, K: Intrinsics, cfg: SfMConfig, samples: int = 256) -> list[tuple[str, str]]:
    """Pairs whose ground-truth surfaces overlap: points of image i, reprojected into j, unoccluded in j's depth.

    Like pairing from poses, but walls block it: two views of the same wood texture in adjacent
    rooms are never paired, which would otherwise register whole sweeps metres off.
    """
    rng = np.random.default_rng(cfg.seed)
    R = np.array([rotation_from_quat(v.qvec) for v in views])
    t = np.array([v.tvec for v in views])
    C = np.einsum("nji,nj->ni", R, -t)
    h, w = depths.shape[1:]
    vv, uu = np.mgrid[0:h, 0:w]
    pix = np.stack([uu * stride + stride // 2, vv * stride + stride // 2], -1).reshape(-1, 2).astype(float)
    Kinv = np.linalg.inv(K.K)
    overlap = np.zeros((len(views), len(views)), np.float32)
    for i in range(len(views)):
        d = depths[i].reshape(-1)
        ok = np.flatnonzero(np.isfinite(d) & (d < 1e4))
        if len(ok) == 0:
            continue
        sel = rng.choice(ok, size=min(samples, len(ok)), replace=False)
        rays = (Kinv @ np.column_stack([pix[sel], np.ones(len(sel))]).T).T * d[sel, None]
        P = (rays - t[i]) @ R[i]  # world points: R^T (x - t)
        near = np.flatnonzero(np.linalg.norm(C - C[i], axis=1) <= cfg.spatial_max_distance_m)
        near = near[near != i]
        X = np.einsum("nab,mb->nma", R[near], P) + t[near][:, None]
        z = X[..., 2]
        u = K.fx * X[..., 0] / np.maximum(z, 1e-6) + K.cx
        v = K.fy * X[..., 1] / np.maximum(z, 1e-6) + K.cy
        ui, vi = np.round((u - stride // 2) / stride).astype(int), np.round((v - stride // 2) / stride).astype(int)
        inside = (z > 0.05) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        dj = np.full(z.shape, np.nan, np.float32)
        idx = np.nonzero(inside)
        dj[idx] = depths[near[idx[0]], vi[idx], ui[idx]]
        visible = inside & (np.abs(dj - z) < 0.05 + 0.03 * z)
        overlap[i, near] = visible.mean(1)
    score = np.minimum(overlap, overlap.T)
    pairs = set()
    for i in range(len(views)):
        cand = np.flatnonzero(score[i] >= cfg.min_covisibility)
        for j in cand[np.argsort(-score[i, cand])[: cfg.spatial_neighbors]]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return [(views[i].name, views[j].name) for i, j in sorted(pairs)]


def _camera_options(K: Intrinsics) -> pycolmap.ImageReaderOptions:
    o = pycolmap.ImageReaderOptions()
    o.camera_model = "PINHOLE"
    o.camera_params = ",".join(f"{p:.6f}" for p in K.colmap_params())
    return o


def sift_options(max_features: int, peak_threshold: float, num_threads: int = -1) -> pycolmap.FeatureExtractionOptions:
    """The SIFT of the map; localization uses the same so query and map features agree."""
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = num_threads
    opts.sift.max_num_features = max_features
    opts.sift.peak_threshold = peak_threshold
    return opts


def extract(database: Path, image_dir: Path, names: list[str], K: Intrinsics, cfg: SfMConfig) -> None:
    opts = sift_options(cfg.max_features, cfg.peak_threshold, cfg.num_threads)
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=_camera_options(K),
        extraction_options=opts,
        device=pycolmap.Device.cpu,
    )


def match(database: Path, work: Path, views: list[CapturedImage], cfg: SfMConfig, covis: tuple[np.ndarray, int, Intrinsics] | None = None) -> int:
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = cfg.num_threads
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.detect_watermark = False  # renders have no watermarks; the check drops valid rotation-only pairs
    vopts.min_num_inliers = cfg.min_pair_inliers
    if cfg.pairing in ("spatial", "covisibility"):
        if cfg.pairing == "covisibility":
            if covis is None:
                raise ValueError("covisibility pairing needs the capture's depth maps (capture/depths.npy)")
            pairs = covisibility_pairs(views, covis[0], covis[1], covis[2], cfg)
        else:
            pairs = spatial_pairs(views, cfg)
        path = work / "pairs.txt"
        path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        popts = pycolmap.ImportedPairingOptions()
        popts.match_list_path = str(path)
        pycolmap.match_image_pairs(database, matching_options=mopts, pairing_options=popts, verification_options=vopts, device=pycolmap.Device.cpu)
        return len(pairs)
    if cfg.pairing == "sequential":
        popts = pycolmap.SequentialPairingOptions()
        popts.overlap = cfg.sequential_overlap
        pycolmap.match_sequential(database, matching_options=mopts, pairing_options=popts, verification_options=vopts, device=pycolmap.Device.cpu)
        return len(views) * cfg.sequential_overlap
    if cfg.pairing == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=mopts, verification_options=vopts, device=pycolmap.Device.cpu)
        return len(views) * (len(views) - 1) // 2
    raise ValueError(f"unknown pairing {cfg.pairing!r}; use covisibility, spatial, sequential or exhaustive")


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


def landmark_arrays(rec: pycolmap.Reconstruction, database: Path) -> dict[str, np.ndarray]:
    """Per-landmark arrays, with the mean (L2-normalised) descriptor of its track for 2D-3D matching."""
    ids = np.array(sorted(rec.points3D), dtype=np.int64)
    db = pycolmap.Database.open(database)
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
        D = np.zeros((len(ids), 128), np.float32)
        for k, pid in enumerate(ids):
            p = rec.points3D[int(pid)]
            xyz[k], rgb[k], err[k] = p.xyz, p.color, p.error
            els = p.track.elements
            tl[k] = len(els)
            m = np.mean([desc(e.image_id)[e.point2D_idx] for e in els], axis=0)
            D[k] = m / max(np.linalg.norm(m), 1e-12)
    finally:
        db.close()
    return {"xyz": xyz, "rgb": rgb, "error": err, "track_len": tl, "point3D_id": ids, "descriptor": D.astype(np.float16)}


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


def build_map(
    image_dir: Path, views: list[CapturedImage], K: Intrinsics, out: Path, cfg: SfMConfig = SfMConfig(), depths: tuple[np.ndarray, int] | None = None
) -> SfMSummary:
    """Run the whole SfM stage into ``out``; writes summary.json even when a quality gate fails (then raises StageFailed)."""
    out = Path(out)
    work = out / "sfm_work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    database = work / "database.db"
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    names = [v.name for v in views]
    log.info("SIFT extraction: %d images", len(names))
    extract(database, image_dir, names, K, cfg)
    times["extract"] = time.perf_counter() - t0
    log.info("matching (%s pairing)", cfg.pairing)
    n_pairs = match(database, work, views, cfg, None if depths is None else (*depths, K))
    times["match"] = time.perf_counter() - t0 - sum(times.values())
    log.info("incremental mapping over %d pairs", n_pairs)
    rec, n_models = reconstruct(database, image_dir, work, cfg)
    times["map"] = time.perf_counter() - t0 - sum(times.values())
    log.info("aligning %d registered images to the ground truth", rec.num_reg_images())
    residual = align_to_ground_truth(rec, views)
    (out / "colmap").mkdir(exist_ok=True)
    rec.write(out / "colmap")
    np.savez(out / "landmarks.npz", **landmark_arrays(rec, database))
    np.savez(out / "cameras.npz", **camera_arrays(rec, views))
    times["export"] = time.perf_counter() - t0 - sum(times.values())
    s = SfMSummary(
        images=len(views),
        registered=rec.num_reg_images(),
        landmarks=rec.num_points3D(),
        mean_reproj_error_px=float(rec.compute_mean_reprojection_error()),
        align_median_m=float(np.median(residual)),
        align_max_m=float(np.max(residual)),
        seconds=round(time.perf_counter() - t0, 2),
        models=n_models,
        pairs=n_pairs,
        stage_seconds={k: round(v, 2) for k, v in times.items()},
    )
    reasons = []
    if s.registered < cfg.min_registered_fraction * s.images:
        reasons.append(f"only {s.registered}/{s.images} mapping images registered in the largest model (gate {cfg.min_registered_fraction:.0%})")
    if s.align_median_m > cfg.max_align_median_m:
        reasons.append(f"median camera-centre error {s.align_median_m:.3f} m after alignment (gate {cfg.max_align_median_m} m)")
    s.passed, s.reason = not reasons, "; ".join(reasons)
    (out / "summary.json").write_text(json.dumps(asdict(s), indent=1))
    shutil.rmtree(work / "models", ignore_errors=True)
    if reasons:
        raise StageFailed("sfm", s.reason)
    return s


def load_landmarks(map_dir: Path) -> dict[str, np.ndarray]:
    with np.load(Path(map_dir) / "landmarks.npz") as z:
        return {k: z[k] for k in z.files}


def load_cameras(map_dir: Path) -> dict[str, np.ndarray]:
    """Registered map cameras; adds 'center' (world) computed from the stored cam_from_world."""
    with np.load(Path(map_dir) / "cameras.npz") as z:
        d = {k: z[k] for k in z.files}
    d["center"] = np.array([camera_center(rotation_from_quat(q), t) for q, t in zip(d["qvec"], d["tvec"], strict=True)]).reshape(-1, 3)
    return d
