"""Procedural single-floor indoor scenes: connected rooms, furniture, decorations -> GLB.

Deterministic from a seed and without downloads. Rooms lie on a grid of random column widths
and row depths; a random spanning tree of doorways (plus maybe a loop) connects them. Walls and
ceilings are mostly flat paint (textureless); floors, wallpaper accents, books, posters and rugs
carry texture, placed only in some places, so that some viewing directions localize well and
others cannot.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from pipeline.geometry import up_axis_to_z

from . import textures


@dataclass(frozen=True)
class SceneConfig:
    seed: int = 0
    rooms: int = 4
    room_size: tuple[float, float] = (3.5, 5.5)  # metres, per grid column width / row depth
    wall_height: tuple[float, float] = (2.6, 2.9)
    wall_thickness: float = 0.12
    door_width: tuple[float, float] = (1.0, 1.8)  # doors to wide open-plan passages
    door_height: float = 2.1
    extra_door_prob: float = 0.5
    posters_per_room: tuple[int, int] = (1, 3)
    plain_wall_prob: float = 0.35  # chance that one wall of a room is flat paint (then it carries a picture)
    wall_band: float = 2.1  # walls above this height are flat paint, like the ceilings
    # Deliberately hard zones of homes with >= 3 rooms (what real homes have and one-room scenes never show):
    corridor: bool = True  # a long, narrow, plain-painted corridor (a grid row of open cells) between the rooms
    corridor_width: tuple[float, float] = (1.4, 1.8)
    plain_room: bool = True  # one room with every wall flat paint and no pictures (the corridor's walls are paint too)
    tile_wall: bool = True  # one wall of one exactly repeated tile (identical features every 0.6 m)
    tiled_walls: bool = False  # every wall of every room the same repeated tile: folds incremental SfM (a test scene)
    tile_m: float = 0.6


@dataclass
class SceneInfo:
    path: str
    triangles: int
    rooms: int
    room_rects: list[list[float]] = field(default_factory=list)  # [x0, y0, x1, y1] interior, z-up world
    room_kinds: list[str] = field(default_factory=list)  # living, bedroom, ..., corridor; "plain" marks the plain room
    wall_height: float = 0.0
    seed: int = 0


# ---------------------------------------------------------------------------------------------- meshes
class _Builder:
    """Collects boxes per material; one trimesh geometry per material in the end."""

    def __init__(self):
        self.materials: dict[str, tuple[np.ndarray | None, tuple[float, float, float], float]] = {}
        self.chunks: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}

    def material(self, name: str, texture: np.ndarray | None = None, color=(255, 255, 255), tile_m: float = 1.0) -> str:
        if name not in self.materials:
            self.materials[name] = (texture, tuple(float(c) / 255 for c in color), tile_m)
            self.chunks[name] = []
        return name

    def box(self, mat: str, lo, hi, R: np.ndarray | None = None, origin=(0.0, 0.0, 0.0), uv_fit: bool = False) -> None:
        """Axis-aligned box [lo, hi] in a local frame, then rotated by R (about z) and moved to origin.

        UVs are metric (tiled by the material's tile size) or, with ``uv_fit``, stretched 0..1 per face.
        """
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        tile = self.materials[mat][2]
        verts, uvs, faces = [], [], []
        for axis in range(3):
            a, b = [k for k in range(3) if k != axis]
            for side in (0, 1):
                q = np.zeros((4, 3))
                q[:, axis] = hi[axis] if side else lo[axis]
                corners = [(0, 0), (1, 0), (1, 1), (0, 1)]
                for n, (i, j) in enumerate(corners):
                    q[n, a] = hi[a] if i else lo[a]
                    q[n, b] = hi[b] if j else lo[b]
                outward = (1 if axis != 1 else -1) * (1 if side else -1) > 0  # winding gives e_a x e_b
                if uv_fit:
                    uv = np.array(corners, float)
                else:
                    uv = np.stack([q[:, a], q[:, b]], 1) / tile
                if not outward:  # seen from outside, e_a points left on this face: u runs the other way, or it reads mirrored
                    uv[:, 0] = 1.0 - uv[:, 0] if uv_fit else -uv[:, 0]
                base = len(verts) * 4
                verts.append(q)
                uvs.append(uv)
                faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]] if outward else [[base, base + 2, base + 1], [base, base + 3, base + 2]]
        V = np.concatenate(verts)
        if R is not None:
            V = V @ R.T
        V = V + np.asarray(origin, float)
        self.chunks[mat].append((V, np.concatenate(uvs), np.asarray(faces)))

    def scene(self) -> trimesh.Scene:
        to_gltf = np.linalg.inv(up_axis_to_z("y"))  # glTF is y-up
        sc = trimesh.Scene()
        for name, chunks in self.chunks.items():
            if not chunks:
                continue
            V, UV, F, off = [], [], [], 0
            for v, uv, f in chunks:
                V.append(v)
                UV.append(uv)
                F.append(f + off)
                off += len(v)
            tex, color, _ = self.materials[name]
            mat = trimesh.visual.material.PBRMaterial(
                name=name,
                baseColorFactor=[*(int(round(c * 255)) for c in color), 255],
                baseColorTexture=None if tex is None else Image.fromarray(tex),
                metallicFactor=0.0,
                roughnessFactor=1.0,
            )
            uv = np.concatenate(UV) if tex is not None else None
            mesh = trimesh.Trimesh(np.concatenate(V), np.concatenate(F), visual=trimesh.visual.TextureVisuals(uv=uv, material=mat), process=False)
            mesh.apply_transform(to_gltf)
            sc.add_geometry(mesh, geom_name=name, node_name=name)
        return sc


def _rot_z(deg: float) -> np.ndarray:
    r = math.radians(deg)
    return np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1.0]])


# -------------------------------------------------------------------------------------------- furniture
# Each builder works in a wall frame: x along the wall (centred), y out of the wall into the room, z up.
def _shelf(b: _Builder, rng, R, o, w, d, h):
    wood = b.material(f"wood_{len(b.chunks)}", textures.wood(rng, 256, 256, ppm=320), tile_m=0.8)
    b.box(wood, (-w / 2, 0, 0), (w / 2, 0.02, h), R, o)  # back
    b.box(wood, (-w / 2, 0, 0), (-w / 2 + 0.02, d, h), R, o)
    b.box(wood, (w / 2 - 0.02, 0, 0), (w / 2, d, h), R, o)
    levels = np.linspace(0.05, h - 0.03, int(rng.integers(3, 6)))
    for z in levels:
        b.box(wood, (-w / 2, 0, z), (w / 2, d, z + 0.025), R, o)
    for z0, z1 in zip(levels[:-1], levels[1:], strict=True):
        if rng.random() < 0.85:
            mat = b.material(f"books_{len(b.chunks)}", textures.book_spines(rng), tile_m=1.0)
            fill = rng.uniform(0.5, 0.95) * (w - 0.06)
            x0 = -w / 2 + 0.03 + rng.uniform(0, w - 0.06 - fill)
            b.box(mat, (x0, 0.03, z0 + 0.025), (x0 + fill, d - 0.02, z1 - rng.uniform(0.02, 0.08)), R, o, uv_fit=True)


def _cabinet(b: _Builder, rng, R, o, w, d, h):
    col = rng.integers(120, 240, 3)
    body = b.material(f"cabinet_{tuple(col)}", color=col)
    b.box(body, (-w / 2, 0, 0), (w / 2, d, h), R, o)
    handle = b.material("metal", color=(60, 60, 65))
    doors = max(1, int(w / 0.45))
    for k in range(doors):
        x = -w / 2 + (k + 0.5) * w / doors
        b.box(handle, (x - 0.01, d, h * 0.55), (x + 0.01, d + 0.03, h * 0.75), R, o)
        b.box(handle, (-w / 2 + k * w / doors, d, 0.02), (-w / 2 + k * w / doors + 0.005, d + 0.005, h - 0.02), R, o)
    if rng.random() < 0.6:  # clutter on top
        for _ in range(int(rng.integers(1, 4))):
            m = b.material(f"clutter_{len(b.chunks)}", textures.poster(rng, 128), tile_m=0.25)
            s = rng.uniform(0.08, 0.25, 3)
            x = rng.uniform(-w / 2 + s[0], w / 2 - s[0])
            b.box(m, (x - s[0] / 2, 0.05, h), (x + s[0] / 2, 0.05 + s[1], h + s[2]), R, o, uv_fit=True)


def _bed(b: _Builder, rng, R, o, w, d, h):
    frame = b.material(f"wood_{len(b.chunks)}", textures.wood(rng, 256, 256, ppm=320), tile_m=0.8)
    cloth = b.material(f"fabric_{len(b.chunks)}", textures.fabric(rng), tile_m=0.5)
    b.box(frame, (-w / 2, 0, 0), (w / 2, 0.08, 1.0), R, o)  # headboard
    b.box(frame, (-w / 2, 0.08, 0), (w / 2, d, 0.3), R, o)
    b.box(cloth, (-w / 2 + 0.03, 0.1, 0.3), (w / 2 - 0.03, d - 0.02, 0.5), R, o)
    pillow = b.material("pillow", color=(235, 235, 230))
    b.box(pillow, (-w / 2 + 0.1, 0.12, 0.5), (w / 2 - 0.1, 0.5, 0.62), R, o)


def _sofa(b: _Builder, rng, R, o, w, d, h):
    cloth = b.material(f"fabric_{len(b.chunks)}", textures.fabric(rng), tile_m=0.5)
    b.box(cloth, (-w / 2, 0, 0), (w / 2, d, 0.42), R, o)
    b.box(cloth, (-w / 2, 0, 0.42), (w / 2, 0.2, 0.85), R, o)
    for s in (-1, 1):
        x0, x1 = sorted((s * w / 2, s * (w / 2 - 0.18)))
        b.box(cloth, (x0, 0, 0.42), (x1, d, 0.62), R, o)


def _table(b: _Builder, rng, R, o, w, d, h):
    wood = b.material(f"wood_{len(b.chunks)}", textures.wood(rng, 256, 256, ppm=320), tile_m=0.8)
    b.box(wood, (-w / 2, -d / 2, h - 0.04), (w / 2, d / 2, h), R, o)
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (w / 2 - 0.06), sy * (d / 2 - 0.06)
            b.box(wood, (x - 0.025, y - 0.025, 0), (x + 0.025, y + 0.025, h - 0.04), R, o)
    for _ in range(int(rng.integers(0, 4))):  # things on the table
        m = b.material(f"clutter_{len(b.chunks)}", textures.poster(rng, 128), tile_m=0.25)
        s = rng.uniform(0.06, 0.2, 3)
        x, y = rng.uniform(-w / 2 + 0.1, w / 2 - 0.1), rng.uniform(-d / 2 + 0.1, d / 2 - 0.1)
        b.box(m, (x - s[0] / 2, y - s[1] / 2, h), (x + s[0] / 2, y + s[1] / 2, h + s[2]), R, o, uv_fit=True)


WALL_PPM = 160.0  # texture pixels per metre on walls
FLOOR_PPM = 100.0

WALL_ITEMS = {  # name: (builder, width range, depth, height)
    "shelf": (_shelf, (0.8, 1.8), 0.32, (1.6, 2.1)),
    "cabinet": (_cabinet, (0.8, 2.0), 0.5, (0.8, 1.0)),
    "bed": (_bed, (1.4, 1.8), 2.0, (1.0, 1.0)),
    "sofa": (_sofa, (1.6, 2.4), 0.85, (0.85, 0.85)),
}
ROOM_KINDS = {
    "living": ["sofa", "shelf", "cabinet"],
    "bedroom": ["bed", "cabinet"],
    "library": ["shelf", "shelf", "cabinet"],
    "kitchen": ["cabinet", "cabinet"],
    "hall": [],
    "corridor": [],
}


# ------------------------------------------------------------------------------------------------ layout
def _grid_shape(n: int) -> tuple[int, int]:
    cols = math.ceil(math.sqrt(n))
    return cols, math.ceil(n / cols)


def generate(cfg: SceneConfig) -> tuple[trimesh.Scene, SceneInfo]:
    if cfg.rooms < 1:
        from pipeline.errors import InputError

        raise InputError("--rooms", f"must be >= 1, got {cfg.rooms}", "Ask for at least one room.")
    rng = np.random.default_rng(cfg.seed)
    b = _Builder()
    hard = cfg.rooms >= 3
    hard_rng = np.random.default_rng([cfg.seed, 3])  # the hard zones draw apart: scenes of < 3 rooms stay as they were
    cells, corridor, widths, depths = _grid(cfg, rng, hard_rng, hard)
    X = np.concatenate([[0], np.cumsum(widths)])
    Y = np.concatenate([[0], np.cumsum(depths)])
    H = float(rng.uniform(*cfg.wall_height))
    index = {cell: k for k, cell in enumerate(cells)}
    door_at = _doors(cfg, rng, cells, corridor, index, widths, depths)
    rooms_only = [k for k, cell in enumerate(cells) if cell not in corridor]
    plain_k = int(hard_rng.choice(rooms_only)) if hard and cfg.plain_room else -1
    tile_k = int(hard_rng.choice([k for k in rooms_only if k != plain_k] or rooms_only)) if hard and cfg.tile_wall else -1
    tile_side = str(hard_rng.choice(["S", "N", "W", "E"]))
    tile_mat = None
    if cfg.tiled_walls or tile_k >= 0:
        px = int(cfg.tile_m * WALL_PPM)
        tile_mat = b.material("wall_tile", textures.floral(np.random.default_rng([cfg.seed, 4]), px, px, WALL_PPM), tile_m=cfg.tile_m)

    t = cfg.wall_thickness / 2
    ceiling = b.material("ceiling_paint", color=(238, 236, 230))
    outside = b.material("exterior", color=(128, 128, 128))
    kinds = [k for k in ROOM_KINDS if k != "corridor"]
    rects, room_kinds = [], []
    for k, (r, c) in enumerate(cells):
        x0, x1, y0, y1 = X[c], X[c + 1], Y[r], Y[r + 1]
        ix0, ix1, iy0, iy1 = x0 + t, x1 - t, y0 + t, y1 - t
        rects.append([float(ix0), float(iy0), float(ix1), float(iy1)])
        floor_kind = str(rng.choice(["wood", "tiles", "carpet"], p=[0.5, 0.25, 0.25]))
        fn = {"wood": textures.wood, "tiles": textures.tiles, "carpet": textures.carpet}[floor_kind]
        tex = fn(np.random.default_rng(rng.integers(1 << 31)), int((y1 - y0) * FLOOR_PPM), int((x1 - x0) * FLOOR_PPM), FLOOR_PPM)
        b.box(b.material(f"floor_{floor_kind}_{k}", tex), (x0, y0, -0.05), (x1, y1, 0.0), uv_fit=True)
        b.box(ceiling, (x0, y0, H), (x1, y1, H + 0.05))
        paint = b.material(f"paint_{k}", color=rng.integers(150, 245, 3))  # flat: textureless
        finishes = _wall_finishes(rng, cfg)
        sides = {  # side -> (wall frame rotation, origin of the wall's inner face centre, length, door key)
            "S": (0.0, ((ix0 + ix1) / 2, iy0), ix1 - ix0, ((r - 1, c), (1, 0))),
            "N": (180.0, ((ix0 + ix1) / 2, iy1), ix1 - ix0, ((r, c), (1, 0))),
            "W": (-90.0, (ix0, (iy0 + iy1) / 2), iy1 - iy0, ((r, c - 1), (0, 1))),
            "E": (90.0, (ix1, (iy0 + iy1) / 2), iy1 - iy0, ((r, c), (0, 1))),
        }
        plain_side = str(rng.choice(list(sides))) if rng.random() < cfg.plain_wall_prob else None
        plain_all = k == plain_k or (r, c) in corridor
        occupied: dict[str, list[tuple[float, float]]] = {s: [] for s in sides}
        open_sides: set[str] = set()
        walls = _Walls(b, cfg, paint, tile_mat, outside, t, H, min(cfg.wall_band, H))
        for side, spec in sides.items():
            finish = None if side == plain_side else finishes[int(rng.integers(len(finishes)))]
            if plain_all:
                finish = None
            if cfg.tiled_walls or (k == tile_k and side == tile_side):
                finish = "tile"
            nb = {"S": (r - 1, c), "N": (r + 1, c), "W": (r, c - 1), "E": (r, c + 1)}[side]
            if walls.side(rng, f"{k}{side}", side, spec, finish, door_at.get(spec[3]), occupied[side], exterior=nb not in index):
                open_sides.add(side)
        kind = kinds[k % len(kinds)] if k < len(kinds) else str(rng.choice(kinds))
        if (r, c) in corridor:
            kind = "corridor"
        room_kinds.append("plain" if k == plain_k else kind)
        free_sides = {q: v for q, v in sides.items() if q not in open_sides}
        _furnish(b, rng, cfg, kind, free_sides, occupied, [], (ix0, iy0, ix1, iy1), H, plain_side, k != plain_k)
    info = SceneInfo(path="", triangles=0, rooms=len(rooms_only), room_rects=rects, room_kinds=room_kinds, wall_height=H, seed=cfg.seed)
    scene = b.scene()
    info.triangles = int(sum(len(g.faces) for g in scene.geometry.values()))
    return scene, info


def _grid(cfg: SceneConfig, rng, hard_rng, hard: bool) -> tuple[list, list, np.ndarray, np.ndarray]:
    """The grid's (row, col) cells of the rooms and the corridor's, and the column widths and row depths."""
    cols, rows = _grid_shape(cfg.rooms)
    widths = rng.uniform(*cfg.room_size, cols)
    depths = rng.uniform(*cfg.room_size, rows)
    cells = [(r, c) for r in range(rows) for c in range(cols)][: cfg.rooms]
    corridor: list[tuple[int, int]] = []
    if hard and cfg.corridor:  # a row of open cells between the rows of rooms
        k = max(1, rows // 2)
        depths = np.insert(depths, k, hard_rng.uniform(*cfg.corridor_width))
        cells = [(r + (r >= k), c) for r, c in cells]
        corridor = [(k, c) for c in range(cols)]
    return cells + corridor, corridor, widths, depths


def _doors(cfg: SceneConfig, rng, cells, corridor, index, widths, depths) -> dict[tuple, tuple[float, float]]:
    """Doors: the corridor's cells open into each other; a random spanning tree over adjacent rooms, plus maybe one
    extra edge (a loop). Key (cell_a, direction) -> (offset of the door centre along the edge, width)."""
    adj = [(index[a], index[(a[0] + dr, a[1] + dc)], a, (dr, dc)) for a in cells for dr, dc in ((0, 1), (1, 0)) if (a[0] + dr, a[1] + dc) in index]
    order = rng.permutation(len(adj))
    parent = list(range(len(cells)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    doors, spare = [], []
    opened = {(a, d) for _, _, a, d in adj if a in corridor and (a[0] + d[0], a[1] + d[1]) in corridor}
    for i, j, a, d in adj:
        if (a, d) in opened:
            parent[find(i)] = find(j)
    for k in order:
        i, j, a, d = adj[k]
        if (a, d) in opened:
            continue
        if find(i) != find(j):
            parent[find(i)] = find(j)
            doors.append((a, d))
        else:
            spare.append((a, d))
    if spare and rng.random() < cfg.extra_door_prob:
        doors.append(spare[0])
    door_at: dict[tuple, tuple[float, float]] = {}
    for a, d in doors:
        length = widths[a[1]] if d == (1, 0) else depths[a[0]]
        dw = float(rng.uniform(*cfg.door_width))
        dw = min(dw, length - 1.2)  # a corridor's side is short
        door_at[(a, d)] = (float(rng.uniform(0.5 + dw / 2, length - 0.5 - dw / 2)), dw)
    for a, d in opened:  # no wall at all
        length = widths[a[1]] if d == (1, 0) else depths[a[0]]
        door_at[(a, d)] = (length / 2, length + 1.0)
    return door_at


@dataclass
class _Walls:
    """What every wall side of one room is built of."""

    b: _Builder
    cfg: SceneConfig
    paint: str
    tile_mat: str | None
    outside: str
    t: float  # half the wall's thickness
    H: float
    band: float  # height of the finish (paint above it)

    def side(self, rng, name: str, side: str, spec, finish, door, occupied: list, exterior: bool) -> bool:
        """One side's wall slab behind the room's inner face (local y in [-t, 0], the edge full length with its
        corners), cut by its door, with its finish; the shell closed from outside on an exterior side without a door.
        Returns whether the side is open (no wall at all)."""
        b, t, H, band, paint = self.b, self.t, self.H, self.band, self.paint
        deg, (ox, oy), length, _ = spec
        R, o = _rot_z(deg), (ox, oy, 0.0)
        half = length / 2 + t
        spans, is_open = [(-half, half)], False
        if door is not None:
            # door offset is measured from the edge start (min x or min y), convert to centred local x
            dx = door[0] - (length + 2 * t) / 2
            if side in ("N", "W"):  # these frames run in the opposite direction along the edge
                dx = -dx
            lo_d, hi_d = dx - door[1] / 2, dx + door[1] / 2
            spans = [(x0, x1) for x0, x1 in ((-half, lo_d), (hi_d, half)) if x1 - x0 > 1e-3]
            if door[1] < length + 2 * t:  # a doorway, not an open side: a lintel above it
                b.box(paint, (lo_d, -t, self.cfg.door_height), (hi_d, 0, H), R, o)
            else:
                is_open = True
            occupied.append((lo_d - 0.25, hi_d + 0.25))
        for n, (x0, x1) in enumerate(spans):
            if finish == "tile":  # metric UVs: the same tile, exactly repeated
                b.box(self.tile_mat, (x0, -t, 0), (x1, 0, band), R, o)
            elif finish is None:
                b.box(paint, (x0, -t, 0), (x1, 0, band), R, o)
            else:  # one texture per wall span: nothing repeats that the finish does not repeat by design
                fn, kind = finish
                tex = fn(np.random.default_rng(rng.integers(1 << 31)), int(band * WALL_PPM), max(int((x1 - x0) * WALL_PPM), 8), WALL_PPM)
                b.box(b.material(f"wall_{kind}_{name}{n}", tex), (x0, -t, 0), (x1, 0, band), R, o, uv_fit=True)
            b.box(paint, (x0, -t, band), (x1, 0, H), R, o)
        if door is None and exterior:
            b.box(self.outside, (-half - t, -2 * t, 0), (half + t, -t, H + 0.05), R, o)
        return is_open


def _wall_finishes(rng, cfg: SceneConfig) -> list[tuple]:
    """Two wall finishes for a room, from mottled plaster (weak texture) to periodic stripes and brick."""
    kinds = {"plaster": textures.plaster, "floral": textures.floral, "stripes": textures.wallpaper, "brick": textures.brick, "panel": textures.wood}
    picked = rng.choice(list(kinds), size=2, replace=False, p=[0.4, 0.35, 0.05, 0.05, 0.15])
    return [(kinds[str(k)], str(k)) for k in picked]


def _overlaps(rect, placed, margin=0.0) -> bool:
    x0, y0, x1, y1 = rect
    return any(x0 < q[2] + margin and q[0] - margin < x1 and y0 < q[3] + margin and q[1] - margin < y1 for q in placed)


def _footprint(R, o, lo, hi) -> tuple[float, float, float, float]:
    pts = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]]) @ R.T + np.asarray(o)
    return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())


def _furnish(b, rng, cfg, kind, sides, occupied, placed, interior, H, plain_side=None, posters: bool = True) -> None:
    """Wall items along free wall stretches, posters above them (one on the plain wall), a table and rug in the middle."""
    ix0, iy0, ix1, iy1 = interior
    plain_side = plain_side if plain_side in sides else None  # an open side (corridor) carries nothing
    for name in ROOM_KINDS[kind]:
        build, wr, depth, hr = WALL_ITEMS[name]
        for _ in range(20):
            side = rng.choice(list(sides))
            deg, (ox, oy), length, _ = sides[side]
            w = float(rng.uniform(*wr))
            if w > length - 0.4:
                continue
            x = float(rng.uniform(-length / 2 + w / 2 + 0.1, length / 2 - w / 2 - 0.1))
            if any(x - w / 2 < hi and lo < x + w / 2 for lo, hi in occupied[side]):
                continue
            R = _rot_z(deg)
            o = np.array([ox, oy, 0.0]) + R @ np.array([x, 0.0, 0.0])
            fp = _footprint(R, o, (-w / 2, 0), (w / 2, depth))
            if _overlaps(fp, placed, 0.1):
                continue
            build(b, rng, R, o, w, depth, float(rng.uniform(*hr)))
            occupied[side].append((x - w / 2, x + w / 2))
            placed.append(fp)
            break
    # posters: on walls, anywhere not over a door; size 0.4-1.0 m
    n_posters = int(rng.integers(cfg.posters_per_room[0], cfg.posters_per_room[1] + 1))
    for p in range((n_posters + (plain_side is not None)) * posters):
        for _ in range(20):
            side = plain_side if (plain_side is not None and p == n_posters) else rng.choice(list(sides))
            deg, (ox, oy), length, _ = sides[side]
            w, h = float(rng.uniform(0.4, 1.0)), float(rng.uniform(0.4, 0.9))
            if side == plain_side:
                w, h = float(rng.uniform(0.9, 1.4)), float(rng.uniform(0.6, 0.9))
            if w > length - 0.4:
                continue
            x = float(rng.uniform(-length / 2 + w / 2 + 0.1, length / 2 - w / 2 - 0.1))
            z = float(rng.uniform(1.2, min(H - 0.2, 2.2) - h / 2)) if min(H - 0.2, 2.2) - h / 2 > 1.2 else 1.3
            R = _rot_z(deg)
            o = np.array([ox, oy, 0.0]) + R @ np.array([x, 0.0, 0.0])
            m = b.material(f"poster_{len(b.chunks)}", textures.poster(rng), tile_m=1.0)
            b.box(m, (-w / 2, 0.0, z - h / 2), (w / 2, 0.015, z + h / 2), R, o, uv_fit=True)
            break
    # a table (and maybe a rug) in the free middle of the room
    cx, cy = (ix0 + ix1) / 2 + rng.uniform(-0.4, 0.4), (iy0 + iy1) / 2 + rng.uniform(-0.4, 0.4)
    if kind == "corridor":
        return
    if kind in ("living", "kitchen", "library") or rng.random() < 0.3:
        w, d = float(rng.uniform(0.8, 1.4)), float(rng.uniform(0.6, 0.9))
        R = _rot_z(float(rng.choice([0.0, 90.0])))
        fp = _footprint(R, (cx, cy, 0), (-w / 2, -d / 2), (w / 2, d / 2))
        if not _overlaps(fp, placed, 0.7):
            _table(b, rng, R, (cx, cy, 0.0), w, d, float(rng.uniform(0.45, 0.78)))
            placed.append(fp)
    if rng.random() < 0.5:
        w, d = float(rng.uniform(1.2, 2.2)), float(rng.uniform(1.0, 1.6))
        m = b.material(f"rug_{len(b.chunks)}", textures.rug(rng), tile_m=1.0)
        b.box(m, ((ix0 + ix1) / 2 - w / 2, (iy0 + iy1) / 2 - d / 2, 0.0), ((ix0 + ix1) / 2 + w / 2, (iy0 + iy1) / 2 + d / 2, 0.008), uv_fit=True)


def main(cfg: SceneConfig, out: Path) -> SceneInfo:
    """Generate a scene and write it as GLB (y-up, as glTF requires), its description beside it first: the GLB, written
    whole or not at all, is what says the scene is there."""
    from pipeline.atomic import write_bytes, write_json

    scene, info = generate(cfg)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    info.path = str(out)
    write_json(out.with_suffix(".json"), asdict(info), indent=1)
    write_bytes(out, scene.export(file_type="glb"))
    return info


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    print(json.dumps(asdict(main(SceneConfig(seed=a.seed), a.out))))
