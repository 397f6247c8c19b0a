"""Free-space sampling: clearance, height bands, inside the building, not inside furniture; also on open meshes."""

import numpy as np
import pytest
import trimesh

from pipeline.freespace import MAPPING, WAYPOINTS, FreeSpace, FreeSpaceConfig
from pipeline.meshes import load_scene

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
