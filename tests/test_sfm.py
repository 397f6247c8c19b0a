"""A real SfM run (capture -> pycolmap -> Sim3 to ground truth), its outputs, its quality gate, and pairing."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pycolmap
import pytest
import trimesh

from pipeline.errors import InputError, StageFailed
from pipeline.geometry import Intrinsics, pose_from_view, quat_from_rotation
from pipeline.maps import features, mapping
from pipeline.maps.capture import CapturedImage, load_capture
from pipeline.maps.map_files import load_cameras, load_landmarks
from pipeline.maps.mapping import MapConfig
from pipeline.maps.pairs import covisibility_pairs, spatial_pairs
from pipeline.maps.sfm import SfMConfig, drop_misplaced, incremental_gate, triangulate, triangulated_gate
from pipeline.rendering.render import Renderer
from pipeline.scenes.meshes import load_scene

from .conftest import actloc, box_room, colored, export_z_up


@pytest.mark.slow
def test_map_landmarks_lie_on_the_scenes_surfaces(small_map):
    """What the gate cannot see: the triangulated points are where the geometry is (checked against the mesh)."""
    out, s = small_map
    assert s["passed"] and s["images"] == 140 and s["mapper"] == "triangulate"
    scene = load_scene(out.parent / "scene.glb")
    mesh = trimesh.util.concatenate([trimesh.Trimesh(p.vertices, p.faces, process=False) for p in scene.parts])
    xyz = load_landmarks(out)["xyz"]
    sample = xyz[np.random.default_rng(0).choice(len(xyz), min(len(xyz), 1500), replace=False)]
    _, dist, _ = trimesh.proximity.closest_point(mesh, sample)
    assert np.median(dist) < 0.01 and np.quantile(dist, 0.9) < 0.05, (np.median(dist), np.quantile(dist, 0.9))


@pytest.mark.slow
def test_map_outputs_agree_with_the_colmap_model(small_map):
    out, s = small_map
    rec = pycolmap.Reconstruction(out / "colmap")
    assert rec.num_reg_images() == s["registered"] and rec.num_points3D() == s["landmarks"]
    lm = load_landmarks(out)
    n = len(lm["xyz"])
    assert n == s["landmarks"] and lm["descriptor"].shape == (n, 128) and lm["rgb"].dtype == np.uint8
    k = int(np.argmax(lm["track_len"]))
    p = rec.points3D[int(lm["point3D_id"][k])]
    np.testing.assert_allclose(lm["xyz"][k], p.xyz, atol=1e-4)
    assert lm["track_len"][k] == len(p.track.elements) and lm["track_len"].min() == 2  # two-view tracks are kept
    np.testing.assert_allclose(np.linalg.norm(lm["descriptor"].astype(np.float32), axis=1), 1, atol=1e-2)
    # the model is in the world frame: landmarks lie inside the building, cameras near their true centres
    cams = load_cameras(out)
    err = np.linalg.norm(cams["center"] - cams["gt_center"], axis=1)
    assert np.median(err) <= 0.02 and len(err) == s["registered"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["passed"] and summary["registered"] == s["registered"]


def test_textureless_scene_fails_its_gate_with_a_reason(tmp_path):
    p = export_z_up(colored(box_room(size=(5, 5, 3)), (200, 200, 200)), tmp_path / "blank.ply")
    cfg = MapConfig(capture=replace(MapConfig().capture, points=3))
    with pytest.raises(StageFailed) as e:
        mapping.main(p, tmp_path / "map", cfg)
    assert e.value.stage == "sfm" and "only 0 landmarks" in e.value.reason
    summary = json.loads((tmp_path / "map" / "summary.json").read_text())
    assert not summary["passed"] and summary["mapper"] == "triangulate" and summary["landmarks"] == 0


def _view(name, pos, yaw):
    R, t = pose_from_view(pos, yaw, 0)
    return CapturedImage(name, list(map(float, pos)), float(yaw), 0.0, quat_from_rotation(R).tolist(), t.tolist())


def test_covisibility_pairing_respects_walls(tmp_path):
    # two closed rooms side by side; B stands behind the wall A looks at
    a = box_room(size=(6, 6, 3))
    b = box_room(size=(6, 6, 3))
    b.apply_translation((6.3, 0, 0))
    scene = load_scene(export_z_up(trimesh.util.concatenate([a, b]), tmp_path / "two.ply"))
    views = [_view("A", (0, 0, 1.5), 0), _view("C", (0, 0.5, 1.5), 10), _view("B", (5, 0, 1.5), 0)]
    K, stride = Intrinsics(), 4
    with Renderer(scene, K) as r:
        depths = np.stack([r.render_view(v.position, v.yaw_deg, 0, depth=True)[1][2::stride, 2::stride] for v in views])
    cfg = SfMConfig()
    cov = set(covisibility_pairs(views, depths, stride, K, cfg))
    assert ("A", "C") in cov and ("A", "B") not in cov
    assert ("A", "B") in set(spatial_pairs(views, cfg))  # poses alone would pair them


@pytest.mark.slow
def test_a_home_tiled_alike_everywhere_folds_incremental_sfm_and_maps_with_auto(tmp_path):
    scene = tmp_path / "tiled.glb"
    assert actloc("scene", "generate", "--seed", "1", "--rooms", "3", "--tiled-walls", "--out", scene).returncode == 0
    r = actloc("map", "build", "--scene", scene, "--out", tmp_path / "map", "--points", "10", "--mapper", "auto", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["passed"] and s["mapper"] == "triangulate" and "incremental SfM failed its gate" in s["mapper_reason"]
    inc = s["incremental"]
    assert inc["reason"] and inc["registered"] < 0.9 * s["images"], "the repeated tile should fold incremental SfM"
    assert s["landmarks"] >= 500 and s["mean_reproj_error_px"] < 1.0
    cams = load_cameras(tmp_path / "map")
    np.testing.assert_allclose(cams["center"], cams["gt_center"], atol=1e-6)  # triangulated maps sit at the true poses


@pytest.mark.slow
def test_triangulated_maps_keep_two_view_points_only_when_asked(small_map, tmp_path):
    """The same database triangulated again without two-view tracks (COLMAP's default; a few tracks shrink to two in
    its filtering): far fewer two-view points and fewer landmarks."""
    out, s = small_map
    shutil.copy(out / "sfm_work" / "database.db", tmp_path / "database.db")
    _, views = load_capture(out / "capture")
    rec = triangulate(tmp_path / "database.db", out / "capture" / "images", tmp_path, views, SfMConfig(two_view_tracks=False, num_threads=2))
    lengths = np.array([p.track.length() for p in rec.points3D.values()])
    kept = load_landmarks(out)["track_len"]  # the fixture's map: two-view tracks kept (~27 % of its points)
    assert (lengths == 2).mean() < 0.05 and (kept == 2).mean() > 0.15, ((lengths == 2).mean(), (kept == 2).mean())
    assert len(lengths) < 0.9 * s["landmarks"], (len(lengths), s["landmarks"])


@pytest.mark.slow
def test_incremental_maps_drop_images_registered_in_the_wrong_place(small_map):
    out, _ = small_map
    rec = pycolmap.Reconstruction(out / "colmap")
    _, views = load_capture(out / "capture")
    im = max(rec.images.values(), key=lambda i: i.num_points3D)
    frame = rec.frame(im.frame_id)
    T = frame.rig_from_world
    frame.rig_from_world = pycolmap.Rigid3d(T.rotation, np.asarray(T.translation) + np.array([1.0, 0.0, 0.0]))  # one image 1 m off
    n_points = rec.num_points3D()
    assert drop_misplaced(rec, views, 0.05) == 1
    assert not rec.images[im.image_id].has_pose and rec.num_reg_images() == len(views) - 1
    assert rec.num_points3D() < n_points and min(p.track.length() for p in rec.points3D.values()) >= 2


def test_gates_name_what_failed():
    cfg = SfMConfig()
    good = {"landmarks": 5000, "mean_track_length": 4.0, "mean_reproj_error_px": 0.3, "observed_fraction": 0.9, "textured_images": 100}
    assert triangulated_gate(good, cfg) == []
    assert "track length" in triangulated_gate(good | {"mean_track_length": 2.0}, cfg)[0]
    assert "reprojection" in triangulated_gate(good | {"mean_reproj_error_px": float("nan")}, cfg)[0]
    assert "observe" in triangulated_gate(good | {"observed_fraction": 0.05}, cfg)[0]  # a broken triangulation: nearly none
    assert incremental_gate({"registered": 100, "align_median_m": 0.01}, 100, cfg) == []
    assert len(incremental_gate({"registered": 50, "align_median_m": 0.5}, 100, cfg)) == 2


def test_opencv_and_colmap_sift_share_colmaps_pixel_convention(procedural_scene):
    from pipeline.rendering.render import Renderer

    with Renderer(load_scene(procedural_scene), Intrinsics()) as r:
        rgb, _ = r.render_view((2.0, 2.0, 1.5), 30.0, -10.0)
    a, _ = features.Extractor(features.FeatureConfig(extractor="opencv")).extract(rgb)
    b, _ = features.Extractor(features.FeatureConfig(extractor="colmap")).extract(rgb)
    assert len(a) > 100 and len(b) > 100
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    near = d.min(1)[d.min(1) < 1.0]  # the same blobs found by both
    assert len(near) > 50 and np.median(near) < 0.2, np.median(near)  # a quarter pixel off either way: 0.36 px


def test_localization_features_are_the_databases_features(procedural_scene):
    """``extract`` (queries, positions only, vectorised) and ``extract_gray`` (the map's database) must describe a view
    identically, or queries would be matched against landmarks described another way."""
    import cv2

    from pipeline.rendering.render import Renderer

    with Renderer(load_scene(procedural_scene), Intrinsics()) as r:
        rgb, _ = r.render_view((2.0, 2.0, 1.5), 30.0, -10.0)
    ex = features.Extractor(features.FeatureConfig())
    kp, desc = ex.extract(rgb)
    kp_db, desc_db = ex.extract_gray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    assert len(kp) > 100 and kp.shape == (len(kp_db), 2) and desc_db.dtype == np.uint8
    np.testing.assert_array_equal(kp, kp_db[:, :2].astype(np.float64))
    np.testing.assert_array_equal(desc, features.unit(desc_db))
    empty_kp, empty_desc = ex.extract(np.zeros((64, 64, 3), np.uint8))
    assert empty_kp.shape == (0, 2) and empty_desc.shape == (0, 128)


def test_a_map_records_its_features_and_old_maps_read_as_colmap_sift(tmp_path):
    assert features.load(tmp_path) == features.LEGACY and features.LEGACY.peak_threshold == 0.004  # as they were built
    features.save(tmp_path, features.FeatureConfig(max_features=1000))
    assert features.load(tmp_path) == features.FeatureConfig(extractor="opencv", max_features=1000)
    with pytest.raises(InputError, match="extractor"):
        features.FeatureConfig(extractor="orb").check()


def test_bad_mapper_or_extractor_fail_before_the_capture(tmp_path, marker_room):
    for bad, what in (({"mapper": "sfm"}, "map.sfm.mapper"), ({"extractor": "orb"}, "map.sfm.extractor")):
        with pytest.raises(InputError, match=what):
            mapping.main(marker_room, tmp_path / "m", MapConfig(sfm=SfMConfig(**bad)))
        assert not (tmp_path / "m" / "capture").exists()


def test_a_map_rebuild_killed_midway_leaves_the_old_map_whole(small_map, tmp_path):
    """`map build` over an existing map, killed while capturing: the old summary, landmarks and capture stay as they were
    (the new map is built beside and swapped in), so no stale summary.json ever describes new files."""
    import hashlib
    import os
    import signal
    import subprocess
    import time

    from .conftest import ACTLOC, ROOT

    def digest(d):
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (d / "summary.json", d / "landmarks.npz", d / "capture" / "capture.json")}

    old = tmp_path / "map"
    shutil.copytree(small_map[0], old)
    before = digest(old)
    scene = small_map[0].parent / "scene.glb"
    p = subprocess.Popen([*ACTLOC, "map", "build", "--scene", str(scene), "--out", str(old), "--points", "14", "--seed", "1"], cwd=ROOT)
    deadline = time.monotonic() + 300
    while not list(tmp_path.glob(".map.tmp-*/capture/images/*.png")):  # the new capture has begun
        assert p.poll() is None and time.monotonic() < deadline, "the rebuild ended before it could be killed"
        time.sleep(0.1)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert digest(old) == before
    assert not list(old.glob("**/*.tmp-*"))
    mapping.check_map_out(old)  # still a map folder to rebuild over
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("not a map")
    with pytest.raises(InputError, match="not a map folder"):
        mapping.main(scene, tmp_path / "mine", MapConfig())
    assert (tmp_path / "mine" / "notes.txt").exists()


def test_our_packages_load_the_system_zlib_before_pycolmap_can_take_it_over():
    """pycolmap's wheel exports its own zlib: imported before anything else loads the system libz, it takes over
    libz's calls to itself and every later zlib user corrupts the heap (pipeline/__init__.py). Each of our packages,
    imported first, must leave zlib, PNG and zip writes sound even when pycolmap comes next, before numpy."""
    import subprocess
    import sys

    from .conftest import ROOT

    code = (
        "import {pkg}, pycolmap, zlib, zipfile, io, cv2, numpy as np\n"
        "zlib.compress(bytes(range(256)) * 64)\n"
        "img = np.arange(3 * 64 * 64, dtype=np.uint8).reshape(64, 64, 3)\n"
        "ok, png = cv2.imencode('.png', img)\n"
        "assert ok and (cv2.imdecode(png, cv2.IMREAD_COLOR) == img).all()\n"
        "zipfile.ZipFile(io.BytesIO(), 'w', zipfile.ZIP_DEFLATED).writestr('a', bytes(5000))\n"
    )
    for pkg in ("pipeline", "storage", "model", "flows", "actloc", "benchmarks"):
        r = subprocess.run([sys.executable, "-c", code.format(pkg=pkg)], capture_output=True, text=True, cwd=ROOT, timeout=120)  # a corrupt heap can hang
        assert r.returncode == 0, (pkg, r.returncode, r.stderr[-800:])
