"""What making the renderer's GL context current for each draw costs, side by side with drawing in a context left
current (the old way, which drew into the wrong context once another renderer had been made in the process).

Both ways render the same views of a procedural home: a label waypoint's 108 views in one ``render_many`` call, and
the capture's one view per ``render`` call; rounds alternate A B B A.

    .venv/bin/python -m benchmarks.gl_context [--seed 1000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> None:
    from pipeline.geometry import Grid, pose_from_view
    from pipeline.maps.capture import CaptureConfig
    from pipeline.rendering.render import Renderer
    from pipeline.scenes import scenegen
    from pipeline.scenes.freespace import FreeSpace
    from pipeline.scenes.meshes import load_scene

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scene.glb"
        scenegen.main(scenegen.SceneConfig(seed=a.seed), path)
        scene = load_scene(path)
    p = FreeSpace(scene).sample(1, CaptureConfig().free_space, seed=0)[0]
    poses = [pose_from_view(p, yaw, pitch) for _, _, yaw, pitch in Grid().cells()]
    r = Renderer(scene)
    current = r._current
    left_current = contextlib.nullcontext
    times: dict[tuple[str, str], list[float]] = {}
    for k in range(a.rounds):
        for way in ("per draw", "left current") if k % 2 == 0 else ("left current", "per draw"):
            r._current = current if way == "per draw" else left_current
            if way == "left current":
                r.ctx.__enter__()
            t0 = time.perf_counter()
            batch = r.render_many(poses)
            t1 = time.perf_counter()
            single = [r.render(R, t) for R, t in poses]
            t2 = time.perf_counter()
            if way == "left current":
                r.ctx.__exit__(None, None, None)
            times.setdefault((way, "batch"), []).append((t1 - t0) / len(poses))
            times.setdefault((way, "single"), []).append((t2 - t1) / len(poses))
            assert all(np.array_equal(x[0], y[0]) for x, y in zip(batch, single, strict=True))
    r._current = current
    r.release()
    for kind in ("batch", "single"):
        a_ms, b_ms = 1000 * np.mean(times["left current", kind]), 1000 * np.mean(times["per draw", kind])
        what = "108 views per render_many" if kind == "batch" else "one view per render"
        print(f"{what:26s} context left current {a_ms:6.2f} ms/frame   made current per draw {b_ms:6.2f} ms/frame   {b_ms / a_ms:.3f}x")


if __name__ == "__main__":
    main()
