"""What the map's tracks say about a waypoint: which landmarks a map camera observed from about where the query
stands, and which the map's own landmarks hide from it.

A landmark counts as seen by a candidate view (``pipeline.geometry.in_view``) whatever it looks like from there; SIFT
matches it only if it was described from a similar ray and distance (SIFT tolerates some 30 degrees of viewpoint
change and a factor of about 2 in scale), and only if nothing stands between. Both depend on the waypoint and the
landmark, not on the view's direction: each is a per-landmark mask, then counted per cell by ``frustum_counts``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np

from pipeline.geometry import VIEW_RANGE_M


@dataclass(frozen=True)
class Observations:
    """A map's tracks as index pairs, sorted by landmark: camera ``camera[e]`` observed landmark ``landmark[e]``."""

    landmark: np.ndarray
    camera: np.ndarray

    def __post_init__(self):
        lm, cam = np.asarray(self.landmark, np.int64), np.asarray(self.camera, np.int64)
        if len(lm) > 1 and np.any(lm[1:] < lm[:-1]):  # pairs in any order: sorted (stably) by landmark, as readers assume
            order = np.argsort(lm, kind="stable")
            lm, cam = lm[order], cam[order]
        object.__setattr__(self, "landmark", lm)
        object.__setattr__(self, "camera", cam)

    @functools.cached_property
    def starts(self) -> np.ndarray:
        """(max landmark + 2,) landmark i's observations are ``starts[i]:starts[i + 1]`` (made once per map)."""
        lm = np.asarray(self.landmark, np.int64)
        return np.searchsorted(lm, np.arange((int(lm[-1]) + 2) if len(lm) else 1)).astype(np.int64)


def _rays(xyz: np.ndarray, centers: np.ndarray, obs: Observations, x: np.ndarray):
    """Per observation: the query's ray to the landmark, the observing camera's ray and both lengths."""
    X = np.asarray(xyz, np.float64)[obs.landmark]
    q = X - np.asarray(x, np.float64)
    c = X - np.asarray(centers, np.float64)[obs.camera]
    return q, c, np.linalg.norm(q, axis=1), np.linalg.norm(c, axis=1)


def observer_angles(
    xyz: np.ndarray, centers: np.ndarray, obs: Observations, x: np.ndarray, max_ratio: float = np.inf, among: np.ndarray | None = None
) -> np.ndarray:
    """(n,) per landmark the smallest angle (degrees) between the query's ray from ``x`` and a map camera's ray to it,
    among the cameras that observed it at a distance within ``max_ratio`` of the query's; 180 where none did.
    ``among``: only these landmarks (indices, in their order): a waypoint's inputs read those in its reach."""
    X, C = np.ascontiguousarray(xyz, np.float64), np.ascontiguousarray(centers, np.float64)
    idx = np.arange(len(X)) if among is None else np.asarray(among, np.int64)
    best = _best_cosines(X, C, obs.starts, np.asarray(obs.camera, np.int64), idx, np.asarray(x, np.float64), float(max_ratio))
    return np.degrees(np.arccos(np.clip(best, -1.0, 1.0)))


@numba.njit(cache=True, nogil=True)
def _best_cosines(xyz, centers, starts, camera, idx, x, max_ratio):
    """Per landmark ``idx[k]`` the largest cosine between the query's ray and an observing ray within the distance
    ratio (-1: none): one pass over its observations, where numpy's temporaries and ``minimum.at`` cost ~30x as much."""
    best = np.full(len(idx), -1.0)
    for k in range(len(idx)):
        i = idx[k]
        if i + 1 >= len(starts):  # observed by no camera
            continue
        q0, q1, q2 = xyz[i, 0] - x[0], xyz[i, 1] - x[1], xyz[i, 2] - x[2]
        nq = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
        for e in range(starts[i], starts[i + 1]):
            j = camera[e]
            c0, c1, c2 = xyz[i, 0] - centers[j, 0], xyz[i, 1] - centers[j, 1], xyz[i, 2] - centers[j, 2]
            nc = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
            if nq > max_ratio * nc or nc > max_ratio * nq:
                continue
            cs = (q0 * c0 + q1 * c1 + q2 * c2) / max(nq * nc, 1e-12)
            if cs > best[k]:
                best[k] = cs
    return best


def seen_like(
    xyz: np.ndarray, centers: np.ndarray, obs: Observations, x: np.ndarray, max_angle_deg: float = 30.0, max_ratio: float = 2.0, among: np.ndarray | None = None
) -> np.ndarray:
    """(n,) bool: a map camera observed the landmark within ``max_angle_deg`` of the query's ray from ``x`` and at a
    distance within a factor ``max_ratio`` of the query's (what SIFT can match across); ``among``: of these only."""
    return observer_angles(xyz, centers, obs, x, max_ratio, among) <= max_angle_deg


