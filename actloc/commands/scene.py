"""`actloc scene generate`: a procedural indoor scene (GLB, or a Sweet Home 3D home furnished from its catalog);
`actloc scene sweethome`: Sweet Home 3D's example homes."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from actloc.common import add_common, count, emit, positive_int


def run_generate(args) -> int:
    from pipeline.errors import InputError
    from pipeline.scenes import homegen, scenegen

    if args.generator == "catalog":
        if args.tiled_walls:
            raise InputError("--tiled-walls", "is a setting of the procedural generator", "Leave it out with --generator catalog.")
        d = homegen.main(homegen.HomeConfig(seed=args.seed, rooms=args.rooms or homegen.HomeConfig.rooms), args.out)
        emit(args, d, f"wrote {d['path']}: {d['rooms']} rooms ({', '.join(d['kinds'])}), {d['pieces']} pieces")
        return 0
    if args.out.suffix.lower() not in (".glb", ".gltf"):
        raise InputError(args.out, "does not end in .glb", "Name the scene SCENE.glb (or pass --generator catalog for a .sh3d home).")
    info = scenegen.main(scenegen.SceneConfig(seed=args.seed, rooms=args.rooms or scenegen.SceneConfig.rooms, tiled_walls=args.tiled_walls), args.out)
    emit(args, asdict(info), f"wrote {info.path}: {info.rooms} rooms, {info.triangles} triangles")
    return 0


def run_sweethome(args) -> int:
    from pipeline.errors import InputError
    from pipeline.scenes import sweethome

    names = args.name or [n for n in sweethome.example_names() if n not in sweethome.RESERVED]
    if not names:
        raise InputError("Sweet Home 3D", "no jar with example homes found", "Run `make setup` (it unpacks Debian's sweethome3d) or set ACTLOC_SWEETHOME3D.")
    written = [str(sweethome.write_example(n, args.out / f"{n}.sh3d")) for n in names]
    emit(args, {"homes": written}, "\n".join(f"wrote {w}" for w in written))
    return 0


def register(sub) -> None:
    scene = sub.add_parser("scene", help="procedural indoor scenes").add_subparsers(dest="scene_cmd", required=True)
    g = scene.add_parser("generate", help="generate a procedural scene: GLB, or a Sweet Home 3D home furnished from its catalog")
    g.add_argument(
        "--generator", choices=("procedural", "catalog"), default="procedural",
        help="procedural: our textured GLB scenes (default); catalog: a .sh3d home of plain paint, catalog floors and furniture",
    )  # fmt: skip
    g.add_argument("--seed", type=count, default=0)
    g.add_argument("--rooms", type=positive_int, help="default 4 (procedural: >= 3 adds a corridor, a plain room, a repeated tile) or 5 (catalog)")
    g.add_argument("--tiled-walls", action="store_true", help="every wall the same repeated tile (folds incremental SfM)")
    g.add_argument("--out", type=Path, required=True)
    add_common(g, scene=False)
    g.set_defaults(fn=run_generate)
    h = scene.add_parser("sweethome", help="Sweet Home 3D's example homes as self-contained .sh3d files (the reserved ones refused)")
    h.add_argument("--name", action="append", help="one example home (repeat for more); default: every one not reserved")
    h.add_argument("--out", type=Path, required=True)
    add_common(h, scene=False)
    h.set_defaults(fn=run_sweethome)
