import numpy as np
import pytest

from pipeline.contract import threshold_key
from pipeline.geometry import (
    Grid,
    Intrinsics,
    camera_center,
    pose_from_view,
    quat_from_rotation,
    rotation_error_deg,
    rotation_from_quat,
    up_axis_to_z,
    world_from_cam_rotation,
)


def test_yaw_zero_looks_along_x_opencv_axes():
    R = world_from_cam_rotation(0, 0)
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)  # forward
    np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)  # right
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # down
    assert np.isclose(np.linalg.det(R), 1)


@pytest.mark.parametrize(
    "yaw,pitch,forward", [(90, 0, (0, 1, 0)), (-90, 0, (0, -1, 0)), (180, 0, (-1, 0, 0)), (0, 90, (0, 0, 1)), (0, -30, (np.cos(np.pi / 6), 0, -0.5))]
)
def test_yaw_counter_clockwise_pitch_up(yaw, pitch, forward):
    np.testing.assert_allclose(world_from_cam_rotation(yaw, pitch)[:, 2], forward, atol=1e-12)


def test_roll_turns_about_the_optical_axis():
    R0, R90 = world_from_cam_rotation(30, 10), world_from_cam_rotation(30, 10, 90)
    np.testing.assert_allclose(R0[:, 2], R90[:, 2], atol=1e-12)
    assert rotation_error_deg(R0.T, R90.T) == pytest.approx(90)


def test_cam_from_world_and_centre():
    C = np.array([1.0, -2.0, 1.5])
    R, t = pose_from_view(C, 40, -10)
    np.testing.assert_allclose(camera_center(R, t), C, atol=1e-12)
    p = C + 2.0 * world_from_cam_rotation(40, -10)[:, 2]  # two metres ahead
    np.testing.assert_allclose(R @ p + t, [0, 0, 2], atol=1e-12)


def test_quaternion_wxyz_roundtrip():
    R, _ = pose_from_view([0, 0, 0], 123, 17, 5)
    q = quat_from_rotation(R)
    assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1)
    np.testing.assert_allclose(rotation_from_quat(q), R, atol=1e-12)
    np.testing.assert_allclose(quat_from_rotation(np.eye(3)), [1, 0, 0, 0])


def test_locmap_grid_convention():
    g = Grid()
    np.testing.assert_allclose(g.pitches(), [60, 40, 20, 0, -20, -40])
    assert g.yaws()[0] == -180 and g.yaws()[9] == 0 and len(g.yaws()) == 18
    fine = Grid(24, 72)
    assert fine.pitches()[0] == 60 and fine.pitch_step_deg == 5 and fine.yaw_step_deg == 5
    assert len(g.cells()) == 108 and g.cells()[9] == (0, 9, 0.0, 60.0)


def test_default_intrinsics_are_the_benchmark_camera():
    K = Intrinsics()
    assert (K.width, K.height, K.fx, K.cx) == (320, 320, 277.13, 159.5)
    assert Intrinsics.from_fov(320, 320, 60).fx == pytest.approx(277.13, abs=0.01)
    assert K.colmap_params()[2] == 160.0  # COLMAP puts pixel centres at +0.5


