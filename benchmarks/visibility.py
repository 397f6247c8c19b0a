"""The one visibility rule, timed: ``frustum.frustum_counts`` (per point, the arcs of yaw that see it in closed form,
compiled, by blocks of points on vector lanes) beside the compiled pass before it (point by point, row by row), the
same closed form in numpy (the count before that), the count before that (each cell projects the points in its
elevation band and azimuth window) and the plain count (every point in range for every row), on a dense map, at the
paper's three grids, the six (today's on one and on two threads) alternating per waypoint. Prints each, their ratios, and checks that the counts are identical.
Run: python -m benchmarks.visibility [--points 150000]"""

from __future__ import annotations

import argparse
import math
import time

import numba
import numpy as np

from pipeline import frustum
from pipeline.frustum import _ARCS, _EVERY_CELL, _NONE, _every_cell, _grow, acos_approx, atan2_approx, frustum_counts
from pipeline.geometry import VIEW_MIN_DEPTH_M, VIEW_RANGE_M, Grid, Intrinsics, cam_from_world_rotations, half_diagonal_deg, in_view


def azimuth_halfwidth_deg(pitch_deg: float, band_deg: float) -> float:
    """How far in azimuth from a view's axis (at ``pitch_deg``) a direction can lie and still be within ``band_deg`` of
    it, over directions whose elevation is within ``band_deg`` of the pitch: 180 when nothing bounds it (near a pole).
    From the haversine of the angle between two directions, hav(g) = hav(de) + cos(e1) cos(e2) hav(da)."""
    worst = abs(pitch_deg) + band_deg  # the band's elevation farthest from the horizon
    if worst >= 90.0:
        return 180.0
    hav = np.sin(np.radians(band_deg) / 2) ** 2 / (np.cos(np.radians(worst)) * np.cos(np.radians(pitch_deg)))
    return 180.0 if hav >= 1.0 else float(np.degrees(2 * np.arcsin(np.sqrt(hav)))) + 1e-6


def azimuth_windows(xyz: np.ndarray, position, grid: Grid, K: Intrinsics, max_range: float = VIEW_RANGE_M) -> np.ndarray:
    """The count before the closed form: each cell projects the points within the image's half-diagonal of its axis,
    in elevation (the row's band) and in azimuth (``azimuth_halfwidth_deg``, bisection in the band sorted by azimuth)."""
    d = np.asarray(xyz, np.float64).reshape(-1, 3) - np.asarray(position, np.float64)
    r2 = np.einsum("ij,ij->i", d, d)
    keep = (r2 <= max_range**2) & (r2 > VIEW_MIN_DEPTH_M**2)  # nearer than the minimum depth: in no view
    d, r = d[keep], np.sqrt(r2[keep])
    elev = np.degrees(np.arcsin(np.clip(d[:, 2] / r, -1.0, 1.0)))
    azim = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    band = half_diagonal_deg(K) + 1e-6
    R = cam_from_world_rotations(grid)
    axis = np.degrees(np.arctan2(R[:, 2, 1], R[:, 2, 0]))  # each view's optical axis (cam_from_world's third row), in azimuth
    out = np.zeros(grid.rows * grid.cols, np.int64)
    for i, pitch in enumerate(grid.pitches()):
        cells = slice(i * grid.cols, (i + 1) * grid.cols)
        row = np.abs(elev - pitch) <= band
        di, ai = d[row], azim[row]
        half = azimuth_halfwidth_deg(float(pitch), band)
        if half >= 180.0:  # near a pole every azimuth may be in view: one product for the row
            pc = (di @ R[cells].reshape(-1, 3).T).reshape(len(di), grid.cols, 3)
            out[cells] = in_view(pc, K, np.inf).sum(axis=0)  # in range already: a rotation keeps the distance
            continue
        order = np.argsort(ai, kind="stable")
        ai = np.concatenate([ai[order] - 360.0, ai[order], ai[order] + 360.0])  # any window narrower than 360 deg is one slice
        di = np.concatenate([di[order]] * 3)
        lo = np.searchsorted(ai, axis[cells] - half, side="left")
        hi = np.searchsorted(ai, axis[cells] + half, side="right")
        for c, a, b in zip(range(cells.start, cells.stop), lo, hi, strict=True):
            out[c] = in_view(di[a:b] @ R[c].T, K, np.inf).sum()
    return out.reshape(grid.rows, grid.cols)


