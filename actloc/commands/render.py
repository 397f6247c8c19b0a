"""`actloc render`: one view of a scene (and its metric depth)."""

from __future__ import annotations

from pathlib import Path

from actloc.common import add_common, emit, finite, hfov, pitch_deg, positive_int, scene_frame


def run(args) -> int:
    from pipeline.geometry import Intrinsics
    from pipeline.rendering.render import Renderer, check_image_path, write_image
    from pipeline.scenes.meshes import load_scene

    check_image_path(args.out)
    if args.depth is not None and args.depth.suffix != ".npy":
        from pipeline.errors import InputError

        raise InputError("--depth", f"is {args.depth}", "Name the depth file with .npy (np.save appends it otherwise).")
    K = Intrinsics.from_fov(args.width, args.height, args.hfov) if (args.width, args.height, args.hfov) != (320, 320, 60.0) else Intrinsics()
    scene = load_scene(args.scene, *scene_frame(args))
    with Renderer(scene, K) as r:
        rgb, depth = r.render_view(args.position, args.yaw, args.pitch, args.roll, depth=args.depth is not None)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_image(args.out, rgb)
    d = {"path": str(args.out), "width": K.width, "height": K.height}
    if args.depth is not None:
        import numpy as np

        np.save(args.depth, depth)
        d["depth"] = str(args.depth)
    emit(args, d, f"wrote {args.out}")
    return 0


def register(sub) -> None:
    r = sub.add_parser("render", help="render one view of a scene")
    r.add_argument("--scene", type=Path, required=True)
    r.add_argument("--position", type=finite, nargs=3, required=True, metavar=("X", "Y", "Z"))
    r.add_argument("--yaw", type=finite, default=0.0, help="degrees about +z, 0 looks along +x")
    r.add_argument("--pitch", type=pitch_deg, default=0.0, help="degrees in [-90, 90], positive looks up")
    r.add_argument("--roll", type=finite, default=0.0)
    r.add_argument("--width", type=positive_int, default=320)
    r.add_argument("--height", type=positive_int, default=320)
    r.add_argument("--hfov", type=hfov, default=60.0)
    r.add_argument("--depth", type=Path, default=None, help="also write metric depth as .npy")
    r.add_argument("--out", type=Path, required=True)
    add_common(r)
    r.set_defaults(fn=run)
