"""Rendering conventions pinned by real renders on EGL."""

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.geometry import Intrinsics, pose_from_view
from pipeline.rendering.render import EGL_APT_PACKAGES, EGLUnavailable, Renderer
from pipeline.scenes.meshes import load_scene

from .conftest import export_z_up


def _centroid(mask):
    v, u = np.nonzero(mask)
    return u.mean(), v.mean(), mask.sum()


def _is(rgb, color):
    return np.all(np.abs(rgb.astype(int) - color) < 40, axis=-1)


@pytest.fixture(scope="module")
def renderer(marker_room):
    with Renderer(load_scene(marker_room)) as r:
        yield r


def test_marker_on_plus_x_is_centred_at_yaw0_pitch0(renderer):
    rgb, _ = renderer.render_view([0, 0, 1.5], 0, 0)
    u, v, n = _centroid(_is(rgb, (255, 0, 0)))
    assert n > 100
    assert abs(u - 159.5) < 0.6 and abs(v - 159.5) < 0.6


def test_yaw_is_counter_clockwise(renderer):
    rgb, _ = renderer.render_view([0, 0, 1.5], 90, 0)
    u, v, n = _centroid(_is(rgb, (0, 255, 0)))
    assert n > 100 and abs(u - 159.5) < 0.6
    assert _is(rgb, (255, 0, 0)).sum() == 0
    # turning left (positive yaw) a little moves the +x marker to the right of the image
    rgb, _ = renderer.render_view([0, 0, 1.5], 10, 0)
    assert _centroid(_is(rgb, (255, 0, 0)))[0] > 159.5 + 30


def test_up_is_up(renderer):
    rgb, _ = renderer.render_view([0, 0, 1.5], 0, 0)
    _, v_blue, n = _centroid(_is(rgb, (0, 0, 255)))
    assert n > 50 and v_blue < 159.5 - 50  # the cube 1 m above the red one is in the upper half
    rgb, _ = renderer.render_view([0, 0, 1.5], 0, 10)  # looking up moves the scene down in the image
    assert _centroid(_is(rgb, (255, 0, 0)))[1] > 159.5 + 30


def test_marker_projects_where_the_intrinsics_say(renderer):
    # the red cube's centre, seen from an off-axis pose, lands at K [R|t] X
    C, yaw, pitch = np.array([-1.0, 1.0, 1.2]), -20.0, 5.0
    R, t = pose_from_view(C, yaw, pitch)
    x = Intrinsics().K @ (R @ np.array([2.5, 0, 1.5]) + t)
    rgb, _ = renderer.render(R, t)
    u, v, n = _centroid(_is(rgb, (255, 0, 0)))
    assert n > 50 and abs(u - x[0] / x[2]) < 1.0 and abs(v - x[1] / x[2]) < 1.0


