"""`actloc plan`: plan the view directions along one path for a user; `actloc plan evaluate`: every planner on a
version's test paths (success at 5 m/10 deg and the released 0.25 m/2 deg/30 deg rule, with intervals)."""

from __future__ import annotations

from pathlib import Path

from actloc.common import add_common, add_count_weight, bar, emit, finite, nonnegative, percent_list, positive, positive_int, scene_frame
from flows.presets import DEFAULT, PRESETS, get


def run(args) -> int:
    if args.plan_command == "evaluate":
        return run_evaluate(args)
    if args.plan_command == "heatmap":
        from model.planning import global_heatmap

        up, unit_scale = scene_frame(args, args.map)
        s = global_heatmap.main(args.scene, args.map, args.model, args.out, height_m=args.height, spacing_m=args.spacing, up=up, unit_scale=unit_scale)
        emit(args, s, f"global heatmap of {s['places']} places in {s['out']}/global_heatmap.png")
        return 0
    from model.planning.planning import PlanConfig

    if args.waypoints is not None:  # follow the given waypoints (a map folder or a COLMAP model, no mesh)
        from model.planning import plan_one

        up = args.up or "auto"
        s = plan_one.follow(args.map, args.model, args.waypoints, args.out or Path("plan"), colmap=args.colmap, up=up, scale=args.scale,
                            plan=PlanConfig(count_weight=args.count_weight))  # fmt: skip
        emit(args, s, f"{s['waypoints']} viewpoints in {s['out']}/viewpoints.parquet (picture path.png), poses in {s['estimate']}")
        return 0
    if args.model is None:
        from model.registry import pretrained

        args.model = pretrained()
    flags = {"scene": "--scene", "map": "--map", "start": "--from", "goal": "--to", "out": "--out"}
    if missing := [flag for dest, flag in flags.items() if getattr(args, dest) is None]:
        from pipeline.errors import InputError

        raise InputError("actloc plan", f"needs {', '.join(missing)}", "Give them all (or run `actloc plan evaluate ...`).")
    from model.planning import plan_one

    up, unit_scale = scene_frame(args, args.map)
    plan = PlanConfig(count_weight=args.count_weight)
    s = plan_one.main(args.scene, args.map, args.model, tuple(args.start), tuple(args.goal), args.out, plan=plan, up=up, unit_scale=unit_scale)
    emit(args, s, f"{s['waypoints']} viewpoints over {s['length_m']} m in {s['out']}/viewpoints.parquet (picture path.png), mean P {s['mean_p_success']:.2f}")
    return 0


def run_evaluate(args) -> int:
    from model.evaluation import plan_evaluate
    from model.reports import plan_report
    from storage import versions

    p = get(args.preset)
    root = Path(args.root or p.root)
    version = versions.resolve(root, args.version)
    model = None if args.model in (None, "none") else Path(args.model)
    if model is not None and args.model == "latest":
        from model import registry

        model = registry.latest(Path(args.registry or p.registry))
    cfg = plan_evaluate.config(
        split=args.split,
        levels=args.levels or p.eval_levels,
        lwl_epochs=args.lwl_epochs or p.lwl_epochs,
        lwl_root=args.lwl_root,
        lwl_version=args.lwl_version,
        lwl_budget_views=args.lwl_budget_views,
        device=args.device,
        count_weight=args.count_weight,
    )
    v = versions.open_version(Path(root), version)
    res = plan_evaluate.evaluate(v, None, model, cfg, progress=lambda it: bar("plan", "path")(it))
    out = plan_report.write(res, v, Path(args.out or Path(p.reports) / version / "planning"))
    if args.log:
        from model import provenance

        provenance.log_scoring(args.log, "planning", args.split, res["provenance"], out, args.recipe)
    keys = ("methods", "paths", "frames", "ci", "paired", "levels", "version", "config")
    human = [f"planning report {out / 'plan_report.md'} ({res['paths']} paths, {res['frames']} frames)"]
    for m, v in res["methods"].items():
        s = v["success"]
        human.append(f"  {m:<20} {100 * s['5m/10deg']:5.1f} % at 5m/10deg, {100 * s['0.25m/2deg/30deg']:5.1f} % at 0.25m/2deg/30deg, "
                     f"{v['turns_over_limit']} frames > {res['config']['max_turn_deg']:.0f} deg, {v['ms_per_waypoint']:.1f} ms/waypoint")  # fmt: skip
    emit(args, {k: res[k] for k in keys} | {"report": str(out)}, "\n".join(human))
    return 0