def test_up_axis_conversion():
    np.testing.assert_allclose(up_axis_to_z("y")[:3, :3] @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_allclose(up_axis_to_z("-y")[:3, :3] @ [0, -1, 0], [0, 0, 1])
    for up in ("x", "y", "z", "-x", "-y", "-z"):
        assert np.isclose(np.linalg.det(up_axis_to_z(up)[:3, :3]), 1)
    with pytest.raises(ValueError):
        up_axis_to_z("w")


def test_threshold_keys():
    assert threshold_key(0.25, 2) == "0.25m/2deg" and threshold_key(5, 10) == "5m/10deg"


def _one_projection_per_cell(xyz, x, g, K):
    from pipeline.geometry import in_view, pose_from_view

    return np.array([in_view((xyz - x) @ pose_from_view(x, yaw, pitch)[0].T, K).sum() for _, _, yaw, pitch in g.cells()]).reshape(g.rows, g.cols)


def test_frustum_counts_equal_one_projection_per_cell_near_the_poles_and_off_centre():
    """The closed form is exact, never a guess: steep pitches (over a pole), an off-centre and a wide camera, a view
    straight up, and points on every side."""
    from pipeline.frustum import frustum_counts
    from pipeline.geometry import Grid, Intrinsics

    rng = np.random.default_rng(11)
    xyz = rng.normal(0, 3, (6000, 3))
    x = np.array([0.2, -0.1, 0.3])
    off = Intrinsics(400, 240, 210.0, 210.0, 120.0, 60.0)  # principal point far from the centre, 87 deg wide
    wide = Intrinsics.from_fov(320, 240, 110.0)
    cases = ((Grid(9, 12, pitch_top_deg=85.0), Intrinsics()), (Grid(5, 7, pitch_top_deg=30.0, yaw_start_deg=-170.0), off), (Grid(24, 72), off),
             (Grid(12, 36), Intrinsics()), (Grid(7, 13, pitch_top_deg=90.0), wide))  # fmt: skip
    for g, K in cases:
        np.testing.assert_array_equal(frustum_counts(xyz, x, g, K), _one_projection_per_cell(xyz, x, g, K))


def test_the_closed_forms_angles_are_within_their_stated_error():
    """The counts' margins carry APPROX_RAD for each approximate arccos and arctan: checked on a dense grid over their
    whole domain (both are smooth there, so the grid's spacing bounds what it misses), every octant of atan2 too."""
    from pipeline.frustum import APPROX_RAD, acos_approx, atan2_approx

    x = np.linspace(-1.0, 1.0, 400_001)
    assert max(abs(acos_approx(v) - np.arccos(v)) for v in x[::7]) < APPROX_RAD
    assert abs(acos_approx(1.0)) < APPROX_RAD and abs(acos_approx(-1.0) - np.pi) < APPROX_RAD
    u = np.linspace(-np.pi, np.pi, 200_001)
    for r in (1e-3, 1.0, 7.5):
        got = np.array([atan2_approx(r * np.sin(a), r * np.cos(a)) for a in u[1:-1]])
        assert np.abs(got - np.arctan2(r * np.sin(u[1:-1]), r * np.cos(u[1:-1]))).max() < APPROX_RAD


def test_frustum_counts_with_a_mask_count_only_the_kept_points_in_either_precision_on_any_threads():
    from pipeline.frustum import frustum_counts
    from pipeline.geometry import Grid, Intrinsics

    rng = np.random.default_rng(5)
    xyz, x = rng.normal(0, 3, (4000, 3)).astype(np.float32), np.array([0.1, 0.2, 0.3])
    keep = rng.uniform(size=len(xyz)) < 0.6
    np.testing.assert_array_equal(frustum_counts(xyz, x, Grid(), Intrinsics(), keep=keep), frustum_counts(xyz[keep], x, Grid(), Intrinsics()))
    np.testing.assert_array_equal(frustum_counts(xyz, x, Grid(), Intrinsics()), frustum_counts(xyz.astype(np.float64), x, Grid(), Intrinsics()))
    many = rng.normal(0, 3, (60_000, 3))  # enough points for three threads, each every third point
    np.testing.assert_array_equal(frustum_counts(many, x, Grid(12, 36), Intrinsics(), threads=3), frustum_counts(many, x, Grid(12, 36), Intrinsics()))
    with pytest.raises(ValueError, match="keep"):
        frustum_counts(xyz, x, Grid(), Intrinsics(), keep=keep[:10])


def test_frustum_counts_decide_points_on_an_image_edge_as_the_rule_does():
    """Points made on a cell's image border or corner, at the minimum depth, on the horizon (the -30 deg row's top
    edge is level) and straight up or down: where the closed form's rounding could tip a point, the rule decides."""
    from pipeline.frustum import frustum_counts
    from pipeline.geometry import Grid, Intrinsics, world_from_cam_rotation

    rng = np.random.default_rng(3)
    x = np.array([0.2, -0.1, 1.3])
    for g, K in ((Grid(6, 18), Intrinsics()), (Grid(24, 72), Intrinsics()), (Grid(24, 72), Intrinsics(400, 240, 210.0, 210.0, 120.0, 60.0)),
                 (Grid(9, 12, pitch_top_deg=85.0), Intrinsics.from_fov(320, 240, 110.0))):  # fmt: skip
        cells, pts = g.cells(), []
        for _ in range(1500):
            _, _, yaw, pitch = cells[rng.integers(len(cells))]
            u, v = rng.uniform(-0.5, K.width - 0.5), rng.uniform(-0.5, K.height - 0.5)
            edge = rng.integers(5)
            u = {0: -0.5, 1: K.width - 0.5}.get(edge, u)
            v = {2: -0.5, 3: K.height - 0.5}.get(edge, v)
            if edge == 4:  # a corner
                u, v = rng.choice([-0.5, K.width - 0.5]), rng.choice([-0.5, K.height - 0.5])
            depth = rng.choice([rng.uniform(0.11, 5.0), 0.1, 0.1 + 1e-9])
            pts.append(x + world_from_cam_rotation(yaw, pitch) @ (np.array([(u - K.cx) / K.fx, (v - K.cy) / K.fy, 1.0]) * depth))
        ring = x + 3 * np.c_[np.cos(np.linspace(0, 2 * np.pi, 300)), np.sin(np.linspace(0, 2 * np.pi, 300)), np.zeros(300)]
        poles = x + np.array([[0, 0, 2.0], [0, 0, -1.0], [1e-12, 0, 2.0], [0, 1e-9, -1.0]])
        xyz = np.vstack([pts, ring, poles])
        counts = frustum_counts(xyz, x, g, K)
        np.testing.assert_array_equal(counts, _one_projection_per_cell(xyz, x, g, K))
        assert counts.sum() > len(pts)  # the edge points are seen (by their own cell at least, when not on an open edge)
