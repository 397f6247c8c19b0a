"""`actloc map build` (capture + SfM map aligned to the ground truth) and `actloc map sparsify`."""

from __future__ import annotations

import time
from dataclasses import asdict, replace
from pathlib import Path

from actloc.common import add_common, bar, count, emit, nonnegative, positive, positive_int, scene_frame, sparsity_level
from flows.presets import DEFAULT


def run_build(args) -> int:
    import pycolmap

    from pipeline.maps import mapping
    from pipeline.maps.capture import CaptureConfig
    from pipeline.maps.sfm import SfMConfig
    from pipeline.scenes.freespace import MAPPING

    pycolmap.logging.minloglevel = 1 if args.verbose else 2
    fs = MAPPING if args.clearance is None else replace(MAPPING, clearance=args.clearance)
    density = {} if args.area_per_point is None else {"area_per_point_m2": args.area_per_point}
    up, unit_scale = scene_frame(args)
    cfg = mapping.MapConfig(
        up=up,
        unit_scale=unit_scale,
        capture=CaptureConfig(points=args.points, seed=args.seed, free_space=fs, **density),
        sfm=SfMConfig(pairing=args.pairing, seed=args.seed, **({"mapper": args.mapper} if args.mapper else {})),
    )
    t0 = time.perf_counter()
    s = mapping.main(args.scene, args.out, cfg, progress=bar("render", "img"))
    d = asdict(s) | {"seconds": round(time.perf_counter() - t0, 2), "map": str(args.out)}
    emit(
        args,
        d,
        f"map {args.out} ({s.mapper}: {s.mapper_reason}): {s.registered}/{s.images} images, {s.landmarks} landmarks, "
        f"track {s.mean_track_length:.1f}, align median {s.align_median_m * 100:.1f} cm, {d['seconds']} s",
    )
    return 0


def run_sparsify(args) -> int:
    from pipeline.labelling import sparsify

    if args.level is not None:
        s = sparsify.main(args.map, args.level, args.out, seed=args.seed)
        emit(args, {**s, "map": str(args.out)}, f"map {args.out}: {s['registered']}/{s['source_registered']} cameras kept, {s['landmarks']} landmarks")
        return 0
    levels = {}
    for lvl in sparsify.DEFAULT_LEVELS[1:]:  # level 0 is the map itself
        s = sparsify.main(args.map, lvl, args.out / f"sparsity-{lvl:02d}", seed=args.seed)
        levels[str(lvl)] = {k: s[k] for k in ("registered", "landmarks")} | {"map": str(args.out / f"sparsity-{lvl:02d}")}
    lines = [f"sparsity {k} %: {v['registered']} cameras, {v['landmarks']} landmarks -> {v['map']}" for k, v in levels.items()]
    emit(args, {"levels": levels}, "\n".join(lines))
    return 0


def run_import(args) -> int:
    from pipeline.maps.colmap_import import import_colmap

    s = import_colmap(args.colmap, args.out, args.database, args.up, args.scale)
    desc = "with descriptors" if s["descriptors"] else "no descriptors (give --database to localize against it)"
    emit(args, s | {"out": str(args.out)}, f"map {args.out}: {s['registered']} cameras, {s['landmarks']} landmarks, {desc}, up {s['up']}, {s['seconds']} s")
    return 0


def register(sub) -> None:
    m = sub.add_parser("map", help="SfM maps").add_subparsers(dest="map_cmd", required=True)
    b = m.add_parser("build", help="capture mapping images and build an SfM map aligned to the ground truth")
    b.add_argument("--scene", type=Path, required=True)
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--seed", type=count, default=0)
    b.add_argument(
        "--points",
        type=positive_int,
        default=DEFAULT.mapping_points,
        help=f"mapping points, 10 images each: at least this many (default {DEFAULT.mapping_points})",
    )
    b.add_argument(
        "--area-per-point",
        type=nonnegative,
        default=None,
        help="one mapping point per this many m2 of floor (all storeys) where that gives more than --points (default 5; 0: exactly --points)",
    )
    b.add_argument("--pairing", default="covisibility", choices=["covisibility", "spatial", "sequential", "exhaustive"])
    b.add_argument(
        "--mapper",
        default=None,
        choices=["triangulate", "incremental", "auto"],
        help="triangulate (from the capture's poses; the default), incremental (SfM), or auto (incremental, then triangulate if it fails its gate)",
    )
    b.add_argument("--clearance", type=nonnegative, default=None, help="metres from geometry for mapping points (default 0.5)")
    add_common(b)
    b.set_defaults(fn=run_build)

    im = m.add_parser("import", help="a COLMAP sparse model (bin or txt; any camera model) as a map folder: no mesh, no ground truth")
    im.add_argument("--colmap", type=Path, required=True, help="the model folder (cameras, images, points3D; or its sparse/0)")
    im.add_argument("--out", type=Path, required=True)
    im.add_argument("--database", type=Path, help="the SfM database.db that made the model: landmark descriptors from it")
    im.add_argument("--up", default="auto", help="the model's up axis (x, y, z, -y, ...); auto: opposite the cameras' mean image-down direction")
    im.add_argument("--scale", type=positive, default=1.0, help="model units to metres (default 1: metric)")
    add_common(im, scene=False)
    im.set_defaults(fn=run_import)

    sp = m.add_parser("sparsify", help="remove a share of the mapping cameras and the landmarks they alone supported")
    sp.add_argument("--map", type=Path, required=True)
    sp.add_argument("--level", type=sparsity_level, default=None, help="percent of mapping cameras to remove; omitted: 10..90 into OUT/sparsity-XX")
    sp.add_argument("--out", type=Path, required=True)
    sp.add_argument("--seed", type=count, default=0)
    add_common(sp, scene=False)
    sp.set_defaults(fn=run_sparsify)
