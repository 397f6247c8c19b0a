"""Procedural Sweet Home 3D homes furnished from the program's own catalog: homes that look like the real ones.

Our first generator (``scenegen``) paints texture where it wants features; the homes people draw in Sweet Home 3D are
plain painted walls, textured floors and furniture from the catalog, and that is what a model must learn on to
predict them. This generator writes a ``.sh3d`` home (Home.xml and every model and image it names) that the same
loader (``pipeline.scenes.sweethome``) turns into a scene, lit as the program lights its 3D view:

- rooms on a grid of random widths and depths, one ceiling height per home, open doorways (the catalog's door frames,
  the odd open door) along a random spanning tree of neighbours, windows in outside walls;
- walls in real paint colours, most of them plain; bathrooms and the odd accent wall tiled, bricked or papered;
- floors from the catalog's textures (wood in living rooms and bedrooms, tiles in kitchens and bathrooms);
- each room furnished for its kind from the catalog (beds, wardrobes, sofas, TV units, bookcases, kitchen rows,
  tables with chairs, bathroom fittings), backs against the walls as people place them, pictures in the catalog's
  frame above them, rugs, plants and clutter on tables.

Deterministic from the seed. Needs the Sweet Home 3D jar (``make setup`` unpacks it; see ``sweethome.catalog_archives``).
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from pipeline.errors import InputError

from . import textures
from .sweethome import Contents, catalog_archives, write_home

CATALOG = "com/eteks/sweethome3d/io/DefaultFurnitureCatalog.properties"
TEXTURES = "com/eteks/sweethome3d/io/DefaultTexturesCatalog.properties"
# Real interior paint colours (off-whites, greiges, pale blues, greens and yellows), as the program's ARGB.
PAINTS = ("FFF1EDE2", "FFF5F5F0", "FFD1CBC1", "FFE8E4D8", "FFDCE3E8", "FFC9D6DF", "FFC3CDB8", "FFD9DEC9", "FFF3E5AB", "FFEADCC8", "FFE6D5CF", "FFBFC5C6")
WOOD_FLOORS = ("eTeks#woodenFloor", "eTeks#oldWoodenFloor")
TILE_FLOORS = ("eTeks#greyTile", "eTeks#beigeTile", "eTeks#blackAndWhiteTiles", "eTeks#stoneTiles", "eTeks#redTiles", "eTeks#lightBlueTile")
WALL_TILES = ("eTeks#wallBeigeTile", "eTeks#greyTile", "eTeks#lightBlueTile", "eTeks#darkBlueTile")
ACCENT_WALLS = ("eTeks#smallBricks", "eTeks#smallWhiteBricks", "eTeks#stoneWall", "eTeks#marbleWall", "eTeks#roughcast")
# What stands against a room's walls, by kind: catalog ids, the first of each tuple needed, the rest drawn from.
AGAINST_WALLS = {
    "living": (("eTeks#sofa", "eTeks#sofa2", "eTeks#cornerSofa"), ("eTeks#tvUnit",), ("eTeks#filledBookcase", "eTeks#bookcase", "eTeks#glassDoorCabinet"),
               ("eTeks#armchair", "eTeks#armchair2"), ("eTeks#piano", "eTeks#dresser", "eTeks#fireplace", "eTeks#plant")),
    "bedroom": (("eTeks#bed140x190", "eTeks#bed90x190", "eTeks#bed"), ("eTeks#wardrobe", "eTeks#chest", "eTeks#dresser"),
                ("eTeks#bedsideTable",), ("eTeks#filledBookcase", "eTeks#desk", "eTeks#plant")),
    "kitchen": (("eTeks#sink",), ("eTeks#cooker",), ("eTeks#fridgeFreezer", "eTeks#fridge"), ("eTeks#kitchenCabinet",), ("eTeks#dishwasher",),
                ("eTeks#kitchenCabinet", "eTeks#clothesWasher")),
    "bathroom": (("eTeks#toiletUnit",), ("eTeks#washbasin", "eTeks#washbasinWithCabinet"), ("eTeks#bath", "eTeks#shower", "eTeks#fittedBath")),
    "office": (("eTeks#desk",), ("eTeks#filledBookcase", "eTeks#bookcase"), ("eTeks#filledBookcase", "eTeks#glassDoorCabinet", "eTeks#plant")),
}  # fmt: skip
# More of what such rooms hold, drawn ``extras_per_room`` times wherever a wall has room.
EXTRAS = {
    "living": ("eTeks#plant", "eTeks#armchair", "eTeks#bookcase", "eTeks#floorUplight", "eTeks#hotWaterRadiator", "eTeks#glassDoorCabinet", "eTeks#chair2"),
    "bedroom": ("eTeks#chair", "eTeks#plant", "eTeks#floorUplight", "eTeks#hotWaterRadiator", "eTeks#chest", "eTeks#bookcase", "eTeks#bedsideTable"),
    "kitchen": ("eTeks#kitchenCabinet", "eTeks#kitchenCabinet", "eTeks#kitchenCabinet", "eTeks#hotWaterRadiator", "eTeks#stool", "eTeks#fridge"),
    "bathroom": ("eTeks#electricRadiator", "eTeks#washbasinWithCabinet", "eTeks#plant"),
    "office": ("eTeks#chair2", "eTeks#plant", "eTeks#floorUplight", "eTeks#hotWaterRadiator", "eTeks#filledBookcase", "eTeks#dresser"),
}  # fmt: skip
KITCHEN_ROW = ("eTeks#kitchenCabinet", "eTeks#sink", "eTeks#dishwasher")  # an upper cabinet may hang above these
HOLD_CLUTTER = ("eTeks#desk", "eTeks#bedsideTable", "eTeks#dresser", "eTeks#chest")
ON_TOP = ("eTeks#flowers", "eTeks#laptop", "eTeks#lamp", "eTeks#plant", "eTeks#aquarium")  # clutter on a table or desk
TABLES = ("eTeks#table", "eTeks#squareTable", "eTeks#roundTable")
CHAIRS = ("eTeks#chair", "eTeks#chair2")
INTERIOR_DOORS = ("eTeks#doorFrame", "eTeks#doorFrame", "eTeks#doorFrame", "eTeks#openDoor")
WINDOWS = ("eTeks#window85x123", "eTeks#doubleWindow126x123", "eTeks#doubleHungWindow80x122", "eTeks#doubleWindow126x163")
GAP_CM = 4.0  # between pieces along a wall, and between a piece and its wall
PLACE_TRIES = 8  # draws of a spot per picture before it is given up


@dataclass(frozen=True)
class HomeConfig:
    seed: int = 0
    rooms: int = 5
    room_size_cm: tuple[float, float] = (280.0, 520.0)  # per grid column width / row depth
    wall_height_cm: tuple[float, float] = (240.0, 280.0)
    wall_thickness_cm: tuple[float, float] = (10.0, 20.0)
    pictures_per_room: tuple[int, int] = (0, 3)
    accent_wall_prob: float = 0.25  # a living room or bedroom with one tiled, bricked or papered wall
    rug_prob: float = 0.5
    extras_per_room: tuple[int, int] = (3, 8)
    extra_door_prob: float = 0.4


@dataclass(frozen=True)
class CatalogPiece:
    id: str
    name: str
    model: str  # the model's path in the jar
    width: float
    depth: float
    height: float
    elevation: float
    door_or_window: bool
    model_rotation: str | None


def _properties(text: str) -> dict[int, dict[str, str]]:
    entries: dict[int, dict[str, str]] = {}
    for line in text.splitlines():
        m = re.match(r"(\w+)#(\d+)=(.*)", line.strip())
        if m:
            entries.setdefault(int(m.group(2)), {})[m.group(1)] = m.group(3).strip()
    return entries


def catalog(contents: Contents) -> tuple[dict[str, CatalogPiece], dict[str, tuple[str, float, float]]]:
    """The jar's default furniture (by id) and textures (id -> image, width and height in cm)."""
    furniture, tex = contents.read(CATALOG), contents.read(TEXTURES)
    if furniture is None or tex is None:
        where = ", ".join(str(z.filename) for z in contents.zips)
        what = f"is not in {where} (the furniture and texture catalogs of SweetHome3D.jar)" if where else "is not on this machine (no jar or library found)"
        raise InputError("Sweet Home 3D catalog", what, "Run `make setup` (it unpacks Debian's sweethome3d package) or set ACTLOC_SWEETHOME3D to its jar.")
    pieces = {}
    for e in _properties(furniture.decode("latin-1")).values():
        if "id" in e and "model" in e:
            pieces[e["id"]] = CatalogPiece(
                e["id"], e.get("name", e["id"]), e["model"].lstrip("/"), float(e["width"]), float(e["depth"]), float(e["height"]),
                float(e.get("elevation", 0.0)), e.get("doorOrWindow") == "true", e.get("modelRotation"),
            )  # fmt: skip
    textures_ = {e["id"]: (e["image"].lstrip("/"), float(e["width"]), float(e["height"])) for e in _properties(tex.decode("latin-1")).values() if "image" in e}
    return pieces, textures_