def every_row(xyz: np.ndarray, position, grid: Grid, K: Intrinsics) -> np.ndarray:
    """The plain count: every point in range projected into every cell."""
    d = xyz - position
    r2 = np.einsum("ij,ij->i", d, d)
    d = d[(r2 <= VIEW_RANGE_M**2) & (r2 > VIEW_MIN_DEPTH_M**2)]
    R = cam_from_world_rotations(grid)
    out = np.zeros(grid.rows * grid.cols, np.int64)
    for i in range(grid.rows):
        cells = slice(i * grid.cols, (i + 1) * grid.cols)
        out[cells] = in_view((d @ R[cells].reshape(-1, 3).T).reshape(len(d), grid.cols, 3), K, np.inf).sum(axis=0)
    return out.reshape(grid.rows, grid.cols)


# The closed form as numpy wrote it before the compiled pass (pipeline/frustum.py at f873581): sorted by elevation,
# each row's points one slice, every step a whole-array operation.
_EPS = 1e-14  # a bound on the rounding of the closed form's O(1) inputs


def numpy_closed_form(xyz: np.ndarray, position, grid: Grid, K: Intrinsics, max_range: float = VIEW_RANGE_M) -> np.ndarray:
    d = np.asarray(xyz, np.float64).reshape(-1, 3) - np.asarray(position, np.float64)
    r2 = np.einsum("ij,ij->i", d, d)
    keep = (r2 <= max_range**2) & (r2 > VIEW_MIN_DEPTH_M**2)  # nearer than the minimum depth: in no view
    d, r = d[keep], np.sqrt(r2[keep])
    h = np.hypot(d[:, 0], d[:, 1])
    el = np.arctan2(d[:, 2], h)
    order = np.argsort(el, kind="stable")
    d, r, h, elev = d[order], r[order], h[order], np.degrees(el[order])
    se, ce, m = d[:, 2] / r, h / r, VIEW_MIN_DEPTH_M / r
    az = np.arctan2(d[:, 1], d[:, 0]) - np.radians(grid.yaw_start_deg)
    band = half_diagonal_deg(K) + 1e-6
    R = cam_from_world_rotations(grid)
    out = np.zeros((grid.rows, grid.cols), np.int64)
    for i, pitch in enumerate(grid.pitches()):
        a, b = int(np.searchsorted(elev, pitch - band, side="left")), int(np.searchsorted(elev, pitch + band, side="right"))
        cells = R[i * grid.cols : (i + 1) * grid.cols]
        out[i] = _row_counts(d[a:b], az[a:b], se[a:b], ce[a:b], m[a:b], float(pitch), grid, K, cells)
    return out


def _exact(d: np.ndarray, cells: np.ndarray, K: Intrinsics) -> np.ndarray:
    """(n, cols) ``in_view`` of every point in every view of the row: the rule itself (in range already)."""
    pc = (d @ cells.reshape(-1, 3).T).reshape(len(d), len(cells), 3)
    return in_view(pc, K, np.inf)


def _c_bounds(se, ce, m, sp: float, cp: float, K: Intrinsics):
    """The depth and image-row tests as bounds on cos u: lo <= cos u <= hi, with the bounds' rounding (err), points no
    yaw can show (none) and points a test cannot decide alone (degenerate: a row whose top or bottom edge is level,
    a point on it)."""
    ya, yb = (-0.5 - K.cy) / K.fy, (K.height - 0.5 - K.cy) / K.fy
    lo = (m - sp * se) / (cp * ce)  # depth: cp ce cos u + sp se > m, and cp ce > 0
    hi = np.full(len(se), 2.0)
    none, degenerate = np.zeros(len(se), bool), np.zeros(len(se), bool)
    scale = cp
    # the rows' tests, each as c ce cos u >= Q: y >= ya z and y < yb z (camera frame over r, y down); c is the row's
    for c, Q in ((sp - ya * cp, (cp + ya * sp) * se), (yb * cp - sp, -(cp + yb * sp) * se)):
        if abs(c) < 1e-9:  # the edge is level: Q alone decides, unless the point is on it
            degenerate |= np.abs(Q) <= 2e-9
            none |= Q > 2e-9
            continue
        scale = min(scale, abs(c))
        t = Q / (c * ce)
        lo, hi = (np.maximum(lo, t), hi) if c > 0 else (lo, np.minimum(hi, t))
    err = 2.5 * _EPS / (scale * ce)  # t's rounding where |t| < 1.5 (beyond, the bound clips to +-1 exactly)
    none |= (lo > 1 + err) | (hi < -1 - err) | (lo > hi + 2 * err)
    return lo, hi, err, none, degenerate


