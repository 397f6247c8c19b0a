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

from .contract import GRID_SHAPE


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

    rows: int = GRID_SHAPE[0]
    cols: int = GRID_SHAPE[1]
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


def view_angles(R: np.ndarray) -> tuple[float, float]:
    """(yaw, pitch) in degrees of a cam_from_world rotation's optical axis: ``pose_from_view``'s inverse."""
    f = np.asarray(R)[2]
    return float(np.degrees(np.arctan2(f[1], f[0]))), float(np.degrees(np.arcsin(np.clip(f[2], -1.0, 1.0))))


def pose_from_view(position, yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_world`` (R, t) of a camera at ``position`` looking at (yaw, pitch)."""
    R = world_from_cam_rotation(yaw_deg, pitch_deg, roll_deg).T
    t = -R @ np.asarray(position, dtype=float)
    return R, t


VIEW_RANGE_M = 8.0  # what a view "sees": points nearer than this ...
VIEW_MIN_DEPTH_M = 0.1  # ... and at least this deep in front of the camera, projecting inside the image


def in_view(pc: np.ndarray, K: Intrinsics, max_range: float = VIEW_RANGE_M) -> np.ndarray:
    """Which camera-frame points (..., 3) a view sees: at least VIEW_MIN_DEPTH_M deep, within ``max_range``, projecting
    inside the image. The one visibility rule of every method (max-visibility, FIF, LWL, ActLoc's visibility input),
    so no method sees a landmark another does not. Compared without a division: x/z inside [a, b) is a z <= x < b z."""
    x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
    ok = z > VIEW_MIN_DEPTH_M
    ok &= (K.fx * x >= (-0.5 - K.cx) * z) & (K.fx * x < (K.width - 0.5 - K.cx) * z)
    ok &= (K.fy * y >= (-0.5 - K.cy) * z) & (K.fy * y < (K.height - 0.5 - K.cy) * z)
    if np.isfinite(max_range):
        ok &= (pc**2).sum(axis=-1) <= max_range**2
    return ok


def pixels(pc: np.ndarray, K: Intrinsics) -> np.ndarray:
    """(n, 2) pixel coordinates of camera-frame points (n, 3) in front of the camera."""
    return np.column_stack([K.fx * pc[:, 0] / pc[:, 2] + K.cx, K.fy * pc[:, 1] / pc[:, 2] + K.cy])


@lru_cache(maxsize=16)
def cam_from_world_rotations(grid: Grid) -> np.ndarray:
    """(H*W, 3, 3) cam_from_world rotation of every cell, row-major; made once per grid, so read-only (every caller
    shares the one array)."""
    R = np.stack([pose_from_view((0.0, 0.0, 0.0), y, p)[0] for _, _, y, p in grid.cells()])
    R.flags.writeable = False
    return R


def half_diagonal_deg(K: Intrinsics) -> float:
    """The largest angle between the optical axis and a ray through the image (its farthest corner)."""
    xs = np.array([-0.5 - K.cx, K.width - 0.5 - K.cx]) / K.fx
    ys = np.array([-0.5 - K.cy, K.height - 0.5 - K.cy]) / K.fy
    return float(np.degrees(np.arctan(np.sqrt(np.max(xs**2) + np.max(ys**2)))))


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
