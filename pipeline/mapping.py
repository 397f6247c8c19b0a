"""Stage: scene file -> mapping capture -> SfM map aligned to the ground truth (one folder per map)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .capture import CaptureConfig, capture, load_depths
from .meshes import load_scene
from .sfm import SfMConfig, SfMSummary, build_map, check_config


@dataclass(frozen=True)
class MapConfig:
    up: str = "auto"
    unit_scale: float = 1.0
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    sfm: SfMConfig = field(default_factory=SfMConfig)


def main(scene_path: Path, out: Path, cfg: MapConfig = MapConfig(), progress=None) -> SfMSummary:
    """Build the map of one scene into ``out`` (capture/ with images and poses, colmap/, arrays, summary.json).

    Raises InputError for a bad scene file and StageFailed when the map misses its quality gates.
    """
    out = Path(out)
    check_config(cfg.sfm)
    scene = load_scene(scene_path, up=cfg.up, unit_scale=cfg.unit_scale)
    cap = out / "capture"
    views = capture(scene, cap, cfg.capture, progress=progress)
    (out / "config.json").write_text(json.dumps({"scene": str(scene_path), **asdict(cfg)}, indent=1, default=str))
    return build_map(cap / "images", views, cfg.capture.intrinsics, out, cfg.sfm, depths=load_depths(cap))
