"""The ActLoc network in one file (the released inference architecture; see docs/architecture.md).

Two token streams per waypoint: map landmarks [xyz - x, rgb/255] (6-D) and map cameras [C - x, qwxyz]
(7-D). Each stream: linear embedding, a post-norm Transformer encoder without positional encoding
(the inputs are sets); then bidirectional cross-attention layers let each stream read the other;
masked mean pooling of each stream, concatenation and an MLP head give logits over the LocMap
grid: (B, classes, H, W). classes = 2 (localizes well / not) or 4 (error levels, the paper's appendix).
Ours, beyond the released model (``visibility``): a per-cell input, the log-count of the map's landmarks in each
cell's view (model.inputs.visibility_input), read by a small convolution (circular in yaw) whose logits are
added to the head's. The token streams see at most a few hundred landmarks and pool them into one vector, so they
cannot tell how densely each direction is mapped; the count can, from one direction histogram per waypoint.
Ours too (``readout="cells"``): instead of mean-pooling each stream into one vector for an MLP that must map it to
every cell at once, one query per cell, its viewing direction embedded, cross-attends to the landmark and camera
tokens and a per-cell MLP reads its logits: a cell can look at what lies in its direction.
Ours, from the map's tracks: landmark tokens may carry what the tracks say of them (model.inputs, ``tracks``), the
per-cell head may read the `matchable` counts beside the visibility count (``matchable``), and with the cell readout
each cell's attention to a landmark may be biased by its ray and the landmark's track terms (``bias_columns``).
All attention goes through torch's scaled_dot_product_attention with padding masks, so padded
tokens change nothing. Variants: full, cameras (cameras only), landmarks (landmarks only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

VARIANTS = ("full", "cameras", "landmarks")
READOUTS = ("mean", "cells")
QUERY_CELLS = 108  # the cell readout's queries: one per cell up to the paper's 6 x 18; a finer grid shares them (CellReadout)


@dataclass(frozen=True)
class ActLocConfig:
    rows: int = 6
    cols: int = 18
    classes: int = 2
    variant: str = "full"
    dim: int = 256
    heads: int = 8
    ffn: int = 1024
    self_layers: int = 6
    cross_layers: int = 4
    head_hidden: int = 256
    dropout: float = 0.1  # residual and feed-forward
    attention_dropout: float = 0.0  # on attention weights: > 0 forces SDPA's unfused kernel, several times slower per layer
    landmark_features: int = 6
    camera_features: int = 7
    visibility: bool = False  # read the per-cell visibility input (batch key "visibility", (B, H, W))
    visibility_channels: int = 16
    camera: tuple[float, ...] = ()  # the label views' (width, height, fx, fy, cx, cy) the visibility input assumes
    readout: str = "mean"  # mean: pooled streams -> MLP over every cell (the released head); cells: CellReadout
    readout_layers: int = 2
    matchable: int = 0  # per-cell `matchable` count channels the cell head reads (batch key "matchable", (B, C, H, W))
    # columns of a landmark token holding the attention bias's per-landmark terms (model.inputs.bias_columns): with the
    # cell readout, each cell's attention to a landmark is biased by a learned function of them and of the angle
    # between the cell's axis and the ray to the landmark ("in this view, seen from here before, not hidden")
    bias_columns: tuple[int, ...] = ()
    # the cell readout's queries at most (0: one per cell at any grid): a finer grid's cells each read the nearest query
    # of a coarser one (query_grid) with their own direction, so the readout's cost stops growing with the grid
    query_cells: int = QUERY_CELLS

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r}: use one of {VARIANTS}")
        if self.readout not in READOUTS:
            raise ValueError(f"readout {self.readout!r}: use one of {READOUTS}")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} is not divisible by heads {self.heads}")
        if self.bias_columns and self.readout != "cells":
            raise ValueError("bias_columns need the cell readout (readout='cells')")
        if self.query_cells < 0:
            raise ValueError(f"query_cells {self.query_cells}: use 0 (one query per cell) or a positive cap")


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q, self.kv, self.out = nn.Linear(dim, dim), nn.Linear(dim, 2 * dim), nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """``bias``: (B, heads, n, m) added to the attention logits (padded tokens stay masked)."""
        b, n, d = x.shape
        h = self.heads
        q = self.q(x).view(b, n, h, d // h).transpose(1, 2)
        k, v = self.kv(ctx).view(b, ctx.shape[1], 2, h, d // h).permute(2, 0, 3, 1, 4)
        mask = ctx_mask[:, None, None, :]
        if bias is not None:
            mask = bias.masked_fill(~mask, float("-inf"))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class Block(nn.Module):
    """Post-norm attention + feed-forward; self-attention when ctx is x, cross-attention otherwise."""

    def __init__(self, cfg: ActLocConfig):
        super().__init__()
        self.attn = Attention(cfg.dim, cfg.heads, cfg.attention_dropout)
        self.ff = nn.Sequential(nn.Linear(cfg.dim, cfg.ffn), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(cfg.ffn, cfg.dim))
        self.n1, self.n2 = nn.LayerNorm(cfg.dim), nn.LayerNorm(cfg.dim)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        x = self.n1(x + self.drop(self.attn(x, ctx, ctx_mask, bias)))
        return self.n2(x + self.drop(self.ff(x)))


class Stream(nn.Module):
    def __init__(self, features: int, cfg: ActLocConfig):
        super().__init__()
        self.embed = nn.Linear(features, cfg.dim)
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.self_layers))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = self.embed(x)
        for layer in self.layers:
            x = layer(x, x, mask)
        return x


def _attendable(mask: torch.Tensor) -> torch.Tensor:
    """A sample with no token at all attends to its (zero) first slot instead of producing NaNs."""
    empty = ~mask.any(dim=1)
    if empty.any():
        mask = mask.clone()
        mask[empty, 0] = True
    return mask


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    w = mask.unsqueeze(-1).to(x.dtype)
    return (x * w).sum(1) / w.sum(1).clamp(min=1.0)


class YawConv(nn.Module):
    """3x3 convolution over a LocMap: circular along yaw (the columns wrap around), zero-padded along pitch."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(F.pad(x, (1, 1, 0, 0), mode="circular"), (0, 0, 1, 1)))