# `matchable`'s parameters, chosen on the benchmark's val homes (benchmarks/matchable.py, benchmarks/results/matchable.txt):
# the baseline (model.methods.methods.Matchable) and ActLoc's per-cell input (model.inputs.WaypointTracks.grids) count with them
MATCHABLE = {"max_angle_deg": 60.0, "max_ratio": 1.25, "occlusion": ("zbuffer",)}
OCCLUSION_TESTS = ("zbuffer", "carve")  # unoccluded, unblocked


# ------------------------------------------------------------------------------------- occlusion from the map alone
PANORAMA_BIN_DEG = 1.0
MAX_SPLAT_DEG = 12.0  # a landmark this near covers at most this radius (a few near ones must not blind a whole view)


def footprints(xyz: np.ndarray, k: int = 4, lo: float = 0.02, hi: float = 0.3) -> np.ndarray:
    """(n,) metres: the surface patch a landmark stands for, its distance to the k-th nearest other landmark."""
    from scipy.spatial import cKDTree

    if len(xyz) <= k:
        return np.full(len(xyz), hi)
    d, _ = cKDTree(xyz).query(xyz, k=k + 1)
    return np.clip(d[:, -1], lo, hi)


def unoccluded(
    xyz: np.ndarray, x: np.ndarray, footprint: np.ndarray, max_range: float = VIEW_RANGE_M, slack: float = 0.15, bin_deg: float = PANORAMA_BIN_DEG
) -> np.ndarray:
    """(n,) bool: no other landmark's patch stands in front of it as seen from ``x`` (a z-buffer of the landmarks,
    each splatted as a disc of its ``footprint`` on a panorama around ``x``); ``slack``: the relative depth within
    which a nearer patch is the same surface. Landmarks out of range count as hidden. Map-only: the mesh is never read."""
    near, v, d = _within(np.ascontiguousarray(xyz), np.asarray(x, np.float64), float(max_range))
    out = np.zeros(len(xyz), bool)
    if not len(near):
        return out
    cols, rows = int(round(360 / bin_deg)), int(round(180 / bin_deg))
    az = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360.0
    el = np.degrees(np.arcsin(np.clip(v[:, 2] / d, -1.0, 1.0)))
    r0 = np.minimum(((90.0 - el) / bin_deg).astype(np.int64), rows - 1)
    c0 = np.minimum((az / bin_deg).astype(np.int64), cols - 1)
    radius = np.minimum(np.degrees(np.arctan2(np.asarray(footprint, np.float64)[near], d)), MAX_SPLAT_DEG) / bin_deg
    k = np.floor(radius).astype(np.int64)
    # a disc of k bins in angle spans more columns near the poles
    widen = 1.0 / np.maximum(np.cos(np.radians(el)), 0.05)
    zbuf = _splat(r0, c0, k, widen, d, rows, cols)
    front = zbuf[r0 * cols + c0]
    out[near] = d <= front * (1.0 + slack) + 0.02
    return out


def in_range(xyz: np.ndarray, x: np.ndarray, radius: float) -> np.ndarray:
    """Ascending indices of the landmarks within ``radius`` of ``x``: a waypoint's inputs (each counting only what
    lies within the view range or the crop) read these instead of the whole map, with the same answer."""
    return np.flatnonzero(_in_range(np.ascontiguousarray(np.asarray(xyz).reshape(-1, 3)), np.asarray(x, np.float64).reshape(3), float(radius) ** 2))


@numba.njit(cache=True, nogil=True)
def _in_range(xyz, x, r2):
    """The mask (a branch-free loop, on the vector lanes; its indices are numpy's to gather)."""
    inside = np.empty(len(xyz), np.bool_)
    for i in range(len(xyz)):
        a, b, c = float(xyz[i, 0]) - x[0], float(xyz[i, 1]) - x[1], float(xyz[i, 2]) - x[2]
        inside[i] = a * a + b * b + c * c <= r2
    return inside


@numba.njit(cache=True, nogil=True)
def _within(xyz, x, max_range):
    """The landmarks within ``max_range`` of x (and not at it): indices, offsets and distances, in float64."""
    idx, v, d, n = np.empty(len(xyz), np.int64), np.empty((len(xyz), 3)), np.empty(len(xyz)), 0
    for i in range(len(xyz)):
        a, b, c = float(xyz[i, 0]) - x[0], float(xyz[i, 1]) - x[1], float(xyz[i, 2]) - x[2]
        r = np.sqrt(a * a + b * b + c * c)
        if r > 1e-6 and r <= max_range:
            idx[n], v[n, 0], v[n, 1], v[n, 2], d[n] = i, a, b, c, r
            n += 1
    return idx[:n], v[:n], d[:n]


