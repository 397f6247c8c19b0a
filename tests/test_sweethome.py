"""Sweet Home 3D homes as scenes: walls, openings, rooms and furniture where the program puts them."""

import zipfile

import numpy as np
import pytest
import trimesh

from pipeline.errors import InputError
from pipeline.scenes import sweethome
from pipeline.scenes.freespace import FreeSpace
from pipeline.scenes.meshes import SceneMesh, load_scene
from tests.test_inputs import assert_bad_input, cli

# a 1 x 1 x 1 box in the program's model frame (y up), with a red top and a glass pane that must not be drawn
BOX_OBJ = """mtllib box.mtl
v 0 0 0
v 1 0 0
v 1 0 1
v 0 0 1
v 0 1 0
v 1 1 0
v 1 1 1
v 0 1 1
v 0.5 2 0.5
usemtl wood
f 1 2 3
f 1 3 4
f 1 6 2
f 1 5 6
usemtl top
f 5 7 6
f 5 8 7
usemtl glass
f 5 6 9
"""
BOX_MTL = "newmtl wood\nKd 0.5 0.3 0.1\nnewmtl top\nKd 1 0 0\nnewmtl glass\nKd 0.9 0.9 0.9\nd 0.2\n"
T = 20.0  # wall thickness, cm


def home_xml(pieces: str = "", extra_walls: str = "") -> str:
    """A 400 x 300 cm room: four joined walls, a 100 cm wide door in the south wall, a floor and a ceiling."""
    corners = [(0, 0), (400, 0), (400, 300), (0, 300)]
    walls = []
    for i in range(4):
        (x0, y0), (x1, y1) = corners[i], corners[(i + 1) % 4]
        walls.append(
            f"<wall id='w{i}' wallAtStart='w{(i - 1) % 4}' wallAtEnd='w{(i + 1) % 4}' xStart='{x0}' yStart='{y0}' xEnd='{x1}' yEnd='{y1}' "
            f"height='250' thickness='{T}' leftSideColor='FF0000FF' rightSideColor='FF00FF00'/>"
        )
    points = "".join(f"<point x='{x}' y='{y}'/>" for x, y in corners)
    door = "<doorOrWindow name='Door' x='200' y='300' width='100' depth='20' height='200' model='door.obj'/>"
    return (
        f"<?xml version='1.0'?><home version='7000' wallHeight='250'>{''.join(walls)}{extra_walls}"
        f"<room floorColor='FF808080' ceilingColor='FFFFFFFF'>{points}</room>{door}{pieces}</home>"
    )


def write_home(path, xml: str) -> None:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("Home.xml", xml)
        for name in ("box.obj", "door.obj"):
            z.writestr(name, BOX_OBJ)
        z.writestr("box.mtl", BOX_MTL)


def hits(scene, origins, directions):
    rays = trimesh.ray.ray_triangle.RayMeshIntersector(scene.geometry)
    loc, idx, _ = rays.intersects_location(np.asarray(origins, float), np.asarray(directions, float), multiple_hits=False)
    out = np.full(len(origins), np.inf)
    out[idx] = np.linalg.norm(loc - np.asarray(origins)[idx], axis=1)
    return out


