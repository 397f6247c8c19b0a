"""`actloc label`: localize every LocMap viewpoint at sampled waypoints against a map."""

from __future__ import annotations

from pathlib import Path

from actloc.common import add_common, bar, count, emit, finite, percent_list, positive_int, scene_frame
from flows.presets import DEFAULT


def run(args) -> int:
    from pipeline.contract import HEADLINE
    from pipeline.geometry import Grid
    from pipeline.labelling import labels

    up, unit_scale = scene_frame(args, args.map)
    cfg = labels.LabelConfig(
        waypoints=args.waypoints,
        seed=args.seed,
        grid=Grid(*args.grid),
        rolls=tuple(args.rolls),
        sparsity=args.sparsity,
        workers=args.workers,
        up=up,
        unit_scale=unit_scale,
    )
    s = labels.main(args.scene, args.map, args.out, cfg, progress=bar("label", "chunk"))
    emit(
        args,
        s,
        f"labels {args.out}: {s['waypoints']} waypoints, {s['viewpoints']} viewpoints, success {s['success_rate'][HEADLINE]:.1%} at {HEADLINE}, "
        f"upper bound {s['upper_bound'][HEADLINE]:.1%}, mixed {s['mixed_waypoints_fraction']:.1%}, {s['seconds_per_waypoint']} s/waypoint",
    )
    return 0


def register(sub) -> None:
    lb = sub.add_parser("label", help="localize every LocMap viewpoint at sampled waypoints against a map")
    lb.add_argument("--scene", type=Path, required=True)
    lb.add_argument("--map", type=Path, required=True)
    lb.add_argument("--out", type=Path, required=True)
    lb.add_argument("--waypoints", type=positive_int, default=DEFAULT.waypoints, help=f"(default {DEFAULT.waypoints})")
    lb.add_argument("--seed", type=count, default=0)
    lb.add_argument("--sparsity", type=percent_list, default=(0,), help="sparsity levels in percent, e.g. 0,30,60 (0, the map itself, is always in)")
    lb.add_argument("--grid", type=positive_int, nargs=2, default=DEFAULT.grid, metavar=("ROWS", "COLS"), help="LocMap grid: 6 18, 12 36 or 24 72")
    lb.add_argument("--rolls", type=finite, nargs="+", default=[0.0], help="roll variants in degrees, e.g. 0 90 -90 180")
    lb.add_argument("--workers", type=positive_int, default=DEFAULT.workers, help="processes (each with its own EGL context)")
    add_common(lb)
    lb.set_defaults(fn=run)
