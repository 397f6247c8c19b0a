"""Single-viewpoint selection metrics (paper Table 1 protocol) over stored error grids.

Every method scores the H x W grid of a waypoint; its argmax cell's stored localization error decides
success at each threshold. Failed localizations are NaN errors and never succeed.

Ties: where several cells share the best score (integer visibility counts, an all-zero FIF grid on a sparse map), the
method picks one of them uniformly at random, and a hit is its expectation: the share of the tied cells that succeed.
No fixed cell (cell 0 looks up and behind) is favoured, and the figure does not depend on a seed.
"""

from __future__ import annotations

import numpy as np

from pipeline.contract import THRESHOLDS, success, threshold_key


def best_cells(scores: np.ndarray) -> np.ndarray:
    """(N, H, W) -> (N, H*W) bool: the cells sharing the best score of each waypoint (NaN scores never win)."""
    s = np.where(np.isnan(scores), -np.inf, np.asarray(scores, np.float64)).reshape(len(scores), -1)
    return s == s.max(axis=1, keepdims=True)


def argmax_cells(scores: np.ndarray, seed: int = 0) -> np.ndarray:
    """(N, H, W) -> (N,) flat index of a best cell; among ties one drawn uniformly (seeded), never a fixed one."""
    best = best_cells(scores)
    rng = np.random.default_rng(seed)
    pick = rng.random(best.shape) * best  # the largest draw among the tied cells (non-tied cells score 0)
    return pick.argmax(axis=1)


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
    """(N,) whether the argmax viewpoint of waypoint n succeeds at ``threshold`` (with ties, the share of the tied
    cells that do): the per-waypoint form of selection_success."""
    return tied_hits(scores, success(t_err, r_err, *threshold))


def tied_hits(scores: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(N,) the share of each waypoint's best-scored cells that succeed (``ok``: (N, ...) bool per cell): 0 or 1
    without a tie, the tied cells' share with one."""
    best = best_cells(scores)
    ok = np.asarray(ok, bool).reshape(len(best), -1)
    return (ok & best).sum(1) / best.sum(1)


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
