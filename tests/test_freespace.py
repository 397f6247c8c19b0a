"""Free-space sampling: clearance, height bands, inside the building, not inside furniture; also on open meshes."""

import numpy as np
import pytest
import trimesh

from pipeline.scenes.freespace import MAPPING, WAYPOINTS, FreeSpace, FreeSpaceConfig
from pipeline.scenes.meshes import load_scene

from .conftest import box_room, export_z_up


def _check(scene_mesh, pts, cfg):
    # clearance by an independent query (signed distance), height by an independent ray cast
    d = np.abs(trimesh.proximity.ProximityQuery(scene_mesh).signed_distance(pts))
    assert d.min() >= cfg.clearance - 1e-6
    loc, idx, _ = scene_mesh.ray.intersects_location(pts, np.tile([0, 0, -1.0], (len(pts), 1)), multiple_hits=False)
    h = np.full(len(pts), np.nan)
    h[idx] = pts[idx, 2] - loc[:, 2]
    assert np.all((h >= cfg.height[0] - 1e-6) & (h <= cfg.height[1] + 1e-6))


@pytest.mark.parametrize("cfg", [MAPPING, WAYPOINTS, FreeSpaceConfig(clearance=0.3, height=(0.4, 2.0), min_spacing=0.5)])
def test_procedural_scene(procedural_scene, cfg):
    scene = load_scene(procedural_scene)
    pts = FreeSpace(scene).sample(150, cfg, seed=3)
    assert len(pts) == 150
    _check(scene.geometry, pts, cfg)
    if cfg.min_spacing:
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 9
        assert d.min() >= cfg.min_spacing
    lo, hi = scene.bounds
    assert np.all((pts[:, :2] > lo[:2]) & (pts[:, :2] < hi[:2]))


def test_never_inside_furniture(tmp_path):
    room = box_room(size=(6, 6, 3))
    block = trimesh.creation.box(extents=(2.5, 2.5, 2.5), transform=trimesh.transformations.translation_matrix((0, 0, 1.25)))
    p = export_z_up(trimesh.util.concatenate([room, block]), tmp_path / "room_block.ply")
    pts = FreeSpace(load_scene(p)).sample(300, FreeSpaceConfig(clearance=0.2, height=(0.4, 2.0)), seed=0)
    inside_block = np.all(np.abs(pts[:, :2]) < 1.25, axis=1) & (pts[:, 2] < 2.5)
    assert not inside_block.any()
    assert len(pts) == 300


def test_open_imperfect_mesh(procedural_scene, tmp_path):
    """A scan-like mesh: holes, missing faces, flipped triangles, no ceiling over part of it; still sampled sanely."""
    scene = load_scene(procedural_scene)
    m = scene.geometry.copy()
    rng = np.random.default_rng(0)
    keep = rng.random(len(m.faces)) > 0.03  # 3 % of triangles missing
    faces = m.faces[keep].copy()
    flip = rng.random(len(faces)) < 0.03  # 3 % with wrong winding
    faces[flip] = faces[flip][:, ::-1]
    open_mesh = trimesh.Trimesh(m.vertices, faces, process=False)
    p = export_z_up(open_mesh, tmp_path / "scan.ply")
    loaded = load_scene(p)
    cfg = WAYPOINTS
    pts = FreeSpace(loaded).sample(100, cfg, seed=1)
    assert len(pts) >= 50
    _check(loaded.geometry, pts, cfg)
    lo, hi = scene.bounds
    assert np.all((pts[:, :2] > lo[:2]) & (pts[:, :2] < hi[:2]))  # never outside the building


def test_outside_the_building_is_not_free_space(tmp_path):
    # a room in a large open ground plane: the space outside the room has a floor but no ceiling
    room = box_room(size=(4, 4, 3))
    ground = trimesh.creation.box(extents=(30, 30, 0.1), transform=trimesh.transformations.translation_matrix((0, 0, -0.2)))
    p = export_z_up(trimesh.util.concatenate([room, ground]), tmp_path / "yard.ply")
    pts = FreeSpace(load_scene(p)).sample(100, WAYPOINTS, seed=0)
    assert np.all(np.abs(pts[:, :2]) < 2.0)


