"""The one visibility rule, timed: ``geometry.frustum_counts`` (each cell projects only the points within the image's
half-diagonal of its axis, in elevation and in azimuth) beside the previous count (elevation bands per row only) and
the plain one (every point in range for every row), on a dense map, at the paper's three grids, the three
alternating per waypoint. Prints each, their ratios, and checks that the counts are identical.
Run: python -m benchmarks.visibility [--points 150000]"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.geometry import (
    VIEW_MIN_DEPTH_M,
    VIEW_RANGE_M,
    Grid,
    Intrinsics,
    cam_from_world_rotations,
    frustum_counts,
    half_diagonal_deg,
    in_view,
)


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
            "bands and azimuth windows (today)": lambda w, g: frustum_counts(xyz, w, g, K)}  # fmt: skip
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
        today = ms["bands and azimuth windows (today)"]
        ratios = f"today {ms['elevation bands'] / today:.2f}x faster than bands alone, {ms['every row'] / today:.2f}x than every row"
        print(f"{a.points} landmarks, {grid.rows}x{grid.cols}: " + ", ".join(f"{k} {v:.1f} ms" for k, v in ms.items()) + f"; {ratios}; identical counts")


if __name__ == "__main__":
    main()
