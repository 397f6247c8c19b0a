"""Your own map: COLMAP models in (binary, text, any camera model, any frame), the ActLoc challenge's files out."""

import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pycolmap
import pytest

from model.registry import PRETRAINED
from pipeline.errors import InputError
from pipeline.geometry import rotation_from_quat
from pipeline.maps.colmap_import import import_colmap
from pipeline.maps.map_files import load_cameras, load_landmarks
from tests.test_inputs import assert_bad_input, cli


def parse_estimate(path):
    """The challenge README's pose file: '#' comments, then ``<name> <qw> <qx> <qy> <qz> <tx> <ty> <tz>`` (cam_from_world)."""
    poses = {}
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        parts = line.split()
        assert len(parts) == 8, line
        q, t = np.array(parts[1:5], float), np.array(parts[5:8], float)
        poses[parts[0]] = (rotation_from_quat(q / np.linalg.norm(q)), t)
    return poses


def waypoints(tmp_path, xyz, ids=None):
    p = tmp_path / "waypoints.txt"
    rows = [f"{i} {x} {y} {z}" for i, (x, y, z) in zip(ids, xyz, strict=True)] if ids else [f"{x} {y} {z}" for x, y, z in xyz]
    p.write_text("# challenge waypoints\n" + "\n".join(rows) + "\n")
    return p


def predict(map_or_colmap: list[str], wp, out):
    code, stdout, err = cli(["predict", *map_or_colmap, "--waypoints", str(wp), "--out", str(out), "--no-png", "--json"])
    assert code == 0, err[-2000:]
    return json.loads(stdout.strip().splitlines()[-1]), np.load(out / "locmaps.npy")


WP = [[1.0, 1.0, 1.2], [2.0, 1.5, 0.8], [3.0, 2.0, 1.5]]


def test_a_colmap_model_imports_in_binary_and_text_and_predicts_as_its_map(small_map, tmp_path):
    map_dir = small_map[0]
    rec = pycolmap.Reconstruction(str(map_dir / "colmap"))
    text = tmp_path / "text"
    text.mkdir()
    for cam in rec.cameras.values():  # another camera model: SIMPLE_RADIAL (f, cx, cy, k)
        f, cx, cy = cam.focal_length_x, cam.principal_point_x, cam.principal_point_y
        cam.model = pycolmap.CameraModelId.SIMPLE_RADIAL
        cam.params = [f, cx, cy, 0.01]
    rec.write_text(str(text))
    wp = waypoints(tmp_path, WP, ids=["a", "b", "c"])
    s0, want = predict(["--map", str(map_dir)], wp, tmp_path / "p0")
    assert s0["checkpoint"] == str(PRETRAINED)  # no --model: the committed pretrained model
    for src in (map_dir / "colmap", text):
        s = import_colmap(src, tmp_path / f"map-{src.name}")
        assert s["up"] == "auto" and np.allclose(s["world_from_colmap"], np.eye(4))  # our maps are z-up: auto finds it
        a, b = load_landmarks(map_dir), load_landmarks(tmp_path / f"map-{src.name}")
        np.testing.assert_allclose(b["xyz"], a["xyz"], atol=1e-5)
        np.testing.assert_array_equal(b["track_len"], a["track_len"])
        assert "descriptor" not in b  # no database given
        ca, cb = load_cameras(map_dir), load_cameras(tmp_path / f"map-{src.name}")
        np.testing.assert_allclose(cb["center"], ca["center"], atol=1e-6)
        _, got = predict(["--map", str(tmp_path / f"map-{src.name}")], wp, tmp_path / f"p-{src.name}")
        np.testing.assert_allclose(got, want, atol=1e-5)
    assert s["camera_models"] == ["SIMPLE_RADIAL"]
    # straight from the COLMAP folder, nothing but the waypoints: the estimate file names each waypoint's chosen pose
    s, got = predict(["--colmap", str(text)], wp, tmp_path / "p-direct")
    np.testing.assert_allclose(got, want, atol=1e-5)
    poses = parse_estimate(tmp_path / "p-direct" / "estimate.txt")
    assert list(poses) == ["a", "b", "c"]
    for (R, t), w, best in zip(poses.values(), WP, s["best_viewpoint"], strict=True):
        np.testing.assert_allclose(-R.T @ t, w, atol=1e-5)  # the camera stands on its waypoint
        assert abs(R[0] @ [0, 0, 1]) < 1e-6  # no roll: the image's x axis is level
        forward = R[2]
        assert np.degrees(np.arcsin(forward[2])) == pytest.approx(best["pitch_deg"], abs=1e-4)
        assert (np.degrees(np.arctan2(forward[1], forward[0])) - best["yaw_deg"] + 180) % 360 - 180 == pytest.approx(0, abs=1e-4)  # -180 is 180


