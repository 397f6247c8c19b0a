"""Planning reports: plan_results.json, plan_report.md (the paper's planning table, with intervals and paired
differences) and top-down pictures: a scene's map landmarks, each path, the chosen view direction per step coloured
by success at the released rule, ActLoc's planner beside forward-facing."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model import provenance
from model.evaluation.plan_evaluate import COARSE_KEY, RULE, RULE_KEY
from pipeline import atomic
from pipeline.contract import success
from pipeline.geometry import Grid
from storage.reader import ShardArrays
from storage.versions import Version

from .formatting import pct, signed_points


def markdown(res: dict) -> str:
    lines = [
        f"# Planning evaluation: {res['version']} / {res['split']}",
        "",
        f"{res['paths']} paths, {res['frames']} frames (path waypoints x sparsity levels {res['levels']}); success per frame, 95 % intervals "
        "from a bootstrap over test scenes then frames. Rules: the paper's 5 m / 10 deg; the released benchmark's 0.25 m / 2 deg and "
        f"<= {res['config']['max_turn_deg']:.0f} deg from the previous frame. Errors are means over frames within 5 m / 10 deg.",
        "",
        f"| planner | {COARSE_KEY} | {RULE_KEY} | t err (m) | r err (deg) | frames > {res['config']['max_turn_deg']:.0f} deg | ms / waypoint |",
        "|---|---|---|---|---|---|---|",
    ]
    for m, v in res["methods"].items():
        ci = res["ci"][m]
        cells = [f"{pct(v['success'][k])} [{pct(ci[k][0])}, {pct(ci[k][1])}]" for k in (COARSE_KEY, RULE_KEY)]
        lines.append(f"| {m} | {' | '.join(cells)} | {v['t_err_m']:.3f} | {v['r_err_deg']:.2f} | {v['turns_over_limit']} | {v['ms_per_waypoint']:.1f} |")
    if res.get("paired"):
        lines += ["", f"Paired on the same frames: {res['reference']} minus each planner (points, 95 % interval; > 0: {res['reference']} is better).", ""]
        lines += [f"| planner | {COARSE_KEY} | {RULE_KEY} |", "|---|---|---|"]
        lines += [f"| {m} | {signed_points(d[COARSE_KEY])} | {signed_points(d[RULE_KEY])} |" for m, d in res["paired"].items()]
    mh = res.get("mahalanobis", {})
    if mh.get("lambda") is not None:
        where = f"tuned on {mh['tuned_on']}" if mh.get("tuned_on") else "not tuned (no val paths): the default"
        lines += ["", f"Mahalanobis planner: lambda {mh['lambda']} ({where}), covariance diag(sigma_pitch, sigma_yaw)^2 = {mh['covariance_deg']} deg."]
    if res.get("lwl_budget_views"):
        budget = f"LWL-local: at most {res['lwl_budget_views']:.0f} views per waypoint"
        why = "as given" if res.get("lwl_budget_given") else "as many as it scores in ActLoc's planning time, measured on this machine"
        lines += ["", f"{budget} ({why}; the views within 30 deg of the previous one, nearest first)."]
    lines += ["", "## Per scene", "", f"| scene | {' | '.join(res['methods'])} |", "|---|" + "---|" * len(res["methods"])]
    for sc, row in res["per_scene"].items():
        lines.append(f"| {sc} | " + " | ".join(f"{pct(row[m][RULE_KEY])} / {pct(row[m][COARSE_KEY])}" for m in res["methods"]) + " |")
    lines += ["", f"(per scene: {RULE_KEY} / {COARSE_KEY})", ""]
    lines += provenance.markdown(res.get("provenance", {}))
    return "\n".join(lines) + "\n"


def topdown(res: dict, v: Version, out: Path, methods=("actloc_dp", "forward_facing"), max_scenes: int = 2) -> list[str]:
    """One picture per scene (its first evaluated level): landmarks from above, each path, an arrow per step in the
    chosen yaw, green where the frame succeeds at the released rule, red where not; one panel per planner."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shards = {ShardArrays(d).scene_id: d for d in v.shards(res["split"])}
    methods = [m for m in methods if m in res["methods"]]
    made = []
    for sc in list(res["per_scene"])[:max_scenes]:
        rows = [p for p in res["per_path"] if p["scene"] == sc and p["level"] == res["levels"][0]]
        if not rows or sc not in shards:
            continue
        a = ShardArrays(shards[sc])
        grid = Grid(a.grid.rows, a.grid.cols)
        t_all, r_all = a.path_errors(res["levels"][0])
        fig, axes = plt.subplots(1, len(methods), figsize=(6 * len(methods), 5), squeeze=False)
        for ax, m in zip(axes[0], methods, strict=True):
            keep = a.xyz[(a.xyz[:, 2] > a.paths["xyz"][:, 2].min() - 1.0) & (a.xyz[:, 2] < a.paths["xyz"][:, 2].max() + 1.0)]
            ax.scatter(keep[:, 0], keep[:, 1], s=0.2, c="0.7", rasterized=True)
            hits = []
            for row in rows:
                sel = np.flatnonzero(a.paths["path"] == row["path"])
                sel = sel[np.argsort(a.paths["step"][sel])]
                xy = a.paths["xyz"][sel, :2]
                cells = np.asarray(row["methods"][m]["cells"])
                r_, c_ = np.divmod(cells, grid.cols)
                yaw = np.radians(grid.yaws()[c_])
                t = t_all[sel].reshape(len(sel), -1)[np.arange(len(sel)), cells]
                r = r_all[sel].reshape(len(sel), -1)[np.arange(len(sel)), cells]
                ok = success(t, r, *RULE)
                hits.append(ok)
                ax.plot(xy[:, 0], xy[:, 1], "-", c="0.3", lw=0.8)
                ax.quiver(xy[:, 0], xy[:, 1], np.cos(yaw), np.sin(yaw), color=np.where(ok, "tab:green", "tab:red"), scale=25, width=0.004)
            share = float(np.concatenate(hits).mean())
            # the home and its paths, not the few stray landmarks triangulated metres outside it
            lo = np.minimum(np.percentile(keep[:, :2], 0.5, axis=0), a.paths["xyz"][:, :2].min(0)) - 0.5
            hi = np.maximum(np.percentile(keep[:, :2], 99.5, axis=0), a.paths["xyz"][:, :2].max(0)) + 0.5
            ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]))
            ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)", title=f"{m}: {100 * share:.0f} % of frames within 0.25 m / 2 deg")
        fig.suptitle(f"scene {sc}, sparsity {res['levels'][0]} %: view direction per 20 cm step (green: localized)")
        fig.tight_layout()
        name = f"topdown_{sc}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        made.append(name)
    return made


SUMMARY_KEYS = ("methods", "ci", "paired", "paths", "frames")  # what the selection report's results carry of planning


def beside_selection(v: Version, checkpoint: Path | None, out: Path, split: str = "test", levels=(0,), lwl_epochs: int = 300, progress=None):
    """The planning evaluation written into a selection report's folder when the split's scenes have paths; its
    results, or None without paths (the CLI's `evaluate` and the evaluate flow both call this)."""
    from model.evaluation import plan_evaluate

    if not plan_evaluate.has_paths(v, split):
        return None
    cfg = plan_evaluate.config(split=split, levels=tuple(levels), lwl_epochs=lwl_epochs)
    res = plan_evaluate.evaluate(v, None, checkpoint and Path(checkpoint), cfg, progress=progress)
    write(res, v, Path(out))
    return res


def write(res: dict, v: Version, out: Path) -> Path:
    """plan_report.md, plan_results.json and the pictures of ``res``, an evaluation of ``v``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pictures = topdown(res, v, out)
    md = markdown(res) + "".join(f"\n![{p}]({p})\n" for p in pictures)
    atomic.write_json(out / "plan_results.json", res, indent=1, default=float)
    atomic.write_text(out / "plan_report.md", md)
    return out
