"""Free-space sampling: points inside the building, clear of all geometry, at a height band above a floor.

Works on open, imperfect meshes (HM3D scans with holes) as well as closed procedural ones:
a point is *inside* when almost every ray from it hits a surface and almost every hit is a
front face (a ray from inside a closed object or wall hits back faces), and when a ceiling
is above it; *clear* when no surface is nearer than the clearance; its *height* is measured
to the first upward-facing surface straight below.

Exported homes are often wound carelessly (single-sided walls facing away from the room, drawn double-sided):
each connected surface is first turned to face the side that enclosed, clear points see it from. A scene without
ceilings (a home-design export seen from above) is *open-top*: there only the rays at or below the horizon must hit
and face the point. A home of several storeys is sampled on every storey.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.errors import InputError

from .meshes import SceneMesh

log = logging.getLogger(__name__)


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


HORIZON_RAYS = 16  # open-top scenes: the inside test's ring of rays on the horizon
VOTE_POINTS = 4096  # candidate points that vote how each surface faces
MIN_STOREY_AREA = 0.25  # a storey's floor has at least this share of the largest storey's roofed floor area
MIN_STOREY_GAP_M = 2.0
CLEARANCE_BLOCK = 64  # candidates per exact clearance query
MIN_HEADROOM_M = 1.8  # a floor has a ceiling at least this far above it
FLOOR_BAND_M = 0.15  # upward faces this close to a storey's floor are its floor (scans are flat to a few cm)


MAPPING = FreeSpaceConfig(clearance=0.5, height=(1.5, 2.0))  # mapping walks the open middle of rooms
WAYPOINTS = FreeSpaceConfig(height=(0.4, 2.0))


def _sphere_directions(n: int) -> np.ndarray:
    """Fibonacci sphere, plus exact up and down."""
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5**0.5) * k
    d = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return np.vstack([d, [[0, 0, 1.0], [0, 0, -1.0]]])


def _directions(n: int, open_top: bool) -> np.ndarray:
    """The inside test's rays: the sphere (its second-last is straight up); open-top, its lower half and a ring of
    HORIZON_RAYS on the horizon (walls all round: outside a building, half the ring escapes)."""
    d = _sphere_directions(n)
    if not open_top:
        return d
    a = np.arange(HORIZON_RAYS) * 2 * np.pi / HORIZON_RAYS
    return np.vstack([d[d[:, 2] < 0], np.column_stack([np.cos(a), np.sin(a), np.zeros(HORIZON_RAYS)])])


def _enclosed(hit: np.ndarray, max_miss_fraction: float, open_top: bool) -> np.ndarray:
    ok = (~hit).sum(1) <= max_miss_fraction * hit.shape[1]
    return ok if open_top else ok & hit[:, -2]  # and a ceiling straight above


class FreeSpace:
    """Precomputes ray and distance structures of one scene; sample() can then be called many times."""

    def __init__(self, scene: SceneMesh):
        self.scene = scene
        self.mesh = scene.geometry
        self.normals = np.asarray(self.mesh.face_normals).copy()
        self._tree: cKDTree | None = None
        self._tree_spacing = 0.0
        self._near: tuple | None = None
        self._storeys: list[tuple[float, float]] | None = None
        self._floor_faces: tuple[np.ndarray, np.ndarray] | None = None  # roofed upward faces: heights, areas from above
        self.flipped_fraction, self.open_top = self._orient()

    def _orient(self, clearance: float = 0.3) -> tuple[float, bool]:
        """Turn each consistently wound patch's normals toward the side enclosed, clear points see it from; say
        whether the scene is open-top (of the points enclosed by walls and floor, under a tenth have a ceiling above).
        Returns (share of the area turned, open_top)."""
        rng = np.random.default_rng(0)
        lo, hi = self.mesh.bounds
        c = rng.uniform(lo, hi, (VOTE_POINTS, 3))
        d, _ = self._surface_tree(clearance / 4).query(c, distance_upper_bound=clearance)
        c = c[~np.isfinite(d)]
        tests = {}
        for top in (False, True):
            hit, face, dot = self._rays(c, _directions(24, top))
            tests[top] = (_enclosed(hit, 0.1, top), hit, face, dot)
        open_top = tests[False][0].sum() < 0.1 * tests[True][0].sum()  # a ceiling only over a few (door lintels, tables)
        voters, hit, face, dot = tests[open_top]
        if not voters.any():
            return 0.0, False
        faces, dots = face[voters][hit[voters]], dot[voters][hit[voters]]
        n = len(self.normals)
        front, back = np.bincount(faces[dots < 0], minlength=n), np.bincount(faces[dots >= 0], minlength=n)
        if not back.any():
            return 0.0, open_top
        labels = _surface_labels(self.mesh)
        k = labels.max() + 1
        flip = (np.bincount(labels, back, minlength=k) > np.bincount(labels, front, minlength=k))[labels]
        self.normals[flip] *= -1
        area = np.asarray(self.mesh.area_faces)
        share = float(area[flip].sum() / max(area.sum(), 1e-12))
        if share > 0:
            log.warning("%s: %.0f %% of its surface faces away from the free space that sees it (careless winding); turned", self.scene.source, 100 * share)
        return share, open_top

    def _rays(self, pts: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per point and direction: hit?, the face hit (-1), and its normal . direction (< 0: a front face)."""
        D = np.tile(dirs, (len(pts), 1))
        dist, face = self._first_hits(np.repeat(pts, len(dirs), axis=0), D)
        hit = np.isfinite(dist)
        dot = np.zeros(len(D))
        dot[hit] = np.einsum("ij,ij->i", self.normals[face[hit]], D[hit])
        return hit.reshape(len(pts), -1), face.reshape(len(pts), -1), dot.reshape(len(pts), -1)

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

    def is_clear(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Exactly ``clearance(points) >= radius``, from the triangles that can reach within ``radius`` only: small
        ones found by their centroid (a KD-tree, built in a second where an R-tree of a 2M-triangle scan's boxes takes
        17), the largest 1 % always."""
        import trimesh

        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros(0, bool)
        if self._near is None:
            tri = np.asarray(self.mesh.triangles)
            centroid = tri.mean(axis=1)
            reach = np.linalg.norm(tri - centroid[:, None], axis=2).max(axis=1)
            cut = max(float(np.quantile(reach, 0.99)), 0.25)
            small = reach <= cut
            self._near = (cKDTree(centroid[small]), np.flatnonzero(small), np.flatnonzero(~small), cut)
        tree, small, large, cut = self._near
        found = tree.query_ball_point(points, radius + cut)
        counts = np.array([len(f) for f in found], dtype=np.int64) + len(large)
        ids = np.concatenate([np.concatenate([small[np.asarray(f, dtype=np.int64)], large]) for f in found])
        owner = np.repeat(np.arange(len(points)), counts)
        near = np.asarray(trimesh.triangles.closest_point(self.mesh.triangles[ids], points[owner]))
        d = np.linalg.norm(near - points[owner], axis=1)
        return np.bincount(owner[d < radius], minlength=len(points)) == 0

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
        hit, _, dot = self._rays(pts, _directions(cfg.rays, self.open_top))
        front = hit & (dot < 0)
        back_ok = (hit & ~front).sum(1) <= cfg.max_backface_fraction * np.maximum(hit.sum(1), 1)
        return _enclosed(hit, cfg.max_miss_fraction, self.open_top) & back_ok

    def _height_above_floor(self, pts: np.ndarray) -> np.ndarray:
        down = np.tile([0, 0, -1.0], (len(pts), 1))
        dist, face = self._first_hits(pts, down)
        ok = face >= 0
        upward = np.zeros(len(pts), bool)
        upward[ok] = self.normals[face[ok], 2] > 0.7
        return np.where(upward, dist, np.inf)

    def floor_level(self) -> float:
        """Most common height of upward-facing area: the main storey's floor (robust to furniture and steps)."""
        return self.storeys()[0][0]

    def storeys(self) -> list[tuple[float, float]]:
        """(floor height, floor area) of each storey, largest first: peaks of upward-facing area with a ceiling at least
        MIN_HEADROOM_M above, MIN_STOREY_GAP_M apart, with MIN_STOREY_AREA of the largest (tables and steps are
        neither)."""
        if self._storeys is not None:
            return self._storeys
        m = self.mesh
        up = self.normals[:, 2] > 0.9
        self._storeys = [(float(m.bounds[0, 2]), 0.0)]
        if not up.any():
            return self._storeys
        centers = m.triangles_center[up]
        covered, _ = self._first_hits(centers + [0, 0, 1e-3], np.tile([0, 0, 1.0], (len(centers), 1)))
        roofed = covered >= MIN_HEADROOM_M  # headroom: not a slab's underside wound upward, nor the floor under a table
        if not self.open_top:
            roofed &= np.isfinite(covered)  # the top of a roof or a slab is no floor
        if not roofed.any():
            return self._storeys
        z = centers[roofed, 2]
        w = m.area_faces[up][roofed]
        self._floor_faces = (z, w * self.normals[up][roofed, 2])  # area as seen from above
        hist, edges = np.histogram(z, bins=max(int((z.max() - z.min()) / 0.05), 1), weights=w)
        levels: list[tuple[float, float]] = []
        for k in np.argsort(-hist, kind="stable"):
            if hist[k] < MIN_STOREY_AREA * hist.max():
                break
            h = float((edges[k] + edges[k + 1]) / 2)
            if all(abs(h - g) >= MIN_STOREY_GAP_M for g, _ in levels):
                levels.append((h, float(hist[k])))
        self._storeys = levels
        return levels

    def floor_area(self) -> float:
        """Floor area of all storeys (m2): roofed upward-facing area within FLOOR_BAND_M of a storey's floor, so that a
        scanned floor, flat only to a few centimetres, counts whole (the storeys' histogram peaks hold 5 cm each)."""
        levels = self.storeys()
        if self._floor_faces is None:
            return 0.0
        z, w = self._floor_faces
        near = np.zeros(len(z), bool)
        for h, _ in levels:
            near |= np.abs(z - h) <= FLOOR_BAND_M
        return float(w[near].sum())

    def sample(self, n: int, cfg: FreeSpaceConfig = MAPPING, seed: int = 0) -> np.ndarray:
        """Up to ``n`` free-space points (n, 3); raises InputError if the scene has none at all."""
        rng = np.random.default_rng(seed)
        lo, hi = self.mesh.bounds
        levels = self.storeys()
        floors = np.array([h for h, _ in levels])
        weights = np.array([a for _, a in levels]) / max(sum(a for _, a in levels), 1e-12)
        tree = self._surface_tree(cfg.clearance / 4)
        kept = np.zeros((0, 3))
        for _ in range(cfg.max_batches):
            if len(kept) >= n:
                break
            floor = floors[0] if len(floors) == 1 else rng.choice(floors, cfg.batch, p=weights)  # each storey by its area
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
            for block in np.array_split(c, -(-len(c) // CLEARANCE_BLOCK)) if len(c) else []:
                if len(kept) >= n:  # exact clearance is the costliest test: only for as many candidates as it takes
                    break
                for p in block[self.is_clear(block, cfg.clearance)]:
                    if len(kept) >= n:
                        break
                    if cfg.min_spacing > 0 and len(kept) and np.min(np.linalg.norm(kept - p, axis=1)) < cfg.min_spacing:
                        continue
                    kept = np.vstack([kept, p])
        if len(kept) == 0:
            roof = "" if self.open_top else ", with a ceiling above"
            raise InputError(
                self.scene.source or "scene",
                f"has no free space (no point {cfg.clearance} m clear of all geometry, {cfg.height[0]}-{cfg.height[1]} m above a floor{roof}, "
                "enclosed by walls and floor)",
                "Check the up axis (--up) and units (--unit-scale), that the mesh is the inside of a building (walls and floors "
                "without large holes), or lower the clearance.",
            )
        return kept


def _surface_labels(mesh) -> np.ndarray:
    """A label per face: its consistently wound patch (faces that share an edge, and only each other, and run along it
    in opposite directions; vertices merged by position). A wall wound the other way than its neighbours is a patch of
    its own, and so is a box that only touches others along an edge (where three or more faces meet)."""
    import trimesh
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    faces, nv = np.asarray(m.faces, dtype=np.int64), len(m.vertices)
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # each face's directed edges
    owner = np.repeat(np.arange(len(faces)), 3)
    key, rev = e[:, 0] * nv + e[:, 1], e[:, 1] * nv + e[:, 0]
    order = np.argsort(key, kind="stable")
    lo, hi = np.searchsorted(key[order], rev, "left"), np.searchsorted(key[order], rev, "right")
    same = np.searchsorted(key[order], key, "right") - np.searchsorted(key[order], key, "left")
    counts = np.where((hi - lo == 1) & (same == 1), 1, 0)  # one face holds it the other way round: manifold, consistent
    first = np.repeat(lo - (np.cumsum(counts) - counts), counts) + np.arange(counts.sum())
    a, b = owner[np.repeat(np.arange(len(e)), counts)], owner[order[first]]
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(len(faces), len(faces)))
    return connected_components(graph, directed=False)[1]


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