class _Home:
    """Home.xml being written: walls, rooms, pieces, and the images it adds to the zip."""

    def __init__(self, pieces: dict[str, CatalogPiece], textures_: dict[str, tuple[str, float, float]]):
        self.pieces, self.textures = pieces, textures_
        self.xml: list[str] = []
        self.images: dict[str, bytes] = {}
        self.n = 0

    def texture(self, attribute: str, tex_id: str) -> str:
        image, w, h = self.textures[tex_id]
        return f"<texture attribute='{attribute}' name={quoteattr(tex_id)} image={quoteattr(image)} width='{w:g}' height='{h:g}'/>"

    def image(self, rgb: np.ndarray, stem: str) -> str:
        """Add a generated image to the home; its name in the zip."""
        from PIL import Image

        name = f"generated/{stem}_{len(self.images)}.png"
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="PNG")
        self.images[name] = buf.getvalue()
        return name

    def wall(self, a, b, thickness: float, height: float, left: str | None, right: str | None) -> None:
        """A wall from a to b (plan cm); each side's finish a paint colour (ARGB) or a catalog texture's id."""
        self.n += 1
        attrs = f"id='wall{self.n}' xStart='{a[0]:.1f}' yStart='{a[1]:.1f}' xEnd='{b[0]:.1f}' yEnd='{b[1]:.1f}'"
        attrs += f" height='{height:.1f}' thickness='{thickness:.1f}'"
        inner = ""
        for side, s in (("left", left), ("right", right)):
            if s in self.textures:
                inner += self.texture(f"{side}SideTexture", s)
            elif s is not None:
                attrs += f" {side}SideColor='{s}'"
        self.xml.append(f"<wall {attrs}>{inner}</wall>" if inner else f"<wall {attrs}/>")

    def room(self, name: str, rect, floor: str, ceiling: str = "FFFFFFFF") -> None:
        x0, y0, x1, y1 = rect
        pts = "".join(f"<point x='{x:.1f}' y='{y:.1f}'/>" for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1)))
        floor_el = self.texture("floorTexture", floor) if floor in self.textures else ""
        color = "" if floor_el else f" floorColor='{floor}'"
        self.xml.append(f"<room name={quoteattr(name)}{color} ceilingColor='{ceiling}'>{pts}{floor_el}</room>")

    def piece(self, pid: str, x: float, y: float, angle: float, elevation: float | None = None, size=None, inner: str = "") -> CatalogPiece:
        p = self.pieces[pid]
        w, d, h = size or (p.width, p.depth, p.height)
        tag = "doorOrWindow" if p.door_or_window else "pieceOfFurniture"
        rot = f" modelRotation='{p.model_rotation}'" if p.model_rotation else ""
        elev = p.elevation if elevation is None else elevation
        self.xml.append(
            f"<{tag} catalogId={quoteattr(p.id)} name={quoteattr(p.name)} model={quoteattr(p.model)} x='{x:.1f}' y='{y:.1f}' elevation='{elev:.1f}' "
            f"angle='{angle % (2 * math.pi):.5f}' width='{w:.1f}' depth='{d:.1f}' height='{h:.1f}'{rot}>{inner}</{tag}>"
        )
        return p

    def document(self, wall_height: float) -> bytes:
        return f"<?xml version='1.0'?>\n<home version='6500' wallHeight='{wall_height:.1f}'>\n{chr(10).join(self.xml)}\n</home>\n".encode()