def _x_root(t: float, k: np.ndarray, cp: float) -> tuple[np.ndarray, np.ndarray]:
    """The u in front of the camera where the image column x/z equals t, and its rounding. There x/z = -sin u / D with
    D = cp cos u + k > 0, which falls monotonically when cos(p + e) > 0: one root. Squared, the test is a quadratic in
    cos u whose larger root has D > 0 (its discriminant is >= 1 there, so the root is well conditioned)."""
    den = 1.0 + t * t * cp * cp
    sq = np.sqrt(np.maximum(den - t * t * k * k, 0.0))
    return np.arctan2(-t * (k + cp * sq) / den, (sq - t * t * cp * k) / den), _EPS * (1 + abs(t)) * (1 + np.abs(k))


def _margin(err: np.ndarray) -> np.ndarray:
    """How far (radians) a closed-form arc end may be from the true one: arccos moves at most sqrt(2 delta) for an
    argument off by delta (at its ends), with room to spare."""
    return 1e-7 + 2.0 * np.sqrt(err)


def _arcs(se, ce, m, pitch: float, K: Intrinsics):
    """The arcs of u = azimuth - yaw that see the points, as flat arrays (the point each belongs to, its ends, their
    margin), and the points the closed form leaves to ``in_view`` (exact)."""
    sp, cp = np.sin(np.radians(pitch)), np.cos(np.radians(pitch))
    polar = (cp * ce - sp * se <= 1e-6) | (ce < 1e-9)  # cos(p + e) <= 0: the point's circle of yaws wraps a pole
    ce = np.maximum(ce, 1e-9)  # (a point straight up or down is polar)
    lo, hi, err, none, degenerate = _c_bounds(se, ce, m, sp, cp, K)
    exact = ~none & (polar | degenerate)
    live = np.flatnonzero(~none & ~exact)
    lo, hi, err, k = lo[live], hi[live], err[live], sp * se[live] / ce[live]
    right, left = (K.width - 0.5 - K.cx) / K.fx, (-0.5 - K.cx) / K.fx
    x1, ex1 = _x_root(right, k, cp)  # the image's right edge (x/z falls as u grows) ...
    x2, ex2 = (-x1, ex1) if left == -right else _x_root(left, k, cp)  # ... then its left (x/z is odd in u)
    u1, u2 = np.arccos(np.clip(hi, -1.0, 1.0)), np.arccos(np.clip(lo, -1.0, 1.0))  # lo <= cos u <= hi: u1 <= |u| <= u2
    eta = _margin(np.maximum(err, np.maximum(ex1, ex2)))
    two = hi < 1.0  # an upper bound on cos u: the arcs u1 <= u <= u2 and -u2 <= u <= -u1; else one through u = 0
    a = np.concatenate([np.maximum(np.where(two, u1, -u2), x1), np.maximum(-u2[two], x1[two])])
    b = np.concatenate([np.minimum(u2, x2), np.minimum(-u1[two], x2[two])])
    pts, eta = np.concatenate([live, live[two]]), np.concatenate([eta, eta[two]])
    ok = b - a >= -2 * eta  # an arc emptier than its margin: none
    return pts[ok], a[ok], b[ok], eta[ok], exact


