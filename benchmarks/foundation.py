"""Foundation figures, measured side by side in one run: render ms/frame, SIFT ms/image, SfM s per 100 images.

    .venv/bin/python -m benchmarks.foundation [--points 14] [--frames 50]

The machine is shared and noisy: read the ratios, not the absolute numbers.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

from model.reports.tables import print_table
from pipeline.geometry import Intrinsics
from pipeline.maps.capture import CaptureConfig, capture, load_depths
from pipeline.maps.features import Extractor, FeatureConfig
from pipeline.maps.sfm import SfMConfig, build_map
from pipeline.rendering.render import Renderer
from pipeline.scenes import scenegen
from pipeline.scenes.freespace import WAYPOINTS, FreeSpace
from pipeline.scenes.meshes import load_scene
from pipeline.scenes.scenegen import SceneConfig


def _time_frames(scene, K, views, depth: bool) -> tuple[float, list[np.ndarray]]:
    with Renderer(scene, K) as r:
        r.render_view(*views[0], depth=depth)  # warm-up (shader compile, texture upload)
        t = time.perf_counter()
        imgs = [r.render_view(*v, depth=depth)[0] for v in views]
        return (time.perf_counter() - t) / len(views) * 1e3, imgs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=14, help="mapping points for the SfM figure (10 images each, 2-room scene)")
    ap.add_argument("--frames", type=int, default=50)
    a = ap.parse_args()
    pycolmap.logging.minloglevel = 2
    rows: list[tuple[str, float, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scenegen.main(SceneConfig(seed=0), tmp / "scene.glb")
        scene = load_scene(tmp / "scene.glb")
        pts = FreeSpace(scene).sample(a.frames, WAYPOINTS, seed=0)
        rng = np.random.default_rng(0)
        views = [(p, float(rng.uniform(-180, 180)), float(rng.uniform(-40, 60))) for p in pts]
        base = None
        imgs = {}
        for name, K in (("320x320", Intrinsics()), ("640x480", Intrinsics.from_fov(640, 480, 60))):
            for depth in (False, True):
                ms, frames = _time_frames(scene, K, views, depth)
                base = base or ms
                rows.append((f"render {name}{' +depth' if depth else ''} (ms/frame)", ms, f"{ms / base:.2f}x"))
                imgs.setdefault(name, frames)
        sift = Extractor(FeatureConfig())  # the maps' default SIFT
        sift_base = None
        for name, frames in imgs.items():
            sift.extract(frames[0])
            t = time.perf_counter()
            n = [len(sift.extract(f)[0]) for f in frames]
            ms = (time.perf_counter() - t) / len(frames) * 1e3
            sift_base = sift_base or ms
            rows.append((f"SIFT {name} (ms/image, {np.mean(n):.0f} kp)", ms, f"{ms / sift_base:.2f}x"))
        render_ms = rows[0][1]
        rows.append(("SIFT / render at 320x320", rows[4][1] / render_ms, "ratio"))

        scenegen.main(SceneConfig(seed=11, rooms=2), tmp / "small.glb")  # the scene of the SfM test
        cap = tmp / "map" / "capture"
        cfg = CaptureConfig(points=a.points)
        t = time.perf_counter()
        views_cap = capture(load_scene(tmp / "small.glb"), cap, cfg)
        cap_s = time.perf_counter() - t
        s = build_map(cap / "images", views_cap, cfg.intrinsics, tmp / "map", SfMConfig(), depths=load_depths(cap))
        per100 = 100.0 / s.images
        rows.append((f"capture (s/100 images, {s.images} images)", cap_s * per100, ""))
        for k, v in (s.stage_seconds or {}).items():
            rows.append((f"SfM {k} (s/100 images)", v * per100, f"{v / s.seconds:.0%} of SfM"))
        rows.append((f"SfM total (s/100 images; {s.registered}/{s.images} reg, {s.align_median_m * 100:.1f} cm)", s.seconds * per100, ""))
    print_table(rows)


if __name__ == "__main__":
    main()
