"""The paper's baselines, each scoring every LocMap cell of a waypoint from the same map inputs.

- max_visibility: landmarks inside the candidate view's frustum within range;
- FIF: Fisher information of the landmarks' observations about the camera (min eigenvalue, determinant or trace),
  in two forms: the 6x6 information of the full pose from the projection Jacobians, as the Fisher information field
  defines it (Zhang & Scaramuzza, RSS 2019), and the 3x3 information of the position from unit bearings; the variant
  (form and score) is chosen on the val split;
- LWL: per view, the image in 30 x 30 bins, per bin the mean pixel position and the mean camera-frame
  point of the landmarks projecting there (5 x 900 = 4500-D), an MLP 4500 -> 300 -> 300 -> 1 trained
  with BCE (label: success at 0.05 m / 0.4 deg, the reference's; also at the headline threshold) on the training
  split, applied one viewpoint at a time.
Random is scored exactly as an expectation in model.metrics.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline.atomic import write_with
from pipeline.frustum import frustum_counts
from pipeline.geometry import VIEW_RANGE_M as MAX_RANGE_M
from pipeline.geometry import Grid, Intrinsics, in_view, pixels, pose_from_view


@dataclass
class View:
    """Landmarks seen by one candidate view: pixels (n, 2) and camera-frame points (n, 3)."""

    uv: np.ndarray
    pc: np.ndarray


def project(xyz: np.ndarray, x: np.ndarray, yaw: float, pitch: float, K: Intrinsics, max_range: float = MAX_RANGE_M) -> View:
    R, t = pose_from_view(x, yaw, pitch)
    pc = np.asarray(xyz, np.float64) @ R.T + t
    pc = pc[in_view(pc, K, max_range)]
    return View(pixels(pc, K), pc)


def views(xyz: np.ndarray, x: np.ndarray, grid: Grid, K: Intrinsics, cells: np.ndarray | None = None):
    """(row, col, View) of every cell (or of the flat ``cells``), row-major."""
    every = grid.cells()
    for c in range(len(every)) if cells is None else cells:
        i, j, yaw, pitch = every[c]
        yield i, j, project(xyz, x, yaw, pitch, K)


def max_visibility(xyz: np.ndarray, x: np.ndarray, grid: Grid, K: Intrinsics) -> np.ndarray:
    return frustum_counts(xyz, x, grid, K).astype(np.float32)


def fisher_information(pc: np.ndarray) -> np.ndarray:
    """3x3 information about the camera position from unit-bearing observations: sum (I - b bT) / d^2."""
    d = np.linalg.norm(pc, axis=1, keepdims=True)
    b = pc / np.maximum(d, 1e-9)
    w = 1.0 / np.maximum(d[:, 0], 1e-9) ** 2
    return (w[:, None, None] * (np.eye(3)[None] - b[:, :, None] * b[:, None, :])).sum(0) if len(pc) else np.zeros((3, 3))


def pose_information(pc: np.ndarray) -> np.ndarray:
    """6x6 information about the camera pose (translation, rotation) from the normalised image coordinates of
    camera-frame points, unit pixel noise: sum J^T J with J = d(x/z, y/z)/dp . [I | -[p]x] (the FIF's form)."""
    if not len(pc):
        return np.zeros((6, 6))
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    iz = 1.0 / z
    Jp = np.zeros((len(pc), 2, 3))
    Jp[:, 0, 0], Jp[:, 0, 2], Jp[:, 1, 1], Jp[:, 1, 2] = iz, -x * iz**2, iz, -y * iz**2
    skew = np.zeros((len(pc), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -z, y, -x
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = z, -y, x
    J = np.concatenate([Jp, -Jp @ skew], axis=2)  # (n, 2, 6)
    return np.einsum("nki,nkj->ij", J, J)


def _logdet(F: np.ndarray) -> float:
    sign, val = np.linalg.slogdet(F)
    return float(val) if sign > 0 else -np.inf


FIF_SCORES = {  # variant -> (information matrix, score of it)
    "min_eig": (fisher_information, lambda F: float(np.linalg.eigvalsh(F)[0])),
    "det": (fisher_information, lambda F: float(np.linalg.det(F))),
    "trace": (fisher_information, lambda F: float(np.trace(F))),
    "pose_min_eig": (pose_information, lambda F: float(np.linalg.eigvalsh(F)[0])),
    "pose_logdet": (pose_information, _logdet),
    "pose_trace": (pose_information, lambda F: float(np.trace(F))),
}


def fif(xyz: np.ndarray, x: np.ndarray, grid: Grid, K: Intrinsics, cells: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every FIF variant at once (one projection per cell): (rows, cols) grids, or (len(cells),) for the flat ``cells``."""
    n = grid.rows * grid.cols if cells is None else len(cells)
    out = {k: np.zeros(n, np.float64) for k in FIF_SCORES}
    forms = {fn for fn, _ in FIF_SCORES.values()}
    for at, (_, _, v) in enumerate(views(xyz, x, grid, K, cells)):
        F = {fn: fn(v.pc) for fn in forms}
        for k, (fn, score) in FIF_SCORES.items():
            out[k][at] = score(F[fn])
    return {k: g.reshape(grid.rows, grid.cols) for k, g in out.items()} if cells is None else out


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


LWL_NOISE = (1.0, 0.02)  # training noise of the reference: 1 px on the pixel means, 2 cm on the point means


class LWL(nn.Module):
    """LWL's MLP over the binned projection, as its reference builds it: each of the 5 channels standardised over the
    occupied bins of the training views (empty bins stay at 0, the channel's mean), dropout on the input and on each
    hidden layer."""

    def __init__(self, bins: int = LWL_BINS, hidden: int = 300, dropout: float = 0.5):
        super().__init__()
        self.bins = bins
        d = nn.Dropout(dropout)
        self.net = nn.Sequential(d, nn.Linear(5 * bins * bins, hidden), nn.ReLU(), d, nn.Linear(hidden, hidden), nn.ReLU(), d, nn.Linear(hidden, 1))
        self.register_buffer("mean", torch.zeros(5))
        self.register_buffer("std", torch.ones(5))

    def standardise(self, x: torch.Tensor) -> torch.Tensor:
        f = x.reshape(len(x), 5, -1)
        occupied = f[:, 4:5] > 0  # a bin holds a point iff its mean depth is > 0 (points are >= 0.1 m deep)
        return ((f - self.mean[:, None]) / self.std[:, None] * occupied).flatten(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.standardise(x))[:, 0]


def channel_stats(X: np.ndarray, chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std over the occupied bins of binned views (N, 5 * bins^2), streamed in chunks."""
    s, s2, n = np.zeros(5), np.zeros(5), 0.0
    for k in range(0, len(X), chunk):
        f = np.asarray(X[k : k + chunk], np.float64).reshape(-1, 5, X.shape[1] // 5)
        occ = f[:, 4] > 0
        s += (f * occ[:, None]).sum(axis=(0, 2))
        s2 += (f**2 * occ[:, None]).sum(axis=(0, 2))
        n += occ.sum()
    mean = s / max(n, 1.0)
    return mean, np.sqrt(np.maximum(s2 / max(n, 1.0) - mean**2, 1e-12))


def _noisy(x: torch.Tensor, std: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Gaussian noise of ``std`` (5,) per channel on the occupied bins."""
    f = x.reshape(len(x), 5, -1)
    occupied = f[:, 4:5] > 0
    return (f + torch.randn(f.shape, generator=g) * std[None, :, None] * occupied).flatten(1)


def train_lwl(
    features: np.ndarray,
    labels: np.ndarray,
    val: tuple[np.ndarray, np.ndarray] | None = None,
    K: Intrinsics | None = None,
    epochs: int = 300,
    patience: int = 10,
    lr: float = 1e-4,
    batch: int = 256,
    seed: int = 0,
    noise: tuple[float, float] = LWL_NOISE,
    resume: Path | None = None,
) -> tuple[LWL, dict]:
    """As LWL's reference trains it: channels standardised over occupied bins, dropout 0.5, 1 px / 2 cm noise on the
    inputs, positives and negatives balanced in the loss, Adam 1e-4. The epoch kept is the one with the best val
    selection success (``val``: the val views, cell-major per waypoint, and whether each succeeds at the headline
    threshold, (waypoints, cells)), the rule ActLoc's checkpoint is chosen by; training stops ``patience`` epochs
    after it. ``resume``: a file the whole training state is written to (atomically) after every epoch and read back
    from on the next call, so a killed training (an hour at 40 homes) loses one epoch at most and ends with the
    weights an uninterrupted one ends with."""
    torch.manual_seed(seed)
    X, y = torch.from_numpy(np.asarray(features, np.float32)), torch.from_numpy(np.asarray(labels, np.float32))
    bins = int(round((X.shape[1] / 5) ** 0.5))
    m = LWL(bins)
    mean, std = channel_stats(features)
    m.mean.copy_(torch.from_numpy(mean))
    m.std.copy_(torch.from_numpy(std))
    K = K or Intrinsics()
    px, metres = noise
    noise_std = torch.tensor([px / K.width, px / K.height, metres, metres, metres], dtype=torch.float32)
    pos = float(y.sum())
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=torch.tensor((len(y) - pos) / max(pos, 1.0)))  # positives weigh what negatives do
    opt = torch.optim.Adam(m.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    s = {"best": -1.0, "best_state": None, "best_epoch": -1, "epoch": -1, "history": [], "stopped": False}
    same = {"views": len(X), "dims": X.shape[1], "positives": pos, "lr": lr, "batch": batch, "seed": seed, "patience": patience, "noise": list(noise)}
    if resume is not None and Path(resume).is_file():
        saved = torch.load(resume, weights_only=False)
        if saved["same"] == same:  # another training's state (other data or settings) is not resumed: it starts afresh
            m.load_state_dict(saved["model"])
            opt.load_state_dict(saved["opt"])
            torch.set_rng_state(saved["torch_rng"])
            g.set_state(saved["generator"])
            s = saved["progress"]
    for epoch in range(s["epoch"] + 1, epochs):
        if s["stopped"]:
            break
        m.train()
        for idx in torch.randperm(len(X), generator=g).split(batch):
            loss = loss_fn(m(_noisy(X[idx], noise_std, g)), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        s["epoch"] = epoch
        if val is not None and len(val[1]):
            score = val_selection_success(m, *val)
            s["history"].append(round(score, 4))
            if score > s["best"]:
                s["best"], s["best_epoch"], s["best_state"] = score, epoch, {k: v.clone() for k, v in m.state_dict().items()}
            elif epoch - s["best_epoch"] >= patience:
                s["stopped"] = True
        if resume is not None:
            state = {"same": same, "model": m.state_dict(), "opt": opt.state_dict(), "torch_rng": torch.get_rng_state(),
                     "generator": g.get_state(), "progress": s}  # fmt: skip
            write_with(Path(resume), lambda f, state=state: torch.save(state, f))
    if s["best_state"] is not None:
        m.load_state_dict(s["best_state"])
    has_val = s["best_state"] is not None
    return m.eval(), {"epochs_run": s["epoch"] + 1, "best_epoch": s["best_epoch"] if has_val else s["epoch"],
                      "val_selection_success": s["best"] if has_val else None, "val_history": s["history"]}  # fmt: skip


def val_selection_success(m: LWL, features: np.ndarray, ok: np.ndarray, chunk: int = 8192) -> float:
    """Share of val waypoints whose best-scored view succeeds (ties: the tied views' share, as model.metrics scores)."""
    from .metrics import tied_hits

    m.eval()
    with torch.inference_mode():
        s = np.concatenate([m(torch.from_numpy(np.asarray(features[k : k + chunk], np.float32))).numpy() for k in range(0, len(features), chunk)])
    return float(tied_hits(s.reshape(ok.shape[0], 1, -1), ok).mean())


def view_features(xyz: np.ndarray, x: np.ndarray, grid: Grid, K: Intrinsics, cells: np.ndarray | None = None) -> np.ndarray:
    """(cells, 5 * bins^2) LWL's input of every cell's view at ``x`` (or of the flat ``cells``), row-major."""
    return np.stack([lwl_features(v, K) for _, _, v in views(xyz, x, grid, K, cells)])


def lwl_apply(m: LWL, feats: np.ndarray) -> np.ndarray:
    """LWL's score of each view (rows of ``view_features``), one view at a time, as LWL is used."""
    with torch.inference_mode():
        return np.array([float(m(torch.from_numpy(f)[None])[0]) for f in feats], np.float32)