class VisibilityHead(nn.Module):
    """Per-cell logits from the per-cell grids (the visibility count, the `matchable` counts) and each row's pitch
    (whether a count helps depends on where one looks)."""

    def __init__(self, cfg: ActLocConfig):
        super().__init__()
        c, cin = cfg.visibility_channels, int(cfg.visibility) + cfg.matchable + 1
        self.net = nn.Sequential(YawConv(cin, c), nn.ReLU(), YawConv(c, c), nn.ReLU(), nn.Conv2d(c, cfg.classes, 1))

    def forward(self, grids: torch.Tensor) -> torch.Tensor:
        """``grids``: (B, C, H, W)."""
        b, _, h, w = grids.shape
        pitch = torch.linspace(1.0, -1.0, h, device=grids.device, dtype=grids.dtype)[None, None, :, None].expand(b, 1, h, w)
        return self.net(torch.cat([grids, pitch], dim=1))


def query_grid(rows: int, cols: int, cells: int) -> tuple[int, int]:
    """The cell readout's query grid for a rows x cols LocMap: the grid itself when it has at most ``cells`` cells (or
    ``cells`` is 0), else the grid divided by the smallest whole factor that brings it within (24 x 72 -> 6 x 18)."""
    if not cells or rows * cols <= cells:
        return rows, cols
    f = max(1, math.ceil(math.sqrt(rows * cols / cells)))
    while math.ceil(rows / f) * math.ceil(cols / f) > cells:
        f += 1
    return math.ceil(rows / f), math.ceil(cols / f)


def cell_directions(rows: int, cols: int) -> torch.Tensor:
    """(rows * cols, 4): each LocMap cell's viewing direction as (cos yaw, sin yaw, cos pitch, sin pitch), the grid of
    pipeline.geometry.Grid (row i at pitch 60 - i * step, column j at yaw -180 + j * 360 / cols)."""
    from pipeline.geometry import Grid

    g = Grid(rows, cols)
    pitch, yaw = np.radians(g.pitches()), np.radians(g.yaws())
    P, Y = np.meshgrid(pitch, yaw, indexing="ij")
    d = np.stack([np.cos(Y), np.sin(Y), np.cos(P), np.sin(P)], axis=-1).reshape(-1, 4)
    return torch.from_numpy(d.astype(np.float32))