def _layout(rng: np.random.Generator, cfg: HomeConfig):
    """Grid cells (col, row) of the rooms, the grid lines (cm), and the doorways: (cell, neighbour) pairs."""
    cols = max(1, math.ceil(math.sqrt(cfg.rooms)))
    rows = math.ceil(cfg.rooms / cols)
    X = np.concatenate([[0.0], np.cumsum(rng.uniform(*cfg.room_size_cm, cols))])
    Y = np.concatenate([[0.0], np.cumsum(rng.uniform(*cfg.room_size_cm, rows))])
    cells = [(c, r) for r in range(rows) for c in range(cols)][: cfg.rooms]
    pairs = [(a, (a[0] + dc, a[1] + dr)) for a in cells for dc, dr in ((1, 0), (0, 1)) if (a[0] + dc, a[1] + dr) in cells]
    group = {c: c for c in cells}

    def root(c):
        while group[c] != c:
            c = group[c]
        return c

    doors, spare = [], []
    for k in rng.permutation(len(pairs)):
        a, b = pairs[k]
        if root(a) != root(b):
            group[root(a)] = root(b)
            doors.append((a, b))
        else:
            spare.append((a, b))
    if spare and rng.random() < cfg.extra_door_prob:
        doors.append(spare[0])
    return cells, X, Y, doors


