"""`actloc build`: build a dataset version with the Prefect flow `build-dataset`, locally (defaults: the preset's)."""

from __future__ import annotations

import json
import sys

from actloc.common import add_common, count, emit, fraction, int_list, name_list, percent_list, positive, positive_int
from flows.presets import DEFAULT, PRESETS


def parse_overrides(pairs: list[str]) -> dict:
    """--set map.capture.points=20 --set labels.localize.ratio=0.8 -> nested dict (values parsed as JSON when they are)."""
    out: dict = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            from pipeline.errors import InputError

            raise InputError("--set", f"expects KEY=VALUE, got {pair!r}", "Write e.g. --set map.capture.points=20.")
        try:
            v = json.loads(value)
        except json.JSONDecodeError:
            v = value
        d = out
        *parents, leaf = key.split(".")
        for k in parents:
            d = d.setdefault(k, {})
        d[leaf] = v
    return out


PARAMS = ("preset", "root", "version", "scenes", "first_seed", "seeds", "rooms", "meshes", "up", "unit_scale", "waypoints", "mapping_points")
PARAMS += ("sparsity", "grid", "paths", "workers", "scheduler", "fail_if", "keep_work", "split", "split_seed", "val_seeds", "test_seeds")
PARAMS += ("val_scenes", "test_scenes")


def run(args) -> int:
    from actloc import lifeline
    from flows.config import check_build

    params = {k: getattr(args, k) for k in PARAMS if getattr(args, k) is not None}
    if args.set:
        params["overrides"] = parse_overrides(args.set)
    check_build(params)  # every parameter, before Prefect (or the supervised child) starts
    rc = lifeline.supervise(args.argv)  # the build runs in a child that cannot outlive this command
    if rc is not None:
        return rc
    lifeline.interrupt_on_term()
    from flows.environment import local_prefect_env

    local_prefect_env()
    from flows.build import BuildFailed, build_dataset
    from flows.report import build_markdown

    try:
        report = build_dataset(**params)
        code = 0
    except BuildFailed as e:
        report, code = e.report, 3
        print(f"error: {e}", file=sys.stderr)
    except KeyboardInterrupt:
        print("interrupted: run the same command again to resume (finished scenes, maps and label chunks are kept)", file=sys.stderr)
        return 130
    emit(args, report, build_markdown(report))
    return code


def register(sub) -> None:
    d = DEFAULT
    bd = sub.add_parser("build", help="build a dataset version with the Prefect flow (local; defaults: the preset's)")
    bd.add_argument("--preset", help=f"named defaults for everything below: {', '.join(PRESETS)} (default {d.name})")
    bd.add_argument("--root", help=f"dataset root (default {d.root})")
    bd.add_argument("--version", help="version name to publish (default: build-<hash of its shards>)")
    bd.add_argument("--scenes", type=positive_int, help=f"procedural scenes (default {d.scenes})")
    bd.add_argument("--first-seed", type=count, help=f"seed of the first procedural scene (default {d.first_seed})")
    bd.add_argument("--seeds", type=int_list, help="explicit procedural seeds, e.g. 1004,1006 (instead of --scenes/--first-seed)")
    bd.add_argument(
        "--rooms", type=positive_int, help=f"rooms per procedural scene (default {d.rooms}; >= 3: with a corridor, a plain room and a repeated tile)"
    )
    bd.add_argument("--meshes", help="your meshes instead: a folder or a glob such as 'hm3d/**/*.glb'")
    bd.add_argument("--up", help="up axis of the meshes (auto, y, z, ...)")
    bd.add_argument("--unit-scale", type=positive, help="multiply mesh coordinates into metres")
    bd.add_argument("--waypoints", type=positive_int, help=f"waypoints per scene (default {d.waypoints})")
    bd.add_argument(
        "--mapping-points",
        type=int,
        help=f"mapping points per scene, 10 images each: at least this many, one per 5 m2 of floor in larger homes (default {d.mapping_points})",
    )
    bd.add_argument("--sparsity", type=percent_list, help=f"sparsity levels, e.g. 0,30,60 (default {','.join(map(str, d.sparsity))})")
    bd.add_argument("--grid", type=positive_int, nargs=2, metavar=("ROWS", "COLS"), help=f"LocMap grid (default {d.grid[0]} {d.grid[1]})")
    bd.add_argument("--paths", type=count, help=f"OMPL paths per scene, every waypoint labelled, for planning evaluation (default {d.paths})")
    bd.add_argument("--set", action="append", metavar="KEY=VALUE", help="pipeline override, e.g. map.sfm.max_features=2048 (repeatable)")
    bd.add_argument("--workers", type=positive_int, help=f"local Dask workers, one core each (default {d.workers})")
    bd.add_argument("--scheduler", help="address of an existing Dask scheduler, e.g. tcp://10.0.0.5:8786")
    bd.add_argument("--fail-if", choices=["all-failed", "any-failed", "never"], help="when the build as a whole fails (default all-failed)")
    bd.add_argument("--keep-work", action="store_const", const=True, help="keep per-scene map/label folders after their shard is written")
    bd.add_argument(
        "--split", type=fraction, nargs=3, metavar=("TRAIN", "VAL", "TEST"), help=f"scene fractions per split (default {' '.join(map(str, d.split))})"
    )
    bd.add_argument("--split-seed", type=count, help=f"seed of the train/val/test scene split (default {d.split_seed})")
    bd.add_argument("--val-seeds", type=int_list, help="procedural seeds held out as val, e.g. 1007 (every other scene trains; instead of --split)")
    bd.add_argument("--test-seeds", type=int_list, help="procedural seeds held out as test, e.g. 1004,1006")
    bd.add_argument("--val-scenes", type=name_list, help="scenes held out as val by name (a mesh's file stem), e.g. 4BedroomHouse")
    bd.add_argument("--test-scenes", type=name_list, help="scenes held out as test by name, e.g. homeA,homeB")
    add_common(bd, scene=False)
    bd.set_defaults(fn=run, up=None, unit_scale=None)
