"""The learning curve: what training homes buy. The chosen ActLoc recipe and LWL trained on nested subsets of a
version's train homes (5, 10, 20, 40 by default), each scored on the same test tracks at every level, with
max-visibility and the upper bound as flat references (they learn nothing). Writes ``learning_curve.json``, ``.md``
and ``.png`` under ``--out``, and what a log-linear fit of the curve predicts at ``--predict-at`` homes (the
paper's 90).

Each subset is a published version of its own (``train{K}-{digest}``: the train split's first K homes by name, so
every subset holds the smaller ones, named by the shards it holds; the val split unchanged, it picks ActLoc's epoch and LWL's
stopping point), so a subset's model and its LWL are trained on exactly the same homes. Everything resumes: a
subset version, a trained run (``--registry``/curve-train{K}-{digest}) and a scored track (``--reports``) found again
are reused, also when the subset is drawn again from a bigger version (homes added: the curve grows while a build runs).
Every test scoring is appended to ``--log``.

    actloc protocol curve --root data/catalog --version catalog52 \
        --recipe benchmarks/results/catalog/recipe.json \
        --test-track procedural=data/benchmark:heldout --test-track real=data/realhomes:realhomes
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from model.protocol.recipes import parse_track
from model.provenance import portable
from model.reports.formatting import signed_points
from pipeline.atomic import write_json, write_text
from pipeline.contract import HEADLINE
from pipeline.errors import InputError
from storage.layout import sha256_file
from storage.versions import load_version, publish, shard_dirs

SIZES = (5, 10, 20, 40)
METHODS = ("actloc", "lwl", "max_visibility")  # max-visibility learns nothing: a flat reference line
PAIRED = ("lwl", "max_visibility")


def nested_subsets(names: dict[str, str], sizes: tuple[int, ...]) -> dict[int, list[str]]:
    """The first K train homes by name (``names``: scene id -> name), for each K: each subset holds every smaller one.

    By name, not by a draw: a generator's homes are named by seed (catalog101, ...), so a subset is the same whether it
    is drawn from 12 homes or 46, and the curve extends when homes are added."""
    order = sorted(names, key=lambda i: (names[i], i))
    if bad := [k for k in sizes if k > len(order) or k < 1]:
        raise InputError("--sizes", f"asks for {bad} training homes of {len(order)}", f"Give sizes from 1 to {len(order)}.")
    return {k: sorted(order[:k]) for k in sizes}


def train_names(root: Path, manifest: dict) -> dict[str, str]:
    from storage.reader import ShardArrays, read_success

    return {read_success(p)["scene_id"]: ShardArrays(p).name for p in shard_dirs(root, manifest, "train")}


def subset_version(root: Path, version: str, train: list[str]) -> str:
    """``train{K}-{digest}``: the version's shards of ``train`` and of its val split, published once and reused. Named
    by what it holds (the digest of its train and val shards), not by the version it was drawn from, so the same homes
    drawn from a version of 12 homes and from one of 46 are the same subset: its model and its LWL are reused."""
    import hashlib

    manifest = load_version(root, version)
    splits = {"train": sorted(train), "val": sorted(manifest["splits"].get("val", [])), "test": []}
    by_scene = {e["scene_id"]: e for e in manifest["shards"]}
    held = [f"{split}:{s}:{by_scene[s]['shard_id']}" for split in ("train", "val") for s in splits[split]]
    name = f"train{len(train)}-{hashlib.sha256(chr(10).join(held).encode()).hexdigest()[:10]}"
    try:
        have = load_version(root, name)
    except InputError:
        have = None
    if have is not None:
        if sorted(f"{e['scene_id']}:{e['shard_id']}" for e in have["shards"]) != sorted(h.split(":", 1)[1] for h in held):
            raise InputError(f"version {name!r}", "exists with other shards than this curve's subset", f"Remove {root}/versions/{name}.json (its shards stay).")
        return name
    shards = [root / by_scene[s]["path"] for s in splits["train"] + splits["val"]]
    publish(root, name, shards, splits=splits, notes=f"learning curve: {len(train)} train homes (first drawn from {version})", config=manifest.get("config"))
    return name


def no_bar(desc: str, unit: str):
    """The progress bar ``bar(desc, unit)(iterable, total)`` where none is shown (the command passes a real one)."""
    return lambda it, total=None: it


def train_subset(root: Path, version: str, settings: dict, registry: Path, bar=no_bar) -> Path:
    """The recipe trained on one subset version (a run trained before with the same settings is reused)."""
    from model import train

    k = load_version(root, version)["splits"]["train"]
    cfg = train.train_config(root=str(root), version=version, registry=str(registry), name=f"curve-{version}", **settings)
    progress = lambda loader, epoch: bar(f"{len(k)} homes, epoch {epoch + 1}/{cfg.epochs}", "batch")(loader)  # noqa: E731
    return Path(train.main(cfg, resume=True, progress=progress)["checkpoint"])


def score_track(checkpoint: Path, track: tuple[str, str, str], fit: tuple[Path, str], levels, lwl_epochs: int, reports: Path, log, tta=(1, 1),
                recipe: Path | None = None, count_weight: float = 0.0, split: str = "test", bar=no_bar) -> dict:  # fmt: skip
    """One subset's model and LWL (trained on the same subset) on one track's ``split``; cached under ``reports``."""
    from model import provenance
    from model.evaluation import evaluate
    from model.methods.methods import test_time_label

    name, troot, tversion = track
    suffix = ("" if tuple(tta) == (1, 1) else f"--tta{tta[0]}x{tta[1]}") + (f"--count{count_weight:g}" if count_weight else "")
    cache = reports / f"{fit[1]}--{name}{suffix}{'' if split == 'test' else '--' + split}.json"
    if cache.exists():
        doc = json.loads(cache.read_text())
        if doc.get("checkpoint_sha256") == sha256_file(checkpoint) and doc.get("levels") == list(levels):
            return doc
    cfg = evaluate.EvalConfig(split=split, levels=tuple(levels), lwl_epochs=lwl_epochs, methods=PAIRED, fit_root=str(fit[0]), fit_version=fit[1],
                              latency_grids=(), heatmaps=0, tta=tuple(tta), count_weight=count_weight)  # fmt: skip
    res = evaluate.evaluate(Path(troot), tversion, [checkpoint], cfg, progress=lambda it: bar(f"{fit[1]} on {name}", "scene-level")(it))
    if log and split == "test":  # the scoring log counts looks at test homes
        what = "learning curve" + test_time_label(tuple(tta), count_weight)  # as actloc evaluate names it
        provenance.log_scoring(log, what, "test", res["provenance"], cache, recipe)
    doc = {"checkpoint": str(checkpoint), "checkpoint_sha256": sha256_file(checkpoint)}
    doc |= {"levels": list(levels), "track": name, "fit_version": fit[1], "levels_figures": figures(res)}
    write_json(cache, doc, indent=1)
    return doc


def figures(res: dict, key: str = HEADLINE) -> dict:
    """Per level: each method's success and interval, the upper bound's, ActLoc's paired differences; at ``key``."""
    out = {}
    for lvl, lv in res["levels"].items():
        row = {m: {"success": lv["methods"][m][key], "ci": lv["ci"][m][key]} for m in METHODS if m in lv["methods"]}
        row["upper_bound"] = {"success": lv["upper_bound"][key], "ci": lv["ci"]["upper_bound"][key]}
        row["paired"] = {m: lv["paired"][m][key] for m in PAIRED if m in lv["paired"]}
        out[lvl] = row | {"waypoints": lv["waypoints"], "scenes": lv["scenes"]}
    return out


