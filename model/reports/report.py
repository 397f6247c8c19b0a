"""Evaluation reports: a folder with report.md, results.json and PNG charts; regressions against the previous
report of the same dataset version. The paper's numbers are shown beside ours, labelled, never mixed in."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from model import provenance
from pipeline import atomic
from pipeline.contract import HEADLINE, MAX_REPROJ_ERROR_PX, PAPER_THRESHOLDS, threshold_key

from .formatting import pct, signed_points

# The paper's HM3D test results (SuperPoint features, RTX 4090): reference only.


def _paper_row(*values: float) -> dict[str, float]:
    return {threshold_key(*t): v for t, v in zip(PAPER_THRESHOLDS, values, strict=True)}


PAPER = {
    "success": {
        "actloc": _paper_row(0.9211, 0.9248, 0.9286, 0.9323),
        "lwl": _paper_row(0.9004, 0.9098, 0.9117, 0.9192),
        "fif": _paper_row(0.6071, 0.6241, 0.6353, 0.6466),
        "upper_bound": _paper_row(0.9774, 0.9774, 0.9793, 0.9850),
    },
    "ms_per_waypoint": {"actloc": {"6x18": 108, "12x36": 108, "24x72": 108}, "lwl": {"6x18": 8300, "12x36": 27500, "24x72": 104000}},
}


def regressions(previous: dict, current: dict, tolerance: float) -> list[str]:
    """Methods whose success at a threshold dropped by more than ``tolerance`` (absolute) since the previous report."""
    out = []
    for m, cur in current["methods"].items():
        prev = previous.get("methods", {}).get(m)
        if not prev or m == "random":
            continue
        for k, v in cur.items():
            if k in prev and v < prev[k] - tolerance:
                out.append(f"{m} at {k}: {100 * prev[k]:.1f} % -> {100 * v:.1f} %")
    return out


def settings(res: dict) -> dict:
    """What makes two scorings comparable: the split, its levels, the landmark filter and ActLoc's test-time settings."""
    tt = {m: {k: v for k, v in i.items() if k.startswith("test_")} for m, i in res.get("inputs", {}).items()}
    return {"split": res.get("split"), "levels": sorted(res.get("levels", {}), key=int), "max_reproj_error_px": res.get("max_reproj_error_px"), "test_time": tt}


def previous_report(reports: Path, version: str, before: str | None = None, like: dict | None = None) -> dict | None:
    """The newest earlier results.json for the same version under the reports folder; with ``like`` (a results dict),
    the newest whose ``settings`` are its: a regression is a drop between comparable scorings only."""
    found = []
    for f in Path(reports).glob(f"{version}/*/results.json"):
        if before and f.parent.name >= before:
            continue
        found.append(f)
    for f in sorted(found, key=lambda f: f.parent.name, reverse=True):
        doc = json.loads(f.read_text())
        if like is None or settings(doc) == settings(like):
            return doc
    return None