def register(sub) -> None:
    d = DEFAULT
    pl = sub.add_parser("plan", help="plan view directions along a path (or: plan evaluate, every planner on a version's test paths)")
    pl.add_argument("--scene", type=Path, help="the scene mesh (glb/gltf/obj/ply)")
    pl.add_argument("--map", type=Path, help="its map folder (actloc map build)")
    pl.add_argument("--model", type=Path, help="checkpoint (best.pt); default: the pretrained model (models/pretrained)")
    pl.add_argument("--from", dest="start", type=finite, nargs=3, metavar=("X", "Y", "Z"), help="start point (its z is the flying height)")
    pl.add_argument("--to", dest="goal", type=finite, nargs=3, metavar=("X", "Y", "Z"), help="goal point")
    pl.add_argument("--out", type=Path, help="output folder: viewpoints.parquet, path.png, summary.json")
    pl.add_argument("--waypoints", type=Path, help="instead of --scene/--from/--to: follow these waypoints in order (x y z or id x y z rows)")
    pl.add_argument("--colmap", type=Path, help="with --waypoints, instead of --map: a COLMAP model folder (imported into OUT/map)")
    pl.add_argument("--scale", type=positive, default=1.0, help="with --colmap: model units to metres (default 1)")
    add_count_weight(pl)
    add_common(pl)
    pl.set_defaults(fn=run, plan_command=None)
    ps = pl.add_subparsers(dest="plan_command")
    ev = ps.add_parser("evaluate", help="every planner on a version's test paths, scored from the stored path labels")
    ev.add_argument("--preset", default=d.name, help=f"named defaults: {', '.join(PRESETS)} (default {d.name})")
    ev.add_argument("--root", help=f"dataset root (default {d.root})")
    ev.add_argument("--version", default="latest")
    ev.add_argument("--model", default="latest", help="checkpoint, latest (newest in the registry) or none (baselines only)")
    ev.add_argument("--registry", help=f"model registry (default {d.registry})")
    ev.add_argument("--split", default="test", choices=["train", "val", "test"])
    ev.add_argument("--levels", type=percent_list, help=f"sparsity levels (default the preset's, {','.join(map(str, d.eval_levels))})")
    ev.add_argument("--lwl-root", help="dataset root of LWL's training version (default --root)")
    ev.add_argument("--lwl-budget-views", type=positive_int, help="LWL-local's views per waypoint (default: as many as it scores in ActLoc's time, measured)")
    ev.add_argument("--lwl-version", help="version whose train split LWL trains on (default the evaluated version)")
    ev.add_argument("--lwl-epochs", type=positive_int, help=f"LWL training epochs at most (default {d.lwl_epochs})")
    ev.add_argument("--out", help="report folder (default <reports>/<version>/planning)")
    ev.add_argument("--device", default="cpu", help="where ActLoc runs: cpu, cuda (cuda:N) or auto")
    add_count_weight(ev)
    ev.add_argument("--log", type=Path, help="append this scoring to a log file (TSV: when, split, data, commit, recipe, checkpoint)")
    ev.add_argument("--recipe", type=Path, help="the recipe file the model was trained from, named in the --log line")
    add_common(ev, scene=False)
    ev.set_defaults(fn=run_evaluate)
    hm = ps.add_parser("heatmap", help="the paper's global score heatmap: dense places at 0.5 m, mean of the 5 best cells")
    hm.add_argument("--scene", type=Path, required=True)
    hm.add_argument("--map", type=Path, required=True)
    hm.add_argument("--model", type=Path, required=True)
    hm.add_argument("--out", type=Path, required=True)
    hm.add_argument("--height", type=nonnegative, default=0.5, help="metres above the floor (default 0.5, the paper's)")
    hm.add_argument("--spacing", type=positive, default=0.25, help="metres between places")
    add_common(hm)
    hm.set_defaults(fn=run)