def log_fit(ks, ys, at: float) -> dict:
    """Least squares of success = a + b ln(homes): the value at ``at`` homes and the points per doubling."""
    ks, ys = np.asarray(ks, float), np.asarray(ys, float)
    if len(ks) < 2:  # no line through one point (and no NaN in a JSON file)
        return {"at": at, "predicted": None, "per_doubling": None}
    b, a = np.polyfit(np.log(ks), ys, 1)
    return {"at": at, "predicted": float(np.clip(a + b * np.log(at), 0.0, 1.0)), "per_doubling": float(b * np.log(2))}


def summarize(scored: dict[int, dict[str, dict]], predict_at: float) -> dict:
    """{track: {level: {"sizes": [...], method: [(success, ci)...], "paired": {m: [...]}, "fit": {method: log_fit}}}}."""
    out: dict = {}
    for k in sorted(scored):
        for track, doc in scored[k].items():
            for lvl, row in doc["levels_figures"].items():
                t = out.setdefault(track, {}).setdefault(lvl, {"sizes": [], "paired": {m: [] for m in PAIRED}})
                t["sizes"].append(k)
                for m in (*METHODS, "upper_bound"):
                    t.setdefault(m, []).append(row.get(m))
                for m in PAIRED:
                    t["paired"][m].append(row["paired"].get(m))
    for levels in out.values():
        for t in levels.values():
            t["fit"] = {m: log_fit(t["sizes"], [v["success"] for v in t[m]], predict_at) for m in ("actloc", "lwl")}
    return out


