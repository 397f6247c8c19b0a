"""Stage: scene file -> mapping capture -> SfM map aligned to the ground truth (one folder per map)."""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

from pipeline.atomic import building, swap_in, write_json
from pipeline.errors import InputError, StageFailed
from pipeline.scenes.meshes import load_scene

from .capture import CaptureConfig, capture, load_depths
from .sfm import SfMConfig, SfMSummary, build_map, check_config


@dataclass(frozen=True)
class MapConfig:
    up: str = "auto"
    unit_scale: float = 1.0
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    sfm: SfMConfig = field(default_factory=SfMConfig)


def main(scene_path: Path, out: Path, cfg: MapConfig = MapConfig(), progress=None) -> SfMSummary:
    """Build the map of one scene into ``out`` (capture/ with images and poses, colmap/, arrays, summary.json).

    The map is built in a folder beside ``out`` and swapped in when done, also when it fails its gate (its
    summary.json says why): a killed build leaves the previous map whole, never a summary beside other files.
    Raises InputError for a bad scene file and StageFailed when the map misses its quality gates.
    """
    out = Path(out)
    check_config(cfg.sfm)
    check_map_out(out)
    scene = load_scene(scene_path, up=cfg.up, unit_scale=cfg.unit_scale)
    tmp = building(out)
    try:
        views = capture(scene, tmp / "capture", cfg.capture, progress=progress)
        write_json(tmp / "config.json", {"scene": str(scene_path), **asdict(cfg)}, indent=1, default=str)
        summary = build_map(tmp / "capture" / "images", views, cfg.capture.intrinsics, tmp, cfg.sfm, depths=load_depths(tmp / "capture"))
        swap_in(tmp, out)
        return summary
    except StageFailed:
        if (tmp / "summary.json").exists():  # a gated-out map is kept, its summary.json says why
            swap_in(tmp, out)
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # gone unless swapped in


MAP_MARKERS = ("summary.json", "config.json", "capture")


def check_map_out(out: Path) -> None:
    """``out`` may be new, empty or a map folder (rebuilt in place); anything else would be deleted by the swap."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not any((out / m).exists() for m in MAP_MARKERS))):
        raise InputError(out, "exists and is not a map folder (it would be replaced)", "Choose a new --out folder, or empty this one.")
