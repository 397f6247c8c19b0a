"""The paper's baselines, each scoring every LocMap cell of a waypoint from the same map inputs.

- max_visibility: landmarks inside the candidate view's frustum within range;
- FIF: Fisher information of the landmarks' bearing vectors about the camera position (min eigenvalue,
  determinant or trace of the 3x3 information matrix);
- LWL: per view, the image in 30 x 30 bins, per bin the mean pixel position and the mean camera-frame
  point of the landmarks projecting there (5 x 900 = 4500-D), an MLP 4500 -> 300 -> 300 -> 1 trained
  with BCE (label: success at 0.05 m / 0.4 deg) on the training split, applied one viewpoint at a time.
Random is scored exactly as an expectation in model.metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from pipeline.geometry import VIEW_MIN_DEPTH_M as MIN_DEPTH_M
from pipeline.geometry import VIEW_RANGE_M as MAX_RANGE_M
from pipeline.geometry import Grid, Intrinsics, frustum_counts, pose_from_view


@dataclass
class View:
    """Landmarks seen by one candidate view: pixels (n, 2) and camera-frame points (n, 3)."""

    uv: np.ndarray
    pc: np.ndarray


def project(xyz: np.ndarray, x: np.ndarray, yaw: float, pitch: float, K: Intrinsics, max_range: float = MAX_RANGE_M) -> View:
    R, t = pose_from_view(x, yaw, pitch)
    pc = xyz @ R.T + t
    z = pc[:, 2]
    ok = (z > MIN_DEPTH_M) & (np.linalg.norm(pc, axis=1) <= max_range)
    pc = pc[ok]
    uv = np.column_stack([K.fx * pc[:, 0] / pc[:, 2] + K.cx, K.fy * pc[:, 1] / pc[:, 2] + K.cy])
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < K.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < K.height - 0.5)
    return View(uv[inside], pc[inside])


def views(xyz: np.ndarray, x: np.ndarray, grid: Grid, K: Intrinsics):
    for i, j, yaw, pitch in grid.cells():
        yield i, j, project(xyz, x, yaw, pitch, K)


def max_visibility(xyz: np.ndarray, x: np.ndarray, grid: Grid, K: Intrinsics) -> np.ndarray:
    return frustum_counts(xyz, x, grid, K).astype(np.float32)


def fisher_information(pc: np.ndarray) -> np.ndarray:
    """3x3 information about the camera position from unit-bearing observations: sum (I - b bT) / d^2."""
    d = np.linalg.norm(pc, axis=1, keepdims=True)
    b = pc / np.maximum(d, 1e-9)
    w = 1.0 / np.maximum(d[:, 0], 1e-9) ** 2
    return (w[:, None, None] * (np.eye(3)[None] - b[:, :, None] * b[:, None, :])).sum(0) if len(pc) else np.zeros((3, 3))


FIF_SCORES = {
    "min_eig": lambda F: float(np.linalg.eigvalsh(F)[0]),
    "det": lambda F: float(np.linalg.det(F)),
    "trace": lambda F: float(np.trace(F)),
}


def fif(xyz: np.ndarray, x: np.ndarray, grid: Grid, K: Intrinsics) -> dict[str, np.ndarray]:
    """All three FIF scores at once (one projection per cell); the evaluation reports the best, as the paper does."""
    out = {k: np.zeros((grid.rows, grid.cols), np.float64) for k in FIF_SCORES}
    for i, j, v in views(xyz, x, grid, K):
        F = fisher_information(v.pc)
        for k, f in FIF_SCORES.items():
            out[k][i, j] = f(F)
    return out


# ------------------------------------------------------------------------------------------------- LWL
LWL_BINS = 30
LWL_THRESHOLD = (0.05, 0.4)


def lwl_features(v: View, K: Intrinsics, bins: int = LWL_BINS) -> np.ndarray:
    """(5 * bins * bins,) per bin: mean u, v (normalised to [0, 1]) and mean camera-frame x, y, z; empty bins are 0."""
    f = np.zeros((bins * bins, 5), np.float32)
    if len(v.uv):
        bu = np.clip((v.uv[:, 0] + 0.5) * bins // K.width, 0, bins - 1).astype(int)
        bv = np.clip((v.uv[:, 1] + 0.5) * bins // K.height, 0, bins - 1).astype(int)
        b = bv * bins + bu
        count = np.bincount(b, minlength=bins * bins).astype(np.float32)
        vals = np.column_stack([v.uv[:, 0] / K.width, v.uv[:, 1] / K.height, v.pc])
        for c in range(5):
            f[:, c] = np.bincount(b, weights=vals[:, c], minlength=bins * bins) / np.maximum(count, 1)
    return f.T.reshape(-1)  # channel-major: 900 u, 900 v, 900 x, 900 y, 900 z


class LWL(nn.Module):
    """LWL's MLP over the binned projection, with the standardisation of its inputs (from the training views) built in."""

    def __init__(self, inputs: int = 5 * LWL_BINS * LWL_BINS, hidden: int = 300, dropout: float = 0.3):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(inputs, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, 1)
        )  # fmt: skip
        self.register_buffer("mean", torch.zeros(inputs))
        self.register_buffer("std", torch.ones(inputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std)[:, 0]


def train_lwl(
    features: np.ndarray,
    labels: np.ndarray,
    val_features: np.ndarray | None = None,
    val_labels: np.ndarray | None = None,
    epochs: int = 300,
    patience: int = 15,
    lr: float = 1e-4,
    batch: int = 256,
    seed: int = 0,
) -> tuple[LWL, dict]:
    """As LWL's reference trains it: standardised features, dropout, positives and negatives balanced in the loss,
    Adam 1e-4, up to ``epochs`` with early stopping on the validation views' loss (the best epoch is kept)."""
    torch.manual_seed(seed)
    X, y = torch.from_numpy(np.asarray(features, np.float32)), torch.from_numpy(np.asarray(labels, np.float32))
    m = LWL(X.shape[1])
    m.mean.copy_(X.mean(0))
    m.std.copy_(X.std(0).clamp_min(1e-6))
    pos = float(y.sum())
    pos_weight = torch.tensor((len(y) - pos) / max(pos, 1.0))  # balance: positives weigh what negatives do
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    opt = torch.optim.Adam(m.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    has_val = val_features is not None and len(val_features) > 0
    if has_val:
        Xv, yv = torch.from_numpy(np.asarray(val_features, np.float32)), torch.from_numpy(np.asarray(val_labels, np.float32))
    best, best_state, best_epoch, epoch = float("inf"), None, -1, -1
    for epoch in range(epochs):
        m.train()
        for idx in torch.randperm(len(X), generator=g).split(batch):
            loss = loss_fn(m(X[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        if not has_val:
            continue
        m.eval()
        with torch.inference_mode():
            val = float(loss_fn(m(Xv), yv))
        if val < best:
            best, best_epoch, best_state = val, epoch, {k: v.clone() for k, v in m.state_dict().items()}
        elif epoch - best_epoch >= patience:
            break
    if best_state is not None:
        m.load_state_dict(best_state)
    return m.eval(), {"epochs_run": epoch + 1, "best_epoch": best_epoch if has_val else epoch, "val_loss": best if has_val else None}


def lwl_scores(m: LWL, xyz: np.ndarray, x: np.ndarray, grid: Grid, K: Intrinsics) -> np.ndarray:
    """One viewpoint at a time, as LWL is used: project, bin, run the MLP."""
    out = np.zeros((grid.rows, grid.cols), np.float32)
    with torch.inference_mode():
        for i, j, v in views(xyz, x, grid, K):
            out[i, j] = float(m(torch.from_numpy(lwl_features(v, K))[None])[0])
    return out