def _pct(v: dict | None) -> str:
    return "–" if not v else f"{100 * v['success']:.1f} [{100 * v['ci'][0]:.1f}, {100 * v['ci'][1]:.1f}]"


def _diff(d: dict | None) -> str:
    return "–" if not d else signed_points(d)


def markdown(summary: dict, title: str) -> str:
    lines = [f"# {title}", "", f"Selection success at {HEADLINE} on each track's homes named in the title (95 % interval, bootstrap over scenes then",
             "waypoints); paired: ActLoc minus the method on the same waypoints, in points. LWL is trained on the same homes as",
             "ActLoc at each size; max-visibility and the upper bound learn nothing.", ""]  # fmt: skip
    for track, levels in summary.items():
        for lvl, t in levels.items():
            lines += [f"## {track}, sparsity {lvl} %", "", "| train homes | ActLoc | LWL | max-visibility | upper bound | ActLoc − LWL | ActLoc − max-vis |",
                      "|---|---|---|---|---|---|---|"]  # fmt: skip
            for i, k in enumerate(t["sizes"]):
                cells = [_pct(t[m][i]) for m in (*METHODS, "upper_bound")] + [_diff(t["paired"][m][i]) for m in PAIRED]
                lines.append(f"| {k} | " + " | ".join(cells) + " |")
            f = t["fit"]
            if f["actloc"]["predicted"] is None:
                lines += ["", "Log-linear fit: needs two sizes or more.", ""]
                continue
            lines += ["", f"Log-linear fit: ActLoc {100 * f['actloc']['per_doubling']:+.1f} points per doubling of homes, "
                      f"{100 * f['actloc']['predicted']:.1f} % predicted at {f['actloc']['at']:g} homes; LWL "
                      f"{100 * f['lwl']['per_doubling']:+.1f} per doubling, {100 * f['lwl']['predicted']:.1f} %.", ""]  # fmt: skip
    return "\n".join(lines)