def test_a_model_in_another_frame_and_units_is_turned_upright_and_poses_go_back_to_it(small_map, tmp_path):
    map_dir = small_map[0]
    rec = pycolmap.Reconstruction(str(map_dir / "colmap"))
    tilt = pycolmap.Rotation3d(np.array([np.sin(np.radians(10)), 0, 0, np.cos(np.radians(10))]))  # 20 degrees about x
    to_y_down = pycolmap.Rotation3d(np.array([np.sqrt(0.5), 0, 0, np.sqrt(0.5)]))  # xyzw: 90 degrees about x, z up -> -y up (a y-down model)
    for rot, name in ((to_y_down, "ydown"), (tilt, "tilted")):
        r = pycolmap.Reconstruction(rec)
        r.transform(pycolmap.Sim3d(0.5, rot, np.array([0.0, 0.0, 0.0])))  # and half-size units
        (tmp_path / name).mkdir()
        r.write(str(tmp_path / name))
    wp = waypoints(tmp_path, WP)
    _, want = predict(["--map", str(map_dir)], wp, tmp_path / "p0")
    s = import_colmap(tmp_path / "ydown", tmp_path / "m1", up="-y", scale=2.0)
    np.testing.assert_allclose(load_landmarks(tmp_path / "m1")["xyz"], load_landmarks(map_dir)["xyz"], atol=1e-4)
    auto = import_colmap(tmp_path / "ydown", tmp_path / "m2", scale=2.0)
    assert np.allclose(auto["world_from_colmap"], s["world_from_colmap"], atol=1e-9)  # auto found -y
    tilted = import_colmap(tmp_path / "tilted", tmp_path / "m3", scale=2.0)
    up = np.asarray(tilted["world_from_colmap"])[:3, :3].T @ [0, 0, 1.0] / 2.0
    true_up = np.asarray(tilt.matrix()) @ [0, 0, 1.0]
    assert np.degrees(np.arccos(up @ true_up)) < 1.0  # the cameras' image-down directions say where up is
    # waypoints in the model's frame; the estimate's poses in it too (its units)
    M = 0.5 * np.asarray(to_y_down.matrix())
    wp_model = waypoints(tmp_path, (np.array(WP) @ M.T).tolist())
    _, got = predict(["--colmap", str(tmp_path / "ydown"), "--up=-y", "--scale", "2"], wp_model, tmp_path / "p1")
    np.testing.assert_allclose(got, want, atol=1e-5)  # the same map once upright and metric: the same LocMaps
    poses = parse_estimate(tmp_path / "p1" / "estimate.txt")
    for (R, t), w in zip(poses.values(), np.array(WP) @ M.T, strict=True):
        np.testing.assert_allclose(-R.T @ t, w, atol=1e-5)
        assert abs(R[0] @ (np.asarray(to_y_down.matrix()) @ [0, 0, 1.0])) < 1e-6  # level in the model's own up


