"""Per-cell features of a waypoint's LocMap, in the groups the signal study compares (benchmarks/signal.py) and the
`gbdt` baseline learns from (model.methods.methods.GBDT).

- A, the control: the count of landmarks in view and the cell's pitch;
- B, what ActLoc's inputs can give: depth quantiles and the nearest landmark, the image-plane spread, the Fisher
  information of the bearings, colour variance, the angle to the nearest map camera's axis;
- C, what the map's tracks give: the in-view landmarks a map camera observed within 15/30/45 degrees of the query's
  ray (at a distance within 2x), those no nearer landmark of the map hides (model.observations), their reprojection
  error and track length.

Every feature reads only what a COLMAP model holds; the mesh's true visibility (group D) is a diagnostic of the study
and never computed here.
"""

from __future__ import annotations

import numpy as np

from model import observations as O
from pipeline.geometry import in_view, pixels, pose_from_view, rotation_from_quat

from .baselines import fisher_information

GROUPS = {
    "A": ("log_count", "pitch"),
    "B": ("depth_q10", "depth_q50", "depth_q90", "nearest", "spread_u", "spread_v", "fisher_min_eig", "rgb_std", "camera_axis_deg"),
    "C": ("seen15", "seen30", "seen45", "seen30_share", "unoccluded", "unoccluded_seen30", "mean_error", "mean_log_track"),
}
NEAR_CAMERA_M = 2.0  # the map cameras whose axes B's angle looks at: those this near the waypoint


def names(groups: tuple[str, ...]) -> list[str]:
    return [n for g in groups for n in GROUPS[g]]


class CellFeatures:
    """Features of every cell of one map level's waypoints; per-map work (footprints, camera axes) done once."""

    def __init__(self, L, groups: tuple[str, ...] = ("A", "B", "C")):
        self.L, self.groups = L, tuple(groups)
        self.xyz, self.rgb, self.err = (np.asarray(a, np.float64) for a in (L.xyz, L.rgb, L.err))  # once per map, not per cell
        self.axes = np.stack([rotation_from_quat(q)[2] for q in L.q]) if len(L.q) else np.zeros((0, 3))
        self.track = np.log2(np.maximum(np.asarray(L.track if L.track is not None else np.ones(len(L.xyz)), np.float64), 1.0))
        self._foot = O.footprints(L.xyz) if "C" in self.groups else None

    def __call__(self, w: int) -> np.ndarray:
        """(cells, features) float32 for waypoint ``w``, row-major cells, columns in ``names(groups)`` order."""
        L, x, xyz = self.L, np.asarray(self.L.waypoints[w], np.float64), self.xyz
        if "C" in self.groups:
            ang = O.observer_angles(L.xyz, L.center, L.observations("gbdt"), x, max_ratio=2.0)
            vis = O.unoccluded(L.xyz, x, self._foot)
        if "B" in self.groups:
            near_cam = self.axes[np.linalg.norm(L.center - x, axis=1) <= NEAR_CAMERA_M]
        rows = []
        for _, _, yaw, pitch in L.grid.cells():
            R, t = pose_from_view(x, yaw, pitch)
            pc = xyz @ R.T + t
            m = in_view(pc, L.K)
            n = int(m.sum())
            f: list[float] = []
            if "A" in self.groups:
                f += [np.log1p(n), pitch]
            if "B" in self.groups:
                v = pc[m]
                d = np.linalg.norm(v, axis=1)
                uv = pixels(v, L.K) if n else np.zeros((0, 2))
                q = np.quantile(d, (0.1, 0.5, 0.9)) if n else np.full(3, 10.0)
                fisher = float(np.linalg.eigvalsh(fisher_information(v))[0]) if n else 0.0
                rgb = float(self.rgb[m].std(axis=0).mean()) if n > 1 else 0.0
                axis = R[2]
                cam = float(np.degrees(np.arccos(np.clip(near_cam @ axis, -1, 1))).min()) if len(near_cam) else 180.0
                f += [*q, d.min() if n else 10.0, uv[:, 0].std() / L.K.width if n > 1 else 0.0, uv[:, 1].std() / L.K.height if n > 1 else 0.0,
                      np.log1p(max(fisher, 0.0)), rgb / 255.0, cam]  # fmt: skip
            if "C" in self.groups:
                s15, s30, s45 = (int((m & (ang <= a)).sum()) for a in (15.0, 30.0, 45.0))
                un = m & vis
                e = self.err[m]
                f += [np.log1p(s15), np.log1p(s30), np.log1p(s45), s30 / max(n, 1), np.log1p(int(un.sum())), np.log1p(int((un & (ang <= 30.0)).sum())),
                      e.mean() if n else 0.0, self.track[m].mean() if n else 0.0]  # fmt: skip
            rows.append(f)
        return np.asarray(rows, np.float32)