def _kinds(rng: np.random.Generator, cells, X, Y) -> dict:
    """The largest room is the living room, the smallest the bathroom, then a kitchen; the rest bedrooms or an office."""
    area = {c: (X[c[0] + 1] - X[c[0]]) * (Y[c[1] + 1] - Y[c[1]]) for c in cells}
    order = sorted(cells, key=lambda c: -area[c])
    kinds = {order[0]: "living"}
    if len(order) > 1:
        kinds[order[-1]] = "bathroom"
    if len(order) > 2:
        kinds[order[1 + int(rng.integers(len(order) - 2))]] = "kitchen"
    for c in order:
        kinds.setdefault(c, "office" if rng.random() < 0.25 else "bedroom")
    return kinds


def generate(cfg: HomeConfig, contents: Contents) -> tuple[bytes, dict[str, bytes], dict]:
    """Home.xml, the generated images it names, and a summary (rooms, kinds, pieces)."""
    if cfg.rooms < 1:
        raise InputError("--rooms", f"must be >= 1, got {cfg.rooms}", "Ask for at least one room.")
    rng = np.random.default_rng(cfg.seed)
    pieces, textures_ = catalog(contents)
    home = _Home(pieces, textures_)
    cells, X, Y, doors = _layout(rng, cfg)
    kinds = _kinds(rng, cells, X, Y)
    H = float(rng.uniform(*cfg.wall_height_cm))
    T = float(rng.uniform(*cfg.wall_thickness_cm))
    rect = {c: (X[c[0]], Y[c[1]], X[c[0] + 1], Y[c[1] + 1]) for c in cells}
    paint = {c: str(rng.choice(PAINTS)) for c in cells}
    accents = [c for c in cells if kinds[c] in ("living", "bedroom") and rng.random() < cfg.accent_wall_prob]
    accent = {c: (int(rng.integers(4)), str(rng.choice(ACCENT_WALLS))) for c in accents}
    tiles = {c: str(rng.choice(WALL_TILES)) for c in cells if kinds[c] == "bathroom"}

    def finish(c, side: int) -> str | None:
        """The finish of room c's wall on its side (0 north, 1 east, 2 south, 3 west)."""
        if c not in kinds:
            return None  # outside
        if c in tiles:
            return tiles[c]
        return accent[c][1] if c in accent and accent[c][0] == side else paint[c]

    # Walls along the grid lines, one per cell edge, so each side takes its own room's finish. Plan y runs down: a wall
    # running east has its left side to the north, one running south its left side to the east.
    openings: dict[tuple, list[tuple[float, float]]] = {}  # (cell, side) -> intervals along that side taken by doors and windows
    for c in cells:
        x0, y0, x1, y1 = rect[c]
        north, west = (c[0], c[1] - 1), (c[0] - 1, c[1])
        home.wall((x0, y0), (x1, y0), T, H, finish(north, 2), finish(c, 0))
        home.wall((x0, y0), (x0, y1), T, H, finish(c, 3), finish(west, 1))
        if (c[0] + 1, c[1]) not in kinds:
            home.wall((x1, y0), (x1, y1), T, H, None, finish(c, 1))
        if (c[0], c[1] + 1) not in kinds:
            home.wall((x0, y1), (x1, y1), T, H, finish(c, 2), None)
    for a, b in doors:
        pid = str(rng.choice(INTERIOR_DOORS))
        w = pieces[pid].width
        if a[1] == b[1]:  # side by side: a door in the vertical wall x = X[b[0]]
            lo, hi = max(Y[a[1]], Y[b[1]]), min(Y[a[1] + 1], Y[b[1] + 1])
            y = float(rng.uniform(lo + 30 + w / 2, hi - 30 - w / 2))
            home.piece(pid, X[b[0]], y, math.pi / 2, size=(w, T, pieces[pid].height))
            openings.setdefault((a, 1), []).append((y - w / 2, y + w / 2))
            openings.setdefault((b, 3), []).append((y - w / 2, y + w / 2))
        else:
            lo, hi = max(X[a[0]], X[b[0]]), min(X[a[0] + 1], X[b[0] + 1])
            x = float(rng.uniform(lo + 30 + w / 2, hi - 30 - w / 2))
            home.piece(pid, x, Y[b[1]], 0.0, size=(w, T, pieces[pid].height))
            openings.setdefault((a, 2), []).append((x - w / 2, x + w / 2))
            openings.setdefault((b, 0), []).append((x - w / 2, x + w / 2))
    summary = {"rooms": len(cells), "kinds": [kinds[c] for c in cells], "wall_height_cm": H, "pieces": 0}
    for c in cells:
        x0, y0, x1, y1 = rect[c]
        outside = [s for s, n in ((0, (c[0], c[1] - 1)), (1, (c[0] + 1, c[1])), (2, (c[0], c[1] + 1)), (3, (c[0] - 1, c[1]))) if n not in kinds]
        for s in outside[: int(rng.integers(1, 3))] if kinds[c] != "bathroom" or rng.random() < 0.5 else []:
            pid = str(rng.choice(WINDOWS))
            w = pieces[pid].width
            length = (x1 - x0) if s in (0, 2) else (y1 - y0)
            if length < w + 80:
                continue
            u = float(rng.uniform(40 + w / 2, length - 40 - w / 2))
            x, y, angle = _on_side(rect[c], s, u, 0.0)  # on the grid line: the wall's centre line
            home.piece(pid, x, y, angle, size=(w, T, pieces[pid].height))
            start = x0 if s in (0, 2) else y0
            openings.setdefault((c, s), []).append((start + u - w / 2, start + u + w / 2))
        floor = str(rng.choice(TILE_FLOORS if kinds[c] in ("kitchen", "bathroom") else WOOD_FLOORS))
        inner = (x0 + T / 2, y0 + T / 2, x1 - T / 2, y1 - T / 2)
        home.room(kinds[c].title(), inner, floor)
        summary["pieces"] += _furnish(home, rng, cfg, kinds[c], inner, {s: openings.get((c, s), []) for s in range(4)}, H)
    return home.document(H), home.images, summary