def test_bad_models_get_named_errors_before_any_work(small_map, tmp_path):
    out = tmp_path / "out"
    assert_bad_input(["map", "import", "--colmap", str(tmp_path / "nowhere"), "--out", str(out)], "nowhere")
    (tmp_path / "empty").mkdir()
    assert_bad_input(["map", "import", "--colmap", str(tmp_path / "empty"), "--out", str(out)], "no complete COLMAP model")
    rec = pycolmap.Reconstruction(str(small_map[0] / "colmap"))
    txt = tmp_path / "txt"
    txt.mkdir()
    rec.write_text(str(txt))
    bad = tmp_path / "unknown-camera"
    shutil.copytree(txt, bad)
    lines = (bad / "cameras.txt").read_text().splitlines()
    (bad / "cameras.txt").write_text("\n".join(line if line.startswith("#") else line.replace("PINHOLE", "NOT_A_MODEL") for line in lines))
    assert_bad_input(["map", "import", "--colmap", str(bad), "--out", str(out)], "cannot be read as a COLMAP model")
    nan = tmp_path / "nan"
    shutil.copytree(txt, nan)
    lines = (nan / "points3D.txt").read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    parts = lines[k].split()
    lines[k] = " ".join([parts[0], "nan", *parts[2:]])
    (nan / "points3D.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="non-finite|cannot be read"):
        import_colmap(nan, out)
    pointless = tmp_path / "pointless"
    r = pycolmap.Reconstruction(rec)
    for pid in list(r.point3D_ids()):
        r.delete_point3D(pid)
    pointless.mkdir()
    r.write(str(pointless))
    assert_bad_input(["map", "import", "--colmap", str(pointless), "--out", str(out)], "no 3D points")
    (txt / "points3D.txt").write_text("")
    assert_bad_input(["map", "import", "--colmap", str(txt), "--out", str(out)], "is empty")
    cut = tmp_path / "cut"
    shutil.copytree(small_map[0] / "colmap", cut)
    f = cut / "points3D.bin"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])  # a copy stopped a third of the way
    assert_bad_input(["map", "import", "--colmap", str(cut), "--out", str(out)], "points3D.bin", "truncated")
    assert not out.exists()  # nothing written by any of them


def test_plan_follows_given_waypoints_on_a_colmap_model_within_the_turn_limit(small_map, tmp_path):
    from model.planning.planning import MAX_TURN_DEG

    line = np.column_stack([np.linspace(1.0, 3.5, 8), np.linspace(1.0, 2.0, 8), np.full(8, 1.2)])
    wp = waypoints(tmp_path, line.tolist(), ids=[f"w{i}" for i in range(8)])
    code, out, err = cli(["plan", "--colmap", str(small_map[0] / "colmap"), "--waypoints", str(wp), "--out", str(tmp_path / "plan"), "--json"])
    assert code == 0, err[-2000:]
    s = json.loads(out.strip().splitlines()[-1])
    assert s["waypoints"] == 8 and s["max_turn_deg"] <= MAX_TURN_DEG + 1e-6 and (tmp_path / "plan" / "path.png").is_file()
    poses = parse_estimate(tmp_path / "plan" / "estimate.txt")
    assert list(poses) == [f"w{i}" for i in range(8)]
    Rs = [R for R, _ in poses.values()]
    for (R, t), w in zip(poses.values(), line, strict=True):
        np.testing.assert_allclose(-R.T @ t, w, atol=1e-5)
    turns = [np.degrees(np.arccos(np.clip((np.trace(a @ b.T) - 1) / 2, -1, 1))) for a, b in zip(Rs[:-1], Rs[1:], strict=True)]
    assert max(turns) <= MAX_TURN_DEG + 1e-4  # the camera never turns past the limit between waypoints
    one = waypoints(tmp_path, line[:1].tolist())
    code, _, err = cli(["plan", "--colmap", str(small_map[0] / "colmap"), "--waypoints", str(one), "--out", str(tmp_path / "p1")])
    assert code == 2 and "at least two waypoints" in err
    far = waypoints(tmp_path, [line[0].tolist(), [500.0, 500.0, 1.0]])
    code, _, err = cli(["plan", "--colmap", str(small_map[0] / "colmap"), "--waypoints", str(far), "--out", str(tmp_path / "p2")])
    assert code == 2 and "off the map" in err and "rows [1]" in err


def challenge_scene(data, scene):
    """A scene of the challenge's training data read by the paths its data parser documents (raw_images/ and
    sfm_and_localization_results/ halves; the model in scene_reconstruction/reference_sfm, each waypoint's errors in
    waypoint_<n>/scene_reconstruction/pose_errors.txt, the mesh as <name after the first dash>.glb)."""
    raw, res = data / "raw_images" / scene, data / "sfm_and_localization_results" / scene
    rec = pycolmap.Reconstruction(str(res / "scene_reconstruction" / "reference_sfm"))
    wps = [line.split() for line in (raw / "sampled_viewpoints.txt").read_text().splitlines() if line.strip() and not line.startswith("#")]
    out = {"points3D": rec.num_points3D(), "waypoints": np.array([r[-3:] for r in wps], float), "mesh": raw / f"{scene.split('-', 1)[-1]}.glb"}
    out["views"] = []
    for i in range(1, len(wps) + 1):
        gt = parse_estimate(raw / f"waypoint_{i}" / "img_name_to_colmap_Tcw.txt")
        errs = {}
        for line in (res / f"waypoint_{i}" / "scene_reconstruction" / "pose_errors.txt").read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                name, te, re_ = line.split()
                errs[name] = (float(te), float(re_))
        out["views"].append({name: (*gt[name], *errs[name]) for name in gt})
    return out


