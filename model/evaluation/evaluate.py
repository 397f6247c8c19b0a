"""Stage: evaluate ActLoc and every registered method (model.methods.methods) on a version's test split (paper Table 1
protocol): selection success against sparsity, intervals and paired differences, ms per waypoint and against grid
size. The report is written by model.reports.report.

Every method scores the same H x W grid from the same map (the landmarks and cameras of that sparsity level); the
argmax cell's stored error decides success at every threshold.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model import provenance
from model.methods import fitted
from model.methods import methods as M
from model.methods.levels import shard_levels
from model.methods.metrics import (
    interval,
    oracle_hits,
    paired_difference,
    random_expectation,
    random_hits,
    scene_bootstrap,
    selection_hits,
    selection_success,
    upper_bound,
)
from pipeline.contract import DEFAULT_LEVELS, GRID_SHAPE, HEADLINE, HEADLINE_THRESHOLD, THRESHOLDS, success, threshold_key
from pipeline.errors import InputError
from pipeline.geometry import Grid
from storage.versions import Version, open_version, opened

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvalConfig:
    split: str = "test"
    train_split: str = "train"  # learned baselines are trained here
    val_split: str = "val"  # their epochs and variants are chosen here, never on the test split
    max_reproj_error_px: float = M.MAX_REPROJ_ERROR_PX
    levels: tuple[int, ...] = DEFAULT_LEVELS  # selection success against sparsity
    lwl_epochs: int = 300  # at most: val selection success decides
    latency_grids: tuple[tuple[int, int], ...] = tuple((GRID_SHAPE[0] * k, GRID_SHAPE[1] * k) for k in (1, 2, 4))  # the paper's table
    heatmaps: int = 2  # sample waypoints with prediction vs ground truth
    regression_tolerance: float = 0.02  # absolute drop in success that is flagged
    bootstrap_reps: int = 2000  # draws of the scene-then-waypoint bootstrap behind every interval
    seed: int = 0
    tta: tuple[int, int] = (1, 1)  # ActLoc's test-time averaging: landmark subsample draws, yaw turns (benchmarks.tta)
    count_weight: float = 0.0  # ActLoc's odds times ((1 + n) / (1 + n_max)) ** this (methods.count_weighted; benchmarks.tta)
    device: str = "cpu"  # where ActLoc runs (the baselines are numpy, or LWL's small MLP one view at a time: CPU)
    methods: tuple[str, ...] | None = None  # registered methods to compare (default: all of model.methods.methods.REGISTRY)
    thresholds: tuple[tuple[float, float], ...] = field(default_factory=lambda: tuple(THRESHOLDS))
    # where learned baselines train (default: the evaluated version): e.g. the procedural benchmark, for real homes
    fit_root: str | None = None
    fit_version: str | None = None
    baselines: str | None = None  # a file of fitted baselines to use instead of fitting (model.methods.fitted)
    save_baselines: str | None = None  # write the fitted baselines here

    def fit_data(self, fit: Version) -> M.FitData:
        return M.FitData(fit.root, fit.manifest, tuple(self.levels), self.train_split, self.val_split, self.max_reproj_error_px, self.lwl_epochs, self.seed)


def fit_source(v: Version, fit_root, fit_version: str | None, split: str, train_split: str = "train", checkpoints: list[Path] = ()) -> Version:
    """The dataset learned baselines train on: the evaluated one; another version when given; when the evaluated one
    has nothing to train on (real homes, all test), the version the first checkpoint was trained on. Refused when its
    train split holds a scene this evaluation scores."""
    manifest = v.manifest
    if not fit_version and not manifest["splits"].get(train_split):
        if not checkpoints:
            what = f"has no {train_split} scenes for the learned baselines (LWL, the prior, FIF's choice) to train on"
            raise InputError(f"version {manifest['name']!r}", what, "Pass --fit-version (and --fit-root) of a version that has them, e.g. the benchmark.")
        from model.registry import read

        meta = read(Path(checkpoints[0])).get("meta", {})
        fit_root, fit_version = meta.get("root"), meta.get("dataset_version")
        if not _version_here(fit_root, fit_version):
            what = f"has no {train_split} scenes, and the checkpoint's training version ({fit_version} of {fit_root}) is not on this machine"
            fix = f"Pass --fit-root and --fit-version of a version with train scenes, or --baselines FILE (a {fitted.FILE} beside the model is read itself)."
            raise InputError(f"version {manifest['name']!r}", what, fix)
        log.info("learned baselines train on the checkpoint's training version %s of %s", fit_version, fit_root)
    if not fit_version:
        return v
    fit = open_version(Path(fit_root or v.root), fit_version)
    if clash := set(fit.splits.get(train_split, [])) & set(v.splits.get(split, [])):
        raise InputError("--fit-version", f"{fit.name!r} trains on {len(clash)} {split} scenes of {v.name!r}", "Train on a version without them.")
    return fit


def check_levels(v: Version, split: str, levels) -> None:
    """Every asked-for sparsity level is labelled in every shard of the split: refused before any work, naming the
    levels the version has (a level left out silently would make a table of fewer levels than asked)."""
    from storage.reader import ShardArrays

    have = [set(ShardArrays(s).levels) for s in v.shards(split)]
    if missing := sorted(set(levels) - set.intersection(*have)) if have else []:
        common = sorted(set.intersection(*have))
        raise InputError("--levels", f"asks for sparsity {missing} %, which version {v.name!r} ({split}) is not labelled at",
                         f"Use levels it has: {','.join(map(str, common))}, or build the dataset with those levels.")  # fmt: skip


def fitted_methods(fit: Version | dict, manifest: dict, cfg: EvalConfig, checkpoints: list[Path]) -> tuple[list[M.Method], dict]:
    """ActLoc (one per checkpoint, leak-checked against the evaluated ``manifest``) and every registered method,
    fitted on the train/val splits of ``fit`` (``fit_source``) or given a file's fitted state (a
    ``model.methods.fitted`` document); and what each fit reports."""
    actlocs = M.actloc_methods(list(checkpoints), manifest, cfg.split, cfg.device, tuple(cfg.tta), cfg.count_weight)
    others = M.baselines(cfg.methods)
    if isinstance(fit, dict):
        return [*actlocs, *others], fitted.apply(fit, others, manifest, cfg.split, cfg.levels)
    data = cfg.fit_data(fit)
    fits = {m.name: m.fit(data) for m in others}
    if cfg.save_baselines:
        fitted.save(Path(cfg.save_baselines), others, fits, fit.root, fit.manifest, cfg.levels, provenance.record(fit))
        log.info("fitted baselines written to %s", cfg.save_baselines)
    return [*actlocs, *others], fits


def baselines_file(v: Version, cfg: EvalConfig, checkpoints: list[Path]) -> Path | None:
    """The fitted baselines to read instead of fitting: ``cfg.baselines``; or, on a version with nothing to train on
    and no --fit-version, the file beside the first checkpoint when the version it was trained on is not on this
    machine (a pretrained model on a user's homes)."""
    if cfg.baselines:
        return Path(cfg.baselines)
    if cfg.fit_version or v.splits.get(cfg.train_split) or not checkpoints:
        return None
    from model.registry import read

    meta = read(Path(checkpoints[0])).get("meta", {})
    f = fitted.beside(checkpoints[0])
    return f if not _version_here(meta.get("root"), meta.get("dataset_version")) and f.is_file() else None


def _version_here(root, version: str | None) -> bool:
    from storage.versions import list_versions

    return bool(version) and Path(root or "").is_dir() and version in list_versions(Path(root))


LATENCY_WAYPOINTS = 3  # the grid study's median is over this many waypoints of one scene: one call alone is noise


def latency_vs_grid(L: M.MapLevel, methods: list[M.Method], grids) -> dict[str, dict[str, float]]:
    """ms per waypoint of each method at each grid size, the median over the first ``LATENCY_WAYPOINTS`` waypoints of
    one real scene after a warm-up call (ActLoc: same architecture, that grid). The selection table's ms/waypoint is
    another figure: the mean over every waypoint of the first level, at the dataset's grid."""
    out: dict[str, dict[str, float]] = {}
    for rows, cols in grids:
        LG = L.with_grid(Grid(rows, cols))
        local = [m.at_grid(rows, cols) for m in methods]
        M.timed_scores(local, LG, 0)  # warm
        runs = [M.timed_scores(local, LG, w)[1] for w in range(min(LATENCY_WAYPOINTS, len(L.waypoints)))]
        out[f"{rows}x{cols}"] = {k: round(1000 * float(np.median([r[k] for r in runs])), 2) for k in runs[0]}
    return out


def _score_levels(todo: list[M.MapLevel], methods: list[M.Method], cfg: EvalConfig, progress=None) -> tuple[dict, dict, list]:
    """Every method's rows on every waypoint of every level: per level {"scores": {row: [grids]}, "t", "r", "scene"},
    seconds per method (first level) and the sample LocMaps of the report."""
    per: dict[int, dict] = {}
    secs: dict[str, list[float]] = {}
    samples: list[dict] = []
    first = todo[0].level if todo else None
    if todo:
        M.timed_scores(methods, todo[0], 0)  # warm-up (lazy inits, caches) so ms per waypoint measures steady state
    for L in progress(todo) if progress else todo:
        acc = per.setdefault(L.level, {"scores": {}, "t": [], "r": [], "scene": []})
        for w in range(len(L.waypoints)):
            scores, s = M.timed_scores(methods, L, w)
            if L.level == first:
                for k, v in s.items():
                    secs.setdefault(k, []).append(v)
            for k, v in scores.items():
                acc["scores"].setdefault(k, []).append(v)
            acc["t"].append(L.t_err[w])
            acc["r"].append(L.r_err[w])
            acc["scene"].append(L.scene_id)
            if L.level == first and "actloc" in scores and len(samples) < cfg.heatmaps:
                truth = success(L.t_err[w], L.r_err[w], *HEADLINE_THRESHOLD).tolist()
                samples.append({"scene": L.scene_id, "name": L.name, "waypoint": w, "pred": scores["actloc"].tolist(), "truth": truth, "threshold": HEADLINE})
    return per, secs, samples


# baseline pairs every report gives (the first minus the second, on the same waypoints): what the map's tracks add to
# counting (docs/protocol.md)
BASELINE_PAIRS = (("matchable", "max_visibility"), ("gbdt", "max_visibility"))


def _uncertainty(acc: dict, t: np.ndarray, r: np.ndarray, rows: dict[str, str], ths, cfg: EvalConfig) -> tuple[dict, dict, dict]:
    """95 % intervals of every reported method's success (and the upper bound's), ActLoc's paired advantage over
    each (ActLoc minus the method on the same waypoints: > 0 where ActLoc is better) and the ``BASELINE_PAIRS``'
    differences, per threshold, from one two-level bootstrap over the test scenes and their waypoints."""
    draws = scene_bootstrap(np.asarray(acc["scene"]), cfg.bootstrap_reps, cfg.seed)
    ci: dict = {}
    paired: dict = {}
    between: dict = {}
    for th in ths:
        key = threshold_key(*th)
        hits = {m: selection_hits(np.stack(acc["scores"][k]), t, r, th) for m, k in rows.items()}
        hits["random"], hits["upper_bound"] = random_hits(t, r, th), oracle_hits(t, r, th)
        for m, h in hits.items():
            ci.setdefault(m, {})[key] = list(interval(h, draws))
            if "actloc" in hits and m not in ("actloc", "upper_bound"):
                paired.setdefault(m, {})[key] = paired_difference(hits["actloc"], h, draws)  # ActLoc minus the method
        for a, b in BASELINE_PAIRS:
            if a in hits and b in hits:
                between.setdefault(f"{a}-{b}", {})[key] = paired_difference(hits[a], hits[b], draws)
    return ci, paired, between


def _level_figures(acc: dict, rows: dict[str, str], variant_of: dict[str, str], cfg: EvalConfig) -> dict:
    """One level's success of every score row, per scene, with intervals and paired differences."""
    ths = cfg.thresholds
    t, r = np.stack(acc["t"]), np.stack(acc["r"])
    figures = {k: selection_success(np.stack(v), t, r, ths) for k, v in acc["scores"].items()}
    for name, row in rows.items():
        if name != row:  # a reported name for a variant row (FIF's, chosen on val)
            figures[name] = dict(figures[row]) | ({"_variant": variant_of[name]} if name in variant_of else {})
    figures["random"] = random_expectation(t, r, ths)
    scenes = sorted(set(acc["scene"]))
    per_scene = {}
    for sc in scenes:
        m = np.array([s == sc for s in acc["scene"]])
        per_scene[sc] = {name: selection_success(np.stack(acc["scores"][row])[m], t[m], r[m], ths) for name, row in rows.items()}
        per_scene[sc]["upper_bound"] = upper_bound(t[m], r[m], ths)
    ci, paired, between = _uncertainty(acc, t, r, rows, ths, cfg)
    return {"waypoints": len(t), "scenes": len(scenes), "methods": figures, "upper_bound": upper_bound(t, r, ths), "per_scene": per_scene,
            "ci": ci, "paired": paired, "paired_baselines": between}  # fmt: skip


def evaluate(root: Path | Version, version: str | None, checkpoints: list[Path], cfg: EvalConfig = EvalConfig(), progress=None) -> dict:
    """Every method on ``cfg.split`` of the version (a ``Version`` already open, or ``root`` and ``version`` to open)."""
    v = opened(root, version)
    version, manifest = v.name, v.manifest
    if not v.shards(cfg.split):
        raise InputError(f"--split {cfg.split}", f"of version {version!r} holds no scenes", "Pick a split that holds scenes (`actloc dataset show`).")
    check_levels(v, cfg.split, cfg.levels)
    if cfg.baselines and (cfg.fit_version or cfg.save_baselines):
        raise InputError("--baselines", "reads fitted baselines, which --fit-version/--save-baselines would fit", "Pass one or the other.")
    bundled = baselines_file(v, cfg, checkpoints)
    fit = fitted.load(bundled) if bundled else fit_source(v, cfg.fit_root, cfg.fit_version, cfg.split, cfg.train_split, checkpoints)
    methods, fits = fitted_methods(fit, manifest, cfg, checkpoints)
    rows = {name: row for m in methods for name, row in m.reported().items()}  # reported name -> score row
    variant_of = {name: fits[m.name]["variant"] for m in methods for name in m.reported() if "variant" in fits.get(m.name, {})}
    todo = [L for shard in v.shards(cfg.split) for L in shard_levels(shard, tuple(cfg.levels), cfg.max_reproj_error_px)]
    per, secs, samples = _score_levels(todo, methods, cfg, progress)
    results: dict = {
        "version": version, "split": cfg.split, "checkpoints": [provenance.portable(c) for c in checkpoints], "levels": {},
        **{k: v for k, v in fits.items() if v},
        "max_reproj_error_px": cfg.max_reproj_error_px,
        "inputs": {m.name: m.inputs() for m in methods if isinstance(m, M.ActLocMethod)},
        "sees": {m.name: m.sees for m in methods},
        "provenance": provenance.record(v, checkpoints),
    }  # fmt: skip
    if isinstance(fit, dict):  # a file's fitted baselines: the dataset they were fitted on, and the file
        results["provenance"]["fit_dataset"] = fit["fit"]["provenance"] | {"baselines_file": fit["path"], "baselines_sha256": fit["sha256"]}
    elif fit is not v:
        results["provenance"]["fit_dataset"] = provenance.record(fit)
    for lvl, acc in per.items():
        results["levels"][str(lvl)] = _level_figures(acc, rows, variant_of, cfg)
    levels = list(cfg.levels)
    base = results["levels"].get(str(levels[0])) or next(iter(results["levels"].values()))
    results["methods"] = {k: {kk: vv for kk, vv in base["methods"][k].items() if not kk.startswith("_")} for k in [*rows, "random"]}
    results["upper_bound"] = base["upper_bound"]
    results["ci"], results["paired"], results["paired_baselines"] = base["ci"], base["paired"], base["paired_baselines"]
    row_secs = {name: secs[m.name] for m in methods for name in m.reported() if m.name in secs}  # a method's rows share its time
    results["ms_per_waypoint"] = {k: round(1000 * float(np.mean(v)), 2) for k, v in row_secs.items()} | {"random": 0.0}
    results["latency_vs_grid"] = latency_vs_grid(todo[0], methods, cfg.latency_grids) if todo else {}
    results["sample_locmaps"] = samples
    results["thresholds"] = [threshold_key(*th) for th in cfg.thresholds]
    return results
