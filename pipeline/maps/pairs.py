"""Image pairs to match, from the capture (hloc's ``pairs_from_*``): the views that can see the same surfaces.

``spatial_pairs`` pairs views near in space looking in similar directions; ``covisibility_pairs`` pairs views whose
ground-truth surfaces overlap, with walls in between blocking it (two views of the same wood texture in
adjacent rooms are never paired). Either is written as COLMAP's pair list and matched by ``matching``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pipeline.geometry import Intrinsics, rotation_from_quat

from .capture import CapturedImage

if TYPE_CHECKING:
    from .sfm_config import SfMConfig


def spatial_pairs(views: list[CapturedImage], cfg: SfMConfig) -> list[tuple[str, str]]:
    """Pairs of views that can overlap: near in space, looking in similar directions; the k best per image."""
    C = np.array([v.position for v in views])
    F = np.array([rotation_from_quat(v.qvec)[2] for v in views])  # forward axis in world = row 2 of cam_from_world
    pairs = set()
    cos_max = np.cos(np.radians(cfg.spatial_max_angle_deg))
    for i in range(len(views)):
        d = np.linalg.norm(C - C[i], axis=1)
        cos = F @ F[i]
        ok = (d <= cfg.spatial_max_distance_m) & (cos >= cos_max)
        ok[i] = False
        idx = np.flatnonzero(ok)
        score = d[idx] + 2.0 * (1 - cos[idx])  # metres plus a penalty for turning away
        for j in idx[np.argsort(score)[: cfg.spatial_neighbors]]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return [(views[i].name, views[j].name) for i, j in sorted(pairs)]


def covisibility_pairs(views: list[CapturedImage], depths: np.ndarray, stride: int, K: Intrinsics, cfg: SfMConfig, samples: int = 256) -> list[tuple[str, str]]:
    """Pairs whose ground-truth surfaces overlap: points of image i, reprojected into j, unoccluded in j's depth.

    Like pairing from poses, but walls block it: two views of the same wood texture in adjacent
    rooms are never paired, which would otherwise register whole sweeps metres off.
    """
    rng = np.random.default_rng(cfg.seed)
    R = np.array([rotation_from_quat(v.qvec) for v in views])
    t = np.array([v.tvec for v in views])
    C = np.einsum("nji,nj->ni", R, -t)
    h, w = depths.shape[1:]
    vv, uu = np.mgrid[0:h, 0:w]
    pix = np.stack([uu * stride + stride // 2, vv * stride + stride // 2], -1).reshape(-1, 2).astype(float)
    Kinv = np.linalg.inv(K.K)
    overlap = np.zeros((len(views), len(views)), np.float32)
    for i in range(len(views)):
        d = depths[i].reshape(-1)
        ok = np.flatnonzero(np.isfinite(d) & (d < 1e4))
        if len(ok) == 0:
            continue
        sel = rng.choice(ok, size=min(samples, len(ok)), replace=False)
        rays = (Kinv @ np.column_stack([pix[sel], np.ones(len(sel))]).T).T * d[sel, None]
        P = (rays - t[i]) @ R[i]  # world points: R^T (x - t)
        near = np.flatnonzero(np.linalg.norm(C - C[i], axis=1) <= cfg.spatial_max_distance_m)
        near = near[near != i]
        X = np.einsum("nab,mb->nma", R[near], P) + t[near][:, None]
        z = X[..., 2]
        u = K.fx * X[..., 0] / np.maximum(z, 1e-6) + K.cx
        v = K.fy * X[..., 1] / np.maximum(z, 1e-6) + K.cy
        ui, vi = np.round((u - stride // 2) / stride).astype(int), np.round((v - stride // 2) / stride).astype(int)
        inside = (z > 0.05) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        dj = np.full(z.shape, np.nan, np.float32)
        idx = np.nonzero(inside)
        dj[idx] = depths[near[idx[0]], vi[idx], ui[idx]]
        visible = inside & (np.abs(dj - z) < 0.05 + 0.03 * z)
        overlap[i, near] = visible.mean(1)
    score = np.minimum(overlap, overlap.T)
    pairs = set()
    for i in range(len(views)):
        cand = np.flatnonzero(score[i] >= cfg.min_covisibility)
        for j in cand[np.argsort(-score[i, cand])[: cfg.spatial_neighbors]]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return [(views[i].name, views[j].name) for i, j in sorted(pairs)]