def test_our_labels_go_out_in_the_challenge_layout_and_come_back_the_same(small_version, tmp_path):
    from storage.reader import ShardArrays, read_success
    from storage.versions import load_version, shard_dirs

    root, name = small_version
    code, out, err = cli(["dataset", "export", "--root", str(root), "--version", name, "--out", str(tmp_path / "challenge"), "--json"])
    assert code == 0, err[-2000:]
    scenes = json.loads(out.strip().splitlines()[-1])["scenes"]
    g = ShardArrays(shard_dirs(root, load_version(root, name))[0]).grid
    first = challenge_scene(tmp_path / "challenge", Path(scenes[0]).name)
    assert first["points3D"] > 0 and first["mesh"].is_file() and len(first["views"]) == len(first["waypoints"])
    assert all(len(v) == g.rows * g.cols for v in first["views"])
    # the mesh in the poses' frame as the challenge's Open3D script reads it (a GLB's coordinates as they are): z-up
    import trimesh

    from pipeline.scenes.meshes import load_scene

    raw = trimesh.load(first["mesh"], force="mesh", process=False)
    built = load_scene(pq.read_table(shard_dirs(root, load_version(root, name))[0] / "scenes.parquet").column("source")[0].as_py())
    np.testing.assert_allclose(raw.bounds, built.geometry.bounds, atol=1e-4)
    wp = first["waypoints"]
    assert (wp[:, 2] > raw.bounds[0, 2]).all() and (wp[:, 2] < raw.bounds[1, 2]).all()  # every waypoint between floor and ceiling
    code, out, err = cli(["dataset", "import-actloc", str(tmp_path / "challenge"), "--root", str(tmp_path / "imported"), "--name", "back", "--json"])
    assert code == 0, err[-2000:]
    said = json.loads(out.strip().splitlines()[-1])
    before = sorted(p.name for p in (tmp_path / "imported" / "scenes").rglob("*") if p.is_dir())
    code, _, err = cli(["dataset", "import-actloc", str(tmp_path / "challenge"), "--root", str(tmp_path / "imported"), "--name", "back"])
    assert code == 2 and "already a published version" in err  # refused before any work: no orphan shard
    assert sorted(p.name for p in (tmp_path / "imported" / "scenes").rglob("*") if p.is_dir()) == before
    assert set(said["level_0_only"]) == {Path(s).name for s in scenes} and all("database.db" in why for why in said["level_0_only"].values())
    one = Path(scenes[0]).name  # the views' half of one scene: in its tree it finds its twin, alone it says where the model is
    code, out, err = cli(
        ["dataset", "import-actloc", str(tmp_path / "challenge" / "raw_images" / one), "--root", str(tmp_path / "half"), "--name", "h", "--json"]
    )
    assert code == 0 and json.loads(out.strip().splitlines()[-1])["scenes"] == 1, err[-2000:]
    shutil.copytree(tmp_path / "challenge" / "raw_images" / one, tmp_path / "alone" / one)
    code, _, err = cli(["dataset", "import-actloc", str(tmp_path / "alone" / one), "--root", str(tmp_path / "half2"), "--name", "h"])
    assert code == 2 and "raw_images/ half" in err and f"sfm_and_localization_results/{one}/" in err, err[-2000:]
    orig = {ShardArrays(s).scene_id: ShardArrays(s) for s in shard_dirs(root, load_version(root, name))}
    back = shard_dirs(tmp_path / "imported", load_version(tmp_path / "imported", "back"))
    assert len(back) == len(orig) == len(scenes)
    for shard in back:
        b = ShardArrays(shard)
        a = orig[read_success(shard)["config"]["scene"]]
        assert b.grid == a.grid and b.levels == [0]
        np.testing.assert_allclose(b.waypoints, a.waypoints, atol=1e-5)
        np.testing.assert_allclose(b.xyz, a.xyz, atol=1e-5)
        ta, ra = a.t_err[a.level_index(0), :, a.roll0], a.r_err[a.level_index(0), :, a.roll0]
        tb, rb = b.t_err[0, :, b.roll0], b.r_err[0, :, b.roll0]
        np.testing.assert_array_equal(np.isnan(tb), np.isnan(ta))  # a failed view comes back failed
        np.testing.assert_allclose(tb, ta, rtol=1e-6, equal_nan=True)
        np.testing.assert_allclose(rb, ra, rtol=1e-6, equal_nan=True)
        for t_m, r_deg in ((0.25, 2.0), (0.05, 0.4)):
            np.testing.assert_array_equal((tb <= t_m) & (rb <= r_deg), (ta <= t_m) & (ra <= r_deg))  # the same success per cell
    from model import train
    from model.train import TrainConfig

    meta = train.main(
        TrainConfig(root=str(tmp_path / "imported"), version="back", size="tiny", epochs=1, batch_size=4, levels=(0,), registry=str(tmp_path / "reg"))
    )
    assert Path(meta["checkpoint"]).is_file()  # it trains as one of our own versions does
    # a half-copied tree (one waypoint's errors missing) or a pose_errors.txt cut short is named, never read as failures
    scene = Path(scenes[0]).name
    errors = sorted((tmp_path / "challenge" / "sfm_and_localization_results" / scene).glob("waypoint_*/**/pose_errors.txt"))
    for damage in ("deleted", "cut"):
        copy = tmp_path / f"copy-{damage}"
        shutil.copytree(tmp_path / "challenge", copy)
        f = copy / errors[-1].relative_to(tmp_path / "challenge")
        f.unlink() if damage == "deleted" else f.write_text("\n".join(f.read_text().splitlines()[:10]) + "\n")
        code, _, err = cli(["dataset", "import-actloc", str(copy), "--root", str(tmp_path / f"r-{damage}"), "--name", "x"])
        assert code == 2 and ("half-copied" if damage == "deleted" else "cut short") in err and errors[-1].parent.parent.name in err, (damage, err[-1500:])
    # a scene without views is named before anything is published
    (tmp_path / "bad" / "s1" / "scene_reconstruction").mkdir(parents=True)
    assert_bad_input(["dataset", "import-actloc", str(tmp_path / "bad"), "--root", str(tmp_path / "r2"), "--name", "x"], "waypoint_")