def test_walls_rooms_and_an_opening_where_the_program_puts_them(tmp_path, caplog):
    write_home(tmp_path / "h.sh3d", home_xml())
    scene = load_scene(tmp_path / "h.sh3d")
    FreeSpace(scene)
    assert "winding" not in caplog.text  # every wall side, reveal, floor and ceiling faces the room it is seen from
    lo, hi = scene.bounds
    # plan (x, y down) cm -> world (x, -y) m; mitred corners reach the walls' outer faces
    assert np.allclose(lo, [-0.1, -3.1, 0.0], atol=1e-4) and np.allclose(hi, [4.1, 0.1, 2.5], atol=1e-4)
    inside = [2.0, -1.5, 1.0]
    d = hits(scene, [inside] * 4, [[0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]])
    assert d[1] == pytest.approx(1.4, abs=1e-3)  # the north wall's inner face
    assert d[2] == pytest.approx(1.0, abs=1e-3) and d[3] == pytest.approx(1.5, abs=1e-3)  # floor and ceiling
    # the south wall has a hole where the door's box is (150..250 cm, up to 200 cm), and only there
    walls = SceneMesh([p for p in scene.parts if p.base_color in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0))])
    through, beside, above = hits(walls, [[2.0, -1.5, 1.0], [1.0, -1.5, 1.0], [2.0, -1.5, 2.3]], [[0, -1, 0]] * 3)
    assert through == np.inf and beside == pytest.approx(1.4, abs=1e-3) and above == pytest.approx(1.4, abs=1e-3)
    assert hits(scene, [[2.0, -1.5, 1.0]], [[0, -1, 0]])[0] == pytest.approx(1.4, abs=1e-3)  # the door's model fills it
    # side colours: the left of start -> end is the program's left (north wall runs east: its left faces north)
    colors = {p.base_color for p in scene.parts}
    assert (0.0, 0.0, 1.0) in colors and (0.0, 1.0, 0.0) in colors


def test_a_piece_is_fitted_turned_mirrored_and_its_glass_left_out(tmp_path):
    piece = (
        "<pieceOfFurniture name='Box' model='box.obj' x='100' y='100' elevation='30' angle='1.5707964' width='80' depth='40' height='50'"
        " modelMirrored='true'><material name='wood' color='FF0000FF'/></pieceOfFurniture>"
    )
    write_home(tmp_path / "h.sh3d", home_xml(piece))
    scene = sweethome.load_home(tmp_path / "h.sh3d", catalogs=[])
    box = [p for p in scene.parts if len(p.faces) <= 4 and p.vertices[:, 2].min() > 0.29 and abs(p.vertices[:, 0].mean() - 1) < 0.3]
    assert len(box) == 2, [p.base_color for p in box]  # wood and top; the glass pane is not drawn
    v = np.concatenate([p.vertices for p in box])
    # the model's box (glass included: 2 units tall) fitted to 80 x 50 x 40 cm, turned a quarter: 40 along x, 80 along y
    assert np.allclose(v.min(axis=0), [0.8, -1.4, 0.30], atol=1e-4) and np.allclose(v.max(axis=0), [1.2, -0.6, 0.55], atol=1e-4)
    colors = {p.base_color for p in box}
    assert (0.0, 0.0, 1.0) in colors and (1.0, 0.0, 0.0) in colors  # the home's override of "wood"; "top" as its MTL says
    # mirroring flips the model's x (its width) before the turn; a box cannot show it, the transform can
    el = sweethome.ET.fromstring("<p x='0' y='0' width='100' depth='100' height='100' modelMirrored='true'/>")
    M = sweethome.piece_transform(el, np.array([[0, 1.0], [0, 1.0], [0, 1.0]]), sweethome.Level())
    assert np.allclose(M @ [1, 0, 0, 1], [-0.5, 0.5, 0, 1]) and np.allclose(M @ [0, 0, 1, 1], [0.5, -0.5, 0, 1])


def test_an_arc_wall_bulges_to_its_left_for_a_positive_extent(tmp_path):
    arc = f"<wall id='a' xStart='1000' yStart='0' xEnd='1200' yEnd='0' height='250' thickness='{T}' arcExtent='1.5707964'/>"
    write_home(tmp_path / "h.sh3d", home_xml(extra_walls=arc))
    scene = sweethome.load_home(tmp_path / "h.sh3d", catalogs=[])
    v = np.concatenate([p.vertices for p in scene.parts])
    v = v[v[:, 0] > 9.5]
    r = 1.0 / np.sin(np.pi / 4)  # chord 2 m, a quarter circle
    centre = np.array([11.0, -1.0])  # on the chord's right (plan y +1 m is world y -1 m); walking east, left is north
    dist = np.linalg.norm(v[:, :2] - centre, axis=1)
    assert np.all((np.abs(dist - (r - 0.1)) < 1e-3) | (np.abs(dist - (r + 0.1)) < 1e-3))
    assert v[:, 1].max() == pytest.approx(r - 1.0 + 0.1, abs=1e-3)  # the bulge, north of the chord


