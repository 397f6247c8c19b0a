"""The one visibility rule, timed: ``frustum.frustum_counts`` (per point, the arcs of yaw that see it in closed form)
beside the count before it (each cell projects the points in its elevation band and azimuth window), elevation bands
alone and the plain count (every point in range for every row), on a dense map, at the paper's three grids, the four
alternating per waypoint. Prints each, their ratios, and checks that the counts are identical.
Run: python -m benchmarks.visibility [--points 150000]"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.frustum import frustum_counts
from pipeline.geometry import (
    VIEW_MIN_DEPTH_M,
    VIEW_RANGE_M,
    Grid,
    Intrinsics,
    cam_from_world_rotations,
    half_diagonal_deg,
    in_view,
)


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


def every_row(xyz: np.ndarray, position, grid: Grid, K: Intrinsics, bands: bool = False) -> np.ndarray:
    """The plain count; with ``bands``, each row over the points in its elevation band (the count before azimuth windows)."""
    d = xyz - position
    r2 = np.einsum("ij,ij->i", d, d)
    d = d[(r2 <= VIEW_RANGE_M**2) & (r2 > VIEW_MIN_DEPTH_M**2)]
    elev = np.degrees(np.arcsin(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1.0, 1.0)))
    R = cam_from_world_rotations(grid)
    out = np.zeros(grid.rows * grid.cols, np.int64)
    for i, pitch in enumerate(grid.pitches()):
        cells = slice(i * grid.cols, (i + 1) * grid.cols)
        di = d[np.abs(elev - pitch) <= half_diagonal_deg(K) + 1e-6] if bands else d
        out[cells] = in_view((di @ R[cells].reshape(-1, 3).T).reshape(len(di), grid.cols, 3), K, np.inf).sum(axis=0)
    return out.reshape(grid.rows, grid.cols)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=150_000)
    ap.add_argument("--waypoints", type=int, default=10)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    xyz = rng.uniform([0, 0, 0], [20, 12, 2.8], size=(a.points, 3))  # a 20 x 12 m storey, landmarks floor to ceiling
    wps = rng.uniform([1, 1, 0.8], [19, 11, 2.0], size=(a.waypoints, 3))
    K = Intrinsics()
    ways = {"every row": lambda w, g: every_row(xyz, w, g, K), "elevation bands": lambda w, g: every_row(xyz, w, g, K, bands=True),
            "bands and azimuth windows": lambda w, g: azimuth_windows(xyz, w, g, K),
            "closed form (today)": lambda w, g: frustum_counts(xyz, w, g, K)}  # fmt: skip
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
        today = ms["closed form (today)"]
        ratios = f"today {ms['bands and azimuth windows'] / today:.2f}x faster than azimuth windows, {ms['elevation bands'] / today:.2f}x than bands alone"
        ratios += f", {ms['every row'] / today:.2f}x than every row"
        print(f"{a.points} landmarks, {grid.rows}x{grid.cols}: " + ", ".join(f"{k} {v:.1f} ms" for k, v in ms.items()) + f"; {ratios}; identical counts")


if __name__ == "__main__":
    main()
