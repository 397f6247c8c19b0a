"""How much a scene gives SfM to work with: SIFT features per rendered view (320 x 320, 60 deg, the mapping camera) at
free-space points, side by side for any scenes (meshes or Sweet Home 3D homes). A home whose views mostly hold fewer
than 100 features fails the map's quality gate. Run:

    python -m benchmarks.features_per_view data/sources/sweethome/*.sh3d [a procedural scene.glb ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def features_per_view(scene_path: Path, points: int = 16, seed: int = 0) -> np.ndarray:
    import cv2

    from pipeline.geometry import Intrinsics
    from pipeline.maps.capture import CaptureConfig
    from pipeline.rendering.render import Renderer
    from pipeline.scenes.freespace import FreeSpace
    from pipeline.scenes.meshes import load_scene

    scene = load_scene(scene_path)
    pts = FreeSpace(scene).sample(points, CaptureConfig().free_space, seed=seed)
    sift, counts = cv2.SIFT_create(), []
    with Renderer(scene, Intrinsics()) as r:
        for p in pts:
            for yaw in range(0, 360, 60):
                for pitch in (-20, 0):
                    rgb, _ = r.render_view(p, yaw, pitch)
                    counts.append(len(sift.detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)))
    return np.array(counts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("scenes", type=Path, nargs="+")
    ap.add_argument("--points", type=int, default=16)
    a = ap.parse_args()
    print(f"{'scene':<40} {'median':>7} {'>= 100':>7}   (SIFT features per view, {a.points} points x 6 yaws x 2 pitches)")
    for s in a.scenes:
        c = features_per_view(s, a.points)
        print(f"{s.stem:<40} {np.median(c):>7.0f} {100 * (c >= 100).mean():>6.0f} %")


if __name__ == "__main__":
    main()