@numba.njit(cache=True, nogil=True)
def _splat(r0, c0, k, widen, d, rows, cols):
    """The z-buffer: each landmark's depth written as a disc of radius k[s] bins around its bin (the nearest wins).
    A disc's columns are rounded and wrapped once per landmark and each of its rows spans only the columns inside it: the
    same bins as testing every (row, column) offset of its square, at a fraction of the cost."""
    zbuf = np.full(rows * cols, np.inf)
    off = np.empty(2 * max(k.max(), 0) + 1 if len(k) else 1, np.int64)
    for s in range(len(d)):
        kk, ds = k[s], d[s]
        lim = max(kk, 0.5) ** 2
        for dc in range(-kk, kk + 1):  # the disc's columns, wrapped once
            cc = c0[s] + int(np.rint(dc * widen[s]))
            while cc < 0:
                cc += cols
            while cc >= cols:
                cc -= cols
            off[dc + kk] = cc
        w = kk
        for dr in range(0, kk + 1):  # w: the widest |dc| with dr^2 + dc^2 <= lim, shrinking as |dr| grows
            while w >= 0 and dr * dr + w * w > lim:
                w -= 1
            if w < 0:
                break
            for sign in (-1, 1):
                if dr == 0 and sign == 1:
                    continue
                rr = min(max(r0[s] + sign * dr, 0), rows - 1)
                base = rr * cols
                for dc in range(kk - w, kk + w + 1):
                    b = base + off[dc]
                    zbuf[b] = min(zbuf[b], ds)  # (branch-free: the same as writing only when nearer)
    return zbuf


# ------------------------------------------------------------------------- free space carved by the map's own rays
CARVE_VOXEL_M = 0.1
CARVE_SKIP_M = (0.3, 0.2)  # a query ray is tested from this far past the waypoint to this far short of the landmark


@dataclass(frozen=True)
class Carved:
    """The space the map's rays crossed (each camera to each landmark it observed), on a voxel grid, dilated by one
    voxel: a plain wall holds no landmark and stops no z-buffer, but no map camera ever saw through it."""

    origin: np.ndarray
    voxel: float
    grid: np.ndarray  # bool (nx, ny, nz)

    def free(self, pts: np.ndarray) -> np.ndarray:
        ijk = np.floor((pts - self.origin) / self.voxel).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.grid.shape)), axis=-1)
        out = np.zeros(pts.shape[:-1], bool)
        k = ijk[inside]
        out[inside] = self.grid[k[:, 0], k[:, 1], k[:, 2]]
        return out


def carve(xyz: np.ndarray, centers: np.ndarray, obs: Observations, voxel: float = CARVE_VOXEL_M, chunk: int = 20000) -> Carved:
    """The voxels every observation ray crosses (sampled every half voxel, stopping a voxel short of the landmark)."""
    from scipy.ndimage import binary_dilation

    xyz, centers = np.asarray(xyz, np.float64), np.asarray(centers, np.float64)
    pts = np.vstack([xyz, centers]) if len(centers) else xyz
    lo, hi = pts.min(axis=0) - voxel, pts.max(axis=0) + voxel
    shape = np.maximum(np.ceil((hi - lo) / voxel).astype(np.int64), 1)
    grid = np.zeros(tuple(shape), bool)
    step = voxel / 2
    for s in range(0, len(obs.landmark), chunk):
        a, b = centers[obs.camera[s : s + chunk]], xyz[obs.landmark[s : s + chunk]]
        d = b - a
        n = np.maximum(np.floor((np.linalg.norm(d, axis=1) - voxel) / step).astype(np.int64), 0)
        if not n.sum():
            continue
        ray = np.repeat(np.arange(len(n)), n)
        t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) * step / np.maximum(np.linalg.norm(d, axis=1)[ray], 1e-9)
        ijk = np.floor((a[ray] + t[:, None] * d[ray] - lo) / voxel).astype(np.int64)
        ijk = np.clip(ijk, 0, shape - 1)
        grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    return Carved(lo, voxel, binary_dilation(grid))


