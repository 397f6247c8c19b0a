"""Viewpoint planning along a path with LocMaps (paper §3.3): at every waypoint pick one grid cell (yaw, pitch).

Every planner takes per-waypoint scores ``P`` (T, H, W) — the model's P(success), or stored hits for the oracle —
and returns the chosen flat cell index per waypoint (T,). Smoothness is measured on the camera's rotation: the
angle between consecutive frames' orientations (roll 0), which is what the released benchmark limits to 30°.

- ``greedy``: the released planner, argmax of P - λ·d with d = |Δrow| + min(|Δcol|, W - |Δcol|) (λ = 0.02).
- ``mahalanobis``: the paper's form, argmax of P - λ·D with D the Mahalanobis distance of (Δpitch, Δyaw) to the
  previous viewpoint under a diagonal covariance (σ_pitch, σ_yaw) in degrees; λ is tuned on val.
- ``viterbi``: exact dynamic programming over the whole path under the scoring rule itself: a frame counts only
  when it turns ≤ ``max_turn_deg`` from the previous one, so the reward of a frame is P·[turn ≤ limit], every
  transition allowed (a planner may give up one frame to jump to a better region), minus λ·Σ D. With P = stored hits
  and λ = 0 it is the oracle: the most frames any planner can get right under the rule.
- ``forward_facing``: the yaw cell nearest the path tangent, pitch nearest 0°.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import Grid, world_from_cam_rotation

RELEASED_LAMBDA = 0.02
MAX_TURN_DEG = 30.0


@dataclass(frozen=True)
class PlanConfig:
    lam: float = RELEASED_LAMBDA  # greedy's λ (cells)
    mahalanobis_lam: float = 0.1  # λ of the paper's form; tune on val (model.evaluation.plan_evaluate.tune_lambda)
    sigma_pitch_deg: float = 20.0  # covariance of the Mahalanobis distance: diag(σ_pitch², σ_yaw²)
    sigma_yaw_deg: float = 40.0  # yaw turns are cheaper than tilting: a robot turns, its camera rarely tilts
    viterbi_lam: float = 0.0  # smoothness weight inside the hard limit
    max_turn_deg: float = MAX_TURN_DEG
    count_weight: float | None = (
        None  # ActLoc's test-time count weight (model.methods.methods.count_weighted); None: the checkpoint's own (registry.count_weight_of)
    )


def cell_rotations(grid: Grid) -> np.ndarray:
    """(H*W, 3, 3) world_from_cam of every cell, row-major."""
    return np.stack([world_from_cam_rotation(y, p) for _, _, y, p in grid.cells()])


def turn_angles(grid: Grid) -> np.ndarray:
    """(H*W, H*W) rotation angle in degrees between the camera orientations of any two cells."""
    R = cell_rotations(grid)
    tr = np.einsum("aij,bij->ab", R, R)  # trace(Ra^T Rb)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def cell_steps(grid: Grid) -> np.ndarray:
    """(H*W, H*W) the released planner's d = |Δrow| + min(|Δcol|, W - |Δcol|)."""
    r, c = np.divmod(np.arange(grid.rows * grid.cols), grid.cols)
    dc = np.abs(c[:, None] - c[None, :])
    return np.abs(r[:, None] - r[None, :]) + np.minimum(dc, grid.cols - dc)


def mahalanobis(grid: Grid, sigma_pitch_deg: float, sigma_yaw_deg: float) -> np.ndarray:
    """(H*W, H*W) Mahalanobis distance of (Δpitch, wrapped Δyaw) under diag(σ_pitch², σ_yaw²)."""
    r, c = np.divmod(np.arange(grid.rows * grid.cols), grid.cols)
    dp = (r[:, None] - r[None, :]) * grid.pitch_step_deg
    dc = np.abs(c[:, None] - c[None, :])
    dy = np.minimum(dc, grid.cols - dc) * grid.yaw_step_deg
    return np.sqrt((dp / sigma_pitch_deg) ** 2 + (dy / sigma_yaw_deg) ** 2)


def _flat(P: np.ndarray) -> np.ndarray:
    P = np.asarray(P, np.float64)
    if P.ndim != 3:
        raise ValueError(f"scores must be (T, H, W), got {P.shape}")
    return P.reshape(len(P), -1)


def greedy(P: np.ndarray, distance: np.ndarray, lam: float, start: int | None = None) -> np.ndarray:
    """Waypoint by waypoint: argmax of P - λ·distance to the previous choice (the first: argmax P, or ``start``)."""
    S = _flat(P)
    out = np.empty(len(S), np.int64)
    prev = start
    for t, s in enumerate(S):
        prev = int(np.argmax(s if prev is None else s - lam * distance[prev]))
        out[t] = prev
    return out


def viterbi(
    P: np.ndarray, turn: np.ndarray, max_turn_deg: float = MAX_TURN_DEG, distance: np.ndarray | None = None, lam: float = 0.0, hard: bool = False
) -> np.ndarray:
    """The sequence maximising Σ_t P[t, c_t]·[turn[c_{t-1}, c_t] <= max_turn_deg] - λ Σ_t distance[c_{t-1}, c_t]
    (the first frame has no previous one and always counts). ``hard``: no turn past the limit at all, for a camera
    that physically cannot turn faster (``actloc plan``); staying put is always allowed, so it is never infeasible."""
    S = _flat(P)
    T, n = S.shape
    allowed = turn <= max_turn_deg + 1e-9  # (from, to)
    cost = lam * distance if distance is not None and lam else 0.0
    if hard:
        cost = cost + np.where(allowed, 0.0, np.inf)
    value = S[0].copy()
    back = np.zeros((T, n), np.int64)
    for t in range(1, T):
        cand = value[:, None] + S[t][None, :] * allowed - cost  # (from, to)
        back[t] = np.argmax(cand, axis=0)
        value = cand[back[t], np.arange(n)]
    out = np.empty(T, np.int64)
    out[-1] = int(np.argmax(value))
    for t in range(T - 1, 0, -1):
        out[t - 1] = back[t, out[t]]
    return out


def rule_score(P: np.ndarray, cells: np.ndarray, turn: np.ndarray, max_turn_deg: float = MAX_TURN_DEG) -> float:
    """Σ_t P[t, c_t]·[turn ≤ limit]: what ``viterbi`` maximises (with λ = 0), for any planner's cells."""
    S, cells = _flat(P), np.asarray(cells)
    ok = np.concatenate([[True], turn[cells[:-1], cells[1:]] <= max_turn_deg + 1e-9])
    return float((S[np.arange(len(cells)), cells] * ok).sum())


def forward_facing(tangents: np.ndarray, grid: Grid) -> np.ndarray:
    """The yaw cell nearest each tangent's heading, the pitch row nearest 0°."""
    t = np.asarray(tangents, np.float64)
    heading = np.degrees(np.arctan2(t[:, 1], t[:, 0]))
    dy = (heading[:, None] - grid.yaws()[None, :] + 180.0) % 360.0 - 180.0
    col = np.argmin(np.abs(dy), axis=1)
    row = int(np.argmin(np.abs(grid.pitches())))
    return row * grid.cols + col


def turns_along(cells: np.ndarray, turn: np.ndarray) -> np.ndarray:
    """(T-1,) rotation in degrees between consecutive chosen cells."""
    cells = np.asarray(cells)
    return turn[cells[:-1], cells[1:]]