def _row_counts(d, az, se, ce, m, pitch: float, grid: Grid, K: Intrinsics, cells: np.ndarray) -> np.ndarray:
    cols = grid.cols
    if np.cos(np.radians(pitch)) < 1e-9:  # looking straight up or down: every yaw is the same circle
        return _exact(d, cells, K).sum(axis=0)
    pts, a, b, eta, exact = _arcs(se, ce, m, pitch, K)
    step = np.radians(grid.yaw_step_deg)
    ep = eta / step
    wide = ep > 0.25  # a margin near a cell's width: project every cell
    if wide.any():
        exact[pts[wide]] = True
    keep = ~exact[pts]
    pts, a, b, ep = pts[keep], a[keep], b[keep], ep[keep]
    # yaw y sees the point when u = azimuth - y is in [a, b]: y in [azimuth - b, azimuth - a], in cell units. A run
    # holds the cells more than the margin inside an arc, where the closed form cannot be wrong; the cells within the
    # margin of an end are the rule's to decide. The two never share a cell: a point's two arcs lie on either side of
    # u = 0 at least 2 u1 > 0 apart, and every arc lies in front of the camera, short of u = +-180.
    p_lo, p_hi = (az[pts] - b) / step, (az[pts] - a) / step
    s_lo = np.floor(p_lo + ep).astype(np.int64) + 1
    n = np.clip(np.ceil(p_hi - ep).astype(np.int64) - s_lo, 0, cols)  # the cells strictly inside: s_lo .. s_lo + n - 1
    start = s_lo % cols
    diff = np.bincount(start, n > 0, 2 * cols + 1) - np.bincount(start + n, n > 0, 2 * cols + 1)
    run = np.cumsum(diff)[: 2 * cols]
    out = (run[:cols] + run[cols:]).astype(np.int64)
    j = np.concatenate([np.rint(p_lo), np.rint(p_hi)])
    near = np.abs(j - np.concatenate([p_lo, p_hi])) <= np.concatenate([ep, ep])
    if near.any():
        key = np.unique(np.concatenate([pts, pts])[near] * cols + j[near].astype(np.int64) % cols)  # a tiny arc: one cell
        ids, idx = np.unique(key // cols, return_inverse=True)
        seen = _exact(d[ids], cells, K)[idx, key % cols]  # the same product as one projection per cell: the same rounding
        out += np.bincount(key % cols, seen, cols).astype(np.int64)
    if exact.any():
        out += _exact(d[exact], cells, K).sum(axis=0)
    return out


@numba.njit(cache=True)
def _row_arcs(se, ce0, m, inv_ce, sp, cp, inv_cp, tests, inv_scale, right, left, inv_step, arc_a, arc_b):
    """What a point (its elevation's sine and cosine, min depth / range) is to a row of views (pitch sp, cp): in none,
    to be projected into every cell (``_EVERY_CELL``: the closed form does not hold), or in the arcs of u = azimuth -
    yaw written to arc_a / arc_b; with how many arcs and their margin in cells."""
    if cp < 1e-9:  # looking straight up or down: every yaw is the same circle
        return _EVERY_CELL, 0, 0.0
    polar = (cp * ce0 - sp * se <= 1e-6) or (ce0 < 1e-9)  # cos(p + e) <= 0: the circle of yaws wraps a pole
    # the depth and image-row tests as bounds on cos u (lo <= cos u <= hi), each row test as c ce cos u >= Q:
    # y >= ya z and y < yb z (camera frame over r, y down); c and Q / se are the row's (``_row_tests``)
    lo, hi, none, degenerate = (m - sp * se) * inv_cp * inv_ce, 2.0, False, False
    for e in range(2):
        c, Q = tests[e, 0], tests[e, 1] * se
        if c == 0.0:  # the edge is level: Q alone decides, unless the point is on it
            degenerate |= abs(Q) <= 2e-9
            none |= Q > 2e-9
            continue
        t = Q * tests[e, 2] * inv_ce
        if c > 0:
            lo = max(lo, t)
        else:
            hi = min(hi, t)
    err = 2.5 * _EPS * inv_scale * inv_ce  # t's rounding where |t| < 1.5 (beyond, the bound clips to +-1 exactly)
    if none or lo > 1 + err or hi < -1 - err or lo > hi + 2 * err:
        return _NONE, 0, 0.0
    if polar or degenerate:
        return _EVERY_CELL, 0, 0.0
    k = sp * se * inv_ce
    x1, ex1 = frustum._x_root(right, k, cp)  # the image's right edge (x/z falls as u grows) ...
    x2, ex2 = (-x1, ex1) if left == -right else frustum._x_root(left, k, cp)  # ... then its left (x/z is odd in u)
    u1 = acos_approx(max(hi, -1.0)) if hi < 1.0 else 0.0  # lo <= cos u <= hi: u1 <= |u| <= u2
    u2 = acos_approx(min(lo, 1.0)) if lo > -1.0 else math.pi
    eta = frustum._margin(max(err, max(ex1, ex2)))
    if hi < 1.0:  # an upper bound on cos u: the arcs u1 <= u <= u2 and -u2 <= u <= -u1; else one through u = 0
        arcs = 2
        arc_a[0], arc_b[0], arc_a[1], arc_b[1] = max(u1, x1), min(u2, x2), max(-u2, x1), min(-u1, x2)
    else:
        arcs = 1
        arc_a[0], arc_b[0] = max(-u2, x1), min(u2, x2)
    live = 0
    for j in range(arcs):
        if arc_b[j] - arc_a[j] >= -2 * eta:  # an arc emptier than its margin: none
            arc_a[live], arc_b[live], live = arc_a[j], arc_b[j], live + 1
    ep = eta * inv_step
    if live and ep > 0.25:  # a margin near a cell's width: project every cell
        return _EVERY_CELL, 0, 0.0
    return _ARCS, live, ep


@numba.njit(cache=True, nogil=True)
def _point_by_point(
    first, step, xyz, mask, pos, max_r2, min_depth, band_lo, band_hi, sp_row, cp_row, inv_cp, tests, inv_scale, yaw0, inv_step, cols, right, left, R, view
):
    """``frustum._closed_form`` before it went by blocks of points (kept to time against it): each point's rows one
    by one, a scalar ``_row_arcs`` each."""
    n, rows = len(xyz), len(sp_row)
    diff = np.zeros((rows, 2 * cols + 1), np.int64)  # each run as +1 at its start, -1 past its end (wrapped once)
    out = np.zeros((rows, cols), np.int64)
    near, n_near = np.empty(256, np.int64), 0
    arc_a, arc_b = np.empty(2), np.empty(2)
    for p in range(first, n, step):
        seen, dx, dy, dz, r2 = frustum._offset(xyz, mask, p, pos, max_r2, min_depth)
        if not seen:
            continue
        r, h = math.sqrt(r2), math.sqrt(dx * dx + dy * dy)
        se, ce0, m = dz / r, h / r, min_depth / r
        inv_ce = 1.0 / max(ce0, 1e-9)  # (a point straight up or down is polar)
        az = atan2_approx(dy, dx) - yaw0
        for i in range(rows):
            if not (band_lo[i] <= se <= band_hi[i]):  # outside the elevations the row's images reach
                continue
            kind, live, ep = _row_arcs(se, ce0, m, inv_ce, sp_row[i], cp_row[i], inv_cp[i], tests[i], inv_scale[i], right, left, inv_step, arc_a, arc_b)
            if kind == _EVERY_CELL:
                near, n_near = _every_cell(out, near, n_near, R, view, i, p, n, cols, dx, dy, dz, min_depth)
            # yaw y sees the point when u = azimuth - y is in [a, b]: y in [azimuth - b, azimuth - a], in cell units.
            # A run holds the cells more than the margin inside an arc, where the closed form cannot be wrong; the
            # cells within the margin of an end are the rule's to decide. The two never share a cell: a point's two
            # arcs lie on either side of u = 0 at least 2 u1 > 0 apart, and every arc lies in front of the camera.
            for j in range(live):
                p_lo, p_hi = (az - arc_b[j]) * inv_step, (az - arc_a[j]) * inv_step
                s_lo = int(math.floor(p_lo + ep)) + 1
                run = min(max(int(math.ceil(p_hi - ep)) - s_lo, 0), cols)  # the cells strictly inside
                if run:
                    start = s_lo % cols
                    diff[i, start] += 1
                    diff[i, start + run] -= 1
                for e in (p_lo, p_hi):
                    col = math.floor(e + 0.5)  # the nearest cell boundary (a tie is 0.5 away: never within ep)
                    if abs(col - e) <= ep:  # a tiny arc, or an end on a cell: the rule decides that cell
                        near = _grow(near, n_near)
                        near[n_near], n_near = (i * n + p) * cols + int(col) % cols, n_near + 1
    for i in range(rows):
        run = 0
        for j in range(2 * cols):
            run += diff[i, j]
            out[i, j % cols] += run
    return out, near[:n_near]


def point_by_point(xyz: np.ndarray, position, grid: Grid, K: Intrinsics, max_range: float = VIEW_RANGE_M) -> np.ndarray:
    """The compiled count before blocks (one thread): the same closed form and the same rule on the same cells."""
    xyz = np.ascontiguousarray(np.asarray(xyz).reshape(-1, 3))
    pos = np.asarray(position, np.float64).reshape(3)
    T, view = frustum._rows(grid, K)
    tests = np.ascontiguousarray(np.stack([T[[frustum._C0, frustum._Q0, frustum._IC0]].T, T[[frustum._C1, frustum._Q1, frustum._IC1]].T], axis=1))
    right, left = (K.width - 0.5 - K.cx) / K.fx, (-0.5 - K.cx) / K.fx
    f = frustum
    rows = [T[k].copy() for k in (f._BAND_LO, f._BAND_HI, f._SP, f._CP, f._INV_CP)]
    yaw = (math.radians(grid.yaw_start_deg), 1.0 / math.radians(grid.yaw_step_deg), grid.cols)
    R = cam_from_world_rotations(grid)
    scene = (xyz, np.ones(0, bool), pos, float(max_range) ** 2, VIEW_MIN_DEPTH_M)
    out, near = _point_by_point(0, 1, *scene, *rows, tests, T[f._INV_SCALE].copy(), *yaw, right, left, R, view)
    if len(near):
        frustum._decide(out, xyz, pos, near, grid, K)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=150_000)
    ap.add_argument("--waypoints", type=int, default=10)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    xyz = rng.uniform([0, 0, 0], [20, 12, 2.8], size=(a.points, 3))  # a 20 x 12 m storey, landmarks floor to ceiling
    wps = rng.uniform([1, 1, 0.8], [19, 11, 2.0], size=(a.waypoints, 3))
    K = Intrinsics()
    ways = {"every row": lambda w, g: every_row(xyz, w, g, K), "bands and azimuth windows": lambda w, g: azimuth_windows(xyz, w, g, K),
            "numpy closed form": lambda w, g: numpy_closed_form(xyz, w, g, K), "compiled, point by point": lambda w, g: point_by_point(xyz, w, g, K),
            "compiled (today)": lambda w, g: frustum_counts(xyz, w, g, K),
            "compiled, 2 threads": lambda w, g: frustum_counts(xyz, w, g, K, threads=2)}  # fmt: skip
    frustum_counts(xyz[:10], wps[0], Grid(), K), point_by_point(xyz[:10], wps[0], Grid(), K)  # numba's compile before the clock
    for grid in (Grid(6, 18), Grid(12, 36), Grid(24, 72)):
        secs = dict.fromkeys(ways, 0.0)
        for w in wps:
            counts = []
            for name, fn in ways.items():
                t0 = time.perf_counter()
                counts.append(fn(w, grid))
                secs[name] += time.perf_counter() - t0
            assert all(np.array_equal(counts[0], c) for c in counts[1:]), "the counts differ"
        ms = {k: 1000 * v / len(wps) for k, v in secs.items()}
        today = ms["compiled (today)"]
        ratios = f"today {ms['compiled, point by point'] / today:.2f}x faster than point by point"
        ratios += f", {ms['numpy closed form'] / today:.2f}x than the numpy closed form"
        ratios += f", {ms['bands and azimuth windows'] / today:.2f}x than azimuth windows, {ms['every row'] / today:.2f}x than every row"
        ratios += f"; on 2 threads {today / ms['compiled, 2 threads']:.2f}x faster than on one"
        print(f"{a.points} landmarks, {grid.rows}x{grid.cols}: " + ", ".join(f"{k} {v:.1f} ms" for k, v in ms.items()) + f"; {ratios}; identical counts")


if __name__ == "__main__":
    main()