def _charts(res: dict, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    ths = res["thresholds"]
    methods = list(res["methods"])
    fig, ax = plt.subplots(figsize=(9.5, 3.4))
    w = 0.8 / (len(methods) + 1)
    for k, m in enumerate(methods + ["upper_bound"]):
        vals = np.array([(res["upper_bound"] if m == "upper_bound" else res["methods"][m]).get(t, np.nan) for t in ths])
        ci = np.array([res.get("ci", {}).get(m, {}).get(t, (np.nan, np.nan)) for t in ths]).reshape(len(ths), 2)
        ax.bar(np.arange(len(ths)) + k * w, vals, w, label=m, yerr=np.abs(ci.T - vals), capsize=2, error_kw={"lw": 0.7})
    ax.set_xticks(np.arange(len(ths)) + 0.4 - w / 2, ths)
    ax.set(ylabel="selection success", ylim=(0, 1.05), title=f"{res['version']} / {res['split']}: success per threshold (ours)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)  # beside the bars, never over one
    fig.tight_layout()
    fig.savefig(out / "success_per_threshold.png", dpi=100)
    plt.close(fig)
    made.append("success_per_threshold.png")

    levels = sorted(res["levels"], key=int)
    if len(levels) > 1:
        fig, ax = plt.subplots(figsize=(6.5, 3.2))
        key = HEADLINE if HEADLINE in ths else ths[0]
        x = np.array([int(lv) for lv in levels], float)
        for k, m in enumerate(methods):
            y = np.array([res["levels"][lv]["methods"].get(m, {}).get(key, np.nan) for lv in levels])
            ci = np.array([res["levels"][lv].get("ci", {}).get(m, {}).get(key, (np.nan, np.nan)) for lv in levels]).reshape(len(levels), 2)
            ax.errorbar(x + 0.6 * (k - len(methods) / 2), y, yerr=np.abs(ci.T - y), fmt="o-", capsize=2, lw=1, label=m)
        ax.plot([int(lv) for lv in levels], [res["levels"][lv]["upper_bound"][key] for lv in levels], "k:", label="upper bound")
        ax.set(xlabel="sparsity (% of mapping cameras removed)", ylabel=f"success at {key}", ylim=(0, 1.05), title="success vs sparsity (95 % intervals)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        fig.tight_layout()
        fig.savefig(out / "success_vs_sparsity.png", dpi=100)
        plt.close(fig)
        made.append("success_vs_sparsity.png")

    lat = res.get("latency_vs_grid") or {}
    if lat:
        fig, ax = plt.subplots(figsize=(5, 3.2))
        grids = list(lat)
        for m in next(iter(lat.values())):
            ax.plot(grids, [lat[g][m] for g in grids], "o-", label=m)
        ax.set(yscale="log", xlabel="LocMap grid", ylabel="ms per waypoint (this CPU)", title="latency vs grid size (median of 3 waypoints, one scene)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "latency_vs_grid.png", dpi=100)
        plt.close(fig)
        made.append("latency_vs_grid.png")

    for k, s in enumerate(res.get("sample_locmaps", [])):
        from model.methods.predict import draw_locmap
        from pipeline.geometry import Grid

        pred, truth = np.array(s["pred"]), np.array(s["truth"], float)
        grid = Grid(*pred.shape)
        fig, ax = plt.subplots(1, 2, figsize=(14, 2.9))
        at = s.get("threshold", HEADLINE)
        draw_locmap(ax[0], fig, pred, grid, "ActLoc", label=f"P(localized at {at})")
        pick = np.unravel_index(int(np.argmax(pred)), pred.shape)
        draw_locmap(ax[1], fig, truth, grid, f"ground truth at {at}", label="localized", mark_argmax=False, pick=pick)
        fig.suptitle(f"{s.get('name') or 'scene ' + s['scene']}, waypoint {s['waypoint']}", fontsize=9)
        fig.tight_layout()
        name = f"locmap_{k}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        made.append(name)
    return made


def pooled(res: dict, key: str) -> dict:
    """Every method's success, the upper bound and random over all evaluated levels together (weighted by waypoints)."""
    lv = list(res["levels"].values())
    n = np.array([v["waypoints"] for v in lv], float)
    out = {m: float(np.dot([v["methods"].get(m, {}).get(key, np.nan) for v in lv], n) / n.sum()) for m in res["methods"]}
    out["upper_bound"] = float(np.dot([v["upper_bound"][key] for v in lv], n) / n.sum())
    return out | {"waypoints": int(n.sum())}


def _per_level(res: dict, lvls: list[str], key: str) -> list[str]:
    """Per sparsity level: each method's success with its interval and ActLoc's paired difference to it."""
    lines = [f"### Per level at {key}: success [95 % interval] and ActLoc minus the method, paired (points)", ""]
    lines += ["| level | method | success | ActLoc minus it |", "|---|---|---|---|"]
    for lv in lvls:
        L = res["levels"][lv]
        for m, v in L["methods"].items():
            if m.startswith("fif_"):
                continue
            lo_hi = L.get("ci", {}).get(m, {}).get(key)
            d = L.get("paired", {}).get(m, {}).get(key)
            succ = pct(v.get(key)) + (f" [{pct(lo_hi[0])}, {pct(lo_hi[1])}]" if lo_hi else "")
            lines.append(f"| {lv} % | {m} | {succ} | {signed_points(d) if d else '–'} |")
    p = pooled(res, key)
    rest = ", ".join(f"{m} {pct(v)} %" for m, v in p.items() if m not in ("upper_bound", "random", "waypoints"))
    lines += [
        "",
        f"Over all levels together ({p['waypoints']} waypoint-levels) at {key}: upper bound {pct(p['upper_bound'])} %, "
        f"random {pct(p.get('random'))} %, {rest}.",
        "",
    ]
    return lines


def markdown(res: dict) -> str:
    """The report, one function per section."""
    sections = (_header, _selection, _paired, _baseline_pairs, _baselines, inputs_section, _paper, _sparsity, _latency, _per_scene)
    lines = [line for section in sections for line in section(res)]
    lines += ["", "Charts: " + ", ".join(f"[{c}]({c})" for c in res.get("charts", [])), ""]
    lines += provenance.markdown(res.get("provenance", {}))
    return "\n".join(lines) + "\n"


def _key(res: dict) -> str:
    return HEADLINE if HEADLINE in res["thresholds"] else res["thresholds"][0]


def _base(res: dict) -> dict:
    return res["levels"][min(res["levels"], key=int)]


def _header(res: dict) -> list[str]:
    runs = ", ".join(Path(c).parent.name for c in res["checkpoints"]) or "(no ActLoc checkpoint)"
    lines = [f"# Evaluation of {runs} on `{res['version']}` / {res['split']}", ""]
    if res.get("regressions"):
        lines += ["**Regressions against the previous report:**", ""] + [f"- {r}" for r in res["regressions"]] + [""]
    elif res.get("previous"):
        lines += [f"No regression against the previous report with the same split, levels and settings ({res['previous']}).", ""]
    return lines


def _selection(res: dict) -> list[str]:
    ths, base, ci = res["thresholds"], _base(res), res.get("ci", {})

    def cell(m: str, v: dict, t: str) -> str:
        lo_hi = ci.get(m, {}).get(t)
        return pct(v.get(t)) + (f" [{pct(lo_hi[0])}, {pct(lo_hi[1])}]" if lo_hi else "")

    lines = [f"## Selection success, % (ours: {base['waypoints']} test waypoints, SIFT, this CPU)", ""]
    lines += ["| method | " + " | ".join(ths) + " | ms/waypoint |", "|---" * (len(ths) + 2) + "|"]
    for m, v in res["methods"].items():
        lines.append(f"| {m} | " + " | ".join(cell(m, v, t) for t in ths) + f" | {res['ms_per_waypoint'].get(m, float('nan')):.1f} |")
    lines.append("| upper bound | " + " | ".join(cell("upper_bound", res["upper_bound"], t) for t in ths) + " | |")
    n_scenes = base.get("scenes", 0)
    lines += ["", f"Brackets: 95 % intervals, bootstrap over the {n_scenes} test scenes, then waypoints within them."]
    if n_scenes < 5:
        lines += [f"With {n_scenes} test scene(s) the intervals cannot show how results vary between scenes: read them as a lower bound."]
    return lines


def _baseline_pairs(res: dict) -> list[str]:
    """What the map's tracks add to counting: matchable (and gbdt) minus max-visibility, paired, per level."""
    key = _key(res)
    rows = [(lv, name, d) for lv in sorted(res["levels"], key=int) for name, v in res["levels"][lv].get("paired_baselines", {}).items() if (d := v.get(key))]
    if not rows:
        return []
    lines = ["", f"### Baselines that read the map's tracks, minus max-visibility, paired on the same waypoints (points at {key}; > 0: better)", ""]
    lines += ["| level | difference | points [95 % interval] |", "|---|---|---|"]
    lines += [f"| {lv} % | {name.replace('-', ' minus ')} | {signed_points(d)} |" for lv, name, d in rows]
    return lines


def _paired(res: dict) -> list[str]:
    ths, paired = res["thresholds"], res.get("paired", {})
    if not paired:
        return []
    lines = ["", "### ActLoc minus each method, paired on the same waypoints (points; > 0: ActLoc better)", ""]
    lines += ["| method | " + " | ".join(ths) + " |", "|---" * (len(ths) + 1) + "|"]
    lines += [f"| {m} | " + " | ".join(signed_points(d) if (d := v.get(t)) else "–" for t in ths) + " |" for m, v in paired.items()]
    d = paired.get("prior", {}).get(HEADLINE)
    if d:
        gap = f"{signed_points(d, ' points')} at {HEADLINE}"
        what = "(the training split's success per cell, one LocMap for every waypoint)"
        verdict = (
            f"ActLoc beats the prior {what} by {gap}: it uses the map."
            if d["low"] > 0
            else f"**ActLoc does not beat the prior** {what}: {gap}. Nothing here shows that it uses the map."
        )
        lines += ["", verdict]
    return lines


def _paper(res: dict) -> list[str]:
    ps = PAPER["success"]
    pth = [t for t in res["thresholds"] if t in ps["actloc"]]
    lines = ["", "## For reference: the paper's numbers (HM3D, SuperPoint, RTX 4090) — not ours", ""]
    lines += ["| method | " + " | ".join(pth) + " |", "|---" * (len(pth) + 1) + "|"]
    lines += [f"| {m} (paper) | " + " | ".join(pct(v[t]) for t in pth) + " |" for m, v in ps.items()]
    return lines + ["", "Paper latency per waypoint: ActLoc 108 ms at every grid; LWL 8.3 s (6×18), 27.5 s (12×36), 104 s (24×72).", ""]


def _sparsity(res: dict) -> list[str]:
    if len(res["levels"]) <= 1:
        return []
    key, lvls = _key(res), sorted(res["levels"], key=int)
    lines = [f"## Success at {key} vs sparsity, %", "", "| method | " + " | ".join(f"{lv} %" for lv in lvls) + " |", "|---" * (len(lvls) + 1) + "|"]
    for m in res["methods"]:
        lines.append(f"| {m} | " + " | ".join(pct(res["levels"][lv]["methods"].get(m, {}).get(key)) for lv in lvls) + " |")
    lines += ["| upper bound | " + " | ".join(pct(res["levels"][lv]["upper_bound"][key]) for lv in lvls) + " |", ""]
    return lines + _per_level(res, lvls, key)


def _latency(res: dict) -> list[str]:
    lat = res.get("latency_vs_grid")
    if not lat:
        return []
    ms = list(next(iter(lat.values())))
    lines = ["## ms per waypoint vs grid size (this CPU, one scene)", "", "| grid | " + " | ".join(ms) + " |", "|---" * (len(ms) + 1) + "|"]
    lines += [f"| {g} | " + " | ".join(f"{lat[g][m]:.1f}" for m in ms) + " |" for g in lat]
    note = "The median over the scene's first waypoints (up to 3) after a warm-up call, as the chart draws it; the selection table's"
    return lines + ["", f"{note} ms/waypoint is the mean over every waypoint of the first level at the dataset's grid.", ""]


def _per_scene(res: dict) -> list[str]:
    key, base = _key(res), _base(res)
    cols = list(next(iter(base["per_scene"].values()), {}))
    lines = [f"## Per scene (success at {key}, %)", "", "| scene | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    return lines + [f"| `{sc}` | " + " | ".join(pct(v.get(m, {}).get(key)) for m in cols) + " |" for sc, v in base["per_scene"].items()]


def _baselines(res: dict) -> list[str]:
    """How LWL was trained and which FIF variant was chosen, on what."""
    lines = []
    lwl = res.get("lwl") or {}
    for name, v in lwl.get("variants", {}).items():
        stop = ""
        if v.get("val_selection_success") is not None:
            stop = f"; epoch {v['best_epoch'] + 1} of {v['epochs_run']} kept by val selection success"
            stop += f" ({pct(v['val_selection_success'])} % on {lwl['val_views']} val views)"
        pos = f"{100 * v['positives']:.1f} % positive, balanced in the loss"
        lines += ["", f"`{name}`: LWL trained on {lwl['views']} train views labelled at {v['label_threshold']} ({pos}){stop}."]
    if lwl.get("variants"):
        lines += ["", "LWL as its reference trains it: each channel standardised over occupied bins, dropout 0.5 on the input and each "
                  "hidden layer, 1 px / 2 cm noise on the bins' means in training."]  # fmt: skip
    fif = res.get("fif") or {}
    if fif.get("chosen_on"):
        tried = ", ".join(f"{k} {pct(v)} %" for k, v in fif["success"].items())
        lines += ["", f"FIF scores with its `{fif['variant']}` variant, chosen on the `{fif['chosen_on']}` split at {HEADLINE} ({tried}; "
                  "`pose_*`: the 6x6 pose information of the FIF paper, the others the 3x3 position information of bearings)."]  # fmt: skip
    return lines


def inputs_section(res: dict) -> list[str]:
    """What each method sees, exactly (each registered method says it): the report's claim that the comparison is
    fair, spelled out."""
    px = res.get("max_reproj_error_px", MAX_REPROJ_ERROR_PX)
    lines = ["", "## What each method sees", "",
             f"Every method reads the same map at each sparsity level: its landmarks with reprojection error < {px} px and its cameras. A landmark is "
             "*visible* from a candidate view when it is >= 0.1 m deep in front of the camera, within 8 m and projects inside the label camera's image "
             "(`pipeline.geometry.in_view`, one rule for every method). Ties in a method's scores are split evenly among the tied cells (no fixed "
             "cell is favoured).", ""]  # fmt: skip
    lines += [f"- {m}: {s}." for m, s in res.get("sees", {}).items()]
    return lines + ["- random: nothing (its exact expectation).", ""]


def write(res: dict, reports: Path, tolerance: float) -> Path:
    """reports/<version>/<UTC timestamp>/ with results.json, report.md and the charts; flags regressions."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out = Path(reports) / res["version"] / stamp
    out.mkdir(parents=True, exist_ok=True)
    prev = previous_report(reports, res["version"], before=stamp, like=res)
    res["previous"] = prev.get("report") if prev else None
    res["regressions"] = regressions(prev, res, tolerance) if prev else []
    res["report"] = provenance.portable(out)
    res["charts"] = _charts(res, out)
    atomic.write_json(out / "results.json", res, indent=1, default=float)
    atomic.write_text(out / "report.md", markdown(res))
    return out


def evaluate_and_write(root: Path, version: str, checkpoints: list[Path], cfg, reports: Path, progress=None, plan_progress=None) -> tuple[dict, Path]:
    """The whole evaluation, as `actloc evaluate` and the evaluate flow both run it: every method on the split, the
    report folder, and the planning table beside it when the split's scenes have paths (``res["planning"]``)."""
    from model.evaluation import evaluate
    from model.reports import plan_report
    from storage.versions import open_version

    v = open_version(Path(root), version)  # once, for the selection and the planning evaluation
    res = evaluate.evaluate(v, None, [Path(c) for c in checkpoints], cfg, progress=progress)
    out = write(res, Path(reports), cfg.regression_tolerance)
    plan = plan_report.beside_selection(v, Path(checkpoints[0]) if checkpoints else None, out, cfg.split, cfg.levels, cfg.lwl_epochs, plan_progress)
    if plan is not None:
        res["planning"] = {k: plan[k] for k in plan_report.SUMMARY_KEYS}
        res["planning_results"] = plan
    return res, out