def test_the_pretrained_model_is_committed_with_its_meta_and_scored_beside_a_new_one():
    from model import registry
    from model.methods import methods

    meta = json.loads((PRETRAINED.parent / "meta.json").read_text())
    assert PRETRAINED.stat().st_size < 10e6 and meta["train_scenes"] and 0 < meta["best_val_selection_success"] <= 1
    ck = registry.read(PRETRAINED)
    assert sorted(ck["meta"]["train_scenes"]) == sorted(meta["train_scenes"])  # the meta describes this very file
    from model.methods import fitted

    doc = fitted.load(fitted.beside(PRETRAINED))  # its learned baselines, fitted on its own training version's homes
    assert doc["fit"]["version"] == meta["dataset_version"] == meta["baselines"]["fitted_on"] and doc["fit"]["levels"] == meta["baselines"]["levels"]
    assert set(doc["fit"]["scenes"]) == set(meta["train_scenes"]) | set(meta["val_scenes"]) and {"lwl", "fif", "gbdt", "prior"} <= set(doc["states"])
    assert fitted.beside(PRETRAINED).stat().st_size < 10e6
    both = registry.resolve(PRETRAINED.parent, "pretrained,pretrained")
    manifest = {"name": "other", "splits": {"test": ["a-held-out-home"]}}
    assert [m.name for m in methods.actloc_methods(both, manifest, "test")] == ["actloc", "pretrained"]
    with pytest.raises(InputError, match="trained or validated on 1"):
        methods.actloc_methods(both[:1], {"name": "bench", "splits": {"test": meta["train_scenes"][:1]}}, "test")


def test_a_database_gives_the_landmarks_their_descriptors_and_a_wrong_one_is_refused(small_map, tmp_path):
    map_dir = small_map[0]
    db = map_dir / "sfm_work" / "database.db"
    s = import_colmap(map_dir / "colmap", tmp_path / "m", database=db)
    assert s["descriptors"]
    np.testing.assert_array_equal(load_landmarks(tmp_path / "m")["descriptor"], load_landmarks(map_dir)["descriptor"])
    wrong = tmp_path / "wrong.db"
    shutil.copy(db, wrong)
    d = pycolmap.Database.open(str(wrong))
    d.clear_descriptors()
    d.close()
    assert_bad_input(["map", "import", "--colmap", str(map_dir / "colmap"), "--database", str(wrong), "--out", str(tmp_path / "w")], "descriptors")
    assert not (tmp_path / "w").exists()


