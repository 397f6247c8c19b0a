"""Stage: planning evaluation (paper §4, "Path Planning Evaluation"), scored by lookup in the stored path labels.

Every planner picks one LocMap cell per path waypoint from the same map (the landmark filter every method shares);
the stored errors of that cell decide success. Two rules: the paper's 5 m / 10°, and the released benchmark's
(≤ 0.25 m, ≤ 2° and ≤ 30° of rotation from the previous frame). Planners:

- ``actloc_dp``: the model's P(success) with the exact Viterbi planner under the scoring rule (a frame that turns
  more than 30° is lost, every move allowed; this project's planner);
- ``actloc_greedy``: the released planner (argmax P - 0.02·d, cell steps d);
- ``actloc_mahalanobis``: the paper's M = C + λ·D, D Mahalanobis (σ_pitch, σ_yaw of PlanConfig), λ tuned on val;
- ``forward_facing``: the yaw nearest the path tangent, pitch 0°;
- ``<method>_local`` for every registered method (model.methods.methods; ``lwl_local``, ``fif_local``, ...): the method
  scoring only the cells within 30° of the previous viewpoint (the paper restricts LWL's sampling to a neighbourhood
  of the previous view), the nearest ``budget`` of them: as many views as LWL scores in ActLoc's time per waypoint;
- ``oracle``: the most any planner can get from the stored errors: at the released rule the DP over hits (a turn past
  30° loses its frame only), at 5 m / 10° (no turn limit) any successful cell per frame, each computed on its own.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from model import provenance, registry
from model.methods import methods as M
from model.methods.metrics import interval, paired_difference, scene_bootstrap
from model.planning import planning as P
from pipeline.contract import COARSE_THRESHOLD, HEADLINE_THRESHOLD, success
from pipeline.errors import InputError
from pipeline.geometry import Grid
from storage.reader import ShardArrays
from storage.versions import Version, opened

from .evaluate import EvalConfig, fit_source

COARSE, RULE = COARSE_THRESHOLD, HEADLINE_THRESHOLD
COARSE_KEY, RULE_KEY = "5m/10deg", "0.25m/2deg/30deg"
REFERENCE = "actloc_dp"


@dataclass(frozen=True)
class PlanEvalConfig:
    split: str = "test"
    val_split: str = "val"  # λ of the Mahalanobis planner is tuned here
    levels: tuple[int, ...] = (0,)
    plan: P.PlanConfig = field(default_factory=P.PlanConfig)
    lambdas: tuple[float, ...] = (0.0, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
    lwl_epochs: int = 300
    lwl_root: str | None = None  # LWL's training version (default: the evaluated one), e.g. the benchmark's
    lwl_version: str | None = None
    lwl_budget_views: int | None = None  # LWL-local's views per waypoint; None: as many as it scores in ActLoc's time (measured once)
    max_reproj_error_px: float = M.MAX_REPROJ_ERROR_PX
    methods: tuple[str, ...] | None = None  # registered methods with a local planner (default: all)
    bootstrap_reps: int = 2000
    seed: int = 0
    device: str = "cpu"  # where ActLoc runs


@dataclass
class _Path:
    level: M.MapLevel  # the map at one sparsity level, ``waypoints`` = this path's points, t_err/r_err their LocMap errors
    path: int
    tangents: np.ndarray


def split_paths(v: Version, split: str, cfg: PlanEvalConfig):
    """Every path of every shard of a split at each evaluated level (shards without paths are skipped)."""
    for shard in v.shards(split):
        a = ShardArrays(shard)
        if not a.has_paths:
            continue
        p = a.paths
        for lvl in cfg.levels:
            if lvl not in a.levels:
                continue
            t, r = a.path_errors(lvl)
            for pid in np.unique(p["path"]):
                m = np.flatnonzero(p["path"] == pid)
                m = m[np.argsort(p["step"][m])]
                yield _Path(M.map_level(a, lvl, p["xyz"][m], t[m], r[m], cfg.max_reproj_error_px), int(pid), p["tangent"][m])


def local_planner(method: M.Method, L: M.MapLevel, turn: np.ndarray, max_turn_deg: float, budget_views: int | None) -> dict[str, np.ndarray]:
    """A method along a path: at each waypoint only the views within ``max_turn_deg`` of the previous choice (all at
    the first), the nearest ``budget_views`` of them when a time budget applies; its best-scoring one is taken. One
    sequence per row the method reports."""
    n_cells = L.grid.rows * L.grid.cols
    rows = method.reported()
    out = {name: np.empty(len(L.waypoints), np.int64) for name in rows}
    prev: dict[str, int | None] = dict.fromkeys(rows)
    for w in range(len(L.waypoints)):
        cands = {}
        for name in rows:
            c = np.arange(n_cells) if prev[name] is None else np.flatnonzero(turn[prev[name]] <= max_turn_deg + 1e-9)
            if budget_views and prev[name] is not None and len(c) > budget_views:
                c = c[np.argsort(turn[prev[name], c], kind="stable")[:budget_views]]
            cands[name] = c
        union = np.unique(np.concatenate(list(cands.values())))
        scores = method.score_cells(L, w, union)  # {row: (len(union),)}
        for name, row in rows.items():
            pos = np.searchsorted(union, cands[name])
            prev[name] = int(cands[name][int(np.argmax(scores[row][pos]))])
            out[name][w] = prev[name]
    return out


def _seconds_per_view(lwl: M.Method, L: M.MapLevel, repeats: int = 31) -> float:
    """LWL's cost of one view (projection, features, the MLP), the median of ``repeats`` timings: one timing on a
    busy machine moves the budget, and with it LWL's success, by tens of views."""
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        lwl.score_cells(L, k % len(L.waypoints), np.array([k % (L.grid.rows * L.grid.cols)]))
        times.append(time.perf_counter() - t0)
    return max(float(np.median(times)), 1e-6)


