"""Dataset store: shards, versions, verification, crash safety, concurrency, and the training reader."""

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from model.inputs import SampleConfig, VersionDataset, collate, model_inputs
from pipeline.contract import success
from pipeline.errors import InputError
from pipeline.maps.map_files import load_landmarks
from storage import versions
from storage.layout import SUCCESS, TMP_PREFIX
from storage.reader import list_shards, open_arrays, read_success
from storage.shards import write_shard

from .conftest import ROOT, actloc
from .conftest import other_scene as _other_scene

pytestmark = pytest.mark.slow
CFG = {"grid": [3, 6], "waypoints": 2}


def _inputs(small_map, small_labels):
    return small_map[0].parent / "scene.glb", small_map[0], small_labels


def test_shard_arrays_match_their_sources(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    d = write_shard(tmp_path, scene, map_dir, labels, CFG)
    doc = read_success(d)
    assert doc["counts"]["waypoints"] == 2 and doc["labels"]["viewpoints"] == 2 * 18
    assert doc["map"] == {"mapper": "triangulate", "mapper_reason": "map.sfm.mapper=triangulate"}  # what made the map, and why
    assert pq.read_table(d / "scenes.parquet").column("mapper").to_pylist() == ["triangulate"]
    assert json.loads((d / "features.json").read_text())["extractor"] == "opencv"
    g = open_arrays(d)
    np.testing.assert_array_equal(g["landmarks/xyz"][:], load_landmarks(map_dir)["xyz"])
    table = pq.read_table(sorted((labels / "viewpoints").glob("*.parquet")))
    vp = {k: table.column(k).to_numpy() for k in ("sparsity", "waypoint", "row", "col", "t_err_m")}
    k = np.flatnonzero((vp["sparsity"] == 50) & (vp["waypoint"] == 1) & (vp["row"] == 2) & (vp["col"] == 4))[0]
    assert g.attrs["levels"] == [0, 50]
    np.testing.assert_equal(g["viewpoints/t_err_m"][1, 1, 0, 2, 4], np.float32(vp["t_err_m"][k]))
    # the sparsified level indexes a subset of the full landmarks, exactly the sparsified map's
    sub = load_landmarks(labels / "maps" / "sparsity-50")
    np.testing.assert_array_equal(g["landmarks/xyz"][:][g["sparsity/50/landmark_index"][:]], sub["xyz"])
    # Parquet tables are queryable as they are
    assert pq.read_table(d / "viewpoints.parquet").num_rows == 2 * 18 * 2 and (d / "colmap" / "points3D.bin").exists()


def test_same_scene_twice_is_one_shard_and_config_changes_the_id(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    a = write_shard(tmp_path, scene, map_dir, labels, CFG)
    b = write_shard(tmp_path, scene, map_dir, labels, CFG)
    assert a == b and list_shards(tmp_path) == [a]
    c = write_shard(tmp_path, scene, map_dir, labels, {**CFG, "waypoints": 3})
    assert c != a and c.parent == a.parent


KILL = """
import os, shutil, signal, sys
from storage import shards
real = shutil.copytree
def die(*a, **k):  # the writer dies mid-shard, after the arrays and tables, before the COLMAP copy
    os.kill(os.getpid(), signal.SIGKILL)
shards.shutil.copytree = die
shards.write_shard(*sys.argv[1:5], {"grid": [3, 6], "waypoints": 2})
"""


def test_killed_writer_leaves_no_visible_shard_and_rerun_completes(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    r = subprocess.run([sys.executable, "-c", KILL, str(tmp_path), str(scene), str(map_dir), str(labels)], cwd=ROOT)
    assert r.returncode == -signal.SIGKILL
    leftovers = list(tmp_path.glob(f"scenes/*/{TMP_PREFIX}*"))
    assert len(leftovers) == 1 and list_shards(tmp_path) == []
    d = write_shard(tmp_path, scene, map_dir, labels, CFG)
    assert list_shards(tmp_path) == [d]
    versions.publish(tmp_path, "v1")
    removed = versions.gc(tmp_path, grace_s=0)
    assert removed == [str(leftovers[0])] and list_shards(tmp_path) == [d]


WRITE = """
import sys
from storage.shards import write_shard
print(write_shard(*sys.argv[1:5], {"grid": [3, 6], "waypoints": 2}, check_scene=False))
"""


def test_two_writers_at_once(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    scenes = [_other_scene(scene, tmp_path, k) for k in (1, 2)]
    procs = [
        subprocess.Popen([sys.executable, "-c", WRITE, str(tmp_path / "root"), str(s), str(map_dir), str(labels)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        for s in scenes
    ]
    outs = [p.communicate()[0].strip() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert sorted(str(p) for p in list_shards(tmp_path / "root")) == sorted(outs) and len(set(outs)) == 2


def test_versions_publish_show_diff_verify(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    shards = [write_shard(tmp_path, _other_scene(scene, tmp_path, k), map_dir, labels, CFG, check_scene=False) for k in range(4)]
    m = versions.publish(tmp_path, "v1", shards[:3], seed=3, notes="three scenes")
    assert sorted(sum(m["splits"].values(), [])) == sorted(e["scene_id"] for e in m["shards"])
    assert all(len(v) >= 1 for v in m["splits"].values())
    with pytest.raises(InputError, match="immutable"):
        versions.publish(tmp_path, "v1", shards)
    versions.publish(tmp_path, "v2", shards)
    s = versions.show(tmp_path, "v1")
    assert s["scenes"] == 3 and s["waypoints"] == 6 and s["viewpoints"] == 3 * 36 and "0.25m/2deg" in s["success_rate"]
    d = versions.diff(tmp_path, "v1", "v2")
    assert len(d["added"]) == 1 and d["removed"] == [] and d["changed"] == []
    assert versions.verify(tmp_path, "v1") == []
    # a flipped byte and a truncated file are named
    chunk = next(p for p in sorted((shards[0] / "arrays.zarr" / "landmarks" / "xyz").rglob("*")) if p.is_file() and p.name != "zarr.json")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    table = shards[1] / "viewpoints.parquet"
    table.write_bytes(table.read_bytes()[:-100])
    problems = versions.verify(tmp_path, "v1")
    assert any(str(chunk) in p for p in problems) and any(str(table) in p for p in problems) and len(problems) == 2
    # readers notice a shard whose _SUCCESS.json no longer matches the manifest
    success_file = shards[2] / SUCCESS
    success_file.write_text(success_file.read_text().replace('"viewpoints"', '"viewpoints" ', 1))
    sid = read_success(shards[2])["scene_id"]
    split = next(k for k, v in m["splits"].items() if sid in v)
    with pytest.raises(InputError, match="does not match version"):
        VersionDataset(tmp_path, "v1", split)


def test_newer_schema_is_refused(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    d = write_shard(tmp_path, scene, map_dir, labels, CFG)
    versions.publish(tmp_path, "v1")
    path = tmp_path / "versions" / "v1.json"
    m = json.loads(path.read_text())
    m["schema_version"] = 99
    os.chmod(path, 0o644)
    path.write_text(json.dumps(m))
    with pytest.raises(InputError, match="newer than this reader"):
        versions.load_version(tmp_path, "v1")
    doc = json.loads((d / SUCCESS).read_text())
    (d / SUCCESS).write_text(json.dumps({**doc, "schema_version": 99}))
    with pytest.raises(InputError, match="Upgrade actloc"):
        read_success(d)


def test_reader_sample_matches_the_arrays(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    d = write_shard(tmp_path, scene, map_dir, labels, CFG)
    versions.publish(tmp_path, "v1", split=(1.0, 0.0, 0.0))
    ds = VersionDataset(tmp_path, "v1", "train", SampleConfig(levels=(0, 50)))
    assert len(ds) == 2 * 2
    g = open_arrays(d)
    s = ds[3]  # waypoint 1 at level 50
    assert s["waypoint_index"] == 1 and s["level"] == 50
    li, ci = g["sparsity/50/landmark_index"][:], g["sparsity/50/camera_index"][:]
    x = g["waypoints/xyz"][1]
    lm, cams = model_inputs(
        g["landmarks/xyz"][:][li], g["landmarks/rgb"][:][li], g["landmarks/error"][:][li], g["cameras/center"][:][ci], g["cameras/qvec"][:][ci], x
    )
    np.testing.assert_array_equal(s["landmarks"].numpy(), lm)
    assert cams.shape == (len(ci), 7) and np.all(np.abs(s["landmarks"][:, :3].numpy()) <= [4, 4, 2])
    t, r = g["viewpoints/t_err_m"][1, 1, 0], g["viewpoints/r_err_deg"][1, 1, 0]
    np.testing.assert_array_equal(s["label"].numpy(), success(t, r, 0.25, 2.0))
    b = collate([ds[0], ds[3]])
    assert b["landmarks"].shape[0] == 2 and b["landmark_mask"].sum(1).tolist() == [len(ds[0]["landmarks"]), len(s["landmarks"])]
    assert b["label"].shape == (2, 3, 6) and b["label"].dtype == torch.bool
    dl = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate, num_workers=2)
    assert sum(len(x["scene_id"]) for x in dl) == len(ds)


def test_dataset_cli(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    root = tmp_path / "root"
    assert actloc("dataset", "write", "--root", root, "--scene", scene, "--map", map_dir, "--labels", labels, "--json").returncode == 0
    assert actloc("dataset", "publish", "--root", root, "--name", "v1", "--json").returncode == 0
    r = actloc("dataset", "show", "--root", root, "v1", "--json")
    d = json.loads(r.stdout)
    for key in ("name", "scenes", "waypoints", "viewpoints", "splits", "success_rate"):
        assert key in d
    assert json.loads(actloc("dataset", "ls", "--root", root, "--json").stdout)["versions"] == ["v1"]
    assert actloc("dataset", "verify", "--root", root, "v1").returncode == 0
    r = actloc("dataset", "publish", "--root", root, "--name", "v1")
    assert r.returncode == 2 and "immutable" in r.stderr


def test_reading_a_dataset_or_a_map_imports_no_pipeline_stage():
    heavy = {"pycolmap", "trimesh", "cv2", "moderngl"}
    for mod in ("model.inputs, storage.versions", "model.methods.methods, model.evaluation.evaluate", "model.methods.predict"):
        code = f"import sys, {mod}; print(','.join(sorted({heavy!r} & set(sys.modules))))"
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
        assert r.stdout.strip() == "", f"{mod} pulls in {r.stdout.strip()}"


def test_the_locmap_is_roll_zero_chosen_by_value(small_map, tmp_path):
    """Rolls are stored sorted: with (0, -90) the first stored roll is -90 degrees, and readers must not take it for roll 0."""
    from model.methods.methods import shard_levels as _levels
    from pipeline.geometry import Grid
    from pipeline.labelling import labels
    from pipeline.labelling.labels import LabelConfig
    from storage.reader import ShardArrays

    map_dir = small_map[0]
    scene = map_dir.parent / "scene.glb"
    out = tmp_path / "labels"
    labels.main(scene, map_dir, out, LabelConfig(waypoints=1, grid=Grid(3, 6), rolls=(0.0, -90.0), workers=1))
    d = write_shard(tmp_path / "root", scene, map_dir, out, {"rolls": [0, -90]})
    a = ShardArrays(d)
    assert a.rolls == [-90.0, 0.0] and a.roll0 == 1
    vp = pq.read_table(sorted((out / "viewpoints").glob("*.parquet")))
    col = {c: vp.column(c).to_numpy() for c in ("roll_deg", "row", "col", "t_err_m")}

    def grid_of(roll):
        m = col["roll_deg"] == roll
        order = np.lexsort((col["col"][m], col["row"][m]))
        return col["t_err_m"][m][order].astype(np.float32).reshape(3, 6)

    for roll in (0.0, -90.0):
        np.testing.assert_array_equal(a.t_err[0, 0, a.rolls.index(roll)], grid_of(roll))
    t0 = grid_of(0.0)
    assert not np.array_equal(t0, grid_of(-90.0), equal_nan=True), "the rolls' errors must differ for this test to tell them apart"
    np.testing.assert_array_equal(a.locmap_errors(0)[0][0], t0)
    [L] = list(_levels(d, (0,)))
    np.testing.assert_array_equal(L.t_err[0], t0)
    versions.publish(tmp_path / "root", "v1", split=(1.0, 0.0, 0.0))
    s = VersionDataset(tmp_path / "root", "v1", "train")[0]
    np.testing.assert_array_equal(s["t_err"].numpy(), t0)


def test_publish_with_a_given_split(small_map, small_labels, tmp_path):
    scene, map_dir, labels = _inputs(small_map, small_labels)
    shards = [write_shard(tmp_path, _other_scene(scene, tmp_path, k), map_dir, labels, CFG, check_scene=False) for k in range(3)]
    ids = [read_success(s)["scene_id"] for s in shards]
    m = versions.publish(tmp_path, "given", shards, splits={"train": ids[:1], "val": ids[1:2], "test": ids[2:]})
    assert m["splits"] == {"train": ids[:1], "val": ids[1:2], "test": ids[2:]}
    for bad in ({"train": ids[:2], "test": ids[1:]}, {"train": ids[:2]}, {"train": ids, "holdout": []}):
        with pytest.raises(InputError, match="exactly one"):
            versions.publish(tmp_path, "bad", shards, splits=bad)


def test_turning_the_map_about_the_waypoint_is_an_exact_yaw_shift():
    from model.inputs import rotate_map
    from pipeline.geometry import pose_from_view, quat_from_rotation, rotation_from_quat

    rng = np.random.default_rng(0)
    x = np.array([1.0, -2.0, 1.3])
    X = rng.uniform(-3, 3, (50, 3)) + x
    R, t = pose_from_view([4.0, 1.0, 1.5], 30.0, 10.0)  # a map camera away from the waypoint
    C = -R.T @ t
    theta = 3 * 20.0
    X2, C2, q2 = rotate_map(X, C[None], quat_from_rotation(R)[None], x, theta)
    R2 = rotation_from_quat(q2[0])
    np.testing.assert_allclose(R2 @ (X2 - C2[0]).T, R @ (X - C).T, atol=1e-9)  # the map camera sees the same points the same way
    for yaw, pitch in ((-180.0, 0.0), (40.0, 20.0), (100.0, -40.0)):  # a LocMap view at yaw sees in the turned world at yaw + theta
        Ra, ta = pose_from_view(x, yaw, pitch)
        Rb, tb = pose_from_view(x, yaw + theta, pitch)
        np.testing.assert_allclose((Rb @ X2.T).T + tb, (Ra @ X.T).T + ta, atol=1e-9)


def test_rotate_rolls_the_labels_with_the_map(small_version):
    root, name = small_version
    plain = VersionDataset(root, name, "train", SampleConfig(levels=(0,)))
    turned = VersionDataset(root, name, "train", SampleConfig(levels=(0,), rotate=True))
    shifts = set()
    for epoch in range(3):
        turned.set_epoch(epoch)
        for i in range(len(plain)):
            a, b = plain[i], turned[i]
            k = b["yaw_shift"]
            shifts.add(k)
            np.testing.assert_array_equal(b["label"].numpy(), np.roll(a["label"].numpy(), k, axis=1))
            np.testing.assert_array_equal(b["t_err"].numpy(), np.roll(a["t_err"].numpy(), k, axis=1))
            assert len(b["cameras"]) == len(a["cameras"])  # cameras are not cropped: the same ones, turned
            np.testing.assert_allclose(np.linalg.norm(b["cameras"][:, :2], axis=1), np.linalg.norm(a["cameras"][:, :2], axis=1), atol=1e-4)
    assert len(shifts) > 1


def test_a_lost_label_chunk_reads_as_a_failure_and_the_reader_refuses_the_shard(small_map, small_labels, tmp_path):
    import zarr

    from storage.reader import ShardArrays

    shard = write_shard(tmp_path, *_inputs(small_map, small_labels), CFG)
    (shard / "arrays.zarr" / "viewpoints" / "t_err_m" / "c" / "0" / "0" / "0" / "0" / "0").unlink()  # level 0, every waypoint
    raw = zarr.open_group(shard / "arrays.zarr", mode="r")["viewpoints/t_err_m"][:]  # what zarr alone reads
    assert np.isnan(raw[0, 0]).all(), "a missing label chunk must not read as 0 m error"
    with pytest.raises(InputError, match=r"is damaged: arrays viewpoints/t_err_m: .* is missing.*dataset verify"):
        ShardArrays(shard)
    with pytest.raises(InputError, match="is damaged"):
        open_arrays(shard)


def test_a_publish_that_fails_midway_leaves_no_manifest_and_can_be_retried(small_map, small_labels, tmp_path, monkeypatch, capsys):
    """A full disk (or a kill) while the manifest is written leaves nothing under the version's name."""
    from pipeline import atomic

    shard = write_shard(tmp_path, *_inputs(small_map, small_labels), CFG)
    real_fsync = os.fsync

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space") as e:
        versions.publish(tmp_path, "v1", [shard])
    assert e.value.filename == str(tmp_path / "versions" / "v1.json")  # the disk's error names no file: the write does
    from actloc.cli import main

    capsys.readouterr()
    assert main(["dataset", "publish", "--root", str(tmp_path), "--name", "v1", "--json"]) == 2  # not a traceback
    out, err = capsys.readouterr()
    assert f"error: {tmp_path / 'versions' / 'v1.json'}: cannot be used (No space left on device). Free space" in err
    assert json.loads(out)["input"] == str(tmp_path / "versions" / "v1.json")
    monkeypatch.setattr(atomic.os, "fsync", real_fsync)
    assert versions.list_versions(tmp_path) == [] and list((tmp_path / "versions").iterdir()) == []
    versions.publish(tmp_path, "v1", [shard])  # not "already published"
    assert versions.verify(tmp_path, "v1") == []
    with pytest.raises(InputError, match="immutable"):
        versions.publish(tmp_path, "v1", [shard])
    (tmp_path / "versions" / "v0.json").write_bytes(b"")  # what an older actloc's interrupted publish left
    with pytest.raises(InputError, match=r"v0.json: is damaged .*Move it aside"):
        versions.load_version(tmp_path, "v0")


def test_gc_deletes_nothing_while_a_build_holds_the_root(small_map, small_labels, tmp_path):
    """A running build's finished shards are unreferenced until it publishes: gc must not take them for leftovers."""
    from storage import leases

    shard = write_shard(tmp_path, *_inputs(small_map, small_labels), CFG)  # finished, not yet published
    with leases.hold(tmp_path, "build v9"):
        with pytest.raises(InputError, match=r"in use by a running build \(build v9"):
            versions.gc(tmp_path, grace_s=0)
        assert list_shards(tmp_path) == [shard]
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    import socket

    (tmp_path / "leases" / "dead.json").write_text(json.dumps({"what": "build", "host": socket.gethostname(), "pid": int(dead.stdout)}))
    assert versions.gc(tmp_path, grace_s=0) == [str(shard)]  # a dead holder's lease holds nothing
    assert not (tmp_path / "leases" / "dead.json").exists()


def test_dataset_diff_builds_tells_a_second_build_of_some_homes_from_a_changed_one(small_version, tmp_path, capsys):
    import json
    import shutil

    from storage.compare import compare

    root, _ = small_version
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(root, a)
    shutil.copytree(root, b)
    assert compare(a, b)
    one = sorted(b.glob("scenes/*/*/_SUCCESS.json"))[0]
    shutil.rmtree(one.parent.parent)  # b holds one home fewer: not the same build, but the same shards in common
    assert not compare(a, b) and compare(a, b, common=True)
    two = sorted(b.glob("scenes/*/*/_SUCCESS.json"))[0]
    doc = json.loads(two.read_text())
    f = next(k for k in doc["files"] if k.endswith(".parquet") and "scenes" not in k)
    doc["files"][f] = "0" * 64  # a label file that differs
    two.write_text(json.dumps(doc))
    assert not compare(a, b, common=True)
    assert "DIFFER" in capsys.readouterr().out
    # the command answers as diff and cmp do: 0 the same, 1 different, 2 not a build's root
    import subprocess
    import sys

    def diff(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "actloc", "dataset", "diff", "--builds", *args, "--json"], capture_output=True, text=True)

    same, changed, empty = diff(str(root), str(a)), diff(str(a), str(b), "--common"), diff(str(a), str(tmp_path / "none"))
    assert same.returncode == 0 and json.loads(same.stdout)["same"] is True
    assert changed.returncode == 1 and any("DIFFER" in line for line in json.loads(changed.stdout)["lines"])
    assert empty.returncode == 2 and "holds no shard" in empty.stderr