def unblocked(xyz: np.ndarray, x: np.ndarray, carved: Carved, max_range: float = VIEW_RANGE_M, skip: tuple[float, float] = CARVE_SKIP_M) -> np.ndarray:
    """(n,) bool: the query's ray from ``x`` to the landmark runs through carved space all the way (past the first
    ``skip[0]`` and short of the last ``skip[1]`` metres), so no surface the map never saw through stands between."""
    v = np.asarray(xyz, np.float64) - np.asarray(x, np.float64)
    d = np.linalg.norm(v, axis=1)
    out = np.zeros(len(v), bool)
    near = np.flatnonzero(d <= max_range)
    out[near[d[near] <= skip[0] + skip[1]]] = True  # too near to test: nothing fits between
    test = near[d[near] > skip[0] + skip[1]]
    if not len(test):
        return out
    step = carved.voxel / 2
    n = np.floor((d[test] - skip[0] - skip[1]) / step).astype(np.int64) + 1
    ray = np.repeat(np.arange(len(test)), n)
    along = skip[0] + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) * step
    pts = np.asarray(x, np.float64) + (v[test] / d[test, None])[ray] * along[:, None]
    free = carved.free(pts)
    blocked = np.zeros(len(test), bool)
    np.logical_or.at(blocked, ray, ~free)
    out[test] = ~blocked
    return out


# ------------------------------------------------------------------- ActLoc's inputs from the tracks (issue 44)
TRACK_FEATURES = ("angle_any", "angle_like", "log_near", "log_far", "cos_mean", "resultant", "unoccluded")
# where an ActLoc readout finds the two per-landmark terms of its attention bias among these
BIAS_TERMS = ("angle_like", "unoccluded")
LIKE_RATIO = 2.0  # the distance ratio of ``angle_like`` (SIFT's scale tolerance; matchable's own ratio is chosen on val)


def _pairs_of(obs: Observations, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The observations of landmarks ``idx`` (``obs`` sorted by landmark): for each, its row in ``idx`` and the camera."""
    lo = np.searchsorted(obs.landmark, idx, side="left")
    hi = np.searchsorted(obs.landmark, idx, side="right")
    n = hi - lo
    row = np.repeat(np.arange(len(idx)), n)
    e = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n) + np.repeat(lo, n)
    return row, obs.camera[e]


def track_features(xyz: np.ndarray, centers: np.ndarray, obs: Observations, idx: np.ndarray, x: np.ndarray, visible: np.ndarray | None = None) -> np.ndarray:
    """(len(idx), 7) float32, per landmark ``idx`` what its track says about the query at ``x`` (``TRACK_FEATURES``):
    the smallest angle between the query's ray and an observing camera's ray, of any camera and of those within
    ``LIKE_RATIO`` of the query's distance (/180; 1 where none); log2 of the query's distance over the nearest and the
    farthest observer's (/4, clipped to +-1); the cosine between the query's ray and the mean observing ray, and that
    mean's length (1: seen from one direction, 0: from all around); and ``visible`` (``unoccluded``), 1 when not
    given. All of them are unchanged by a turn of the world about x's vertical (the rotation augmentation)."""
    idx = np.asarray(idx, np.int64)
    out = np.zeros((len(idx), len(TRACK_FEATURES)), np.float32)
    out[:, :2] = 1.0
    out[:, 6] = 1.0 if visible is None else np.asarray(visible, np.float32)[idx]
    if not len(idx):
        return out
    row, cam = _pairs_of(obs, idx)
    X = np.asarray(xyz, np.float64)[idx]
    q = X - np.asarray(x, np.float64)
    nq = np.maximum(np.linalg.norm(q, axis=1), 1e-9)
    if not len(row):
        return out
    c = X[row] - np.asarray(centers, np.float64)[cam]
    nc = np.maximum(np.linalg.norm(c, axis=1), 1e-9)
    cu = c / nc[:, None]
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", q[row], cu) / nq[row], -1.0, 1.0)))
    like = np.where((nq[row] <= LIKE_RATIO * nc) & (nc <= LIKE_RATIO * nq[row]), ang, 180.0)
    a_any, a_like, near, far = np.full(len(idx), 180.0), np.full(len(idx), 180.0), np.full(len(idx), np.inf), np.zeros(len(idx))
    np.minimum.at(a_any, row, ang)
    np.minimum.at(a_like, row, like)
    np.minimum.at(near, row, nc)
    np.maximum.at(far, row, nc)
    mean = np.zeros((len(idx), 3))
    np.add.at(mean, row, cu)
    per = np.bincount(row, minlength=len(idx))
    seen = per > 0
    mean[seen] /= per[seen, None]
    res = np.linalg.norm(mean, axis=1)
    out[:, 0], out[:, 1] = a_any / 180.0, a_like / 180.0
    out[seen, 2] = np.clip(np.log2(nq[seen] / near[seen]) / 4.0, -1.0, 1.0)
    out[seen, 3] = np.clip(np.log2(nq[seen] / np.maximum(far[seen], 1e-9)) / 4.0, -1.0, 1.0)
    out[:, 4] = np.einsum("ij,ij->i", q, mean) / nq / np.maximum(res, 1e-9) * (res > 0)
    out[:, 5] = res
    return out