def test_bad_homes_get_named_errors(tmp_path):
    (tmp_path / "a.sh3d").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a zip"):
        load_scene(tmp_path / "a.sh3d")
    with zipfile.ZipFile(tmp_path / "b.sh3d", "w") as z:
        z.writestr("Home", b"\xac\xed serialized java")
    with pytest.raises(InputError, match="older than 5.3"):
        load_scene(tmp_path / "b.sh3d")
    with zipfile.ZipFile(tmp_path / "c.sh3d", "w") as z:
        z.writestr("Home.xml", "<furnitureCatalog/>")
    with pytest.raises(InputError, match="not a Sweet Home 3D"):
        load_scene(tmp_path / "c.sh3d")
    write_home(tmp_path / "d.sh3d", home_xml())
    with pytest.raises(InputError, match="own up axis"):
        load_scene(tmp_path / "d.sh3d", up="y")
    for bad, shown in (("xStart='0'", "xStart='abc'"), ("xStart='0'", "xStart='NaN'"), ("leftSideColor='FF0000FF'", "leftSideColor='zz'")):
        write_home(tmp_path / "e.sh3d", home_xml().replace(bad, shown, 1))
        with pytest.raises(InputError, match="not a number") as e:
            load_scene(tmp_path / "e.sh3d")
        assert "e.sh3d" in str(e.value) and shown.split("=")[1].strip("'") in str(e.value)


def test_a_catalog_that_is_no_zip_is_named(tmp_path, monkeypatch):
    (tmp_path / "fake.jar").write_bytes(b"not a jar")
    monkeypatch.setenv(sweethome.CATALOG_ENV, str(tmp_path / "fake.jar"))
    with pytest.raises(InputError, match="fake.jar.*no Sweet Home 3D catalog.*ACTLOC_SWEETHOME3D"):
        sweethome.example_names()


def test_an_example_home_is_self_contained_and_the_reserved_ones_are_refused(tmp_path):
    assert sweethome.catalog_archives(), "make setup unpacks Sweet Home 3D's jar into the virtualenv"
    names = sweethome.example_names()
    assert "1BedroomApartmentWithRoundWall" in names and set(sweethome.RESERVED) <= set(names)
    for reserved in sweethome.RESERVED:
        assert_bad_input(["scene", "sweethome", "--name", reserved, "--out", str(tmp_path)], reserved)
    code, _, err = cli(["scene", "sweethome", "--name", "Nope", "--out", str(tmp_path)])
    assert code == 2 and "1BedroomApartmentWithRoundWall" in err and "make setup" not in err and sweethome.RESERVED[0] not in err
    code, out, err = cli(["scene", "sweethome", "--name", "1BedroomApartmentWithRoundWall", "--out", str(tmp_path)])
    assert code == 0, err
    home = tmp_path / "1BedroomApartmentWithRoundWall.sh3d"
    alone = sweethome.load_home(home, catalogs=[])  # every model and image is inside the file
    full = load_scene(home)  # with the jar: its built-in materials colour the catalog's OBJs
    assert alone.num_triangles == full.num_triangles > 50_000
    assert len({p.base_color for p in full.parts}) > len({p.base_color for p in alone.parts}) + 10
    lo, hi = full.bounds
    assert 2.4 < hi[2] - lo[2] < 2.6 and 5 < hi[0] - lo[0] < 8  # one storey of a small flat
    pts = FreeSpace(full).sample(30, seed=0)
    assert len(pts) == 30 and np.all((pts[:, 2] > lo[2] + 0.5) & (pts[:, 2] < hi[2] - 0.5))


