"""The one visibility rule, timed: ``geometry.frustum_counts`` (rows restricted to the points in their elevation band)
beside the same count over every point in range for every row, on a dense map. Prints both, their ratio, and checks
that the counts are identical. Run: python -m benchmarks.visibility [--points 100000]"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.geometry import VIEW_RANGE_M, Grid, Intrinsics, cam_from_world_rotations, frustum_counts, in_view


def every_row(xyz: np.ndarray, position, grid: Grid, K: Intrinsics) -> np.ndarray:
    d = xyz - position
    d = d[np.einsum("ij,ij->i", d, d) <= VIEW_RANGE_M**2]
    R = cam_from_world_rotations(grid)
    out = np.zeros(grid.rows * grid.cols, np.int64)
    for i in range(grid.rows):
        cells = slice(i * grid.cols, (i + 1) * grid.cols)
        out[cells] = in_view((d @ R[cells].reshape(-1, 3).T).reshape(len(d), grid.cols, 3), K, np.inf).sum(axis=0)
    return out.reshape(grid.rows, grid.cols)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--waypoints", type=int, default=20)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    xyz = rng.uniform([0, 0, 0], [20, 12, 2.8], size=(a.points, 3))  # a 20 x 12 m storey, landmarks floor to ceiling
    wps = rng.uniform([1, 1, 0.8], [19, 11, 2.0], size=(a.waypoints, 3))
    grid, K = Grid(), Intrinsics()
    t_old = t_new = 0.0
    for w in wps:
        t0 = time.perf_counter()
        old = every_row(xyz, w, grid, K)
        t1 = time.perf_counter()
        new = frustum_counts(xyz, w, grid, K)
        t_new += time.perf_counter() - t1
        t_old += t1 - t0
        assert np.array_equal(old, new), "the counts differ"
    n = a.waypoints
    print(
        f"{a.points} landmarks, {n} waypoints, 6x18 grid: every row {1000 * t_old / n:.1f} ms, elevation bands {1000 * t_new / n:.1f} ms "
        f"per waypoint ({t_old / t_new:.2f}x), identical counts"
    )


if __name__ == "__main__":
    main()
