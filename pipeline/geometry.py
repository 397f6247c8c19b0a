"""The project's geometric conventions, in one place (see docs/architecture.md).

World: right-handed, z up, metres. Camera: OpenCV (x right, y down, z forward).
Poses are ``cam_from_world`` (R, t) as in COLMAP; the centre is C = -R^T t.
Quaternions are (w, x, y, z). Yaw turns about world +z (0 looks along +x,
counter-clockwise positive); pitch is elevation (positive looks up); roll turns
about the optical axis (positive turns the image clockwise as seen by the camera).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera; the default is the released ActLoc/benchmark camera (60 deg HFoV)."""

    width: int = 320
    height: int = 320
    fx: float = 277.13
    fy: float = 277.13
    cx: float = 159.5
    cy: float = 159.5

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float = 60.0) -> Intrinsics:
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
        return cls(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def colmap_params(self) -> list[float]:
        """Parameters of COLMAP's PINHOLE model (fx, fy, cx, cy); COLMAP also puts pixel centres at integers+0.5
        from the corner, i.e. (0,0) is the corner, so the principal point shifts by +0.5."""
        return [self.fx, self.fy, self.cx + 0.5, self.cy + 0.5]

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Grid:
    """The LocMap grid: row i looks at pitch ``pitch_max - i*step``, column j at yaw ``-180 + j*step``."""

    rows: int = 6
    cols: int = 18
    pitch_top_deg: float = 60.0
    yaw_start_deg: float = -180.0

    def __post_init__(self) -> None:
        if not all(isinstance(n, int | np.integer) and n >= 1 for n in (self.rows, self.cols)):
            from .errors import InputError

            raise InputError("--grid", f"is {self.rows} x {self.cols}", "Give rows and columns >= 1: 6 18, 12 36 or 24 72 (the same span, finer).")

    @property
    def pitch_step_deg(self) -> float:
        return 120.0 / self.rows

    @property
    def yaw_step_deg(self) -> float:
        return 360.0 / self.cols

    def pitches(self) -> np.ndarray:
        return self.pitch_top_deg - self.pitch_step_deg * np.arange(self.rows)

    def yaws(self) -> np.ndarray:
        return self.yaw_start_deg + self.yaw_step_deg * np.arange(self.cols)

    def cells(self) -> list[tuple[int, int, float, float]]:
        """(row, col, yaw_deg, pitch_deg) for every cell, row-major."""
        return [(i, j, float(y), float(p)) for i, p in enumerate(self.pitches()) for j, y in enumerate(self.yaws())]

    def to_dict(self) -> dict:
        return asdict(self)


def world_from_cam_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Columns are the camera's x (right), y (down), z (forward) axes in world coordinates."""
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    forward = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)])
    right = np.array([np.sin(y), -np.cos(y), 0.0])  # forward x up, normalised; defined at any pitch
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], axis=1)
    if roll_deg:
        r = np.radians(roll_deg)
        c, s = np.cos(r), np.sin(r)
        R = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return R


