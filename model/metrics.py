"""Single-viewpoint selection metrics (paper Table 1 protocol) over stored error grids.

Every method scores the H x W grid of a waypoint; its argmax cell's stored localization error decides
success at each threshold. Failed localizations are NaN errors and never succeed.
"""

from __future__ import annotations

import numpy as np

from pipeline.contract import THRESHOLDS, success, threshold_key


def argmax_cells(scores: np.ndarray) -> np.ndarray:
    """(N, H, W) -> (N,) flat index of the best cell (NaN scores never win; ties: the first)."""
    s = np.where(np.isnan(scores), -np.inf, scores).reshape(len(scores), -1)
    return s.argmax(axis=1)


def selection_success(scores: np.ndarray, t_err: np.ndarray, r_err: np.ndarray, thresholds=THRESHOLDS) -> dict[str, float]:
    return {threshold_key(*th): float(selection_hits(scores, t_err, r_err, th).mean()) for th in thresholds}


def upper_bound(t_err: np.ndarray, r_err: np.ndarray, thresholds=THRESHOLDS) -> dict[str, float]:
    """Share of waypoints where any viewpoint succeeds: what a perfect selector reaches."""
    return {threshold_key(*th): float(oracle_hits(t_err, r_err, th).mean()) for th in thresholds}


def random_expectation(t_err: np.ndarray, r_err: np.ndarray, thresholds=THRESHOLDS) -> dict[str, float]:
    """Expected success of a uniformly random viewpoint (exact, not sampled)."""
    return {threshold_key(*th): float(random_hits(t_err, r_err, th).mean()) for th in thresholds}


# ------------------------------------------------------------------------ per waypoint, and uncertainty
def selection_hits(scores: np.ndarray, t_err: np.ndarray, r_err: np.ndarray, threshold: tuple[float, float]) -> np.ndarray:
    """(N,) 1.0 where the argmax viewpoint of waypoint n succeeds at ``threshold``: the per-waypoint form of selection_success."""
    idx = argmax_cells(scores)
    t = t_err.reshape(len(t_err), -1)[np.arange(len(idx)), idx]
    r = r_err.reshape(len(r_err), -1)[np.arange(len(idx)), idx]
    return success(t, r, *threshold).astype(np.float64)


def random_hits(t_err: np.ndarray, r_err: np.ndarray, threshold: tuple[float, float]) -> np.ndarray:
    """(N,) a random viewpoint's success probability per waypoint."""
    return success(t_err, r_err, *threshold).reshape(len(t_err), -1).mean(1)


def oracle_hits(t_err: np.ndarray, r_err: np.ndarray, threshold: tuple[float, float]) -> np.ndarray:
    """(N,) 1.0 where any viewpoint succeeds (the upper bound per waypoint)."""
    return success(t_err, r_err, *threshold).reshape(len(t_err), -1).any(1).astype(np.float64)


def scene_bootstrap(scenes: np.ndarray, reps: int = 2000, seed: int = 0) -> list[np.ndarray]:
    """Index draws of a two-level bootstrap: test scenes with replacement, then waypoints with replacement within each
    drawn scene. Waypoints of one scene are correlated (one map, one room layout), so scenes are the unit of
    uncertainty; every method is resampled with the same draws, which makes differences between methods paired."""
    rng = np.random.default_rng(seed)
    groups = [np.flatnonzero(scenes == s) for s in np.unique(scenes)]
    draws = []
    for _ in range(reps):
        picked = rng.integers(0, len(groups), len(groups))
        draws.append(np.concatenate([rng.choice(groups[g], len(groups[g])) for g in picked]))
    return draws


def interval(values: np.ndarray, draws: list[np.ndarray], level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the mean of ``values`` (N,) over bootstrap draws."""
    means = np.array([values[d].mean() for d in draws])
    lo, hi = np.percentile(means, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def paired_difference(a: np.ndarray, b: np.ndarray, draws: list[np.ndarray], level: float = 0.95) -> dict[str, float]:
    """mean(a - b) over the same waypoints and its interval: ``a`` is better where low > 0, worse where high < 0."""
    lo, hi = interval(a - b, draws, level)
    return {"difference": float((a - b).mean()), "low": lo, "high": hi}
