"""Mapping capture (paper): free-space points at 1.5-2.0 m, a 360 deg sweep in 36 deg yaw steps,
each view with an integer pitch drawn from [-15, 15). Writes images and their ground-truth poses."""

from __future__ import annotations

import json
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipeline.geometry import Intrinsics, pose_from_view, quat_from_rotation
from pipeline.rendering.render import Renderer, write_image
from pipeline.scenes.freespace import MAPPING, FreeSpace, FreeSpaceConfig
from pipeline.scenes.meshes import SceneMesh

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CaptureConfig:
    points: int = 24  # at least; more where the floor is larger than points x area_per_point_m2
    area_per_point_m2: float = 5.0  # one mapping point per this much floor (all storeys); 0: exactly `points`
    yaw_steps: int = 10  # 36 deg apart
    pitch_range: tuple[int, int] = (-15, 15)  # integer pitch in [lo, hi)
    min_spacing: float = 0.6  # metres between mapping points
    seed: int = 0
    intrinsics: Intrinsics = Intrinsics()
    free_space: FreeSpaceConfig = MAPPING
    depth_stride: int = 4  # keep every k-th depth pixel for co-visibility pairing


@dataclass
class CapturedImage:
    name: str
    position: list[float]
    yaw_deg: float
    pitch_deg: float
    qvec: list[float]  # cam_from_world rotation, (w, x, y, z)
    tvec: list[float]


def plan_views(points: np.ndarray, cfg: CaptureConfig) -> list[CapturedImage]:
    """Views for each mapping point; the sweep starts at a random yaw per point."""
    rng = np.random.default_rng([cfg.seed, 1])
    views = []
    for i, p in enumerate(points):
        yaw0 = rng.uniform(-180, 180)
        for k in range(cfg.yaw_steps):
            yaw = (yaw0 + k * 360.0 / cfg.yaw_steps + 180) % 360 - 180
            pitch = float(rng.integers(*cfg.pitch_range))
            R, t = pose_from_view(p, yaw, pitch)
            views.append(CapturedImage(f"p{i:04d}_y{k:02d}.png", [float(x) for x in p], float(yaw), pitch, quat_from_rotation(R).tolist(), t.tolist()))
    return views


def mapping_points(floor_area_m2: float, cfg: CaptureConfig) -> int:
    """How many mapping points a scene with this much floor (``FreeSpace.floor_area``) gets: ``cfg.points``, or one per
    ``area_per_point_m2`` where that is more, so a 200 m2 two-storey home is mapped as densely as a procedural 100 m2
    one (40 points, not 24)."""
    if cfg.area_per_point_m2 <= 0:
        return cfg.points
    return max(cfg.points, round(floor_area_m2 / cfg.area_per_point_m2))


def capture(scene: SceneMesh, out: Path, cfg: CaptureConfig = CaptureConfig(), free_space: FreeSpace | None = None, progress=None) -> list[CapturedImage]:
    """Render the mapping images into ``out/images`` and write ``out/capture.json``."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    fs = free_space or FreeSpace(scene)
    fs_cfg = FreeSpaceConfig(**{**asdict(cfg.free_space), "min_spacing": cfg.min_spacing})
    area = fs.floor_area()
    n = mapping_points(area, cfg)
    if n > cfg.points:
        log.info("%s: %d mapping points for %.0f m2 of floor (one per %g m2; at least %d)", scene.source or "scene", n, area, cfg.area_per_point_m2, cfg.points)
    points = fs.sample(n, fs_cfg, seed=cfg.seed)
    views = plan_views(points, cfg)
    with Renderer(scene, cfg.intrinsics) as r:
        depths = render_views(r, views, out / "images", cfg.depth_stride, progress)
    np.save(out / "depths.npy", depths)
    meta = {
        "intrinsics": cfg.intrinsics.to_dict(),
        "depth_stride": cfg.depth_stride,
        "floor_area_m2": round(area, 2),
        "points": points.tolist(),
        "images": [asdict(v) for v in views],
    }
    (out / "capture.json").write_text(json.dumps(meta))
    return views


def render_views(r: Renderer, views: list[CapturedImage], images: Path, depth_stride: int, progress=None) -> np.ndarray:
    """Write each view's PNG into ``images``; returns the views' depth maps subsampled by ``depth_stride`` (float16).

    Views are rendered ``r.batch`` at a time (the same pixels as one by one, sooner) and their PNGs encoded on a
    thread while the next batch renders (benchmarks.build_profile)."""
    s, K = depth_stride, r.K
    depths = np.zeros((len(views), K.height // s, K.width // s), np.float16)
    batch: list[tuple[int, CapturedImage]] = []
    writes: list = []
    with ThreadPoolExecutor(1) as writer:

        def flush() -> None:
            frames = r.render_many([pose_from_view(v.position, v.yaw_deg, v.pitch_deg) for _, v in batch], depth=True)
            for f in writes:  # one batch of PNGs in flight at most
                f.result()
            writes.clear()
            for (k, v), (rgb, depth) in zip(batch, frames, strict=True):
                writes.append(writer.submit(write_image, images / v.name, rgb))
                depths[k] = np.minimum(depth[s // 2 :: s, s // 2 :: s], 6e4)[: depths.shape[1], : depths.shape[2]]
            batch.clear()

        for k, v in enumerate(views if progress is None else progress(views)):
            batch.append((k, v))
            if len(batch) == r.batch:
                flush()
        if batch:
            flush()
        for f in writes:
            f.result()
    return depths


def load_capture(out: Path) -> tuple[Intrinsics, list[CapturedImage]]:
    meta = json.loads((Path(out) / "capture.json").read_text())
    return Intrinsics(**meta["intrinsics"]), [CapturedImage(**v) for v in meta["images"]]


def load_depths(out: Path) -> tuple[np.ndarray, int]:
    """Subsampled ground-truth depth of every mapping image, and the stride it was taken with."""
    meta = json.loads((Path(out) / "capture.json").read_text())
    return np.load(Path(out) / "depths.npy").astype(np.float32), int(meta["depth_stride"])
