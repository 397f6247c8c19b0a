"""Rendering a real-mesh-sized home: frustum culling of mesh pieces against drawing everything, side by side.

A procedural home is ~2k triangles; an HM3D home or a Replica scan is 0.5-2M in a few large parts. The scene here
is a procedural home subdivided to ``--triangles`` (each part split evenly, so its look is unchanged), rendered from
the same free-space views with ``Renderer(cull=False)`` and with the default culling, alternating A B B A.

    .venv/bin/python -m benchmarks.render [--triangles 2000000] [--views 36] [--rounds 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def subdivided(scene, triangles: int):
    import trimesh

    from pipeline.scenes.mesh_model import Part, SceneMesh

    parts = []
    for q in scene.parts:
        v, f, uv = q.vertices.astype(np.float64), q.faces.astype(np.int64), q.uv
        while len(f) < triangles * len(q.faces) / scene.num_triangles:
            if uv is not None:
                v, f, attr = trimesh.remesh.subdivide(v, f, vertex_attributes={"uv": uv})
                uv = attr["uv"]
            else:
                v, f = trimesh.remesh.subdivide(v, f)
        uv = None if uv is None else uv.astype(np.float32)
        parts.append(Part(v.astype(np.float32), f.astype(np.uint32), uv=uv, texture=q.texture, base_color=q.base_color))
    return SceneMesh(parts, source=scene.source)


def frames(scene, views: list, cull: bool, depth: bool) -> tuple[float, list]:
    from pipeline.rendering.render import Renderer

    with Renderer(scene, cull=cull) as r:
        r.render_view(*views[0])
        t = time.perf_counter()
        out = [r.render_view(*v, depth=depth) for v in views]
        return (time.perf_counter() - t) / len(views), out


def main(argv: list[str] | None = None) -> None:
    from pipeline.scenes import scenegen
    from pipeline.scenes.freespace import WAYPOINTS, FreeSpace
    from pipeline.scenes.meshes import load_scene
    from pipeline.scenes.scenegen import SceneConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--triangles", type=int, default=2_000_000)
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        scenegen.main(SceneConfig(seed=3), Path(tmp) / "home.glb")
        small = load_scene(Path(tmp) / "home.glb")
    pts = FreeSpace(small).sample(4, WAYPOINTS, seed=1)
    big = subdivided(small, args.triangles)
    views = [(pts[i % len(pts)], i * 360.0 / args.views, (-30.0, 0.0, 30.0)[i % 3]) for i in range(args.views)]
    print(f"home of {big.num_triangles:,} triangles in {len(big.parts)} parts, {len(views)} views of 320x320")
    for depth in (False, True):
        t = {False: [], True: []}
        for cull in [False, True, True, False] * args.rounds:
            dt, out = frames(big, views, cull, depth)
            t[cull].append(dt)
            if cull:
                culled = out
            else:
                full = out
        off = sum(int((a[0] != b[0]).any(axis=-1).sum()) for a, b in zip(full, culled, strict=True))
        a, b = np.median(t[False]), np.median(t[True])
        kind = "rgb + depth" if depth else "rgb"
        n = len(views) * 320 * 320
        print(f"{kind:12s} draw all {1000 * a:7.1f} ms/frame   culled {1000 * b:7.1f} ms/frame   {a / b:.2f}x   pixels that differ: {off} of {n:,}")


if __name__ == "__main__":
    main()