def _on_side(r, side: int, u: float, inset: float) -> tuple[float, float, float]:
    """The plan point ``u`` cm along side ``side`` of rect r (from its west or north end), ``inset`` cm into the room,
    and the angle that turns a piece's front to face the room."""
    x0, y0, x1, y1 = r
    if side == 0:
        return x0 + u, y0 + inset, 0.0
    if side == 2:
        return x0 + u, y1 - inset, math.pi
    if side == 3:
        return x0 + inset, y0 + u, 1.5 * math.pi
    return x1 - inset, y0 + u, 0.5 * math.pi


def _free(taken: list[tuple[float, float]], lo: float, hi: float) -> bool:
    return all(hi + GAP_CM <= a or lo - GAP_CM >= b for a, b in taken)


def _furnish(home: _Home, rng: np.random.Generator, cfg: HomeConfig, kind: str, r, openings: dict[int, list[tuple[float, float]]], height: float) -> int:
    """Pieces for the room's kind against its walls, a lamp, a table or rug in the middle, pictures and clutter;
    returns how many."""
    room = _Room(home, rng, r, openings)
    n = sum(room.against_a_wall(str(rng.choice(options))) for options in AGAINST_WALLS[kind])
    n += sum(room.against_a_wall(str(rng.choice(EXTRAS[kind]))) for _ in range(int(rng.integers(*cfg.extras_per_room))))
    lamp = home.pieces["eTeks#pendantLamp"]
    home.piece(lamp.id, room.cx, room.cy, 0.0, elevation=height - lamp.height)
    n += 1 + room.middle(kind, cfg.rug_prob)
    return n + room.pictures(int(rng.integers(cfg.pictures_per_room[0], cfg.pictures_per_room[1] + 1)) if kind != "bathroom" else 0)


