"""How many points each LocMap cell's view sees, counted per point instead of per view.

For a point at azimuth a and elevation e and a row of views at pitch p, whether the view at yaw y sees it depends
only on u = a - y, and each of ``in_view``'s five tests (depth, two image columns, two image rows) is a half-plane
in (cos u, sin u): the yaws that see the point are a union of at most two arcs, found in closed form. Each arc adds
one to a run of cells, so a row costs O(points) instead of O(points x cells). The compiled pass takes the points in
range ordered by elevation, in blocks: for each block and each row its images may reach, every point's arcs at once,
in a loop written without branches so that it runs on the CPU's vector lanes (``_block_arcs``), then their runs
added to the row. The closed form is exact up to rounding (its angles are polynomial approximations whose error the
margins carry); every cell within ``_margin`` of an arc's end is tested by ``in_view`` itself, and every point where
the closed form does not hold (its view of the row wraps over a pole, or a test is degenerate) is projected into each
cell of the row in the pass, a test within rounding of its edge again left to ``in_view``: the counts are those of
one projection per cell, bit for bit (tests/test_geometry.py)."""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from .geometry import VIEW_MIN_DEPTH_M, VIEW_RANGE_M, Grid, Intrinsics, cam_from_world_rotations, in_view
from .procs import thread_pool

_EPS = 1e-14  # a bound on the rounding of the closed form's O(1) inputs
# Abramowitz & Stegun 4.4.46 (arccos on [0, 1] as sqrt(1 - x) times a polynomial) and 4.4.49 (arctan on [-1, 1]):
# several times cheaper than libm's, within APPROX_RAD of the true angle (checked densely in tests/test_geometry.py);
# the margins carry it, so the counts stay exact
_ACOS = (1.5707963050, -0.2145988016, 0.0889789874, -0.0501743046, 0.0308918810, -0.0170881256, 0.0066700901, -0.0012624911)
_ATAN = (-0.3333314528, 0.1999355085, -0.1420889944, 0.1065626393, -0.0752896400, 0.0429096138, -0.0161657367, 0.0028662257)
APPROX_RAD = 5e-8