def plot(summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tracks = list(summary)
    levels = list(dict.fromkeys(lvl for t in summary.values() for lvl in t))
    fig, axes = plt.subplots(len(tracks), len(levels), figsize=(3.2 * len(levels), 2.9 * len(tracks)), squeeze=False, sharex=True)
    style = {"actloc": ("C0", "o", "ActLoc"), "lwl": ("C1", "s", "LWL")}
    style |= {"max_visibility": ("C2", None, "max-visibility"), "upper_bound": ("k", None, "upper bound")}
    for i, track in enumerate(tracks):
        for j, lvl in enumerate(levels):
            ax, t = axes[i][j], summary[track].get(lvl)
            if t is None:
                ax.set_visible(False)
                continue
            ks = np.asarray(t["sizes"])
            for m, (colour, marker, label) in style.items():
                y = np.array([100 * v["success"] for v in t[m]])
                lo = np.array([100 * v["ci"][0] for v in t[m]])
                hi = np.array([100 * v["ci"][1] for v in t[m]])
                if marker:  # trained: points with intervals
                    ax.errorbar(ks, y, yerr=[y - lo, hi - y], color=colour, marker=marker, capsize=3, label=label)
                else:  # flat references: the mean over the sizes (the same test homes each time)
                    ax.axhline(float(y.mean()), color=colour, ls="--" if m == "max_visibility" else ":", label=label)
            ax.set_xscale("log")
            ax.set_xticks(ks, [str(k) for k in ks])
            ax.minorticks_off()  # the log axis's minor labels (6x10^0, ...) overlap: the sizes are the ticks
            ax.set(title=f"{track}, {lvl} %", ylim=(0, 100))
            if j == 0:
                ax.set_ylabel(f"success at {HEADLINE} (%)")
            if i == len(tracks) - 1:
                ax.set_xlabel("training homes")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def point(root: Path, version: str, k: int, registry: Path = Path("models/curve")) -> tuple[Path, str]:
    """The run folder of the curve's ``k``-home point and its subset version (the homes it and its LWL trained on):
    ``make benchmark``'s model is the curve's largest point. Refused before the curve trained it."""
    root = Path(root)
    ids = nested_subsets(train_names(root, load_version(root, version)), (k,))[k]
    sub = subset_version(root, version, ids)
    run_dir = Path(registry) / f"curve-{sub}"
    if not (run_dir / "best.pt").exists():
        raise InputError(str(run_dir), f"holds no trained run of the curve's {k}-home point", f"Run the curve first (make curve, --sizes with {k}).")
    return run_dir, sub


def run(root: Path, version: str, settings: dict, tracks: list[tuple[str, str, str]], sizes=SIZES, *, levels=None,
        lwl_epochs: int = 300, registry: Path = Path("models/curve"), reports: Path = Path("reports/learning_curve"),
        out: Path = Path("benchmarks/results"), log: Path | None = None, predict_at: float = 90, tta=(1, 1), recipe: Path | None = None,
        count_weight: float = 0.0, split: str = "val", bar=no_bar) -> dict:  # fmt: skip
    """The whole curve (see the module docstring); returns the summary it writes. ``recipe``: the file ``settings``
    came from, named in the scoring log. ``split``: the tracks' split every point is scored on: val, since the sealed
    test split is scored once per method (docs/protocol.md), never once per point."""
    root = Path(root)
    manifest = load_version(root, version)
    levels = tuple(levels or settings.get("levels") or (0,))
    for name, troot, tversion in tracks:  # before any training: every track has homes of that split
        if not shard_dirs(Path(troot), load_version(troot, tversion), split):
            raise InputError(f"--test-track {name}={troot}:{tversion}", f"has no {split} split", f"Give a version with {split} homes.")
    subsets = nested_subsets(train_names(root, manifest), tuple(sizes))
    reports.mkdir(parents=True, exist_ok=True)
    scored: dict[int, dict[str, dict]] = {}
    out.mkdir(parents=True, exist_ok=True)
    for k, ids in subsets.items():
        print(f"learning curve: {k} training homes", file=sys.stderr, flush=True)
        sub = subset_version(root, version, ids)
        ckpt = train_subset(root, sub, settings, registry, bar)
        scored[k] = {t[0]: score_track(ckpt, t, (root, sub), levels, lwl_epochs, reports, log, tta, recipe, count_weight, split, bar) for t in tracks}
        summary = summarize(scored, predict_at)  # written after every point: a curve stopped midway shows what it has
        title = f"Learning curve: ActLoc and LWL trained on {', '.join(map(str, scored))} homes of {version}"
        title += f", scored on the tracks' {split} split"
        title += "" if tuple(tta) == (1, 1) else f" (ActLoc averaged over {tta[0]} draws x {tta[1]} turns)"
        title += f" (ActLoc's odds times ((1 + n) / (1 + n_max)) ** {count_weight:g})" if count_weight else ""
        doc = {"version": version, "root": portable(root), "settings": settings, "subsets": {n: subsets[n] for n in scored}, "summary": summary}
        write_json(out / "learning_curve.json", doc, indent=1)
        write_text(out / "learning_curve.md", markdown(summary, title))
        plot(summary, out / "learning_curve.png", title)
    return summary


def main(args: argparse.Namespace, bar=no_bar) -> int:
    """The curve, or with ``args.point_of`` one point's run folder (``actloc protocol curve``'s flags are ``args``)."""
    import torch

    from model.train import read_recipe

    if args.point_of is not None:
        print(*point(args.root, args.version, args.point_of, args.registry))
        return 0
    if not args.test_track:
        raise InputError("--test-track", "is missing", "Name at least one track to score the curve on: --test-track NAME=ROOT:VERSION.")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    settings, _ = read_recipe(args.recipe)
    sizes = tuple(int(s) for s in args.sizes.split(","))
    levels = tuple(int(v) for v in args.levels.split(",")) if args.levels else None
    tracks = [parse_track(t) for t in args.test_track]
    run(args.root, args.version, settings, tracks, sizes, levels=levels, lwl_epochs=args.lwl_epochs, registry=args.registry,
        reports=args.reports, out=args.out, log=args.log, predict_at=args.predict_at, tta=tuple(args.tta), recipe=args.recipe,
        count_weight=args.count_weight, split=args.split, bar=bar)  # fmt: skip
    print((args.out / "learning_curve.md").read_text())
    return 0
