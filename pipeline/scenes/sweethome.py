"""Sweet Home 3D homes (``.sh3d``) as scenes: walls, rooms, furniture, doors and windows from the home's Home.xml.

A ``.sh3d`` is a zip holding ``Home.xml`` and the models and textures it names (furniture as OBJ with its MTL and
images). Models an entry does not hold are looked up in the Sweet Home 3D catalogs on this machine (the program's jar
and ``.sh3f`` furniture libraries, see ``catalog_archives``), as the program itself does for its example homes.
Coordinates are the program's: centimetres, plan x right and y down, elevation up; the scene comes out z-up in metres
as (x, -y, z) / 100, a rotation, so nothing is mirrored.

The geometry follows the program's own rules where they change what a camera sees: walls with their thickness,
(sloping) height, mitred joins, arcs, side colours or textures and baseboards, with a hole where a door or window
stands in them; floors and ceilings of rooms at their level's elevation and height; each piece's model rotated by its
``modelRotation``, fitted to its width × height × depth, mirrored, turned by its angle and set on its elevation.
Glass (materials more than half transparent) is left out, so windows show what lies behind them.

A home's surfaces hold no light of their own (unlike a scan's or our generator's textures), so they are lit at load
time the way the program lights its 3D view: three white directional lights from above, a grey one from below and a
little ambient light, diffuse, on each vertex (``lit``). The light is fixed to the home, not to the camera, so every
view of a surface sees it shaded alike, as SfM needs.
"""

from __future__ import annotations

import io
import logging
import os
import re
import struct
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from pipeline.atomic import replacing
from pipeline.errors import InputError
from pipeline.procs import REPO

from .mesh_model import Part, SceneMesh, apply_uv_maps, image_rgb, mtl_texture, part_from_trimesh

log = logging.getLogger(__name__)

CM = 0.01  # the program's unit
DEFAULT_WALL_HEIGHT_CM = 250.0
DEFAULT_SURFACE = (0.85, 0.85, 0.85)  # walls, floors and ceilings without a colour: the program's near-white
GLASS_ALPHA = 0.5  # materials more transparent than this are glass
ARC_STEP_DEG = 10.0  # an arc wall is drawn as straight pieces this many degrees apart
MAX_MITER = 4.0  # a join moves a wall's corner at most this many thicknesses (near-parallel walls keep square ends)
OBJ_LOADER = "com/eteks/sweethome3d/j3d/OBJLoader.class"  # its constant pool holds the materials OBJs name without an MTL
EXAMPLES = "com/eteks/sweethome3d/io/resources/examples/"
# The project's external check: never build, train, tune or score on these (see README).
RESERVED = ("Studio", "2BedroomApartment", "3BedroomApartment")
# The program's 3D view lights (com/eteks/sweethome3d/swing/HomeComponent3D): directions the light travels, in the
# world frame (the program's Java3D (x, y up, z) is our (x, -z, y)), and their colours; then the ambient light.
LIGHTS = (((1.5, 1.0, -0.8), 1.0), ((-1.5, 1.0, -0.8), 1.0), ((0.0, -1.0, -0.8), 1.0), ((0.0, 0.0, 1.0), 0.7))
AMBIENT = 0.2
ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # the date written homes' entries carry
CATALOG_ENV = "ACTLOC_SWEETHOME3D"  # extra catalog files or folders, separated by ':'
CATALOG_DIRS = (REPO / ".venv/share/sweethome3d/usr/share/sweethome3d", Path("/usr/share/sweethome3d"))


def catalog_archives() -> list[Path]:
    """The Sweet Home 3D jar and furniture libraries on this machine: those ``$ACTLOC_SWEETHOME3D`` names first, then
    the copy `make setup` unpacks into the virtualenv, then the Debian package's."""
    roots = [Path(p) for p in os.environ.get(CATALOG_ENV, "").split(":") if p] + list(CATALOG_DIRS)
    found: list[Path] = []
    for r in roots:
        files = [r] if r.is_file() else sorted(r.glob("*.jar")) + sorted(r.glob("furniture/*.sh3f")) + sorted(r.glob("*.sh3f")) if r.is_dir() else []
        found += [f for f in files if f not in found]
    return found


