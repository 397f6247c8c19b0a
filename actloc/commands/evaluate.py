"""`actloc evaluate`: ActLoc vs LWL, FIF, max-visibility and random on a version's test split; writes a report."""

from __future__ import annotations

from pathlib import Path

from actloc.common import add_common, add_count_weight, bar, emit, percent_list, positive_int
from flows.presets import DEFAULT, PRESETS, get


def run(args) -> int:
    from model import registry
    from model.evaluation import evaluate
    from model.methods.methods import test_time_label
    from model.reports import report
    from pipeline.contract import HEADLINE
    from storage import versions

    if args.fit_root and not args.fit_version:
        from pipeline.errors import InputError

        raise InputError("--fit-root", f"is {args.fit_root} without --fit-version", "Pass --fit-version NAME too (the version the learned baselines train on).")
    p = get(args.preset)
    root, reg, out_dir = Path(args.root or p.root), Path(args.registry or p.registry), Path(args.out or p.reports)
    ckpts, version = registry.resolve(reg, args.model), versions.resolve(root, args.version)
    fit_version = versions.resolve(Path(args.fit_root or root), args.fit_version) if args.fit_version else None
    cfg = evaluate.EvalConfig(
        split=args.split, levels=args.levels or p.eval_levels, lwl_epochs=args.lwl_epochs or p.lwl_epochs, device=args.device,
        fit_root=args.fit_root, fit_version=fit_version, tta=tuple(args.tta), count_weight=args.count_weight,
        baselines=args.baselines and str(args.baselines), save_baselines=args.save_baselines and str(args.save_baselines),
    )  # fmt: skip
    res, out = report.evaluate_and_write(root, version, ckpts, cfg, out_dir, lambda it: bar("evaluate", "scene-level")(it), lambda it: bar("plan", "path")(it))
    if args.log:
        from model import provenance

        what = "selection" + test_time_label(tuple(args.tta), args.count_weight)  # a setting of its own
        what += f" ({', '.join([*res['methods'], 'upper_bound'])})"  # one logged scoring per method and track (docs/protocol.md)
        provenance.log_scoring(args.log, what, args.split, res["provenance"], out, args.recipe)
    human = [f"report {out / 'report.md'}"]
    for m, v in res["methods"].items():
        lo, hi = res["ci"].get(m, {}).get(HEADLINE, (float("nan"), float("nan")))
        d = res["paired"].get(m, {}).get(HEADLINE)
        vs = f", ActLoc {report.signed_points(d)}" if d else ""
        human.append(f"  {m:<16} {100 * v.get(HEADLINE, float('nan')):5.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] at {HEADLINE}{vs}, "
                     f"{res['ms_per_waypoint'].get(m, 0):.1f} ms/waypoint")  # fmt: skip
    human += [f"  {'upper bound':<16} {100 * res['upper_bound'][HEADLINE]:5.1f} %"] + [f"  REGRESSION {r}" for r in res["regressions"]]
    if "planning" in res:  # the planning table beside the selection report
        human.append(f"  planning: {out / 'plan_report.md'} ({res['planning']['paths']} paths)")
    keys = ("version", "methods", "upper_bound", "ms_per_waypoint", "latency_vs_grid", "regressions", "report", "ci", "paired", "paired_baselines")
    emit(
        args,
        {k: res[k] for k in keys}
        | ({"planning": res["planning"]} if "planning" in res else {})
        | {"by_sparsity": {lv: v["methods"] for lv, v in res["levels"].items()}},
        "\n".join(human),
    )
    return 0


def register(sub) -> None:
    d = DEFAULT
    ev = sub.add_parser("evaluate", help="ActLoc vs LWL, FIF, max-visibility and random on a version's test split; writes a report")
    ev.add_argument("--preset", default=d.name, help=f"named defaults: {', '.join(PRESETS)} (default {d.name})")
    ev.add_argument("--model", default="latest",
                    help="checkpoint (best.pt), several comma-separated (ablations), latest (newest in --registry) or none (the baselines alone)")  # fmt: skip
    ev.add_argument("--version", default="latest", help="dataset version, or latest")
    ev.add_argument("--root", type=Path, help=f"dataset root (default {d.root})")
    ev.add_argument("--registry", type=Path, help=f"model registry (default {d.registry})")
    ev.add_argument("--out", type=Path, help=f"reports folder: the report goes to OUT/<version>/<UTC time>/ (default {d.reports})")
    ev.add_argument("--split", default="test", choices=["train", "val", "test"])
    ev.add_argument("--levels", type=percent_list, help=f"sparsity levels for the robustness table (default {','.join(map(str, d.eval_levels))})")
    ev.add_argument("--tta", nargs=2, type=positive_int, default=(1, 1), metavar=("DRAWS", "TURNS"),
                    help="ActLoc's test-time averaging: landmark subsample draws x yaw turns of the map, rolled back (default 1 1: none)")  # fmt: skip
    add_count_weight(ev, answers=False)
    ev.add_argument("--device", default="cpu", help="where ActLoc runs: cpu, cuda (cuda:N) or auto")
    ev.add_argument("--log", type=Path, help="append this scoring to a log file (TSV: when, split, data, commit, recipe, checkpoint)")
    ev.add_argument("--recipe", type=Path, help="the recipe file the model was trained from, named in the --log line")
    ev.add_argument("--fit-root", help="dataset root of --fit-version (default --root)")
    ev.add_argument("--fit-version", help="train the learned baselines on this version's train/val splits (default: the evaluated one's)")
    ev.add_argument("--baselines", type=Path,
                    help="read the learned baselines fitted in this file (--save-baselines wrote it) instead of fitting them; a checkpoint's "
                         "baselines.pt is read by itself where the version has no train split and the checkpoint's training version is not here")  # fmt: skip
    ev.add_argument("--save-baselines", type=Path, help="write the learned baselines this evaluation fits to this file (e.g. beside a model as baselines.pt)")
    ev.add_argument("--lwl-epochs", type=positive_int, help=f"LWL training epochs at most, early-stopped on val (default {d.lwl_epochs})")
    add_common(ev, scene=False)
    ev.set_defaults(fn=run)