def frustum_counts(
    xyz: np.ndarray, position, grid: Grid, K: Intrinsics, max_range: float = VIEW_RANGE_M, keep: np.ndarray | None = None, threads: int = 1
) -> np.ndarray:
    """(rows, cols): how many points each LocMap cell's view at ``position`` sees (``in_view``): the max-visibility
    baseline's score and ActLoc's visibility input; ``keep``: a mask of the points to count (instead of a copy);
    ``threads``: how many to count on (one inference's cores; a build's workers already fill theirs)."""
    xyz = np.ascontiguousarray(np.asarray(xyz).reshape(-1, 3))
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    mask = np.ones(0, bool) if keep is None else np.ascontiguousarray(keep, bool)
    if keep is not None and len(mask) != len(xyz):
        raise ValueError(f"keep has {len(mask)} entries for {len(xyz)} points")
    pos = np.asarray(position, np.float64).reshape(3)
    T, view = _rows(grid, K)
    right, left = (K.width - 0.5 - K.cx) / K.fx, (-0.5 - K.cx) / K.fx
    args = (xyz, mask, pos, float(max_range) ** 2, VIEW_MIN_DEPTH_M, T, math.radians(grid.yaw_start_deg), 1.0 / math.radians(grid.yaw_step_deg),
            grid.cols, right, left, cam_from_world_rotations(grid), view)  # fmt: skip
    threads = max(1, min(threads, len(xyz) // 20_000))  # a thread per 20k points at most: below, its start-up costs more
    if threads == 1:
        out, near = _closed_form(0, 1, *args)
    else:  # every threads-th point in each (the pass holds no lock: numba releases the GIL)
        parts = list(thread_pool(threads, "frustum").map(lambda t: _closed_form(t, threads, *args), range(threads)))
        out, near = sum(o for o, _ in parts), np.concatenate([nr for _, nr in parts])
    if len(near):
        _decide(out, xyz, pos, near, grid, K)
    return out


@functools.lru_cache(maxsize=16)
def _rows(grid: Grid, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """A grid's row constants for ``_block_arcs`` (the fields _SP ... _BAND_HI by row) and the image bounds for
    ``_every_cell``: the same for every waypoint, so made once."""
    pitch = grid.pitches().astype(np.float64)
    sp, cp = np.sin(np.radians(pitch)), np.cos(np.radians(pitch))
    band_lo, band_hi = _row_elevations(sp, cp, K)
    tests, inv_scale = _row_tests(sp, cp, K)
    with np.errstate(divide="ignore"):
        inv_cp = 1.0 / cp
    T = np.stack([sp, cp, inv_cp, *tests[:, 0].T, *tests[:, 1].T, inv_scale, band_lo, band_hi])
    view = np.array([K.fx, K.fy, -0.5 - K.cx, K.width - 0.5 - K.cx, -0.5 - K.cy, K.height - 0.5 - K.cy])
    T.flags.writeable = view.flags.writeable = False
    return T, view


def _row_elevations(sp: np.ndarray, cp: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the least and greatest sine of elevation of a ray through its image (widened by 1e-9 for rounding): a
    point outside them is in none of the row's views. The ray through (x, y) on the image plane (y down) has sine of
    elevation (sp - y cp) / |(x, y, 1)|; its extremes lie at the corners, at x = 0 on the top and bottom edges, where
    its derivative in y vanishes on the side edges, or at the zenith or nadir inside the image."""
    xs = np.array([-0.5 - K.cx, K.width - 0.5 - K.cx]) / K.fx
    ys = np.array([-0.5 - K.cy, K.height - 0.5 - K.cy]) / K.fy
    lo, hi = np.empty(len(sp)), np.empty(len(sp))
    for i, (s, c) in enumerate(zip(sp, cp, strict=True)):
        pts = [(x, y) for x in xs for y in ys]
        if xs[0] <= 0.0 <= xs[1]:
            pts += [(0.0, y) for y in ys]
        if abs(s) > 1e-12:
            pts += [(x, y) for x in xs for y in [-c * (1 + x * x) / s] if ys[0] <= y <= ys[1]]
            if xs[0] <= 0.0 <= xs[1] and ys[0] <= -c / s <= ys[1]:
                pts.append((0.0, -c / s))  # the zenith (or nadir) is in view
        v = np.array([(s - y * c) / np.sqrt(1 + x * x + y * y) for x, y in pts])
        lo[i], hi[i] = max(v.min() - 1e-9, -1.0), min(v.max() + 1e-9, 1.0)
    return lo, hi


def _row_tests(sp: np.ndarray, cp: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per row, its two image-row tests as c ce cos u >= (Q / se) se: (rows, 2, [c, Q / se, 1 / c]), c = 0 where the
    edge is level; and 1 / the smallest scale the bounds divide by (the rounding's)."""
    ya, yb = (-0.5 - K.cy) / K.fy, (K.height - 0.5 - K.cy) / K.fy
    tests = np.zeros((len(sp), 2, 3))
    tests[:, 0, 0], tests[:, 0, 1] = sp - ya * cp, cp + ya * sp
    tests[:, 1, 0], tests[:, 1, 1] = yb * cp - sp, -(cp + yb * sp)
    level = np.abs(tests[:, :, 0]) < 1e-9
    tests[:, :, 0][level] = 0.0
    with np.errstate(divide="ignore"):
        tests[:, :, 2] = np.where(level, 0.0, 1.0 / np.where(level, 1.0, tests[:, :, 0]))
    scale = np.minimum(cp, np.where(level, np.inf, np.abs(tests[:, :, 0])).min(axis=1))
    with np.errstate(divide="ignore"):
        return tests, 1.0 / scale


def _decide(out: np.ndarray, xyz: np.ndarray, pos: np.ndarray, near: np.ndarray, grid: Grid, K: Intrinsics) -> None:
    """Adds what ``in_view`` itself says for the (row, point, column) triples the closed form left to it, on the same
    matrix product as one projection per cell: the same rounding."""
    n, cols = len(xyz), grid.cols
    R = cam_from_world_rotations(grid)
    near = np.unique(near)  # a cell reached from both ends of an arc, or from both arcs: once
    for i in np.unique(near // (n * cols)):
        key = near[near // (n * cols) == i] % (n * cols)
        ids, idx = np.unique(key // cols, return_inverse=True)
        seen = _project(xyz[ids], pos, R[i * cols : (i + 1) * cols], K)[idx, key % cols]
        out[i] += np.bincount(key % cols, seen, cols).astype(np.int64)


def _project(xyz: np.ndarray, pos: np.ndarray, cells: np.ndarray, K: Intrinsics) -> np.ndarray:
    """(n, cols) ``in_view`` of points in every view of a row: the rule itself (in range already)."""
    d = np.asarray(xyz, np.float64) - pos
    pc = (d @ cells.reshape(-1, 3).T).reshape(len(d), len(cells), 3)
    return in_view(pc, K, np.inf)


@numba.njit(cache=True)
def _poly7(x: float, c) -> float:
    """c[0] + c[1] x + ... + c[7] x^7 by Estrin's scheme (a shallower chain than Horner's)."""
    x2 = x * x
    return (c[0] + c[1] * x) + x2 * (c[2] + c[3] * x) + x2 * x2 * ((c[4] + c[5] * x) + x2 * (c[6] + c[7] * x))


@numba.njit(cache=True)
def acos_approx(x: float) -> float:
    a = abs(x)
    r = math.sqrt(1.0 - a) * _poly7(a, _ACOS)
    flipped = math.pi - r
    return flipped if x < 0 else r  # (written as selects, not branches: the block loop runs on vector lanes)


@numba.njit(cache=True, error_model="numpy")
def atan2_approx(y: float, x: float) -> float:
    ax, ay = abs(x), abs(y)
    steep = ay > ax
    num = ax if steep else ay
    den = ay if steep else ax
    t = num / (den if den > 0.0 else 1.0)
    t2 = t * t
    r = t * (1.0 + t2 * _poly7(t2, _ATAN))
    r1 = 0.5 * math.pi - r
    r = r1 if steep else r
    r2 = math.pi - r
    r = r2 if x < 0 else r
    r3 = -r
    r = r3 if y < 0 else r
    return 0.0 if den == 0.0 else r


@numba.njit(cache=True)
def _every_cell(out, near, n_near, R, view, i, p, n, cols, dx, dy, dz, min_depth):
    """Point p projected into every view of row i where the closed form does not hold: ``in_view``'s five tests on
    each cell's rotation, a test within 1e-10 (relative) of its edge left to the rule itself (``near``)."""
    fx, fy, x_lo, x_hi, y_lo, y_hi = view[0], view[1], view[2], view[3], view[4], view[5]
    for j in range(cols):
        Rc = R[i * cols + j]
        x = Rc[0, 0] * dx + Rc[0, 1] * dy + Rc[0, 2] * dz
        y = Rc[1, 0] * dx + Rc[1, 1] * dy + Rc[1, 2] * dz
        z = Rc[2, 0] * dx + Rc[2, 1] * dy + Rc[2, 2] * dz
        seen, sure = True, True
        for a, b in ((z, min_depth), (fx * x, x_lo * z), (x_hi * z, fx * x), (fy * y, y_lo * z), (y_hi * z, fy * y)):
            if abs(a - b) <= 1e-10 * (abs(a) + abs(b)):
                sure = False
            elif a < b:
                seen = False
                break
        if not seen:
            continue
        if sure:
            out[i, j] += 1
        else:
            near = _grow(near, n_near)
            near[n_near], n_near = (i * n + p) * cols + j, n_near + 1
    return near, n_near


@numba.njit(cache=True)
def _grow(buf: np.ndarray, n: int) -> np.ndarray:
    if n < len(buf):
        return buf
    out = np.empty(2 * len(buf), buf.dtype)
    out[:n] = buf[:n]
    return out


@numba.njit(cache=True, error_model="numpy")
def _x_root(t: float, k: float, cp: float):
    """The u in front of the camera where the image column x/z equals t, and its rounding. There x/z = -sin u / D with
    D = cp cos u + k > 0, which falls monotonically when cos(p + e) > 0: one root. Squared, the test is a quadratic in
    cos u whose larger root has D > 0 (its discriminant is >= 1 there, so the root is well conditioned); atan2 takes
    its sine and cosine unnormalised."""
    sq = math.sqrt(max(1.0 + t * t * cp * cp - t * t * k * k, 0.0))
    return atan2_approx(-t * (k + cp * sq), sq - t * t * cp * k), _EPS * (1 + abs(t)) * (1 + abs(k))  # (over den > 0)


@numba.njit(cache=True)
def _margin(err: float) -> float:
    """How far (radians) a closed-form arc end may be from the true one: arccos moves at most sqrt(2 delta) for an
    argument off by delta (at its ends), with room to spare; plus the approximate angles' error, twice (the point's
    azimuth and the arc's end)."""
    return 1e-7 + 2.0 * APPROX_RAD + 2.0 * math.sqrt(err)


_NONE, _EVERY_CELL, _ARCS = 0, 1, 2  # what a point is to a row: in no view, to be projected into every cell, or arcs
_NEAR = (4, 8)  # flags: arc 0 / arc 1 has an end within the margin of a cell's edge
_RUN_BITS = 21  # a run packed with its first cell: start + 2^21 length (both below 2^21: exact in a float)
_RUN = float(1 << _RUN_BITS)
_BLOCK = 256  # points per block: their work fits in the first-level cache
_BINS = 64  # elevation buckets: a block of points whose elevations are close meets few rows
(_SP, _CP, _INV_CP, _C0, _Q0, _IC0, _C1, _Q1, _IC1, _INV_SCALE, _BAND_LO, _BAND_HI) = range(12)  # a row's constants


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _block_arcs(P, lo, hi, T, i, inv_step, cols, right, left, W):
    """What the points lo..hi of ``P`` are to row i (``_closed_form``), written to W[:, j]: the two arcs' ends in cell
    units (0-3), each arc's run of cells strictly inside it packed with its first cell (4, 5; 0 unless the point's
    kind is arcs), the margin in cells (6), and the kind with the _NEAR flags (7). Written as selects, with no
    branch, so the compiler runs the loop on vector lanes (the points of a block share the row)."""
    s, c, inv_cp, inv_scale = T[_SP, i], T[_CP, i], T[_INV_CP, i], T[_INV_SCALE, i]
    c0, q0, ic0, c1, q1, ic1 = T[_C0, i], T[_Q0, i], T[_IC0, i], T[_C1, i], T[_Q1, i], T[_IC1, i]
    band_lo, band_hi, symmetric = T[_BAND_LO, i], T[_BAND_HI, i], left == -right
    for j in range(hi - lo):
        se, ce0, m, inv_ce, az = P[0, lo + j], P[1, lo + j], P[2, lo + j], P[3, lo + j], P[4, lo + j]
        inband = (band_lo <= se) & (se <= band_hi)  # within the elevations the row's images reach
        polar = (c * ce0 - s * se <= 1e-6) | (ce0 < 1e-9)  # cos(p + e) <= 0: the circle of yaws wraps a pole
        # the depth and image-row tests as bounds on cos u (lo <= cos u <= hi), each row test as c ce cos u >= Q:
        # y >= ya z and y < yb z (camera frame over r, y down); c and Q / se are the row's (``_row_tests``); a level
        # edge (c = 0): Q alone decides, unless the point is on it
        Q0, Q1 = q0 * se, q1 * se
        degenerate = ((c0 == 0.0) & (abs(Q0) <= 2e-9)) | ((c1 == 0.0) & (abs(Q1) <= 2e-9))
        none = ((c0 == 0.0) & (Q0 > 2e-9)) | ((c1 == 0.0) & (Q1 > 2e-9))
        t0, t1 = Q0 * ic0 * inv_ce, Q1 * ic1 * inv_ce
        lo_c, hi_c = (m - s * se) * inv_cp * inv_ce, 2.0
        lo_c = max(lo_c, t0) if c0 > 0 else lo_c
        hi_c = min(hi_c, t0) if c0 < 0 else hi_c
        lo_c = max(lo_c, t1) if c1 > 0 else lo_c
        hi_c = min(hi_c, t1) if c1 < 0 else hi_c
        err = 2.5 * _EPS * inv_scale * inv_ce  # t's rounding where |t| < 1.5 (beyond, the bound clips to +-1 exactly)
        empty = none | (lo_c > 1 + err) | (hi_c < -1 - err) | (lo_c > hi_c + 2 * err)
        k = s * se * inv_ce
        x1, ex1 = _x_root(right, k, c)  # the image's right edge (x/z falls as u grows) ...
        xl, exl = _x_root(left, k, c)  # ... then its left (x/z is odd in u)
        x2 = -x1 if symmetric else xl
        ex2 = ex1 if symmetric else exl
        acos_hi, acos_lo = acos_approx(min(max(hi_c, -1.0), 1.0)), acos_approx(max(min(lo_c, 1.0), -1.0))
        u1 = acos_hi if hi_c < 1.0 else 0.0  # lo <= cos u <= hi: u1 <= |u| <= u2
        u2 = acos_lo if lo_c > -1.0 else math.pi
        eta = _margin(max(err, max(ex1, ex2)))
        # an upper bound on cos u: the arcs u1 <= u <= u2 and -u2 <= u <= -u1; else one through u = 0. An arc
        # emptier than its margin: none
        two = hi_c < 1.0
        a0 = max(u1, x1) if two else max(-u2, x1)
        b0 = min(u2, x2)
        a1, b1 = max(-u2, x1), min(-u1, x2)
        v0 = b0 - a0 >= -2 * eta
        v1 = two & (b1 - a1 >= -2 * eta)
        ep = eta * inv_step
        kind = 2.0  # (the kinds as floats: an integer select keeps the loop off the vector lanes)
        kind = 1.0 if ((v0 | v1) & (ep > 0.25)) else kind  # a margin near a cell's width: project every cell
        kind = 1.0 if (polar | degenerate) else kind
        kind = 0.0 if empty else kind
        kind = 1.0 if c < 1e-9 else kind  # looking straight up or down: every yaw is the same circle
        kind = 0.0 if not inband else kind
        # yaw y sees the point when u = azimuth - y is in [a, b]: y in [azimuth - b, azimuth - a], in cell units. A
        # run holds the cells more than the margin inside an arc, where the closed form cannot be wrong; the cells
        # within the margin of an end are the rule's to decide. The two never share a cell: a point's two arcs lie on
        # either side of u = 0 at least 2 u1 > 0 apart, and every arc lies in front of the camera.
        arcs = kind == 2.0
        pl0, ph0, pl1, ph1 = (az - b0) * inv_step, (az - a0) * inv_step, (az - b1) * inv_step, (az - a1) * inv_step
        s0, s1 = np.floor(pl0 + ep) + 1.0, np.floor(pl1 + ep) + 1.0
        r0 = min(max(np.ceil(ph0 - ep) - s0, 0.0), float(cols))
        r1 = min(max(np.ceil(ph1 - ep) - s1, 0.0), float(cols))
        n0 = (abs(np.floor(pl0 + 0.5) - pl0) <= ep) | (abs(np.floor(ph0 + 0.5) - ph0) <= ep)  # (a tie is 0.5 away)
        n1 = (abs(np.floor(pl1 + 0.5) - pl1) <= ep) | (abs(np.floor(ph1 + 0.5) - ph1) <= ep)
        W[0, j], W[1, j], W[2, j], W[3, j] = pl0, ph0, pl1, ph1
        W[4, j] = (s0 - cols * np.floor(s0 / cols)) + _RUN * r0 if (arcs & v0) else 0.0
        W[5, j] = (s1 - cols * np.floor(s1 / cols)) + _RUN * r1 if (arcs & v1) else 0.0
        W[6, j] = ep
        W[7, j] = kind + (4.0 if (arcs & v0 & n0) else 0.0) + (8.0 if (arcs & v1 & n1) else 0.0)


@numba.njit(cache=True)
def _offset(xyz, mask, p, pos, max_r2, min_depth):
    """Point p's offset from ``pos`` and its squared range, and whether any view may see it: kept by the mask, within
    range and farther than the minimum depth (nearer, it is in no view)."""
    dx, dy, dz = np.float64(xyz[p, 0]) - pos[0], np.float64(xyz[p, 1]) - pos[1], np.float64(xyz[p, 2]) - pos[2]
    r2 = dx * dx + dy * dy + dz * dz
    return (len(mask) == 0 or mask[p]) and r2 <= max_r2 and r2 > min_depth * min_depth, dx, dy, dz, r2


@numba.njit(cache=True, nogil=True)
def _in_range(first, step, xyz, mask, pos, max_r2, min_depth, yaw0):
    """The points first, first + step, ... in range, ordered by elevation bucket (a counting sort): (8, k) of sine and
    cosine of elevation, min depth / range, 1 / cosine, azimuth from yaw0, and the offset from ``pos``; their indices.
    Two passes, so that only the points in range take the eight fields (a large map's far landmarks take none)."""
    n = len(xyz)
    ids, bucket = np.empty(max((n - first + step - 1) // step, 0), np.int64), np.empty(max((n - first + step - 1) // step, 0), np.int32)
    starts = np.zeros(_BINS + 1, np.int64)
    k = 0
    for p in range(first, n, step):
        seen, dx, dy, dz, r2 = _offset(xyz, mask, p, pos, max_r2, min_depth)
        if not seen:
            continue
        ids[k], bucket[k] = p, min(max(int((dz / math.sqrt(r2) + 1.0) * 0.5 * _BINS), 0), _BINS - 1)
        starts[bucket[k] + 1] += 1
        k += 1
    for b in range(_BINS):
        starts[b + 1] += starts[b]
    P, order = np.empty((8, k)), np.empty(k, np.int64)
    for q in range(k):
        t, p = starts[bucket[q]], ids[q]
        starts[bucket[q]] += 1
        _, dx, dy, dz, r2 = _offset(xyz, mask, p, pos, max_r2, min_depth)
        r = math.sqrt(r2)
        se, ce0 = dz / r, math.sqrt(dx * dx + dy * dy) / r
        P[0, t], P[1, t], P[2, t], P[3, t] = se, ce0, min_depth / r, 1.0 / max(ce0, 1e-9)  # (straight up or down is polar)
        P[4, t], P[5, t], P[6, t], P[7, t] = atan2_approx(dy, dx) - yaw0, dx, dy, dz
        order[t] = p
    return P, order


@numba.njit(cache=True, nogil=True)
def _closed_form(first, step, xyz, mask, pos, max_r2, min_depth, T, yaw0, inv_step, cols, right, left, R, view):
    """Per row, how many of the points first, first + step, ... the views see, and the (row, point, column) triples
    the rule must decide: on an arc's end, or too near an image edge when projected. The points in range, by
    elevation, in blocks: for each block and each row its images may reach, every point's arcs at once
    (``_block_arcs``), then their runs added to the row."""
    n, rows = len(xyz), T.shape[1]
    diff = np.zeros((rows, 2 * cols + 1), np.int64)  # each run as +1 at its start, -1 past its end (wrapped once)
    out = np.zeros((rows, cols), np.int64)
    near, n_near = np.empty(256, np.int64), 0
    P, order = _in_range(first, step, xyz, mask, pos, max_r2, min_depth, yaw0)
    W = np.empty((8, _BLOCK))
    for lo in range(0, P.shape[1], _BLOCK):
        hi = min(lo + _BLOCK, P.shape[1])
        se_min, se_max = P[0, lo:hi].min(), P[0, lo:hi].max()
        for i in range(rows):
            if T[_BAND_HI, i] < se_min or T[_BAND_LO, i] > se_max:  # no point of the block within the row's elevations
                continue
            _block_arcs(P, lo, hi, T, i, inv_step, cols, right, left, W)
            for j in range(hi - lo):
                for a in range(2):  # (no run: +1 and -1 on one cell)
                    packed = int(W[4 + a, j])
                    start = packed & (int(_RUN) - 1)
                    diff[i, start] += 1
                    diff[i, start + (packed >> _RUN_BITS)] -= 1
                code = int(W[7, j])
                if not code & (_EVERY_CELL | _NEAR[0] | _NEAR[1]):  # in no view, or in arcs with no end to decide
                    continue
                p, q = order[lo + j], lo + j
                if code & 3 == _EVERY_CELL:
                    near, n_near = _every_cell(out, near, n_near, R, view, i, p, n, cols, P[5, q], P[6, q], P[7, q], min_depth)
                    continue
                for a in range(2):
                    if code & _NEAR[a]:
                        for e in (W[2 * a, j], W[2 * a + 1, j]):
                            col = math.floor(e + 0.5)  # the nearest cell boundary
                            if abs(col - e) <= W[6, j]:  # a tiny arc, or an end on a cell: the rule decides that cell
                                near = _grow(near, n_near)
                                near[n_near], n_near = (i * n + p) * cols + int(col) % cols, n_near + 1
    for i in range(rows):
        run = 0
        for j in range(cols):
            run += diff[i, j]
            out[i, j] += run
        for j in range(cols, 2 * cols):
            run += diff[i, j]
            out[i, j - cols] += run
    return out, near[:n_near]
