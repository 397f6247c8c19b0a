"""A real SfM run (capture -> pycolmap -> Sim3 to ground truth), its outputs, its quality gate, and pairing."""

import json
from dataclasses import replace

import numpy as np
import pycolmap
import pytest
import trimesh

from pipeline.capture import CapturedImage
from pipeline.errors import StageFailed
from pipeline.geometry import Intrinsics, pose_from_view, quat_from_rotation
from pipeline.mapping import MapConfig
from pipeline.mapping import main as build_map
from pipeline.meshes import load_scene
from pipeline.render import Renderer
from pipeline.sfm import SfMConfig, covisibility_pairs, load_cameras, load_landmarks, spatial_pairs

from .conftest import box_room, colored, export_z_up


@pytest.mark.slow
def test_map_meets_quality_gates(small_map):
    out, s = small_map
    for key in ("images", "registered", "landmarks", "mean_reproj_error_px", "align_median_m", "align_max_m", "seconds"):
        assert key in s
    assert s["images"] == 140
    assert s["registered"] >= 0.9 * s["images"]
    assert s["align_median_m"] <= 0.02
    assert s["landmarks"] > 1000 and 0 < s["mean_reproj_error_px"] < 1.0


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
    assert lm["track_len"][k] == len(p.track.elements) and lm["track_len"].min() >= 2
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
        build_map(p, tmp_path / "map", cfg)
    assert e.value.stage == "sfm" and ("no model" in e.value.reason or "registered" in e.value.reason)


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
