"""`actloc scene generate`: a procedural indoor scene as GLB."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from actloc.common import add_common, count, emit, positive_int


def run_generate(args) -> int:
    from pipeline import scenegen

    info = scenegen.main(scenegen.SceneConfig(seed=args.seed, rooms=args.rooms, tiled_walls=args.tiled_walls), args.out)
    emit(args, asdict(info), f"wrote {info.path}: {info.rooms} rooms, {info.triangles} triangles")
    return 0


def register(sub) -> None:
    scene = sub.add_parser("scene", help="procedural indoor scenes").add_subparsers(dest="scene_cmd", required=True)
    g = scene.add_parser("generate", help="generate a procedural scene as GLB")
    g.add_argument("--seed", type=count, default=0)
    g.add_argument("--rooms", type=positive_int, default=4, help=">= 3 adds the hard zones: a corridor, a plain room, a wall of one repeated tile")
    g.add_argument("--tiled-walls", action="store_true", help="every wall the same repeated tile (folds incremental SfM)")
    g.add_argument("--out", type=Path, required=True)
    add_common(g, scene=False)
    g.set_defaults(fn=run_generate)