def _quad_room(size=(5.0, 4.0, 2.8), flip=(), ceiling=True) -> trimesh.Trimesh:
    """A room of single-sided quads facing in (as a careless exporter writes walls drawn double-sided); the
    surfaces named in ``flip`` face out."""
    sx, sy, sz = size[0] / 2, size[1] / 2, size[2]
    quads = {  # corners counter-clockwise as seen from inside the room
        "floor": [(-sx, -sy, 0), (sx, -sy, 0), (sx, sy, 0), (-sx, sy, 0)],
        "ceiling": [(-sx, -sy, sz), (-sx, sy, sz), (sx, sy, sz), (sx, -sy, sz)],
        "east": [(sx, -sy, 0), (sx, -sy, sz), (sx, sy, sz), (sx, sy, 0)],
        "west": [(-sx, -sy, 0), (-sx, sy, 0), (-sx, sy, sz), (-sx, -sy, sz)],
        "north": [(-sx, sy, 0), (sx, sy, 0), (sx, sy, sz), (-sx, sy, sz)],
        "south": [(-sx, -sy, 0), (-sx, -sy, sz), (sx, -sy, sz), (sx, -sy, 0)],
    }
    parts = []
    for name, q in quads.items():
        if name == "ceiling" and not ceiling:
            continue
        faces = np.array([[0, 1, 2], [0, 2, 3]])
        parts.append(trimesh.Trimesh(np.array(q, float), faces[:, ::-1] if name in flip else faces, process=False))
    return trimesh.util.concatenate(parts)


def test_walls_wound_away_from_the_room_are_turned(tmp_path):
    good = FreeSpace(load_scene(export_z_up(_quad_room(), tmp_path / "good.ply")))
    assert good.flipped_fraction == 0 and not good.open_top
    assert (good.normals[:, 2][np.abs(good.normals[:, 2]) > 0.9] > 0).sum() == 2  # the floor faces up, the ceiling down
    careless = FreeSpace(load_scene(export_z_up(_quad_room(flip=("east", "north", "ceiling")), tmp_path / "careless.ply")))
    assert careless.flipped_fraction > 0.3
    np.testing.assert_allclose(careless.normals, good.normals, atol=1e-9)
    pts = careless.sample(60, WAYPOINTS, seed=0)
    assert len(pts) == 60 and np.all(np.abs(pts[:, 0]) < 2.5 - 0.3) and np.all(np.abs(pts[:, 1]) < 2.0 - 0.3)


def test_a_home_without_ceilings_is_sampled_inside_its_walls_not_in_the_yard(tmp_path):
    ground = trimesh.creation.box(extents=(30, 30, 0.1), transform=trimesh.transformations.translation_matrix((0, 0, -0.06)))
    p = export_z_up(trimesh.util.concatenate([_quad_room(ceiling=False), ground]), tmp_path / "roofless.ply")
    space = FreeSpace(load_scene(p))
    assert space.open_top
    pts = space.sample(100, WAYPOINTS, seed=0)
    assert len(pts) == 100 and np.all(np.abs(pts[:, 0]) < 2.5) and np.all(np.abs(pts[:, 1]) < 2.0)
    covered = FreeSpace(load_scene(export_z_up(trimesh.util.concatenate([_quad_room(), ground]), tmp_path / "roofed.ply")))
    assert not covered.open_top


def test_every_storey_is_sampled(tmp_path):
    lower = box_room(size=(6, 6, 3))
    upper = box_room(size=(4, 5, 2.6))
    upper.apply_translation((0.5, 0, 3.2))  # its floor top at 3.2 m, on the lower room's ceiling slab
    p = export_z_up(trimesh.util.concatenate([lower, upper]), tmp_path / "two_storeys.ply")
    space = FreeSpace(load_scene(p))
    floors = sorted(h for h, _ in space.storeys())
    np.testing.assert_allclose(floors, [0.0, 3.2], atol=0.05)
    pts = space.sample(200, WAYPOINTS, seed=0)
    _check(space.mesh, pts, WAYPOINTS)
    upstairs = pts[:, 2] > 3.2
    assert 0.2 < upstairs.mean() < 0.6  # by floor area: 20 of 56 m2


def test_is_clear_agrees_with_the_exact_distance(procedural_scene):
    # large walls and small furniture triangles alike; points near and far from surfaces
    space = FreeSpace(load_scene(procedural_scene))
    lo, hi = space.mesh.bounds
    pts = np.random.default_rng(0).uniform(lo, hi, (3000, 3))
    d = space.clearance(pts)
    for r in (0.05, 0.3, 0.5):
        decided = np.abs(d - r) > 1e-9
        np.testing.assert_array_equal(space.is_clear(pts, r)[decided], (d >= r)[decided])
    assert 0.2 < (d >= 0.3).mean() < 0.9  # both answers occur


