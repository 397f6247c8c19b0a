import numpy as np
import pytest

from pipeline.labelling import trajectories
from pipeline.scenes.freespace import FreeSpace
from pipeline.scenes.meshes import load_scene


@pytest.fixture(scope="module")
def planned(procedural_scene):
    scene = load_scene(procedural_scene)
    cfg = trajectories.PathConfig(paths=2, seed=3)
    table, report = trajectories.plan_trajectories(scene, cfg)
    return scene, cfg, table, report


def _crossings(mesh, a: np.ndarray, b: np.ndarray) -> int:
    """Segments a[i] -> b[i] that hit a surface before their end."""
    d = b - a
    length = np.linalg.norm(d, axis=1)
    loc, idx, _ = mesh.ray.intersects_location(a, d / length[:, None], multiple_hits=False)
    if len(idx) == 0:
        return 0
    return int(np.sum(np.linalg.norm(loc - a[idx], axis=1) < length[idx]))


def test_paths_cross_the_home_at_20_cm_and_never_through_a_wall(planned):
    scene, cfg, table, report = planned
    assert [p.get("failed") for p in report["paths"]] == [None, None], report
    pid, xyz = table.column("path").to_numpy(), np.column_stack([table.column(c).to_numpy() for c in "xyz"]).astype(np.float64)
    for i in (0, 1):
        p = xyz[pid == i]
        assert len(p) >= 15  # key locations by farthest-point sampling: metres apart
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        np.testing.assert_allclose(step[:-1], cfg.spacing_m, atol=0.02)  # arc length 0.2 m; a chord is at most that
        assert 0 < step[-1] <= cfg.spacing_m + 1e-6
        assert _crossings(scene.geometry, p[:-1], p[1:]) == 0
    clear = FreeSpace(scene).clearance(xyz)
    assert clear.min() >= cfg.clearance_m - cfg.cell_m, clear.min()  # the checker's grid is 5 cm
    t = np.column_stack([table.column(c).to_numpy() for c in ("tx", "ty", "tz")])
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-5)


def test_paths_are_seeded(planned, procedural_scene):
    scene, cfg, table, _ = planned
    again, _ = trajectories.plan_trajectories(scene, cfg)
    assert again.equals(table)


def test_a_blocked_goal_has_no_path():
    grid = trajectories.FreeGrid(np.zeros(2), 0.1, 1.0, np.ones((40, 40), bool))
    grid.mask[:, 20] = False  # a wall across the whole room at y = 2 m
    cfg = trajectories.PathConfig(time_s=0.3)
    a, b = np.array([1.0, 0.5]), np.array([1.0, 3.5])
    assert trajectories.plan_lines(grid, [(a, b), (a, np.array([3.0, 1.0]))], cfg)[0] is None
    line = trajectories.plan_lines(grid, [(a, np.array([3.0, 1.0]))], cfg)[0]
    assert line is not None and np.allclose(line[0], a) and np.allclose(line[-1], [3.0, 1.0])


def test_resample_by_arc_length_keeps_the_corner():
    pts, tan = trajectories.resample(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.5]]), 0.2)
    assert len(pts) == 9  # 0, 0.2, ..., 1.4 and the end at 1.5
    np.testing.assert_allclose(pts[5], [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(pts[-1], [1.0, 0.5])
    np.testing.assert_allclose(tan[0], [1.0, 0.0])
    np.testing.assert_allclose(tan[-1], [0.0, 1.0])


def test_the_free_slice_of_an_upper_storey(tmp_path):
    import trimesh

    from .conftest import box_room, export_z_up

    lower = box_room(size=(6, 6, 3))
    upper = box_room(size=(4, 5, 2.6))
    upper.apply_translation((0.5, 0, 3.2))
    space = FreeSpace(load_scene(export_z_up(trimesh.util.concatenate([lower, upper]), tmp_path / "two_storeys.ply")))
    cfg = trajectories.PathConfig()
    down, up = trajectories.free_grid(space, cfg, z=1.0), trajectories.free_grid(space, cfg, z=4.2)
    xy = up.centres()
    assert down.mask.sum() > up.mask.sum() > 0
    assert np.all(np.abs(xy[:, 0] - 0.5) < 2.0) and np.all(np.abs(xy[:, 1]) < 2.5)  # inside the upper room