def test_a_group_on_an_upper_level_puts_its_pieces_there_and_hidden_levels_are_left_out(tmp_path):
    piece = "<pieceOfFurniture name='Box' model='box.obj' x='100' y='100' width='50' depth='50' height='40'/>"
    levels = (
        "<level id='l0' elevation='0' height='250'/><level id='l1' elevation='262' height='250'/>"
        "<level id='roof' elevation='524' height='100' visible='false'/>"
    )
    group = f"<furnitureGroup name='g' level='l1' x='100' y='100' width='50' depth='50' height='40'>{piece}</furnitureGroup>"
    hidden = "<pieceOfFurniture name='Hat' level='roof' model='box.obj' x='300' y='200' width='50' depth='50' height='40'/>"
    xml = home_xml(pieces=group + hidden).replace("<home version='7000' wallHeight='250'>", f"<home version='7000' wallHeight='250'>{levels}")
    write_home(tmp_path / "h.sh3d", xml)
    scene = sweethome.load_home(tmp_path / "h.sh3d", catalogs=[])
    boxes = [p for p in scene.parts if len(p.faces) <= 4 and abs(p.vertices[:, 0].mean() - 1.0) < 0.3]
    assert boxes and abs(min(p.vertices[:, 2].min() for p in boxes) - 2.62) < 1e-4  # on level l1, not the ground
    assert scene.bounds[1][2] < 5.24  # nothing of the hidden roof level


def test_a_tilted_piece_spans_its_height_in_plan_from_its_elevation():
    """The program's own figures for a ramp of the example homes: 557 cm deep, 0.1 cm thick, pitched 2.869 rad, lists
    depthInPlan 536.5 and heightInPlan 149.9 cm."""
    el = sweethome.ET.fromstring("<p x='0' y='0' elevation='30' angle='0' pitch='2.869321' width='267' depth='557' height='0.1'/>")
    M = sweethome.piece_transform(el, np.array([[0, 1.0], [0, 1.0], [0, 1.0]]), sweethome.Level(elevation=12.0))
    corners = np.array(np.meshgrid([0, 1.0], [0, 1.0], [0, 1.0])).reshape(3, -1).T
    w = (np.c_[corners, np.ones(8)] @ M.T)[:, :3]
    ext = np.ptp(w, axis=0) * 100
    assert ext[0] == pytest.approx(267, abs=1e-3) and ext[1] == pytest.approx(536.5084, abs=1e-2) and ext[2] == pytest.approx(149.88475, abs=1e-2)
    assert w[:, 2].min() == pytest.approx(0.42, abs=1e-6)  # its lowest point on its elevation, above its level's


def test_a_home_is_lit_by_lights_fixed_to_it_as_the_program_draws_it(tmp_path):
    from pipeline.geometry import Intrinsics
    from pipeline.rendering.render import Renderer

    write_home(tmp_path / "h.sh3d", home_xml())
    scene = load_scene(tmp_path / "h.sh3d")

    def centre(position, yaw, pitch):
        rgb, _ = r.render_view(np.asarray(position, float), yaw, pitch)
        return rgb[rgb.shape[0] // 2 - 2 : rgb.shape[0] // 2 + 2, rgb.shape[1] // 2 - 2 : rgb.shape[1] // 2 + 2].reshape(-1, 3).mean(axis=0)

    with Renderer(scene, Intrinsics.from_fov(64, 64, 60.0)) as r:
        floor, ceiling = centre([2.0, -1.5, 1.2], 90, -89), centre([2.0, -1.5, 1.2], 90, 89)
        east, north = centre([2.0, -1.5, 1.2], 0, 0), centre([2.0, -1.5, 1.2], 90, 0)
        east_near = centre([3.5, -1.0, 1.0], 0, 0)
    # the grey floor (128) takes the three lights from above, the white ceiling (255) only the grey one from below
    assert 180 < floor[0] < 255 and np.ptp(floor) < 2
    assert 200 < ceiling[0] < 250 and ceiling[0] > floor[0]
    # walls of one colour (green) facing east and north are shaded apart; a wall looks the same from anywhere
    assert east[1] < north[1] - 5 and np.allclose(east, east_near, atol=2)