class _Room:
    """One room being furnished: which stretches of each wall (0 north, 1 east, 2 south, 3 west; cm from the west or
    north end) are taken, which of them reach eye height, and the pieces' footprints on the floor."""

    def __init__(self, home: _Home, rng: np.random.Generator, r, openings: dict[int, list[tuple[float, float]]]):
        x0, y0, x1, y1 = r
        self.home, self.rng, self.r = home, rng, r
        self.lengths = {0: x1 - x0, 2: x1 - x0, 1: y1 - y0, 3: y1 - y0}
        start = {0: x0, 2: x0, 1: y0, 3: y0}
        self.taken = {s: [(a - start[s], b - start[s]) for a, b in openings[s]] for s in range(4)}
        self.tall = {s: list(self.taken[s]) for s in range(4)}  # where no picture hangs: openings and pieces at eye height
        self.placed: list[tuple] = []
        self.cx, self.cy = (x0 + x1) / 2, (y0 + y1) / 2

    def against_a_wall(self, pid: str) -> int:
        """Stand the piece, its back to a wall where it fits; returns how many pieces that put in the room."""
        home, rng, p = self.home, self.rng, self.home.pieces[pid]
        for side in map(int, rng.permutation(4)):
            length = self.lengths[side]
            if p.width + 2 * GAP_CM > length or p.depth > 0.45 * self.lengths[(side + 1) % 4]:
                continue
            u = float(rng.uniform(p.width / 2 + GAP_CM, length - p.width / 2 - GAP_CM))
            if not _free(self.taken[side], u - p.width / 2, u + p.width / 2):
                continue
            x, y, angle = _on_side(self.r, side, u, p.depth / 2 + GAP_CM)
            fp = _footprint(x, y, p.width, p.depth, angle)
            if any(_overlap(fp, q) for q in self.placed):
                continue
            home.piece(pid, x, y, angle, elevation=p.elevation)
            self.taken[side].append((u - p.width / 2, u + p.width / 2))
            if p.height > 110 or pid in KITCHEN_ROW:
                self.tall[side].append((u - p.width / 2, u + p.width / 2))
            self.placed.append(fp)
            n = 1
            if pid == "eTeks#tvUnit":
                home.piece("eTeks#flatTV", x, y, angle, elevation=p.height)
                n += 1
            if pid in KITCHEN_ROW and rng.random() < 0.7:
                up = home.pieces["eTeks#kitchenUpperCabinet"]
                ux, uy, _ = _on_side(self.r, side, u, up.depth / 2 + GAP_CM)
                home.piece(up.id, ux, uy, angle)
                n += 1
            if pid in HOLD_CLUTTER and rng.random() < 0.7:
                home.piece(str(rng.choice(ON_TOP)), x, y, angle, elevation=p.height)
                n += 1
            return n
        return 0

    def middle(self, kind: str, rug_prob: float) -> int:
        """A table with chairs and something on it (kitchens and living rooms that have the room), else maybe a rug."""
        home, rng, (x0, y0, x1, y1), cx, cy = self.home, self.rng, self.r, self.cx, self.cy
        if kind in ("kitchen", "living") and min(x1 - x0, y1 - y0) > 300:
            tid = str(rng.choice(TABLES))
            t = home.pieces[tid]
            fp = _footprint(cx, cy, t.width + 100, t.depth + 100, 0.0)
            if any(_overlap(fp, q) for q in self.placed):
                return 0
            home.piece(tid, cx, cy, 0.0)
            chair = str(rng.choice(CHAIRS))
            sides = ((0, -1, 0.0), (0, 1, math.pi), (-1, 0, 1.5 * math.pi), (1, 0, 0.5 * math.pi))  # each chair faces the table
            for dx, dy, a in sides[: int(rng.integers(2, 5))]:
                off = (t.width if dx else t.depth) / 2 + 15
                home.piece(chair, cx + dx * off, cy + dy * off, a)
            home.piece(str(rng.choice(ON_TOP)), cx, cy, float(rng.uniform(0, 2 * math.pi)), elevation=t.height)
            self.placed.append(fp)
            return 6
        if kind in ("living", "bedroom", "office") and rng.random() < rug_prob:
            w, d = float(rng.uniform(120, 220)), float(rng.uniform(90, 160))
            if w < x1 - x0 - 80 and d < y1 - y0 - 80:
                img = home.image(textures.rug(rng), "rug")
                inner = f"<texture attribute='texture' name='rug' image='{img}' width='{w:.0f}' height='{d:.0f}'/>"
                home.piece("eTeks#texturableBox", cx, cy, 0.0, elevation=0.0, size=(w, d, 1.0), inner=inner)
                return 1
        return 0

    def pictures(self, wanted: int) -> int:
        """Pictures in the catalog's frame where no opening or tall piece is; returns how many were hung."""
        home, rng, hung = self.home, self.rng, 0
        for _ in range(wanted * PLACE_TRIES):
            if hung == wanted:
                break
            side = int(rng.integers(4))
            w, h = float(rng.uniform(40, 110)), float(rng.uniform(30, 80))
            if w + 40 > self.lengths[side]:
                continue
            u = float(rng.uniform(w / 2 + 20, self.lengths[side] - w / 2 - 20))
            if not _free(self.tall[side], u - w / 2, u + w / 2):
                continue
            self.tall[side].append((u - w / 2, u + w / 2))
            x, y, angle = _on_side(self.r, side, u, 1.1 + 0.5)
            img = home.image(textures.poster(rng), "picture")
            inner = f"<material name='Picture'><texture name='picture' image='{img}' width='{w:.0f}' height='{h:.0f}'/></material>"
            home.piece("eTeks#frame", x, y, angle, elevation=float(rng.uniform(120, 160)), size=(w, 2.2, h), inner=inner)
            hung += 1
        return hung


def _footprint(x: float, y: float, w: float, d: float, angle: float) -> tuple[float, float, float, float]:
    """The axis-aligned box of a piece turned by a multiple of 90 degrees."""
    quarter = round(angle / (math.pi / 2)) % 2
    hw, hd = (d / 2, w / 2) if quarter else (w / 2, d / 2)
    return x - hw, y - hd, x + hw, y + hd


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def main(cfg: HomeConfig, out: Path, catalogs: list[Path] | None = None) -> dict:
    """Write the home as a self-contained ``.sh3d``; returns its summary."""
    out = Path(out)
    if out.suffix.lower() != ".sh3d":
        raise InputError(out, "does not end in .sh3d", "Name the home file HOME.sh3d.")
    catalogs = catalog_archives() if catalogs is None else catalogs
    contents = Contents.of(None, catalogs)
    try:
        xml, images, summary = generate(cfg, contents)
    finally:
        contents.close()
    write_home(xml, out, images, catalogs)
    return {"path": str(out), "seed": cfg.seed, **summary}
