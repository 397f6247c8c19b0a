"""Free-space sampling: points inside the building, clear of all geometry, at a height band above the floor.

Works on open, imperfect meshes (HM3D scans with holes) as well as closed procedural ones:
a point is *inside* when almost every ray from it hits a surface and almost every hit is a
front face (a ray from inside a closed object or wall hits back faces), and when a ceiling
is above it; *clear* when no surface is nearer than the clearance; its *height* is measured
to the first upward-facing surface straight below.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError
from .meshes import SceneMesh


@dataclass(frozen=True)
class FreeSpaceConfig:
    clearance: float = 0.3  # metres to the nearest surface
    height: tuple[float, float] = (1.5, 2.0)  # above the floor below
    min_spacing: float = 0.0  # between accepted points
    rays: int = 24  # directions for the inside test
    max_miss_fraction: float = 0.1  # rays allowed to escape through holes
    max_backface_fraction: float = 0.1  # hits allowed on back faces (bad winding in scans)
    batch: int = 4096
    max_batches: int = 60


MAPPING = FreeSpaceConfig(clearance=0.5, height=(1.5, 2.0))  # mapping walks the open middle of rooms
WAYPOINTS = FreeSpaceConfig(height=(0.4, 2.0))


def _sphere_directions(n: int) -> np.ndarray:
    """Fibonacci sphere, plus exact up and down."""
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5**0.5) * k
    d = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return np.vstack([d, [[0, 0, 1.0], [0, 0, -1.0]]])


class FreeSpace:
    """Precomputes ray and distance structures of one scene; sample() can then be called many times."""

    def __init__(self, scene: SceneMesh):
        self.scene = scene
        self.mesh = scene.geometry
        self.normals = np.asarray(self.mesh.face_normals)
        self._tree: cKDTree | None = None
        self._tree_spacing = 0.0

    def _surface_tree(self, spacing: float) -> cKDTree:
        if self._tree is None or self._tree_spacing > spacing:
            area = float(self.mesh.area)
            n = int(min(max(area / spacing**2, 10_000), 4_000_000))
            pts, _ = _sample_surface_even(self.mesh, n, seed=0)
            self._tree, self._tree_spacing = cKDTree(pts), spacing
        return self._tree

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Exact distance from each point to the nearest triangle."""
        import trimesh

        if len(points) == 0:
            return np.zeros(0)
        _, dist, _ = trimesh.proximity.closest_point(self.mesh, points)
        return np.asarray(dist)

    def _first_hits(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the first hit along each ray (inf if none) and the face index (-1)."""
        loc, ray_idx, tri = self.mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
        dist = np.full(len(origins), np.inf)
        face = np.full(len(origins), -1)
        if len(ray_idx):
            dist[ray_idx] = np.linalg.norm(loc - origins[ray_idx], axis=1)
            face[ray_idx] = tri
        return dist, face

    def _inside(self, pts: np.ndarray, cfg: FreeSpaceConfig) -> np.ndarray:
        dirs = _sphere_directions(cfg.rays)
        origins = np.repeat(pts, len(dirs), axis=0)
        D = np.tile(dirs, (len(pts), 1))
        dist, face = self._first_hits(origins, D)
        hit = np.isfinite(dist)
        front = np.zeros_like(hit)
        front[hit] = np.einsum("ij,ij->i", self.normals[face[hit]], D[hit]) < 0
        hit, front = hit.reshape(len(pts), -1), front.reshape(len(pts), -1)
        n = hit.shape[1]
        miss_ok = (~hit).sum(1) <= cfg.max_miss_fraction * n
        back_ok = (hit & ~front).sum(1) <= cfg.max_backface_fraction * np.maximum(hit.sum(1), 1)
        ceiling = hit[:, -2]  # the exact up ray
        return miss_ok & back_ok & ceiling

    def _height_above_floor(self, pts: np.ndarray) -> np.ndarray:
        down = np.tile([0, 0, -1.0], (len(pts), 1))
        dist, face = self._first_hits(pts, down)
        ok = face >= 0
        upward = np.zeros(len(pts), bool)
        upward[ok] = self.normals[face[ok], 2] > 0.7
        return np.where(upward, dist, np.inf)

    def floor_level(self) -> float:
        """Most common height of upward-facing area: the storey's floor (robust to furniture and steps)."""
        m = self.mesh
        up = self.normals[:, 2] > 0.9
        if not up.any():
            return float(m.bounds[0, 2])
        centers = m.triangles_center[up]
        covered, _ = self._first_hits(centers + [0, 0, 1e-3], np.tile([0, 0, 1.0], (len(centers), 1)))
        roofed = np.isfinite(covered)  # the top of a roof or ceiling slab is no floor
        if not roofed.any():
            return float(m.bounds[0, 2])
        z = centers[roofed, 2]
        w = m.area_faces[up][roofed]
        hist, edges = np.histogram(z, bins=max(int((z.max() - z.min()) / 0.05), 1), weights=w)
        k = int(np.argmax(hist))
        return float((edges[k] + edges[k + 1]) / 2)

    def sample(self, n: int, cfg: FreeSpaceConfig = MAPPING, seed: int = 0) -> np.ndarray:
        """Up to ``n`` free-space points (n, 3); raises InputError if the scene has none at all."""
        rng = np.random.default_rng(seed)
        lo, hi = self.mesh.bounds
        floor = self.floor_level()
        tree = self._surface_tree(cfg.clearance / 4)
        kept = np.zeros((0, 3))
        for _ in range(cfg.max_batches):
            if len(kept) >= n:
                break
            c = np.column_stack([rng.uniform(lo[0], hi[0], cfg.batch), rng.uniform(lo[1], hi[1], cfg.batch), floor + rng.uniform(*cfg.height, cfg.batch)])
            d_approx, _ = tree.query(c, distance_upper_bound=cfg.clearance)
            c = c[~np.isfinite(d_approx) | (d_approx >= cfg.clearance)]
            if len(c) == 0:
                continue
            h = self._height_above_floor(c)
            c = c[(h >= cfg.height[0]) & (h <= cfg.height[1])]
            if len(c) == 0:
                continue
            c = c[self._inside(c, cfg)]
            c = c[self.clearance(c) >= cfg.clearance]
            for p in c:
                if len(kept) >= n:
                    break
                if cfg.min_spacing > 0 and len(kept) and np.min(np.linalg.norm(kept - p, axis=1)) < cfg.min_spacing:
                    continue
                kept = np.vstack([kept, p])
        if len(kept) == 0:
            raise InputError(
                self.scene.source or "scene",
                f"has no free space (no point {cfg.clearance} m clear of all geometry, {cfg.height[0]}-{cfg.height[1]} m above a floor, with a ceiling above)",
                "Check the up axis (--up) and units (--unit-scale), or lower the clearance.",
            )
        return kept


def _sample_surface_even(mesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples (deterministic), denser than the clearance so distances are upper bounds."""
    rng = np.random.default_rng(seed)
    area = mesh.area_faces
    face = rng.choice(len(area), size=n, p=area / area.sum())
    tri = mesh.triangles[face]
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    pts = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    return pts, face


def sample_free_space(scene: SceneMesh, n: int, cfg: FreeSpaceConfig = MAPPING, seed: int = 0) -> np.ndarray:
    return FreeSpace(scene).sample(n, cfg, seed)