def frame_outcomes(cells: np.ndarray, t_err: np.ndarray, r_err: np.ndarray, turn: np.ndarray, max_turn_deg: float) -> dict[str, np.ndarray]:
    """Per frame of one path: errors of the chosen cell, success at both rules, and whether it broke the turn limit."""
    n = len(cells)
    t = t_err.reshape(n, -1)[np.arange(n), cells]
    r = r_err.reshape(n, -1)[np.arange(n), cells]
    turns = np.concatenate([[0.0], P.turns_along(cells, turn)])
    broke = turns > max_turn_deg + 1e-6
    return {"t": t, "r": r, "coarse": success(t, r, *COARSE), "rule": success(t, r, *RULE) & ~broke, "broke": broke}


def plan_path(
    pth: _Path, actloc: M.ActLocMethod | None, others: list[M.Method], cfg: PlanEvalConfig, tables: dict, lam: float, budget: int | None = None
) -> tuple[dict, dict]:
    """Every planner's cells for one path and its planning seconds per waypoint. The local planners score ``budget``
    views per waypoint; None: as many as LWL scores in ActLoc's time on this path (returned as lwl_budget_views)."""
    L, pc = pth.level, cfg.plan
    n = len(L.waypoints)
    cells, secs = {}, {}
    if actloc is not None:
        t0 = time.perf_counter()
        prob = np.stack([actloc.probabilities(L, w) for w in range(n)])
        infer = (time.perf_counter() - t0) / n
        for name, fn in (
            ("actloc_dp", lambda: P.viterbi(prob, tables["turn"], pc.max_turn_deg, tables["steps"], pc.viterbi_lam)),
            ("actloc_greedy", lambda: P.greedy(prob, tables["steps"], pc.lam)),
            ("actloc_mahalanobis", lambda: P.greedy(prob, tables["maha"], lam)),
        ):
            t0 = time.perf_counter()
            cells[name] = fn()
            secs[name] = infer + (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    cells["forward_facing"] = P.forward_facing(pth.tangents, L.grid)
    secs["forward_facing"] = (time.perf_counter() - t0) / n
    lwl = next((m for m in others if m.name == "lwl"), None)
    if budget is None and lwl is not None and "actloc_dp" in secs:  # as many views as LWL scores in ActLoc's time (at least one)
        budget = max(1, int(secs["actloc_dp"] / _seconds_per_view(lwl, L)))
    secs["lwl_budget_views"] = budget
    for m in others:
        t0 = time.perf_counter()
        got = local_planner(m, L, tables["turn"], pc.max_turn_deg, budget)
        for name, c in got.items():
            cells[f"{name}_local"] = c
            secs[f"{name}_local"] = (time.perf_counter() - t0) / n / len(got)
    hits = success(L.t_err, L.r_err, *RULE).astype(np.float64)
    cells["oracle"] = P.viterbi(hits, tables["turn"], pc.max_turn_deg)
    cells["oracle_coarse"] = success(L.t_err, L.r_err, *COARSE).reshape(n, -1).argmax(1)  # 5 m / 10 deg has no turn rule
    secs["oracle"] = 0.0
    return cells, secs


@functools.lru_cache(maxsize=8)
def _tables(rows: int, cols: int, sigma_pitch_deg: float, sigma_yaw_deg: float) -> dict:
    """The per-grid cell-to-cell matrices every planner reads, made once per grid."""
    g = Grid(rows, cols)
    return {"turn": P.turn_angles(g), "steps": P.cell_steps(g), "maha": P.mahalanobis(g, sigma_pitch_deg, sigma_yaw_deg)}


def tables(grid: Grid, plan: P.PlanConfig) -> dict:
    return _tables(grid.rows, grid.cols, plan.sigma_pitch_deg, plan.sigma_yaw_deg)


def tune_lambda(paths: list[_Path], actloc: M.ActLocMethod, cfg: PlanEvalConfig) -> dict:
    """λ of the Mahalanobis planner by success at the released rule on the val split's paths."""
    if not paths:
        return {"lambda": cfg.plan.mahalanobis_lam, "tuned_on": None, "success": {}}
    got: dict[float, list] = {lam: [] for lam in cfg.lambdas}
    for pth in paths:
        L = pth.level
        tb = tables(L.grid, cfg.plan)
        prob = np.stack([actloc.probabilities(L, w) for w in range(len(L.waypoints))])
        for lam in cfg.lambdas:
            c = P.greedy(prob, tb["maha"], lam)
            got[lam].append(frame_outcomes(c, L.t_err, L.r_err, tb["turn"], cfg.plan.max_turn_deg)["rule"])
    rate = {lam: float(np.concatenate(v).mean()) for lam, v in got.items()}
    return {"lambda": max(rate, key=lambda k: (rate[k], -k)), "tuned_on": cfg.val_split, "success": {str(k): v for k, v in rate.items()}}


def evaluate(root: Path | Version, version: str | None, checkpoint: Path | None, cfg: PlanEvalConfig = PlanEvalConfig(), progress=None) -> dict:
    """Plan every test path with every planner; success, errors, violations and ms per waypoint, with intervals (of a
    ``Version`` already open, or ``root`` and ``version`` to open)."""
    v = opened(root, version)
    version = v.name
    manifest = v.manifest
    test = list(split_paths(v, cfg.split, cfg))
    if not test:
        raise InputError(f"version {version}", f"has no paths in split {cfg.split!r}", "Build it with paths (actloc build --paths N).")
    actloc = M.ActLocMethod.load(checkpoint, cfg.device) if checkpoint else None
    if actloc is not None:
        M.check_unseen(actloc, checkpoint, manifest, cfg.split)
        actloc.count_weight = registry.count_weight_of(checkpoint, cfg.plan.count_weight)
    ev = EvalConfig(levels=cfg.levels, lwl_epochs=cfg.lwl_epochs, max_reproj_error_px=cfg.max_reproj_error_px, seed=cfg.seed)
    lwl = fit_source(v, cfg.lwl_root, cfg.lwl_version, cfg.split, ev.train_split)
    lwl_manifest = lwl.manifest
    others, fits = [], {}
    if lwl_manifest["splits"].get(ev.train_split):  # the registered methods, fitted on the LWL version's train/val splits
        others = M.baselines(cfg.methods)
        data = ev.fit_data(lwl)
        fits = {m.name: m.fit(data) for m in others}
    lwl_info = fits.get("lwl", {})
    tuned = tune_lambda(list(split_paths(v, cfg.val_split, cfg)), actloc, cfg) if actloc is not None else {"lambda": None}
    lam = tuned["lambda"] if tuned["lambda"] is not None else cfg.plan.mahalanobis_lam
    frames: dict[str, dict[str, list]] = {}
    secs: dict[str, list] = {}
    scene_of: list[str] = []
    per_path = []
    budget = cfg.lwl_budget_views
    for pth in progress(test) if progress else test:
        L = pth.level
        tb = tables(L.grid, cfg.plan)
        cells, s = plan_path(pth, actloc, others, cfg, tb, lam, budget)
        budget = s.get("lwl_budget_views")  # measured on the first path, kept for the rest
        scene_of += [L.scene_id] * len(L.waypoints)
        row = {"scene": L.scene_id, "level": L.level, "path": pth.path, "frames": len(L.waypoints), "methods": {}}
        coarse_oracle = cells.pop("oracle_coarse")
        for name, c in cells.items():
            o = frame_outcomes(c, L.t_err, L.r_err, tb["turn"], cfg.plan.max_turn_deg)
            if name == "oracle":  # each rule's oracle on its own (errors: of the 5 m / 10 deg one, as they are averaged there)
                oc = frame_outcomes(coarse_oracle, L.t_err, L.r_err, tb["turn"], cfg.plan.max_turn_deg)
                o |= {k: oc[k] for k in ("coarse", "t", "r")}
            for k, outcome in o.items():
                frames.setdefault(name, {}).setdefault(k, []).append(outcome)
            secs.setdefault(name, []).append(s[name])
            row["methods"][name] = {COARSE_KEY: float(o["coarse"].mean()), RULE_KEY: float(o["rule"].mean()), "cells": c.tolist()}
        per_path.append(row)
    scenes = np.array(scene_of)
    draws = scene_bootstrap(scenes, cfg.bootstrap_reps, cfg.seed)
    methods, ci, paired, per_scene = {}, {}, {}, {}
    cat = {m: {k: np.concatenate(v) for k, v in f.items()} for m, f in frames.items()}
    for m, f in cat.items():
        ok = f["coarse"]
        methods[m] = {
            "success": {COARSE_KEY: float(ok.mean()), RULE_KEY: float(f["rule"].mean())},
            "t_err_m": float(np.nanmean(f["t"][ok])) if ok.any() else float("nan"),
            "r_err_deg": float(np.nanmean(f["r"][ok])) if ok.any() else float("nan"),
            "turns_over_limit": int(f["broke"].sum()),  # frames turning more than config.max_turn_deg
            "ms_per_waypoint": round(1000 * float(np.mean(secs[m])), 3),
        }
        ci[m] = {k: list(interval(f[src].astype(np.float64), draws)) for k, src in ((COARSE_KEY, "coarse"), (RULE_KEY, "rule"))}
        for sc in np.unique(scenes):
            sel = scenes == sc
            per_scene.setdefault(str(sc), {})[m] = {COARSE_KEY: float(f["coarse"][sel].mean()), RULE_KEY: float(f["rule"][sel].mean())}
    ref = REFERENCE if REFERENCE in cat else None
    if ref:
        for m, f in cat.items():
            if m != ref:
                paired[m] = {
                    k: paired_difference(cat[ref][src].astype(np.float64), f[src].astype(np.float64), draws)
                    for k, src in ((COARSE_KEY, "coarse"), (RULE_KEY, "rule"))
                }  # ActLoc's planner minus the method
    return {
        "version": version,
        "split": cfg.split,
        "checkpoint": str(checkpoint) if checkpoint else None,
        "levels": list(cfg.levels),
        "paths": len({(p["scene"], p["path"]) for p in per_path}),
        "frames": int(len(scenes)),  # path waypoints x evaluated levels
        "lwl_budget_views": budget,
        "lwl_budget_given": cfg.lwl_budget_views is not None,
        "methods": methods,
        "ci": ci,
        "paired": paired,
        "reference": ref,
        "per_scene": per_scene,
        "per_path": per_path,
        "mahalanobis": tuned | {"covariance_deg": [cfg.plan.sigma_pitch_deg, cfg.plan.sigma_yaw_deg]},
        "lwl": lwl_info,
        "fits": {k: v for k, v in fits.items() if v and k != "lwl"},
        "config": {
            "max_turn_deg": cfg.plan.max_turn_deg,
            "greedy_lambda": cfg.plan.lam,
            "viterbi_lambda": cfg.plan.viterbi_lam,
            "count_weight": None if actloc is None else actloc.count_weight,
        },
        "provenance": provenance.record(v, [checkpoint] if checkpoint else [])
        | {"lwl_dataset": provenance.record(lwl) | {"cache_key": lwl_info.get("cache_key")}},
    }


def has_paths(v: Version, split: str = "test") -> bool:
    return any(ShardArrays(d).has_paths for d in v.shards(split))


def config(**kw) -> PlanEvalConfig:
    """PlanEvalConfig from flat settings (CLI / flow): PlanConfig fields go into ``plan``."""
    plan_names = set(P.PlanConfig.__dataclass_fields__)
    plan = replace(P.PlanConfig(), **{k: v for k, v in kw.items() if k in plan_names and v is not None})
    rest = {k: (tuple(v) if isinstance(v, list) else v) for k, v in kw.items() if k not in plan_names and v is not None}
    return PlanEvalConfig(plan=plan, **rest)