def test_sparsity_levels_come_in_where_the_database_and_the_images_are(small_map, small_version, tmp_path):
    """Our export plus what the challenge ships beside it (the SfM database, the views' images): level 50 comes back
    localized again against our sparsified map, as our own labels of the same map at 50 % were."""
    import cv2

    from pipeline.geometry import Intrinsics
    from pipeline.rendering.render import Renderer
    from pipeline.scenes.meshes import load_scene
    from storage.reader import ShardArrays, open_arrays, read_success
    from storage.versions import load_version, shard_dirs

    root, name = small_version
    data = tmp_path / "challenge"
    code, out, err = cli(["dataset", "export", "--root", str(root), "--version", name, "--split", "train", "--out", str(data), "--json"])
    assert code == 0, err[-2000:]
    scene = Path(json.loads(out.strip().splitlines()[-1])["scenes"][0]).name
    for other in {Path(s).name for s in json.loads(out.strip().splitlines()[-1])["scenes"]} - {scene}:
        shutil.rmtree(data / "raw_images" / other)
        shutil.rmtree(data / "sfm_and_localization_results" / other)
    # asked for levels it cannot make (no database yet): named before anything is written
    assert_bad_input(["dataset", "import-actloc", str(data), "--root", str(tmp_path / "r0"), "--name", "x", "--sparsity", "0,50"], "database.db")
    assert not (tmp_path / "r0" / "versions").exists()
    db = data / "sfm_and_localization_results" / scene / "scene_reconstruction" / "reference_sfm" / "database.db"
    shutil.copy(small_map[0] / "sfm_work" / "database.db", db)
    with sqlite3.connect(db) as con:  # as hloc writes one: keypoints and matches, no descriptors
        con.execute("DELETE FROM descriptors")
    code, out, err = cli(["dataset", "import-actloc", str(data), "--root", str(tmp_path / "r1"), "--name", "x", "--json"])
    assert code == 0, err[-2000:]
    assert "descriptors" in json.loads(out.strip().splitlines()[-1])["level_0_only"][scene]
    shutil.copy(small_map[0] / "sfm_work" / "database.db", db)
    views = challenge_scene(data, scene)["views"]
    assert_bad_input(["dataset", "import-actloc", str(data), "--root", str(tmp_path / "r0"), "--name", "x", "--sparsity", "0,50"], "is not there")
    cams = (data / "raw_images" / scene / "waypoint_1" / "img_nm_to_colmap_cam.txt").read_text().split()
    K = Intrinsics(int(cams[2]), int(cams[3]), float(cams[4]), float(cams[5]), float(cams[6]) - 0.5, float(cams[7]) - 0.5)  # COLMAP's centre: ours + 0.5
    with Renderer(load_scene(small_map[0].parent / "scene.glb"), K) as r:
        for i, wp_views in enumerate(views, start=1):
            for img, (R, t, *_errors) in wp_views.items():
                rgb, _ = r.render(R, t)
                jpg = data / "raw_images" / scene / f"waypoint_{i}" / f"{img}.jpg"  # the pose files name views without a suffix
                cv2.imwrite(str(jpg), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
    code, out, err = cli(["dataset", "import-actloc", str(data), "--root", str(tmp_path / "imported"), "--name", "back", "--sparsity", "0,50", "--json"])
    assert code == 0, err[-2000:]
    assert json.loads(out.strip().splitlines()[-1])["levels"] == {scene: [0, 50]}
    (shard,) = shard_dirs(tmp_path / "imported", load_version(tmp_path / "imported", "back"))
    b = ShardArrays(shard)
    a = next(ShardArrays(s) for s in shard_dirs(root, load_version(root, name)) if ShardArrays(s).scene_id == read_success(shard)["config"]["scene"])
    assert b.levels == [0, 50]
    ok = {x: (s.t_err[s.level_index(50), :, s.roll0] <= 0.25) & (s.r_err[s.level_index(50), :, s.roll0] <= 2.0) for x, s in (("ours", a), ("back", b))}
    # the same map, the same sparsifier and localizer; only the JPEG round trip of the images differs
    n_inliers = {x: (open_arrays(s.path)["viewpoints/n_inliers"], s) for x, s in (("ours", a), ("back", b))}
    inliers = {(x, lv): arr[s.level_index(lv), :, s.roll0].astype(float) for x, (arr, s) in n_inliers.items() for lv in (0, 50)}
    # localized against the sparsified map, not the whole one: the inlier counts follow ours at 50 %, not at 0 %
    assert np.median(np.abs(inliers["back", 50] - inliers["ours", 50])) < np.median(np.abs(inliers["back", 50] - inliers["ours", 0]))
    assert (ok["ours"] == ok["back"]).mean() >= 0.9, (ok["ours"].mean(), ok["back"].mean())
    assert ok["back"].any() and not ok["back"].all()
    level0 = {x: (s.t_err[s.level_index(0), :, s.roll0] <= 0.25) & (s.r_err[s.level_index(0), :, s.roll0] <= 2.0) for x, s in (("ours", a), ("back", b))}
    np.testing.assert_array_equal(level0["back"], level0["ours"])  # level 0 is the challenge's own pose_errors.txt


def test_an_export_with_images_is_what_the_challenges_scripts_read_and_comes_back_with_its_sparsity_levels(small_version, tmp_path):
    """--images renders the views and mapping images again: each waypoint's images/ holds a PNG per pose line (the
    challenge's match_and_localize.py checks that), the database holds the model's own keypoints and descriptors,
    results.txt the views our localizer placed, and import-actloc makes level 50 from the export alone."""
    from flows.challenge import EXPORT_RECORD
    from storage.reader import ShardArrays, read_success
    from storage.versions import load_version, shard_dirs

    root, name = small_version
    data = tmp_path / "challenge"
    code, out, err = cli(["dataset", "export", "--root", str(root), "--version", name, "--split", "val", "--images", "--out", str(data), "--json"])
    assert code == 0, err[-2000:]
    (scene,) = [Path(s).name for s in json.loads(out.strip().splitlines()[-1])["scenes"]]
    said = json.loads((data / EXPORT_RECORD).read_text())["images"][scene]
    raw, res = data / "raw_images" / scene, data / "sfm_and_localization_results" / scene
    model = res / "scene_reconstruction" / "reference_sfm"
    rec = pycolmap.Reconstruction(str(model))
    mapping = sorted(p.name for p in (raw / "scene_reconstruction" / "images").iterdir())
    assert said["database"] and len(mapping) == said["mapping_images"] >= rec.num_reg_images() > 0
    assert sorted(parse_estimate(raw / "scene_reconstruction" / "img_name_to_colmap_Tcw.txt")) == mapping
    db = pycolmap.Database.open(str(model / "database.db"))
    for im in list(rec.images.values())[:20]:  # the database's keypoint i is the model's 2D point i
        xy = np.array([p.xy for p in im.points2D])
        np.testing.assert_allclose(np.asarray(db.read_keypoints(im.image_id))[:, :2], xy, atol=0.01)
        assert db.read_image(im.image_id).name == im.name
    db.close()
    a = ShardArrays(next(s for s in shard_dirs(root, load_version(root, name), "val")))
    agree = []
    for i in range(1, len(a.waypoints) + 1):
        poses = parse_estimate(raw / f"waypoint_{i}" / "img_name_to_colmap_Tcw.txt")
        images = sorted(p.name for p in (raw / f"waypoint_{i}" / "images").iterdir())
        assert images == sorted(f"{n}.png" for n in poses)  # match_and_localize.py's check_buffers
        found = parse_estimate(res / f"waypoint_{i}" / "scene_reconstruction" / "results.txt")
        errs = {ln.split()[0]: float(ln.split()[1]) for ln in (res / f"waypoint_{i}" / "scene_reconstruction" / "pose_errors.txt").read_text().splitlines()[1:]}
        assert set(found) <= set(poses)
        for n, (R, t) in found.items():  # an estimate is the pose its error in pose_errors.txt was measured from
            centre, truth = -R.T @ t, -poses[n][0].T @ poses[n][1]
            agree.append(np.isfinite(errs[n]) and abs(np.linalg.norm(centre - truth) - errs[n]) < 0.05)
    assert len(agree) > 0 and np.mean(agree) >= 0.9, np.mean(agree)
    assert said["agree_with_labels"] >= 0.9
    code, out, err = cli(["dataset", "import-actloc", str(data), "--root", str(tmp_path / "back"), "--name", "back", "--sparsity", "0,50", "--json"])
    assert code == 0, err[-2000:]
    assert json.loads(out.strip().splitlines()[-1])["levels"] == {scene: [0, 50]}
    (shard,) = shard_dirs(tmp_path / "back", load_version(tmp_path / "back", "back"))
    b = ShardArrays(shard)
    assert read_success(shard)["config"]["scene"] == scene
    ok = {x: (s.t_err[s.level_index(50), :, s.roll0] <= 0.25) & (s.r_err[s.level_index(50), :, s.roll0] <= 2.0) for x, s in (("ours", a), ("back", b))}
    assert (ok["ours"] == ok["back"]).mean() >= 0.9 and ok["back"].any()
    moved = tmp_path / "moved.glb"  # without the mesh there is nothing to render: named before anything is written
    src = pq.read_table(a.path / "scenes.parquet").column("source")[0].as_py()
    shutil.move(src, moved)
    try:
        code, _, err = cli(["dataset", "export", "--root", str(root), "--version", name, "--split", "val", "--images", "--out", str(tmp_path / "none")])
    finally:
        shutil.move(moved, src)
    assert code == 2 and "--images" in err and "mesh" in err and not (tmp_path / "none" / "raw_images").exists()


def test_a_waypoints_answer_does_not_depend_on_its_row(small_map):
    """predict seeds each waypoint's landmark subsample by its coordinates: alone, second in a file or in another batch,
    the same LocMap."""
    from model.methods.predict import Predictor

    p = Predictor(PRETRAINED, small_map[0])
    a, b = np.array([[1.0, 1.0, 1.2]]), np.array([[2.0, 1.5, 0.8]])
    alone = p(b)
    np.testing.assert_allclose(p(np.vstack([a, b]))[1], alone[0], atol=1e-6)  # up to a batch's float rounding
    np.testing.assert_allclose(p(np.vstack([a, a, b]), batch_size=2)[2], alone[0], atol=1e-6)


def test_sparsifying_an_imported_map_says_what_to_do_instead(small_map, tmp_path):
    from pipeline.labelling import sparsify

    import_colmap(small_map[0] / "colmap", tmp_path / "imported", write_model=True)
    with pytest.raises(InputError, match="imported from a COLMAP model") as e:
        sparsify.main(tmp_path / "imported", 50, tmp_path / "s50")
    assert "sfm_work/database.db" in str(e.value) and not (tmp_path / "s50").exists()


def test_an_export_at_a_sparsity_level_holds_that_levels_map_and_never_mixes_with_another(small_version, tmp_path):
    import pycolmap

    from flows.challenge import EXPORT_RECORD
    from storage.reader import ShardArrays
    from storage.versions import load_version, shard_dirs

    root, name = small_version
    data = tmp_path / "challenge"
    code, out, err = cli(["dataset", "export", "--root", str(root), "--version", name, "--split", "train", "--level", "50", "--out", str(data), "--json"])
    assert code == 0, err[-2000:]
    record = json.loads((data / EXPORT_RECORD).read_text())
    assert record["level"] == 50 and record["split"] == "train" and record["version"] == name
    for shard in shard_dirs(root, load_version(root, name), "train"):
        a = ShardArrays(shard)
        li, ci = a.subsets(50)
        rec = pycolmap.Reconstruction(str(data / "sfm_and_localization_results" / a.scene_id / "scene_reconstruction" / "reference_sfm"))
        full = pycolmap.Reconstruction(str(shard / "colmap"))
        assert rec.num_reg_images() == len(ci) < full.num_reg_images()
        assert 0 < rec.num_points3D() <= len(li) < full.num_points3D()
        assert set(rec.point3D_ids()) <= set(a.point3D_id[li].tolist())  # only the level's landmarks
    before = sorted(str(p.relative_to(data)) for p in data.rglob("*"))
    for args, what in ((["--split", "test"], "would mix them"), (["--split", "train", "--level", "0"], "would mix them")):
        code, _, err = cli(["dataset", "export", "--root", str(root), "--version", name, "--out", str(data), *args])
        assert code == 2 and what in err and "another --out" in err, err[-1500:]
    assert sorted(str(p.relative_to(data)) for p in data.rglob("*")) == before  # refused before anything was written
    code, _, err = cli(["dataset", "export", "--root", str(root), "--version", name, "--level", "7", "--out", str(tmp_path / "seven")])
    assert code == 2 and "--level" in err and "7" in err and not (tmp_path / "seven" / "raw_images").exists()