def _axes(d: torch.Tensor) -> torch.Tensor:
    """(cells, 3) the unit axis (x, y, z) of each cell's view from its ``cell_directions``."""
    return torch.stack([d[:, 0] * d[:, 2], d[:, 1] * d[:, 2], d[:, 3]], dim=1)


class CellReadout(nn.Module):
    """One query per cell from its viewing direction, cross-attending to the streams' tokens; logits per cell. With
    ``bias_columns``, a small MLP of (cosine between the cell's axis and the ray to the landmark, the landmark's bias
    terms, their products) biases each head's attention to each landmark token; camera tokens get none. On a grid of
    more than ``query_cells`` cells the queries sit on a coarser grid (``query_grid``): each cell takes the answer of
    the query nearest its direction plus an embedding of its own direction, and the per-cell head reads the sum (the
    visibility head still counts every cell of the fine grid)."""

    def __init__(self, cfg: ActLocConfig):
        super().__init__()
        self.rows, self.cols, self.classes, self.heads = cfg.rows, cfg.cols, cfg.classes, cfg.heads
        self.bias_columns = tuple(cfg.bias_columns)
        qr, qc = query_grid(cfg.rows, cfg.cols, cfg.query_cells)
        d = cell_directions(qr, qc)
        self.register_buffer("directions", d, persistent=False)
        self.register_buffer("axes", _axes(d), persistent=False)
        self.query = nn.Sequential(nn.Linear(4, cfg.dim), nn.ReLU(), nn.Linear(cfg.dim, cfg.dim))
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.readout_layers))
        self.out = nn.Sequential(nn.Linear(cfg.dim, cfg.head_hidden), nn.ReLU(), nn.LayerNorm(cfg.head_hidden), nn.Linear(cfg.head_hidden, cfg.classes))
        if self.bias_columns:
            n = 1 + 2 * len(self.bias_columns)
            self.bias = nn.Sequential(nn.Linear(n, 32), nn.ReLU(), nn.Linear(32, cfg.heads))
        self.shared = (qr, qc) != (cfg.rows, cfg.cols)
        if self.shared:
            fine = cell_directions(cfg.rows, cfg.cols)
            self.register_buffer("fine_directions", fine, persistent=False)
            self.register_buffer("parent", (_axes(fine) @ self.axes.T).argmax(dim=1), persistent=False)  # the nearest query
            self.fine = nn.Sequential(nn.Linear(4, cfg.dim), nn.ReLU(), nn.Linear(cfg.dim, cfg.dim))

    def attention_bias(self, landmarks: torch.Tensor, extra: int) -> torch.Tensor:
        """(B, heads, cells, N + extra) from the raw landmark features (B, N, F); zero for the ``extra`` tokens."""
        ray = F.normalize(landmarks[..., :3], dim=-1)
        cos = torch.einsum("cd,bnd->bcn", self.axes, ray)  # (B, cells, N)
        terms = landmarks[..., list(self.bias_columns)]  # (B, N, T)
        t = terms[:, None].expand(-1, cos.shape[1], -1, -1)
        pair = torch.cat([cos[..., None], t, cos[..., None] * t], dim=-1)  # (B, cells, N, 1 + 2T)
        b = self.bias(pair).permute(0, 3, 1, 2)
        return F.pad(b, (0, extra))

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor, landmarks: torch.Tensor | None = None) -> torch.Tensor:
        q = self.query(self.directions).unsqueeze(0).expand(tokens.shape[0], -1, -1)
        bias = self.attention_bias(landmarks, tokens.shape[1] - landmarks.shape[1]) if self.bias_columns else None
        for layer in self.layers:
            q = layer(q, tokens, mask, bias)
        if self.shared:
            q = q[:, self.parent] + self.fine(self.fine_directions)
        return self.out(q).transpose(1, 2).reshape(-1, self.classes, self.rows, self.cols)