def pose_from_view(position, yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_world`` (R, t) of a camera at ``position`` looking at (yaw, pitch)."""
    R = world_from_cam_rotation(yaw_deg, pitch_deg, roll_deg).T
    t = -R @ np.asarray(position, dtype=float)
    return R, t


VIEW_RANGE_M = 8.0  # what a view "sees" for the visibility count: points nearer than this ...
VIEW_MIN_DEPTH_M = 0.1  # ... and at least this far in front of the camera
DIRECTION_BIN_DEG = 0.5  # frustum_counts' direction histogram


def _direction_bins(deg: float) -> np.ndarray:
    """Unit vectors of the centres of a (elevation, azimuth) histogram, row-major, elevation from -90."""
    el = np.radians(-90.0 + deg * (np.arange(round(180 / deg)) + 0.5))[:, None]
    az = np.radians(-180.0 + deg * (np.arange(round(360 / deg)) + 0.5))[None, :]
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1).reshape(-1, 3)


def _bins_in_view(dirs: np.ndarray, K: Intrinsics, yaw: float, pitch: float) -> np.ndarray:
    R, _ = pose_from_view((0.0, 0.0, 0.0), yaw, pitch)
    pc = dirs @ R.T
    z = pc[:, 2]
    zs = np.where(z > 1e-9, z, 1.0)
    u, v = K.fx * pc[:, 0] / zs + K.cx, K.fy * pc[:, 1] / zs + K.cy
    return np.flatnonzero((z > 1e-9) & (u >= -0.5) & (u < K.width - 0.5) & (v >= -0.5) & (v < K.height - 0.5))


def _runs(bins: np.ndarray, n_az: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Histogram bins (flat) -> runs of consecutive azimuths per elevation band: (band, first azimuth, length), a
    run through azimuth 0 kept whole (first near the end, length past it)."""
    el, az = np.divmod(np.sort(bins), n_az)
    out = []
    for e in np.unique(el):
        a = az[el == e]
        if len(a) == n_az:
            out.append((e, 0, n_az))
            continue
        cut = np.flatnonzero(np.diff(a) != 1) + 1
        runs = [(r[0], len(r)) for r in np.split(a, cut)]
        if len(runs) > 1 and runs[0][0] == 0 and runs[-1][0] + runs[-1][1] == n_az:  # wraps through azimuth 0
            runs = [(runs[-1][0], runs[-1][1] + runs[0][1])] + runs[1:-1]
        out += [(e, a0, n) for a0, n in runs]
    b, a0, n = (np.array(x, np.int64) for x in zip(*out, strict=True)) if out else (np.zeros(0, np.int64),) * 3
    return b, a0, n


@lru_cache(maxsize=16)
def _cell_runs(grid: Grid, K: Intrinsics, deg: float) -> tuple[np.ndarray, ...]:
    """The runs of histogram bins each cell's image holds, concatenated: (cell, band, first azimuth, length); once
    per grid and camera. A row's cells differ by a turn about the vertical, a shift of whole azimuth bins when the
    yaw step is a multiple of the bin: one projection per row."""
    dirs, n_az = _direction_bins(deg), round(360 / deg)
    step = grid.yaw_step_deg / deg
    whole = abs(step - round(step)) < 1e-9
    parts = []
    for i, pitch in enumerate(grid.pitches()):
        first = _runs(_bins_in_view(dirs, K, float(grid.yaws()[0]), float(pitch)), n_az)
        for j, yaw in enumerate(grid.yaws()):
            if whole:
                b, a, n = first[0], (first[1] + j * round(step)) % n_az, first[2]
            else:
                b, a, n = _runs(_bins_in_view(dirs, K, float(yaw), float(pitch)), n_az)
            parts.append((np.full(len(b), i * grid.cols + j), b, a, n))
    return tuple(np.concatenate(x) for x in zip(*parts, strict=True))


def frustum_counts(xyz: np.ndarray, position, grid: Grid, K: Intrinsics, max_range: float = VIEW_RANGE_M) -> np.ndarray:
    """(rows, cols): how many points each LocMap cell's view at ``position`` holds in its image,
    nearer than ``max_range``: the max-visibility baseline's score and ActLoc's visibility input.

    The points are binned once by direction (0.5 deg bins); a cell's image holds runs of bins along each elevation
    band, summed from prefix sums, so a waypoint costs one pass over the points and a few hundred sums per cell at
    any grid (a projection per cell cost 0.6 s on a 60k-point map). A point within a quarter degree of an image edge
    may be counted as its bin's centre is."""
    d = np.asarray(xyz, np.float64).reshape(-1, 3) - np.asarray(position, np.float64)
    dist = np.linalg.norm(d, axis=1)
    keep = (dist <= max_range) & (dist > VIEW_MIN_DEPTH_M)
    d, dist = d[keep], dist[keep]
    deg = DIRECTION_BIN_DEG
    n_el, n_az = round(180 / deg), round(360 / deg)
    el = np.clip(((np.degrees(np.arcsin(np.clip(d[:, 2] / dist, -1, 1))) + 90.0) / deg).astype(np.int64), 0, n_el - 1)
    az = np.clip(((np.degrees(np.arctan2(d[:, 1], d[:, 0])) + 180.0) / deg).astype(np.int64), 0, n_az - 1)
    hist = np.bincount(el * n_az + az, minlength=n_el * n_az).astype(np.float64).reshape(n_el, n_az)
    prefix = np.zeros((n_el, 2 * n_az + 1))
    np.cumsum(np.concatenate([hist, hist], axis=1), axis=1, out=prefix[:, 1:])  # twice round: runs through 0
    cell, b, a, n = _cell_runs(grid, K, deg)
    return np.bincount(cell, weights=prefix[b, a + n] - prefix[b, a], minlength=grid.rows * grid.cols).reshape(grid.rows, grid.cols)


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -R.T @ t


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_est R_gt^T in degrees."""
    c = (np.trace(R_est @ R_gt.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def quat_from_rotation(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z), w >= 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def rotation_from_quat(q_wxyz) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


UP_AXES = ("x", "-x", "y", "-y", "z", "-z")


def up_axis_to_z(up: str) -> np.ndarray:
    """4x4 transform taking a mesh with the given up axis ('x', 'y', 'z', or '-y' etc.) to our z-up world."""
    up = up.lower()
    table = {
        "z": np.eye(3),
        "-z": np.diag([1.0, -1.0, -1.0]),
        "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # glTF/HM3D: (x, y, z) -> (x, -z, y)
        "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
        "x": np.array([[0, 0, -1.0], [0, 1, 0], [1, 0, 0]]),
        "-x": np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]]),
    }
    if up not in table:
        raise ValueError(f"unknown up axis {up!r}; use one of {sorted(table)}")
    T = np.eye(4)
    T[:3, :3] = table[up]
    return T