def _catalog_zip(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        where = f" (named by ${CATALOG_ENV})" if str(path) in os.environ.get(CATALOG_ENV, "").split(":") else ""
        raise InputError(
            path, f"is no Sweet Home 3D catalog{where}: not a zip/jar file ({e})", f"Point {CATALOG_ENV} at SweetHome3D.jar or a .sh3f library."
        ) from None


class Contents:
    """Named files of a home: its own zip's entries first, then the catalogs' (``zips`` in that order)."""

    def __init__(self, zips: list[zipfile.ZipFile]):
        self.zips = zips
        self._names = [set(z.namelist()) for z in self.zips]

    @classmethod
    def of(cls, home: zipfile.ZipFile | None, catalogs: list[Path]) -> Contents:
        return cls(([home] if home is not None else []) + [_catalog_zip(c) for c in catalogs])

    def find(self, name: str) -> tuple[zipfile.ZipFile, str] | None:
        name = name.split("!/", 1)[-1].lstrip("/")  # jar:file:...!/path, the form a catalog model may be saved in
        for z, names in zip(self.zips, self._names, strict=True):
            if name in names:
                return z, name
        return None

    def read(self, name: str) -> bytes | None:
        hit = self.find(name)
        return None if hit is None else hit[0].read(hit[1])

    def close(self) -> None:
        for z in self.zips:
            z.close()


def default_materials(contents: Contents) -> str:
    """The program's built-in MTL (``amber``, ``flblonde``, ... that catalog OBJs use without an ``mtllib``), read from
    the string constants of its OBJ loader's class file; empty when no jar is found."""
    data = contents.read(OBJ_LOADER)
    if data is None:
        return ""
    return "\n".join(s for s in _class_strings(data) if "newmtl " in s)


def _class_strings(data: bytes) -> list[str]:
    """The UTF-8 constants of a Java class file, in pool order."""
    sizes = {3: 4, 4: 4, 5: 8, 6: 8, 7: 2, 8: 2, 9: 4, 10: 4, 11: 4, 12: 4, 15: 3, 16: 2, 17: 4, 18: 4, 19: 2, 20: 2}
    (count,) = struct.unpack_from(">H", data, 8)
    out, i, k = [], 10, 1
    while k < count:
        tag = data[i]
        if tag == 1:
            (n,) = struct.unpack_from(">H", data, i + 1)
            out.append(data[i + 3 : i + 3 + n].decode("utf-8", errors="replace"))
            i += 3 + n
        else:
            i += 1 + sizes[tag]
        k += 2 if tag in (5, 6) else 1
    return out


def _color(argb: str | None, default: tuple[float, float, float] | None = None) -> tuple[float, float, float] | None:
    """'AARRGGBB' as 0..1 rgb."""
    if not argb:
        return default
    try:
        v = int(argb, 16)
    except ValueError:
        raise _BadValue(f'colour "{argb}" is not AARRGGBB hexadecimal') from None
    return ((v >> 16 & 255) / 255.0, (v >> 8 & 255) / 255.0, (v & 255) / 255.0)


class _BadValue(ValueError):
    """An attribute of Home.xml that is no finite number (load_home names the file)."""


def _f(el: ET.Element, name: str, default: float = 0.0) -> float:
    v = el.get(name)
    if v is None:
        return default
    try:
        x = float(v)
    except ValueError:
        x = float("nan")
    if not np.isfinite(x):
        raise _BadValue(f'<{el.tag} {name}="{v}"> is not a finite number')
    return x


@dataclass
class Surface:
    """How a surface looks: a flat colour, or a texture tiled every ``size`` centimetres."""

    color: tuple[float, float, float] = DEFAULT_SURFACE
    texture: str | None = None  # an image's name among the contents
    size: tuple[float, float] = (100.0, 100.0)
    angle: float = 0.0

    @classmethod
    def of(cls, el: ET.Element, color_attr: str, texture_attr: str, default=DEFAULT_SURFACE) -> Surface:
        tex = next((t for t in el.findall("texture") if t.get("attribute") == texture_attr), None)
        s = cls(_color(el.get(color_attr), default))
        if tex is not None and tex.get("image"):
            scale = _f(tex, "scale", 1.0) or 1.0
            s.texture, s.size, s.angle = tex.get("image"), (_f(tex, "width", 100.0) * scale, _f(tex, "height", 100.0) * scale), _f(tex, "angle")
        return s


@dataclass
class _Batch:
    """Triangles that share one surface, in world metres; uv in texture tiles."""

    surface: Surface
    vertices: list[np.ndarray] = field(default_factory=list)
    uv: list[np.ndarray] = field(default_factory=list)


class _Builder:
    """Collects the home's flat surfaces (walls, floors, ceilings) by look, then makes one Part per look."""

    def __init__(self, contents: Contents):
        self.contents = contents
        self.batches: dict[tuple, _Batch] = {}

    def add(self, surface: Surface, tris: np.ndarray, tex_coords: np.ndarray, facing) -> None:
        """``tris`` (n, 3, 3) in plan centimetres (x, y down, z up), wound to face ``facing`` (a plan direction) once
        in the world (the plan is left-handed); ``tex_coords`` (n, 3, 2) in centimetres."""
        if len(tris) == 0:
            return
        world = plan_to_world(tris)
        normal = np.cross(world[:, 1] - world[:, 0], world[:, 2] - world[:, 0])
        flip = normal @ plan_to_world(np.asarray(facing, np.float64)) < 0
        tris, tex_coords = np.array(tris, np.float64), np.array(tex_coords, np.float64)
        tris[flip] = tris[flip][:, [0, 2, 1]]
        tex_coords[flip] = tex_coords[flip][:, [0, 2, 1]]
        key = (surface.color, surface.texture, surface.size, surface.angle)
        b = self.batches.setdefault(key, _Batch(surface))
        b.vertices.append(np.asarray(tris, np.float64).reshape(-1, 3))
        c, s = np.cos(surface.angle), np.sin(surface.angle)
        uv = np.asarray(tex_coords, np.float64).reshape(-1, 2) @ np.array([[c, -s], [s, c]])
        b.uv.append(uv / np.asarray(surface.size))

    def quad(self, surface: Surface, corners: np.ndarray, tex: np.ndarray, facing) -> None:
        """A planar quad (4, 3) in order around it, with its texture coordinates (4, 2)."""
        idx = np.array([[0, 1, 2], [0, 2, 3]])
        self.add(surface, corners[idx], tex[idx], facing)

    def parts(self) -> list[Part]:
        out = []
        for b in self.batches.values():
            v = plan_to_world(np.concatenate(b.vertices)).astype(np.float32)
            f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
            s = b.surface
            img = _image(self.contents, s.texture) if s.texture else None
            if img is not None:
                out.append(Part(v, f, uv=np.concatenate(b.uv).astype(np.float32), texture=img, base_color=s.color))
            else:
                out.append(Part(v, f, base_color=s.color))
        return out


def plan_to_world(p: np.ndarray) -> np.ndarray:
    """Plan centimetres (x, y down, z up) to world metres z-up."""
    p = np.asarray(p, np.float64)
    return np.stack([p[..., 0], -p[..., 1], p[..., 2]], axis=-1) * CM


def _image(contents: Contents, name: str) -> np.ndarray | None:
    data = contents.read(name)
    if data is None:
        log.warning("texture %s is neither in the home nor in a catalog; drawn in its colour", name)
        return None
    from PIL import Image

    try:
        return image_rgb(Image.open(io.BytesIO(data)))
    except Exception as e:  # a damaged image fails its surface, not the home
        log.warning("texture %s cannot be read (%s); drawn in its colour", name, e)
        return None


@dataclass
class Level:
    elevation: float = 0.0
    height: float = DEFAULT_WALL_HEIGHT_CM
    visible: bool = True


def _levels(home: ET.Element) -> dict[str | None, Level]:
    wall_height = _f(home, "wallHeight", DEFAULT_WALL_HEIGHT_CM)
    levels: dict[str | None, Level] = {None: Level(0.0, wall_height)}
    for el in home.iter("level"):
        visible = el.get("visible", "true") != "false" and el.get("viewable", "true") != "false"
        levels[el.get("id")] = Level(_f(el, "elevation"), _f(el, "height", wall_height), visible)
    return levels


# --- walls -------------------------------------------------------------------------------------------------------


@dataclass
class Wall:
    el: ET.Element
    start: np.ndarray
    end: np.ndarray
    thickness: float
    height: float
    height_end: float
    level: Level
    arc: float | None

    @property
    def direction(self) -> np.ndarray:
        d = self.end - self.start
        return d / max(np.linalg.norm(d), 1e-9)

    def sides(self, joined: dict[str, Wall]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline, left and right side polylines (k, 2), with straight walls' ends mitred into the walls they join."""
        if self.arc:
            return self._arc_sides()
        centre = np.stack([self.start, self.end])
        left, right = self._straight_lines()
        for end_idx, attr in ((0, "wallAtStart"), (1, "wallAtEnd")):
            other = joined.get(self.el.get(attr) or "")
            if other is None or other.arc:
                continue
            o_left, o_right = other._straight_lines()
            # walking on through the join keeps the side; meeting start-to-start or end-to-end swaps it
            same = (end_idx == 0 and other.el.get("wallAtEnd") == self.el.get("id")) or (end_idx == 1 and other.el.get("wallAtStart") == self.el.get("id"))
            for line, o_line in ((left, o_left if same else o_right), (right, o_right if same else o_left)):
                p = _intersect(line[0], line[1], o_line[0], o_line[1])
                if p is not None and np.linalg.norm(p - line[end_idx]) < MAX_MITER * self.thickness:
                    line[end_idx] = p
        return centre, left, right

    def _straight_lines(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right side lines of the straight wall, unjoined."""
        d = self.direction
        n = np.array([d[1], -d[0]]) * self.thickness / 2  # the program's left side: left of start -> end on the plan
        c = np.stack([self.start, self.end])
        return c + n, c - n

    def _arc_sides(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The arc the program draws: its centre on the chord's right for a positive ``arcExtent`` (the wall bulges
        to its left), swept from start to end through that extent."""
        chord = self.end - self.start
        length = np.linalg.norm(chord)
        a = float(self.arc)
        normal = np.array([-chord[1], chord[0]]) / max(length, 1e-9)
        centre_pt = (self.start + self.end) / 2 + normal * length / (2 * np.tan(a / 2))
        radius = float(np.linalg.norm(self.start - centre_pt))
        a0 = np.arctan2(*(self.start - centre_pt)[::-1])
        delta = (np.arctan2(*(self.end - centre_pt)[::-1]) - a0 + np.pi) % (2 * np.pi) - np.pi
        sweep = min((delta, delta - 2 * np.pi, delta + 2 * np.pi), key=lambda c: abs(abs(c) - abs(a)))
        steps = max(2, int(np.ceil(abs(np.degrees(sweep)) / ARC_STEP_DEG)))
        ang = a0 + np.linspace(0, 1, steps + 1) * sweep
        rad = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        line = centre_pt + radius * rad
        line[0], line[-1] = self.start, self.end
        half = np.sign(sweep) * self.thickness / 2  # the left normal of the walking direction is sign(sweep) x radial
        return line, centre_pt + (radius + half) * rad, centre_pt + (radius - half) * rad


def _intersect(a0, a1, b0, b1) -> np.ndarray | None:
    da, db = a1 - a0, b1 - b0
    den = da[0] * db[1] - da[1] * db[0]
    if abs(den) < 1e-6 * np.linalg.norm(da) * np.linalg.norm(db):
        return None
    t = ((b0[0] - a0[0]) * db[1] - (b0[1] - a0[1]) * db[0]) / den
    return a0 + t * da


@dataclass
class Opening:
    """A door or window's box: footprint corners in plan (4, 2) and its height range."""

    corners: np.ndarray
    z0: float
    z1: float


def _footprint(x: float, y: float, w: float, d: float, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    local = np.array([[-w / 2, -d / 2], [w / 2, -d / 2], [w / 2, d / 2], [-w / 2, d / 2]])
    return local @ np.array([[c, s], [-s, c]]) + [x, y]  # plan y down: the program's angle turns clockwise on screen


def _holes(a: np.ndarray, b: np.ndarray, thickness: float, openings: list[Opening]) -> list[tuple[float, float, float, float]]:
    """Openings that cut the wall segment a→b (centreline): (u0, u1, z0, z1) along it."""
    seg = b - a
    length = np.linalg.norm(seg)
    if length < 1e-6:
        return []
    d = seg / length
    n = np.array([-d[1], d[0]])
    out = []
    for o in openings:
        rel = o.corners - a
        u, v = rel @ d, rel @ n
        if v.min() < thickness / 2 and v.max() > -thickness / 2 and u.max() > 0 and u.min() < length:
            out.append((max(0.0, float(u.min())), min(float(length), float(u.max())), o.z0, o.z1))
    return out


def _side(builder: _Builder, surf: Surface, a, b, z_bot, top_a, top_b, holes, facing, u_base: float = 0.0) -> None:
    """One face of a wall segment a→b (plan), from z_bot to a top sloping from top_a to top_b, less its holes, seen
    from the ``facing`` side (a plan direction)."""
    length = float(np.linalg.norm(b - a))
    if length < 1e-6:
        return
    cuts = sorted({0.0, length, *[min(max(h[k], 0.0), length) for h in holes for k in (0, 1)]})

    def top(u):
        return top_a + (top_b - top_a) * u / length

    for ua, ub in zip(cuts[:-1], cuts[1:], strict=False):
        if ub - ua < 1e-6:
            continue
        um = (ua + ub) / 2
        lo = z_bot
        spans = sorted((h[2], h[3]) for h in holes if h[0] <= um <= h[1])
        solid = []
        for z0, z1 in spans:
            if z0 > lo:
                solid.append((lo, z0))
            lo = max(lo, z1)
        solid.append((lo, None))  # up to the top
        pa, pb = a + (b - a) * ua / length, a + (b - a) * ub / length
        for z0, z1 in solid:
            za1, zb1 = (top(ua), top(ub)) if z1 is None else (min(z1, top(ua)), min(z1, top(ub)))
            if za1 <= z0 and zb1 <= z0:
                continue
            corners = np.array([[*pa, z0], [*pb, z0], [*pb, zb1], [*pa, za1]])
            tex = np.array([[u_base + ua, z0], [u_base + ub, z0], [u_base + ub, zb1], [u_base + ua, za1]])
            builder.quad(surf, corners, tex, (*facing, 0.0))


def _add_wall(builder: _Builder, w: Wall, joined: dict[str, Wall], openings: list[Opening]) -> None:
    centre, left, right = w.sides(joined)
    left_s = Surface.of(w.el, "leftSideColor", "leftSideTexture")
    right_s = Surface.of(w.el, "rightSideColor", "rightSideTexture")
    top_s = Surface(_color(w.el.get("topColor"), DEFAULT_SURFACE))
    z = w.level.elevation
    k = len(centre) - 1
    seg_len = np.linalg.norm(np.diff(centre, axis=0), axis=1)
    frac = np.concatenate([[0.0], np.cumsum(seg_len)]) / max(seg_len.sum(), 1e-9)
    tops = z + w.height + (w.height_end - w.height) * frac
    u_left = u_right = 0.0
    for i in range(k):
        holes = _holes(centre[i], centre[i + 1], w.thickness, openings)
        d = (centre[i + 1] - centre[i]) / max(seg_len[i], 1e-9)
        sides = ((left, left_s, u_left, 1.0, "leftSideBaseboard"), (right, right_s, u_right, -1.0, "rightSideBaseboard"))
        for side, surf, u0, out, board in sides:
            a, b = side[i], side[i + 1]
            # an opening's u on this side: its u on the centreline, shifted by where this side's segment starts
            shift = float((centre[i] - a) @ d)
            side_holes = [(h0 + shift, h1 + shift, z0, z1) for h0, h1, z0, z1 in holes]
            facing = out * np.array([d[1], -d[0]])
            _side(builder, surf, a, b, z, tops[i], tops[i + 1], side_holes, facing, u0)
            _baseboard(builder, w.el, board, a, b, z, side_holes, facing)
        u_left += float(np.linalg.norm(left[i + 1] - left[i]))
        u_right += float(np.linalg.norm(right[i + 1] - right[i]))
        for h0, h1, z0, z1 in holes:  # the opening's reveals, across the wall's thickness
            n = np.array([d[1], -d[0]]) * w.thickness / 2
            p0, p1 = centre[i] + d * h0, centre[i] + d * h1
            top_z = min(z1, tops[i])
            for p, into in ((p0, d), (p1, -d)):
                _side(builder, left_s, p + n, p - n, z0, top_z, top_z, [], into)
            for zz, up in ((z0, 1.0), (top_z, -1.0)) if z0 > z + 1e-3 else ((top_z, -1.0),):
                flat = np.array([[*(p0 + n), zz], [*(p1 + n), zz], [*(p1 - n), zz], [*(p0 - n), zz]])
                builder.quad(left_s, flat, flat[:, :2], (0.0, 0.0, up))
    for i in range(k):  # the top
        quad = np.array([[*left[i], tops[i]], [*left[i + 1], tops[i + 1]], [*right[i + 1], tops[i + 1]], [*right[i], tops[i]]])
        builder.quad(top_s, quad, quad[:, :2], (0.0, 0.0, 1.0))
    for idx, attr, outward in ((0, "wallAtStart", centre[0] - centre[1]), (k, "wallAtEnd", centre[k] - centre[k - 1])):  # ends that join nothing
        if not w.el.get(attr):
            _side(builder, left_s, left[idx], right[idx], z, tops[idx], tops[idx], [], outward)


def _baseboard(builder: _Builder, wall: ET.Element, attr: str, a, b, z: float, holes, facing: np.ndarray) -> None:
    """A side's baseboard (``attr``): a strip its thickness out from the side a→b, cut where a door reaches the floor."""
    bb = next((e for e in wall.findall("baseboard") if e.get("attribute") == attr), None)
    if bb is None:
        return
    n = facing * _f(bb, "thickness", 1.0)
    height = _f(bb, "height", 10.0)
    doors = [(h0, h1, z, z + height) for h0, h1, z0, _ in holes if z0 <= z + height]
    _side(builder, Surface.of(bb, "color", "texture", DEFAULT_SURFACE), a + n, b + n, z, z + height, z + height, doors, facing)


# --- rooms -------------------------------------------------------------------------------------------------------


def _triangulate(points: np.ndarray) -> np.ndarray:
    import mapbox_earcut

    return mapbox_earcut.triangulate_float64(points.astype(np.float64), np.array([len(points)], np.uint32)).reshape(-1, 3)


def _add_room(builder: _Builder, el: ET.Element, level: Level) -> None:
    pts = np.array([[_f(p, "x"), _f(p, "y")] for p in el.findall("point")])
    if len(pts) < 3:
        return
    tris = _triangulate(pts)
    if len(tris) == 0:
        return
    for visible, color, tex, z, up in (
        ("floorVisible", "floorColor", "floorTexture", level.elevation, 1.0),
        ("ceilingVisible", "ceilingColor", "ceilingTexture", level.elevation + level.height, -1.0),
    ):
        if el.get(visible, "true") == "false":
            continue
        surf = Surface.of(el, color, tex)
        xyz = np.concatenate([pts, np.full((len(pts), 1), z)], axis=1)
        builder.add(surf, xyz[tris], pts[tris], (0.0, 0.0, up))


# --- furniture ---------------------------------------------------------------------------------------------------


class _ContentsResolver(trimesh.resolvers.Resolver):
    """Hands trimesh a model's sibling files (MTL, images) from the home's contents; ``extra`` are made-up files."""

    def __init__(self, contents: Contents, folder: str, extra: dict[str, bytes] | None = None):
        self.contents, self.folder, self.extra = contents, folder, extra or {}

    def get(self, name: str) -> bytes:
        if name in self.extra:
            return self.extra[name]
        data = self.contents.read(self.folder + name)
        if data is None:
            raise FileNotFoundError(self.folder + name)
        return data

    def keys(self):
        return iter(self.extra)

    def namespaced(self, namespace):
        return _ContentsResolver(self.contents, self.folder + namespace.rstrip("/") + "/", self.extra)

    def write(self, name, data):
        raise OSError("read-only")


MERGED_MTL = "__actloc_materials__.mtl"


def _obj_materials(obj_text: str, resolver: _ContentsResolver, defaults: str) -> tuple[str, dict[str, np.ndarray]]:
    """The OBJ with one ``mtllib``: the program's built-in materials, then the OBJ's own (theirs win), map_Kd options
    taken out (trimesh misreads them); the uv scale/offset each material's options asked for."""
    libs = re.findall(r"^mtllib[ \t]+(.+?)\s*$", obj_text, flags=re.M)
    texts = [defaults]
    for lib in libs:
        try:
            texts.append(resolver.get(lib).decode("utf-8", errors="replace"))
        except FileNotFoundError:
            log.warning("material library %s%s not found; its surfaces take the program's defaults", resolver.folder, lib)
    blocks: dict[str, list[str]] = {}
    uv: dict[str, np.ndarray] = {}
    for text in texts:
        name = None
        for line in text.splitlines():
            words = line.split()
            if words and words[0] == "newmtl":
                name = " ".join(words[1:])
                blocks[name] = []
            elif name is not None and words:
                if words[0].lower() == "map_kd" and len(words) > 1:
                    file, scale, offset = mtl_texture(line)
                    if (scale, offset) != ((1.0, 1.0), (0.0, 0.0)):
                        uv[name] = np.array([[scale[0], 0, offset[0]], [0, scale[1], offset[1]], [0, 0, 1.0]])
                    line = f"map_Kd {file}"
                blocks[name].append(line)
    resolver.extra[MERGED_MTL] = "\n".join(f"newmtl {n}\n" + "\n".join(b) for n, b in blocks.items()).encode()
    body = re.sub(r"^mtllib[ \t].*$", "", obj_text, flags=re.M)
    return f"mtllib {MERGED_MTL}\n{body}", uv


@dataclass
class Model:
    """A catalog model as loaded: its surfaces in model coordinates (the program's y up) with their material names."""

    meshes: list[trimesh.Trimesh]
    materials: list[str]
    bounds: np.ndarray  # (3, 2): each axis' low and high over every surface, glass included


def _load_model(contents: Contents, name: str, defaults: str) -> Model | None:
    hit = contents.find(name)
    if hit is None:
        log.warning("model %s is neither in the home nor in a catalog; the piece is left out", name)
        return None
    z, entry = hit
    data = z.read(entry)
    folder = entry.rsplit("/", 1)[0] + "/" if "/" in entry else ""
    if data[:2] == b"PK":  # a model saved as a zip of its files
        inner = zipfile.ZipFile(io.BytesIO(data))
        objs = [n for n in inner.namelist() if n.lower().endswith(".obj")]
        if not objs:
            log.warning("model %s holds no OBJ (%s); the piece is left out", name, ", ".join(inner.namelist()[:3]))
            return None
        contents, entry, data = Contents([inner]), objs[0], inner.read(objs[0])
        folder = entry.rsplit("/", 1)[0] + "/" if "/" in entry else ""
    elif not entry.lower().endswith(".obj") and b"\nv " not in data[:65536]:
        log.warning("model %s is not an OBJ; only OBJ models are read, the piece is left out", name)
        return None
    resolver = _ContentsResolver(contents, folder)
    text, uv_maps = _obj_materials(data.decode("utf-8", errors="replace"), resolver, defaults)
    try:
        loaded = trimesh.load(io.BytesIO(text.encode()), file_type="obj", resolver=resolver, force="scene", process=False)
    except Exception as e:  # a broken model loses its piece, not the home
        log.warning("model %s cannot be read (%s: %s); the piece is left out", name, type(e).__name__, e)
        return None
    meshes, mats, all_bounds = [], [], []
    for g in loaded.dump(concatenate=False):
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            continue
        all_bounds.append(g.bounds)  # the program fits the whole model, glass included
        mat = getattr(g.visual, "material", None)
        if mat is not None and _alpha(mat) < GLASS_ALPHA:
            continue
        apply_uv_maps(g, uv_maps)
        meshes.append(g)
        mats.append(getattr(mat, "name", "") or "")
    return Model(meshes, mats, np.array([np.min(all_bounds, axis=0)[0], np.max(all_bounds, axis=0)[1]]).T) if meshes else None


def _alpha(mat) -> float:
    kw = getattr(mat, "kwargs", {}) or {}
    for key, invert in (("d", False), ("tr", True)):
        if key in kw:
            try:
                v = float(np.ravel(kw[key])[0])
            except (TypeError, ValueError):
                continue
            return 1.0 - v if invert else v
    return 1.0


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def piece_transform(el: ET.Element, bounds: np.ndarray, level: Level) -> np.ndarray:
    """4x4 from a model's coordinates to world metres: the program's modelRotation, the model's box fitted to the
    piece's width × height × depth and centred, mirrored, tilted by ``pitch`` (about its width) or ``roll`` (about its
    depth), turned by ``angle`` and set on its elevation (a tilted piece's lowest point there)."""
    R = np.eye(4)
    if el.get("modelRotation"):
        R[:3, :3] = np.array([float(v) for v in el.get("modelRotation").split()]).reshape(3, 3)
    corners = np.array(np.meshgrid(*bounds)).reshape(3, -1).T  # bounds: (3, 2), each axis' low and high
    rb = corners @ R[:3, :3].T
    lo, hi = rb.min(axis=0), rb.max(axis=0)
    size = np.maximum(hi - lo, 1e-9)
    w, h, d = _f(el, "width", 1.0), _f(el, "height", 1.0), _f(el, "depth", 1.0)
    S = np.diag([w / size[0] * (-1 if el.get("modelMirrored") == "true" else 1), h / size[1], d / size[2], 1.0])
    C = np.eye(4)
    C[:3, 3] = -(lo + hi) / 2
    tilt = np.eye(4)
    tilt[:3, :3] = _rot_x(-_f(el, "pitch")) @ _rot_z(-_f(el, "roll"))
    box = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).reshape(3, -1).T * [w, h, d]
    height_in_plan = np.ptp(box @ tilt[:3, :3].T, axis=0)[1]  # the program's heightInPlan
    turn = np.eye(4)
    turn[:3, :3] = _rot_y(-_f(el, "angle"))
    T = np.eye(4)
    T[:3, 3] = [_f(el, "x"), level.elevation + _f(el, "elevation") + height_in_plan / 2, _f(el, "y")]
    to_world = np.array([[CM, 0, 0, 0], [0, 0, -CM, 0], [0, CM, 0, 0], [0, 0, 0, 1.0]])  # the program's 3D (x, elevation, y) -> z-up
    return to_world @ T @ turn @ tilt @ S @ C @ R


def _piece_parts(el: ET.Element, model: Model, level: Level, contents: Contents) -> list[Part]:
    """A piece's surfaces in the world. The home's overrides win over the model's MTL: a texture of the whole piece, a
    colour of the whole piece, or a material's colour or texture. A texture is drawn with the model's own texture
    coordinates (a picture in its frame, a rug's top); a surface without any is drawn in the texture's mean colour."""
    M = piece_transform(el, model.bounds, level)
    color = _color(el.get("color"))
    overrides = {m.get("name"): m for m in el.findall("material")}
    piece_tex = _texture_image(el, contents)
    out = []
    for mesh, name in zip(model.meshes, model.materials, strict=True):
        m = mesh.copy()
        m.apply_transform(M)
        p = part_from_trimesh(m)
        mat = overrides.get(name)
        img = piece_tex if piece_tex is not None else (_texture_image(mat, contents) if mat is not None else None)
        if img is not None:
            uv = getattr(m.visual, "uv", None)
            if uv is not None and len(uv) == len(p.vertices):
                p = Part(p.vertices, p.faces, uv=np.asarray(uv, np.float32), texture=img, base_color=(1.0, 1.0, 1.0))
            else:
                p = Part(p.vertices, p.faces, base_color=tuple(float(c) for c in img.reshape(-1, 3).mean(axis=0) / 255.0))
        elif color is not None:
            p = Part(p.vertices, p.faces, base_color=color)
        elif mat is not None and mat.get("color"):
            p = Part(p.vertices, p.faces, base_color=_color(mat.get("color")))
        out.append(p)
    return out


def _texture_image(el: ET.Element, contents: Contents) -> np.ndarray | None:
    """The image of a piece's or a material's own texture (its ``texture`` element, the attribute absent or 'texture')."""
    tex = next((t for t in el.findall("texture") if t.get("attribute") in (None, "texture") and t.get("image")), None)
    return None if tex is None else _image(contents, tex.get("image"))


def _pieces(home: ET.Element):
    """Every visible piece, door and window, in groups too (a piece without a level of its own is on its group's)."""

    def walk(el, visible=True, level=None):
        for c in el:
            if c.tag == "furnitureGroup":
                yield from walk(c, visible and c.get("visible", "true") != "false", c.get("level", level))
            elif c.tag in ("pieceOfFurniture", "doorOrWindow", "light") and visible and c.get("visible", "true") != "false":
                if level is not None and c.get("level") is None:
                    c.set("level", level)
                yield c

    yield from walk(home)


# --- the home ------------------------------------------------------------------------------------------------------


def read_home_xml(path: Path) -> tuple[ET.Element, zipfile.ZipFile | None]:
    """The Home.xml root of a .sh3d (or of a bare Home.xml file) and the zip its contents are in."""
    if path.suffix.lower() == ".xml":
        return _parse(path, path.read_bytes()), None
    try:
        z = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise InputError(path, "is not a Sweet Home 3D file (not a zip archive)", "Save the home again from Sweet Home 3D (File > Save).") from None
    if "Home.xml" not in z.namelist():
        z.close()
        raise InputError(
            path,
            "holds no Home.xml (saved by Sweet Home 3D older than 5.3, or not a home)",
            "Open it in Sweet Home 3D 5.3 or later and save it again.",
        )
    return _parse(path, z.read("Home.xml")), z


def _parse(path: Path, data: bytes) -> ET.Element:
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        raise InputError(path, f"its Home.xml cannot be parsed ({e})", "Save the home again from Sweet Home 3D.") from None
    if root.tag != "home":
        raise InputError(path, f"its XML is a <{root.tag}>, not a Sweet Home 3D <home>", "Pass a .sh3d saved by Sweet Home 3D.")
    return root


def load_home(path: str | Path, catalogs: list[Path] | None = None) -> SceneMesh:
    """A Sweet Home 3D home as a z-up, metric SceneMesh (see the module's docstring)."""
    path = Path(path)
    root, z = read_home_xml(path)
    contents = Contents.of(z, catalog_archives() if catalogs is None else catalogs)
    try:
        return _build(path, root, contents)
    except _BadValue as e:
        raise InputError(
            path, f"its Home.xml holds a value that is not a number: {e}", "Fix or remove that attribute, or save the home again from Sweet Home 3D."
        ) from None
    finally:
        contents.close()


def _build(path: Path, root: ET.Element, contents: Contents) -> SceneMesh:
    levels = _levels(root)
    visible = {k for k, v in levels.items() if v.visible}
    defaults = default_materials(contents)
    if not defaults:
        log.warning("%s: no Sweet Home 3D jar found (%s); catalog materials take a plain grey", path, CATALOG_ENV)
    builder = _Builder(contents)
    pieces = [p for p in _pieces(root) if p.get("level") in visible]
    openings: dict[str | None, list[Opening]] = {}
    for p in pieces:
        if p.tag == "doorOrWindow":
            lv = levels[p.get("level")]
            z0 = lv.elevation + _f(p, "elevation")
            corners = _footprint(_f(p, "x"), _f(p, "y"), _f(p, "width"), _f(p, "depth"), _f(p, "angle"))
            openings.setdefault(p.get("level"), []).append(Opening(corners, z0, z0 + _f(p, "height")))
    walls = []
    for el in root.iter("wall"):
        if el.get("level") not in visible:
            continue
        lv = levels[el.get("level")]
        h = _f(el, "height", levels[None].height)
        start, end = np.array([_f(el, "xStart"), _f(el, "yStart")]), np.array([_f(el, "xEnd"), _f(el, "yEnd")])
        if np.linalg.norm(end - start) < 1e-3 or _f(el, "thickness") <= 0:
            continue
        arc = _f(el, "arcExtent") or None
        walls.append(Wall(el, start, end, _f(el, "thickness"), h, _f(el, "heightAtEnd", h), lv, arc))
    by_id = {w.el.get("id"): w for w in walls if w.el.get("id")}
    for w in walls:
        _add_wall(builder, w, by_id, openings.get(w.el.get("level"), []))
    for el in root.iter("room"):
        if el.get("level") in visible:
            _add_room(builder, el, levels[el.get("level")])
    parts = builder.parts()
    cache: dict[str, Model | None] = {}
    left_out = 0
    for p in pieces:
        name = p.get("model")
        if not name:
            continue
        if name not in cache:
            cache[name] = _load_model(contents, name, defaults)
        if cache[name] is None:
            left_out += 1
            continue
        parts += _piece_parts(p, cache[name], levels[p.get("level")], contents)
    if left_out:
        log.warning("%s: %d of %d pieces left out (models missing or unreadable)", path, left_out, len(pieces))
    if not parts:
        raise InputError(path, "holds no walls, rooms or furniture", "Pass a home with at least walls and rooms.")
    rooms, placed = len(list(root.iter("room"))), len(pieces) - left_out
    log.info("%s: %d walls, %d rooms, %d pieces, %d triangles", path, len(walls), rooms, placed, sum(len(p.faces) for p in parts))
    return SceneMesh([lit(p) for p in parts], source=str(path), up="z")


def lit(part: Part) -> Part:
    """The part with the program's lights baked into its vertex colours (a texture is multiplied by them when drawn).

    One-sided, as the surfaces are wound to face where they are seen from."""
    normals = trimesh.Trimesh(part.vertices, part.faces, process=False).vertex_normals
    shade = np.full(len(part.vertices), AMBIENT)
    for direction, strength in LIGHTS:
        d = np.asarray(direction) / np.linalg.norm(direction)
        shade += strength * np.clip(-(normals @ d), 0.0, None)
    base = part.colors.astype(np.float64) / 255.0 if part.colors is not None else np.asarray(part.base_color, np.float64)
    colors = np.clip(np.broadcast_to(base, (len(shade), 3)) * shade[:, None], 0.0, 1.0)
    return Part(part.vertices, part.faces, uv=part.uv, texture=part.texture, colors=np.round(colors * 255).astype(np.uint8), base_color=part.base_color)


# --- the program's example homes ------------------------------------------------------------------------------------


def example_names(catalogs: list[Path] | None = None) -> list[str]:
    """The example homes the Sweet Home 3D jar holds, reserved ones included (callers refuse those)."""
    names = set()
    for c in catalog_archives() if catalogs is None else catalogs:
        with _catalog_zip(c) as z:
            names |= {n[len(EXAMPLES) : -4] for n in z.namelist() if n.startswith(EXAMPLES) and n.endswith(".xml")}
    return sorted(names)


def write_example(name: str, out: Path, catalogs: list[Path] | None = None) -> Path:
    """One of the program's example homes as a self-contained .sh3d (Home.xml and every file it names), the way the
    program saves a home. Reserved homes are refused."""
    if name in RESERVED:
        hint = f"Use another example; never build, train, tune or score on {', '.join(RESERVED)}."
        raise InputError(name, "is reserved as the project's external check", hint)
    catalogs = catalog_archives() if catalogs is None else catalogs
    contents = Contents.of(None, catalogs)
    try:
        xml = contents.read(f"{EXAMPLES}{name}.xml")
    finally:
        contents.close()
    if xml is None and not catalogs:
        hint = "Run `make setup` (it unpacks Debian's sweethome3d package) or set ACTLOC_SWEETHOME3D to its jar."
        raise InputError(name, "cannot be looked up: no Sweet Home 3D jar is on this machine", hint)
    if xml is None:
        names = [n for n in example_names(catalogs) if n not in RESERVED]
        raise InputError(name, f"is not an example home of the Sweet Home 3D jar ({', '.join(map(str, catalogs))})", f"Use one of: {', '.join(names)}.")
    return write_home(xml, out, {}, catalogs, source=Path(name))


def write_home(xml: bytes, out: Path, files: dict[str, bytes], catalogs: list[Path], source: Path | None = None) -> Path:
    """A self-contained .sh3d (written whole or not at all): Home.xml, ``files``, and every model (with its MTL and
    images) and image the XML names that the catalogs hold."""
    root = _parse(source or Path(out), xml)
    names = {el.get(a) for el in root.iter() for a in ("model", "image") if el.get(a)} - set(files)
    files = dict(files)
    contents = Contents.of(None, catalogs)
    try:
        for n in sorted(names):
            hit = contents.find(n)
            if hit is None:
                continue
            folder = n.rsplit("/", 1)[0] + "/"
            files[n] = hit[0].read(hit[1])
            if n.lower().endswith(".obj"):  # its MTL and images sit beside it
                for lib in re.findall(r"^mtllib[ \t]+(.+?)\s*$", files[n].decode("utf-8", errors="replace"), flags=re.M):
                    mtl = contents.read(folder + lib)
                    if mtl is not None:
                        files[folder + lib] = mtl
                        for line in mtl.decode("utf-8", errors="replace").splitlines():
                            if line.split()[:1] and line.split()[0].lower() == "map_kd":
                                img = folder + mtl_texture(line)[0]
                                if (data := contents.read(img)) is not None:
                                    files[img] = data
    finally:
        contents.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with replacing(out) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for n, data in {"Home.xml": xml, **files}.items():  # a fixed date: the same home is the same bytes (its scene id)
            z.writestr(zipfile.ZipInfo(n, date_time=ZIP_DATE), data, compress_type=zipfile.ZIP_DEFLATED)
    return out