class ActLoc(nn.Module):
    def __init__(self, cfg: ActLocConfig = ActLocConfig()):
        super().__init__()
        self.cfg = cfg
        self.use_landmarks, self.use_cameras = cfg.variant in ("full", "landmarks"), cfg.variant in ("full", "cameras")
        if self.use_landmarks:
            self.landmarks = Stream(cfg.landmark_features, cfg)
        if self.use_cameras:
            self.cameras = Stream(cfg.camera_features, cfg)
        if cfg.variant == "full":
            self.l_from_c = nn.ModuleList(Block(cfg) for _ in range(cfg.cross_layers))
            self.c_from_l = nn.ModuleList(Block(cfg) for _ in range(cfg.cross_layers))
        streams = int(self.use_landmarks) + int(self.use_cameras)
        if cfg.readout == "cells":
            self.readout = CellReadout(cfg)
        else:
            self.head = nn.Sequential(
                nn.Linear(streams * cfg.dim, cfg.head_hidden),
                nn.ReLU(),
                nn.LayerNorm(cfg.head_hidden),
                nn.Linear(cfg.head_hidden, cfg.classes * cfg.rows * cfg.cols),
            )
        self.visibility = VisibilityHead(cfg) if cfg.visibility or cfg.matchable else None

    def forward(self, data: dict[str, torch.Tensor]) -> torch.Tensor:
        """A batch as ``model.inputs.collate`` makes it -> logits (B, classes, rows, cols).

        Reads ``landmarks`` (B, N, 6), ``landmark_mask`` (B, N) bool, ``cameras`` (B, M, 7) and ``camera_mask`` (B, M)
        bool; masks are True on real tokens; with ``cfg.visibility`` also ``visibility`` (B, rows, cols), with
        ``cfg.matchable`` ``matchable`` (B, matchable, rows, cols). Other keys
        (labels, ids) are ignored.
        """
        logits = self.token_logits(data)
        return logits if self.visibility is None else logits + self.grid_logits(data)

    def grid_logits(self, data: dict[str, torch.Tensor]) -> torch.Tensor:
        """The per-cell head's logits from the per-cell grids alone (``visibility``, ``matchable``): added to
        ``token_logits``, they are ``forward``'s; apart, inference can read the tokens before the grids are counted."""
        grids = ([data["visibility"][:, None]] if self.cfg.visibility else []) + ([data["matchable"]] if self.cfg.matchable else [])
        return self.visibility(torch.cat(grids, dim=1))

    def token_logits(self, data: dict[str, torch.Tensor]) -> torch.Tensor:
        """The token streams' logits (``forward`` without the per-cell grids' head)."""
        landmarks, landmark_mask, cameras, camera_mask = data["landmarks"], data["landmark_mask"], data["cameras"], data["camera_mask"]
        pooled = []
        lm_mask, cam_mask = _attendable(landmark_mask), _attendable(camera_mask)
        lm = self.landmarks(landmarks, lm_mask) if self.use_landmarks else None
        cam = self.cameras(cameras, cam_mask) if self.use_cameras else None
        if self.cfg.variant == "full":
            for a, b in zip(self.l_from_c, self.c_from_l, strict=True):
                lm, cam = a(lm, cam, cam_mask), b(cam, lm, lm_mask)  # both read the other's previous state
        if self.cfg.readout == "cells":
            streams = [(x, m) for x, m in ((lm, landmark_mask), (cam, camera_mask)) if x is not None]
            tokens, mask = torch.cat([x for x, _ in streams], dim=1), torch.cat([m for _, m in streams], dim=1)
            logits = self.readout(tokens, _attendable(mask), landmarks if self.use_landmarks else None)
        else:
            if lm is not None:
                pooled.append(masked_mean(lm, landmark_mask))
            if cam is not None:
                pooled.append(masked_mean(cam, camera_mask))
            logits = self.head(torch.cat(pooled, dim=-1)).view(-1, self.cfg.classes, self.cfg.rows, self.cfg.cols)
        return logits


class TokenLogits(nn.Module):
    """An ActLoc's ``token_logits`` as a module's forward (what inference traces: model.methods.methods)."""

    def __init__(self, model: ActLoc):
        super().__init__()
        self.model = model

    def forward(self, data: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.model.token_logits(data)


def parameter_count(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
