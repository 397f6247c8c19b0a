"""Feature matching of a map's images in its COLMAP database: the configured pairing (``pairs``, or COLMAP's
sequential or exhaustive), SIFT matches, and two-view verification unless the known poses verify them later."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pycolmap

from pipeline.geometry import Intrinsics

from .capture import CapturedImage
from .pairs import covisibility_pairs, spatial_pairs

if TYPE_CHECKING:
    from .sfm_config import SfMConfig


def match(
    database: Path, work: Path, views: list[CapturedImage], cfg: SfMConfig, covis: tuple[np.ndarray, int, Intrinsics] | None = None, verify: bool = True
) -> int:
    """Match the pairs of the configured pairing; ``verify=False`` leaves two-view verification to the known poses."""
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = cfg.num_threads
    mopts.skip_geometric_verification = not verify
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.detect_watermark = False  # renders have no watermarks; the check drops valid rotation-only pairs
    vopts.min_num_inliers = cfg.min_pair_inliers if verify else cfg.min_known_pose_inliers  # also drops pairs with fewer raw matches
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


def clear_matches(database: Path) -> None:
    db = pycolmap.Database.open(database)
    try:
        db.clear_matches()
        db.clear_two_view_geometries()
    finally:
        db.close()
