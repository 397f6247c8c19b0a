"""The renderer's lifecycle at build scale, over and over: the hunt for the heap corruption a build's worker died of.

Every label chunk and map capture of a build makes a GL context, uploads its scene, draws and releases it. Three
times (December 2026) a Dask worker died inside llvmpipe under a draw (``malloc(): smallbin double linked list
corrupted``, a SIGSEGV in ``calloc``), right after a scene change. This loop does that lifecycle in a worker thread, as
a Dask worker does: a label-style renderer (no MSAA, a batch of views) or every fifth cycle a capture-style one (MSAA,
depth), SIFT on two of its frames, scenes taken in turn, while another thread allocates and collects garbage like
Dask's and Prefect's do. A corrupted heap aborts the process (run it with ``ulimit -c unlimited`` to keep the core);
a clean run prints how many lifecycles it survived.

    .venv/bin/python -m benchmarks.gl_churn [--minutes 10] [--scene home.sh3d --scene scan.glb ...]

Without ``--scene`` it makes two procedural homes. Pass real homes (Sweet Home 3D, glb) for textured scenes like
those the deaths happened on: ``MALLOC_PERTURB_=165`` makes a read of freed memory return garbage sooner.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

CAPTURE_EVERY = 5  # one map capture per four label chunks, about a build's mix


def _noise(stop: threading.Event) -> None:
    """Another thread that allocates and collects, as a Dask worker's event loop and Prefect's clients do."""
    rng = np.random.default_rng(0)
    while not stop.is_set():
        blocks = [np.ones(int(n)) for n in rng.integers(1, 50_000, 20)]
        del blocks
        gc.collect(0)
        time.sleep(0.005)


def _lifecycle(scene, cycle: int, views: int, sift) -> int:
    """Make a renderer, draw ``views`` views from a point of the scene, describe two frames, release it."""
    import cv2

    from pipeline.geometry import Intrinsics, pose_from_view
    from pipeline.rendering.render import Renderer

    lo = np.min([p.vertices.min(axis=0) for p in scene.parts], axis=0)
    hi = np.max([p.vertices.max(axis=0) for p in scene.parts], axis=0)
    pos = lo + (hi - lo) * np.random.default_rng(cycle).uniform(0.2, 0.8, 3)
    pos[2] = lo[2] + 1.5
    capture = cycle % CAPTURE_EVERY == CAPTURE_EVERY - 1
    n = 10 if capture else views
    poses = [pose_from_view(pos, yaw, 0.0, 0.0) for yaw in np.linspace(0.0, 360.0, n, endpoint=False)]
    with Renderer(scene, Intrinsics(), samples=4 if capture else 0) as r:
        frames = r.render_many(poses, depth=capture)
    return sum(len(sift.detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)) for rgb, _ in frames[:2])


def _scenes(paths: list[Path], tmp: Path) -> list:
    from pipeline.scenes import scenegen
    from pipeline.scenes.meshes import load_scene

    if not paths:
        paths = [tmp / f"seed{s}.glb" for s in (1000, 1001)]
        for s, p in zip((1000, 1001), paths, strict=True):
            scenegen.main(scenegen.SceneConfig(seed=s), p)
    return [load_scene(p) for p in paths]


def main(argv: list[str] | None = None) -> None:
    import cv2

    from pipeline.malloc import keep_freed_memory

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--scene", type=Path, action="append", default=[], help="a mesh or .sh3d home (repeatable)")
    ap.add_argument("--views", type=int, default=18, help="views per label-style renderer (one batch)")
    ap.add_argument("--every", type=int, default=50, help="print a line every this many lifecycles")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        scenes = _scenes(a.scene, Path(tmp))
    cv2.setNumThreads(1)  # as the label worker sets it
    keep_freed_memory()  # the worker's allocator settings
    sift = cv2.SIFT_create(1024)
    stop = threading.Event()
    threading.Thread(target=_noise, args=(stop,), daemon=True).start()
    t0, cycles = time.perf_counter(), 0
    with ThreadPoolExecutor(1) as worker:  # a Dask worker's one executor thread
        while time.perf_counter() - t0 < 60.0 * a.minutes:
            worker.submit(_lifecycle, scenes[cycles % len(scenes)], cycles, a.views, sift).result()
            cycles += 1
            if cycles % a.every == 0:
                print(f"{cycles} lifecycles in {time.perf_counter() - t0:.0f} s", flush=True)
    stop.set()
    wall = time.perf_counter() - t0
    print(f"{cycles} renderer lifecycles ({len(scenes)} scenes) in {wall:.0f} s, {cycles / wall:.2f} a second: no crash")


if __name__ == "__main__":
    main()