def _room_with_scanned_floor(size, uneven_m: float) -> trimesh.Trimesh:
    """A quad room with a table, whose floor is a grid that rises and falls gently by up to ``uneven_m`` (a scanned
    floor is flat to centimetres)."""
    sx, sy = size[0] / 2, size[1] / 2
    nx, ny = int(size[0] * 5), int(size[1] * 5)
    x, y = np.meshgrid(np.linspace(-sx, sx, nx + 1), np.linspace(-sy, sy, ny + 1), indexing="ij")
    z = uneven_m * np.sin(x / 1.5) * np.cos(y / 1.3)
    v = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    k = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)[:-1, :-1].ravel()
    faces = np.vstack([np.column_stack([k, k + ny + 1, k + ny + 2]), np.column_stack([k, k + ny + 2, k + 1])])  # up
    walls = _quad_room(size)
    walls.update_faces(np.arange(2, len(walls.faces)))  # the quad floor gives way to the scanned one
    table = trimesh.creation.box(extents=(2, 1, 0.05), transform=trimesh.transformations.translation_matrix((1, 1, 0.75)))
    return trimesh.util.concatenate([trimesh.Trimesh(v, faces, process=False), walls, table])


def test_floor_area_counts_every_storey_and_a_floor_flat_only_to_centimetres(tmp_path):
    from pipeline.maps.capture import CaptureConfig, mapping_points

    lower, upper = box_room(size=(6, 6, 3)), box_room(size=(4, 5, 2.6))
    upper.apply_translation((0.5, 0, 3.2))
    two = FreeSpace(load_scene(export_z_up(trimesh.util.concatenate([lower, upper]), tmp_path / "two.ply")))
    assert two.floor_area() == pytest.approx(6.2 * 6.2 + 4.2 * 5.2, rel=0.01)  # the slabs' tops
    scanned = FreeSpace(load_scene(export_z_up(_room_with_scanned_floor((10, 8, 2.8), 0.05), tmp_path / "scan.ply")))
    assert scanned.floor_area() == pytest.approx(80 - 2, rel=0.02)  # not the table top, nor the floor under it
    assert sum(a for _, a in scanned.storeys()) < 0.85 * scanned.floor_area()  # a 5 cm histogram bin holds only part of it
    # no ceiling, and the floor slab's underside 5 cm below wound upward like the floor: it is no second floor
    roofless = _quad_room(ceiling=False)
    under = trimesh.Trimesh(np.array([(-2.5, -2, -0.05), (2.5, -2, -0.05), (2.5, 2, -0.05), (-2.5, 2, -0.05)]), [[0, 1, 2], [0, 2, 3]], process=False)
    open_top = FreeSpace(load_scene(export_z_up(trimesh.util.concatenate([roofless, under]), tmp_path / "roofless.ply")))
    assert open_top.open_top and open_top.floor_area() == pytest.approx(20, rel=0.01)
    assert abs(open_top.floor_level()) < 0.03
    big = FreeSpace(load_scene(export_z_up(_room_with_scanned_floor((20, 12, 2.8), 0.01), tmp_path / "big.ply")))
    assert mapping_points(scanned.floor_area(), CaptureConfig()) == 24  # 80 m2 / 5 = 16: the minimum holds
    assert mapping_points(big.floor_area(), CaptureConfig()) == 48  # 240 m2: one point per 5 m2
    assert mapping_points(big.floor_area(), CaptureConfig(points=10, area_per_point_m2=0)) == 10


@pytest.mark.slow
def test_map_build_takes_one_mapping_point_per_area_or_exactly_the_points_asked(tmp_path):
    import json

    from .conftest import actloc

    scene = export_z_up(_room_with_scanned_floor((20, 12, 2.8), 0.01), tmp_path / "hall.ply")  # 238 m2 of floor
    counts = {}
    for area in ("0", "40"):
        out = tmp_path / f"map-{area}"
        actloc("map", "build", "--scene", scene, "--out", out, "--points", "2", "--area-per-point", area, "--json")  # a plain hall: the gate may fail
        meta = json.loads((out / "capture" / "capture.json").read_text())
        counts[area] = len(meta["points"])
        assert meta["floor_area_m2"] == pytest.approx(238, rel=0.02)
    assert counts == {"0": 2, "40": 6}
