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
    idx = argmax_cells(scores)
    t = t_err.reshape(len(t_err), -1)[np.arange(len(idx)), idx]
    r = r_err.reshape(len(r_err), -1)[np.arange(len(idx)), idx]
    return {threshold_key(*th): float(success(t, r, *th).mean()) for th in thresholds}


def upper_bound(t_err: np.ndarray, r_err: np.ndarray, thresholds=THRESHOLDS) -> dict[str, float]:
    """Share of waypoints where any viewpoint succeeds: what a perfect selector reaches."""
    n = len(t_err)
    return {threshold_key(*th): float(success(t_err, r_err, *th).reshape(n, -1).any(1).mean()) for th in thresholds}


def random_expectation(t_err: np.ndarray, r_err: np.ndarray, thresholds=THRESHOLDS) -> dict[str, float]:
    """Expected success of a uniformly random viewpoint (exact, not sampled)."""
    n = len(t_err)
    return {threshold_key(*th): float(success(t_err, r_err, *th).reshape(n, -1).mean(1).mean()) for th in thresholds}
