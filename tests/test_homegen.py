"""Procedural Sweet Home 3D homes furnished from the program's catalog: deterministic, loadable, furnished, open."""

import zipfile
from pathlib import Path

import numpy as np

from pipeline.scenes import homegen
from pipeline.scenes.freespace import WAYPOINTS, FreeSpace
from tests.test_inputs import assert_bad_input


def test_same_seed_same_home_other_seed_other_home(tmp_path, monkeypatch):
    import time

    a = homegen.main(homegen.HomeConfig(seed=3), tmp_path / "a.sh3d")
    later = time.time() + 3600.0
    monkeypatch.setattr(time, "time", lambda: later)  # written an hour later: the zip's entries must not date it
    b, c = (homegen.main(homegen.HomeConfig(seed=s), tmp_path / f"{k}.sh3d") for k, s in (("b", 3), ("c", 4)))
    read = lambda r: Path(r["path"]).read_bytes()  # noqa: E731  the file itself: its bytes are its scene id
    assert read(a) == read(b) and read(a) != read(c)
    assert a["rooms"] == 5 and "living" in a["kinds"] and "bathroom" in a["kinds"] and a["pieces"] >= 25


def test_a_home_is_self_contained_furnished_and_every_room_has_free_space(tmp_path):
    info = homegen.main(homegen.HomeConfig(seed=7, rooms=4), tmp_path / "h.sh3d")
    names = zipfile.ZipFile(info["path"]).namelist()
    assert any(n.endswith(".obj") for n in names) and any(n.startswith("generated/picture") for n in names)
    scene = load_home_without_catalogs(info["path"])
    textured = [p for p in scene.parts if p.texture is not None]
    assert len(textured) >= 3  # floors from the catalog's textures, pictures in their frames
    xml = zipfile.ZipFile(info["path"]).read("Home.xml").decode()
    assert xml.count("<pieceOfFurniture") >= 15 and ("doorFrame" in xml or "openDoor" in xml)
    pts = FreeSpace(scene).sample(200, WAYPOINTS, seed=0)
    # waypoints fall in every room: the doorways are open (no room sealed off from the rest)
    rooms = [r for r in _room_rects(xml)]
    inside = [np.any((pts[:, 0] > x0) & (pts[:, 0] < x1) & (pts[:, 1] > -y1) & (pts[:, 1] < -y0)) for x0, y0, x1, y1 in rooms]
    assert all(inside), inside


def load_home_without_catalogs(path):
    """The home as the loader reads it from its own zip alone (no jar needed to open it elsewhere)."""
    from pipeline.scenes import sweethome

    return sweethome.load_home(path, catalogs=[])


def _room_rects(xml: str):
    import re

    for room in re.findall(r"<room .*?</room>", xml):
        pts = np.array([(float(x), float(y)) for x, y in re.findall(r"<point x='([-\d.]+)' y='([-\d.]+)'/>", room)]) / 100.0
        yield (*pts.min(axis=0), *pts.max(axis=0))


def test_bad_home_parameters_are_named(tmp_path):
    assert_bad_input(["scene", "generate", "--generator", "catalog", "--rooms", "0", "--out", str(tmp_path / "x.sh3d")], "--rooms")
    assert_bad_input(["scene", "generate", "--generator", "catalog", "--out", str(tmp_path / "x.glb")], ".sh3d")
    assert_bad_input(["scene", "generate", "--generator", "catalog", "--tiled-walls", "--out", str(tmp_path / "x.sh3d")], "--tiled-walls")
    assert_bad_input(["scene", "generate", "--out", str(tmp_path / "x.sh3d")], ".glb")  # the procedural generator writes GLB