def test_depth_agrees_with_ray_cast(procedural_scene):
    scene = load_scene(procedural_scene)
    K = Intrinsics()
    C, yaw, pitch = np.array([2.0, 1.8, 1.6]), 30.0, -20.0
    R, t = pose_from_view(C, yaw, pitch)
    with Renderer(scene, K) as r:
        _, depth = r.render(R, t, depth=True)
    rng = np.random.default_rng(0)
    uv = rng.integers(5, 315, (200, 2))
    rays_cam = np.column_stack([(uv[:, 0] - K.cx) / K.fx, (uv[:, 1] - K.cy) / K.fy, np.ones(len(uv))])
    dirs = rays_cam @ R  # R^T applied to each row
    norm = np.linalg.norm(dirs, axis=1)
    loc, idx, _ = scene.geometry.ray.intersects_location(np.tile(C, (len(uv), 1)), dirs / norm[:, None], multiple_hits=False)
    z_ray = np.full(len(uv), np.inf)
    z_ray[idx] = np.linalg.norm(loc - C, axis=1) / norm[idx]  # distance along the ray -> depth along the axis
    z_img = depth[uv[:, 1], uv[:, 0]]
    # ignore pixels on depth edges, where a sub-pixel shift changes the surface hit
    pad = np.pad(depth, 1, mode="edge")
    local = np.stack([pad[uv[:, 1] + 1 + dy, uv[:, 0] + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    smooth = (local.max(0) - local.min(0)) < 0.05 * z_img
    assert smooth.sum() > 150
    np.testing.assert_allclose(z_img[smooth], z_ray[smooth], rtol=2e-3, atol=5e-3)


def test_textures_are_not_mirrored(tmp_path):
    # a quad 2 m ahead (+x) with a texture whose top-left quadrant is red, written as y-up GLB
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:] = (0, 0, 255)
    tex[:32, :32] = (255, 0, 0)
    v = np.array([[2, 0.5, 1.0], [2, -0.5, 1.0], [2, -0.5, 2.0], [2, 0.5, 2.0]])  # bottom-left, bottom-right, top-right, top-left as seen
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    mesh = trimesh.Trimesh(
        v,
        [[0, 1, 2], [0, 2, 3]],
        visual=trimesh.visual.TextureVisuals(
            uv=uv, material=trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(tex), baseColorFactor=[255, 255, 255, 255])
        ),
        process=False,
    )
    path = export_z_up(trimesh.Scene(mesh), tmp_path / "quad.glb")
    with Renderer(load_scene(path)) as r:
        rgb, _ = r.render_view([0, 0, 1.5], 0, 0)
    red = _is(rgb, (255, 0, 0))
    u, v_, n = _centroid(red)
    assert n > 100 and u < 159.5 and v_ < 159.5  # top-left as seen by the camera
    assert _is(rgb, (0, 0, 255)).sum() > 2 * n


def test_vertex_colours_and_image_size(tmp_path, marker_room):
    K = Intrinsics.from_fov(640, 480, 70)
    with Renderer(load_scene(marker_room), K) as r:
        rgb, depth = r.render_view([0, 0, 1.5], 0, 0, depth=True)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8 and depth.shape == (480, 640)
    assert _is(rgb[235:245, 315:325], (255, 0, 0)).all()
    assert depth[240, 320] == pytest.approx(2.5 - 0.15, abs=0.01)  # front face of the red cube


def test_missing_egl_names_the_apt_packages(monkeypatch, marker_room):
    import moderngl

    def no_egl(*a, **k):
        raise RuntimeError("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    with pytest.raises(EGLUnavailable) as e:
        Renderer(load_scene(marker_room))
    assert EGL_APT_PACKAGES in str(e.value)


def test_culled_pieces_render_the_same_image(procedural_scene):
    # split into 0.5 m pieces so that most of them are out of view in each frame: every pixel and depth must stay
    rng = np.random.default_rng(0)
    scene = load_scene(procedural_scene)
    lo, hi = scene.bounds
    views = [
        ([rng.uniform(lo[0] + 1, hi[0] - 1), rng.uniform(lo[1] + 1, hi[1] - 1), rng.uniform(0.5, 2.0)], *rng.uniform([-180, -60, -90], [180, 60, 90]))
        for _ in range(24)
    ]
    frames = {}
    for name, kw in [("full", {"cull": False}), ("culled", {"chunk_triangles": 8, "chunk_m": 0.5})]:
        with Renderer(scene, **kw) as r:  # one context at a time: GL calls go to the current one
            frames[name] = [r.render_view(*v, depth=True) for v in views]
            poses = [pose_from_view(*v) for v in views]
            frames[name + " kept"] = [len(r.visible_draws(R, t)) / len(r.draws) for R, t in poses]
            frames[name + " draws"] = len(r.draws)
    assert frames["culled draws"] > 2 * frames["full draws"]
    # pieces draw in another order, so where two surfaces tie in depth another one may win: a few pixels of 2.5M
    rgb_off = sum(int((a != b).any(axis=-1).sum()) for (a, _), (b, _) in zip(frames["full"], frames["culled"], strict=True))
    depth_off = sum(int((np.abs(da - db) > 1e-4).sum()) for (_, da), (_, db) in zip(frames["full"], frames["culled"], strict=True))
    assert rgb_off <= 10 and depth_off <= 10
    assert np.mean(frames["culled kept"]) < 0.6  # culling did leave pieces out


@pytest.mark.parametrize("samples", [0, 4])
def test_batched_frames_are_the_frames_of_single_renders(procedural_scene, samples):
    # render_many draws `batch` frames before reading any back; each must be the frame render() gives, bit for bit
    rng = np.random.default_rng(1)
    scene = load_scene(procedural_scene)
    lo, hi = scene.bounds
    poses = [pose_from_view([*rng.uniform(lo[:2] + 1, hi[:2] - 1), rng.uniform(0.5, 2.0)], *rng.uniform([-180, -60, -30], [180, 60, 30])) for _ in range(11)]
    with Renderer(scene, samples=samples, batch=4) as r:  # 11 frames: batches of 4, 4 and 3
        single = [r.render(R, t, depth=True) for R, t in poses]
        many = r.render_many(poses, depth=True)
        rgb_only = r.render_many(poses[:5])
    assert len(many) == len(poses) and all(d is None for _, d in rgb_only)
    for (a, da), (b, db) in zip(single, many, strict=True):
        assert np.array_equal(a, b) and np.array_equal(da, db)
    assert all(np.array_equal(a, b) for (a, _), (b, _) in zip(single, rgb_only, strict=False))
    assert len({a.tobytes() for a, _ in single}) == len(poses)  # distinct views: a stale frame would show


def test_renderers_made_and_released_in_turn_or_used_from_other_threads_draw_their_own_scene(procedural_scene, marker_room):
    """A renderer draws its own scene whatever other renderers did in this process before (made, drew, released)
    and on whichever thread it is called from: each use makes its own GL context current."""
    import threading

    K = Intrinsics.from_fov(64, 64, 60.0)
    pos = np.array([0.0, 0.0, 1.5])
    a = Renderer(load_scene(marker_room), K)
    alone = a.render_view(pos, 0, 0)[0].copy()
    b = Renderer(load_scene(procedural_scene), K)
    other = b.render_view(pos, 90, -10)[0]
    b.release()
    assert np.abs(a.render_view(pos, 0, 0)[0].astype(int) - alone).max() == 0
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("rgb", a.render_view(pos, 0, 0)[0]))
    t.start()
    t.join()
    assert np.abs(out["rgb"].astype(int) - alone).max() == 0
    assert np.abs(other.astype(int) - alone).max() > 0  # the two scenes look different: the check can tell them apart
    a.release()
