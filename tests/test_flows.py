"""The build-dataset flow with real components: Prefect (test harness and a real server + worker), Dask
LocalClusters, real renders, real pycolmap maps and real shards, on 1-room procedural scenes."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from flows.config import apply_overrides, scene_configs, shard_config
from pipeline.errors import InputError
from pipeline.maps.mapping import MapConfig
from pipeline.scenes.mesh_sources import find_meshes
from storage.reader import ShardArrays, open_arrays
from storage.versions import load_version, show

from .conftest import ACTLOC, ROOT

TINY = dict(waypoints=4, mapping_points=8, grid=(3, 6), sparsity=(0, 50))  # 2 label chunks per scene
TINY_ARGS = ["--waypoints", "4", "--mapping-points", "8", "--grid", "3", "6", "--sparsity", "0,50"]


@pytest.fixture(scope="session")
def mesh_dir(tmp_path_factory) -> Path:
    """Two good 1-room scenes and one corrupt mesh."""
    from pipeline.scenes import scenegen
    from pipeline.scenes.scenegen import SceneConfig

    d = tmp_path_factory.mktemp("meshes")
    for seed in (0, 1):
        scenegen.main(SceneConfig(seed=seed, rooms=1), d / f"room{seed}.glb")
    (d / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00" + os.urandom(200))
    return d


@pytest.fixture(scope="session")
def clean_build(tmp_path_factory, mesh_dir, harness):
    """One uninterrupted build of the mesh folder, on an existing Dask scheduler (a LocalCluster of 2 workers)."""
    from distributed import Client, LocalCluster, get_task_stream

    from flows.build import build_dataset

    root = tmp_path_factory.mktemp("clean")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, Client(cluster) as client:
        with get_task_stream(client) as ts:
            report = build_dataset(root=str(root), meshes=str(mesh_dir), version="v1", scheduler=cluster.scheduler_address, **TINY)
        workers = {t["worker"] for t in ts.data}
    return root, report, workers


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    """A real Prefect server on a free loopback port, deployments from prefect.yaml, a process worker."""
    from flows import server as srv

    home = tmp_path_factory.mktemp("prefect-home")
    state = srv.start(home, port=0)
    env = os.environ | srv.prefect_env(home, state["api_url"])
    yield state, env
    srv.stop(home)


def _shard_data(shard: Path) -> dict:
    g = open_arrays(shard)
    out = {f"viewpoints/{k}": np.asarray(g["viewpoints"][k][...]) for k in ("t_err_m", "r_err_deg", "status", "n_inliers")}
    out["landmarks/xyz"] = np.asarray(g["landmarks"]["xyz"][...])
    out["waypoints/xyz"] = np.asarray(g["waypoints"]["xyz"][...])
    vp = pq.read_table(shard / "viewpoints.parquet")
    out["parquet"] = np.column_stack([np.nan_to_num(vp.column(c).to_numpy()) for c in ("waypoint", "row", "col", "sparsity", "t_err_m", "r_err_deg")])
    return out


def _assert_same_version(root_a: Path, root_b: Path, name: str) -> None:
    a, b = load_version(root_a, name), load_version(root_b, name)
    assert [(e["scene_id"], e["shard_id"]) for e in a["shards"]] == [(e["scene_id"], e["shard_id"]) for e in b["shards"]]
    for ea, eb in zip(a["shards"], b["shards"], strict=True):
        da, db = _shard_data(root_a / ea["path"]), _shard_data(root_b / eb["path"])
        for k in da:
            np.testing.assert_array_equal(da[k], db[k], err_msg=k)


# --------------------------------------------------------------------------------------------- fast unit
def test_overrides_apply_and_name_bad_keys():
    cfg = apply_overrides(MapConfig(), {"capture": {"points": 5}, "sfm": {"max_features": 1024}})
    assert cfg.capture.points == 5 and cfg.sfm.max_features == 1024 and cfg.capture.yaw_steps == MapConfig().capture.yaw_steps
    with pytest.raises(InputError, match=r"overrides\.capture\.pointz.*Use one of: .*points"):
        apply_overrides(MapConfig(), {"capture": {"pointz": 5}}, "overrides")
    with pytest.raises(InputError, match="overrides.sfmm"):
        scene_configs(0, 8, 4, [0], [3, 6], "auto", 1.0, {"sfmm": {}})


def test_a_presets_overrides_reach_the_map_config_and_the_command_line_wins_key_by_key():
    from flows.config import deep_merge
    from flows.presets import get

    real = get("realhomes").overrides
    merged = deep_merge(real, {"map": {"capture": {"points": 30}}, "labels": {"chunk": 3}})
    m, lab, _ = scene_configs(0, 24, 4, [0], [3, 6], "auto", 1.0, merged)
    assert m.capture.area_per_point_m2 == 1.0 and m.capture.points == 30 and lab.chunk == 3
    m, _, _ = scene_configs(0, 24, 4, [0], [3, 6], "auto", 1.0, deep_merge(real, {"map": {"capture": {"area_per_point_m2": 4.0}}}))
    assert m.capture.area_per_point_m2 == 4.0 and get("default").overrides == {}


def test_shard_address_ignores_runtime_settings_only():
    base = shard_config(*scene_configs(0, 8, 4, [0, 50], [3, 6], "auto", 1.0, None))
    more_workers = shard_config(*scene_configs(0, 8, 4, [0, 50], [3, 6], "auto", 1.0, {"labels": {"workers": 7, "chunk": 3}}))
    more_waypoints = shard_config(*scene_configs(0, 8, 5, [0, 50], [3, 6], "auto", 1.0, None))
    stricter_gate = shard_config(*scene_configs(0, 8, 4, [0, 50], [3, 6], "auto", 1.0, {"map": {"sfm": {"min_landmarks": 900}}}))
    more_features = shard_config(*scene_configs(0, 8, 4, [0, 50], [3, 6], "auto", 1.0, {"map": {"sfm": {"max_features": 1024}}}))
    assert base == more_workers == stricter_gate  # a gate decides whether a map is kept, not what it holds
    assert base != more_waypoints and base != more_features
    assert "num_threads" not in json.dumps(base)


def test_only_unexpected_errors_are_retried():
    from prefect.states import Failed

    from flows.dag import _transient
    from pipeline.errors import StageFailed

    assert not _transient(None, None, Failed(data=InputError("x.glb", "cannot be read", "Fix it.")))
    assert not _transient(None, None, Failed(data=StageFailed("sfm", "below the gate")))
    assert _transient(None, None, Failed(data=OSError("EGL context lost")))


def test_a_build_opens_scenes_in_order_and_a_few_at_a_time():
    """One more open scene than threads: the build finishes homes in order instead of mapping them all first."""
    from flows.build import scenes_to_open
    from flows.dag import SceneRun

    todo = [SceneRun(f"{i:03d}-s{i}", {}) for i in range(6)]
    assert [s.label for s in scenes_to_open(todo, 3)] == ["000-s0", "001-s1", "002-s2"]
    for s in todo[:3]:
        s.tasks = 1  # started
    assert scenes_to_open(todo, 3) == []  # three open: none more
    todo[1].status = "skipped"  # its shard existed
    todo[2].status = "failed"
    assert [s.label for s in scenes_to_open(todo, 3)] == ["003-s3", "004-s4"]  # the next in order, as many as ended
    todo[0].status = "ok"
    assert [s.label for s in scenes_to_open(todo, 1)] == ["003-s3"]


def test_a_homes_views_are_described_beside_its_map_and_its_chunks_wait_for_both():
    """The DAG as the driver walks it: waypoints and their views need the scene alone, so they start with the map;
    a chunk starts once the levels and every describe task have returned; finish once every chunk has."""
    from flows import dag

    s = dag.SceneRun("000-s", {})
    s.map_cfg, s.label_cfg, s.path_cfg = scene_configs(0, 8, 4, [0, 50], [3, 6], "auto", 1.0, None)
    s.work, s.path = Path("/w"), "/scene.glb"

    def names(batches):
        return [(st.name, len(kws)) for st, kws in batches]

    def returned(stage: str, res):  # as the driver settles a task: the scene keeps its result, then what follows
        st = dag.BY_NAME[stage]
        st.keep(s, res)
        return dag.following(s, st, res)

    assert names(dag.start(s)) == [("prepare", 1)]
    assert names(dag.following(s, dag.BY_NAME["prepare"], None)) == [("map", 1), ("waypoints", 1)]  # its keep needs a root
    describes = returned("waypoints", {"chunks": [0, 1, 2], "seconds": 1.0})
    assert names(describes) == [("describe", 3)] and s.chunks == [0, 1, 2]
    kw = describes[0][1][0]
    assert kw["features"] == s.map_cfg.sfm.features and kw["intrinsics"] == s.map_cfg.capture.intrinsics
    assert names(returned("describe", {})) == []
    assert names(returned("map", {})) == [("levels", 1)]
    assert names(returned("describe", {})) == []  # a describe task still out
    chunks = returned("levels", {"map_dirs": {0: "/w/map", 50: "/w/labels/maps/sparsity-50"}})
    assert names(chunks) == []  # the levels are in, the last describe task is not
    chunks = returned("describe", {})
    assert names(chunks) == [("chunk", 3)] and chunks[0][1][2]["map_dirs"] == s.map_dirs and chunks[0][1][2]["chunk_id"] == 2
    assert names(returned("chunk", {})) == [] and names(returned("chunk", {})) == []  # a chunk still out
    assert names(returned("chunk", {})) == [("finish", 1)]


def test_find_meshes(tmp_path):
    (tmp_path / "a").mkdir()
    for name in ("a/x.glb", "a/y.OBJ", "z.ply", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    assert [p.name for p in find_meshes(str(tmp_path))] == ["x.glb", "y.OBJ", "z.ply"]
    assert [p.name for p in find_meshes(str(tmp_path / "a" / "*.glb"))] == ["x.glb"]
    with pytest.raises(InputError, match="matches no mesh files"):
        find_meshes(str(tmp_path / "nothing-*.glb"))


def test_find_meshes_skips_semantic_and_basis_duplicates_and_names_scenes_apart(tmp_path):
    from pipeline.scenes.mesh_sources import mesh_labels

    names = [
        "hm3d/00800-TEEsavR23oF/TEEsavR23oF.glb",
        "hm3d/00800-TEEsavR23oF/TEEsavR23oF.basis.glb",  # the same home with Basis textures
        "hm3d/00800-TEEsavR23oF/TEEsavR23oF.semantic.glb",  # objects coloured by label
        "hm3d/00801-HaxA7YrQdEC/HaxA7YrQdEC.basis.glb",  # only the Basis file: kept, and its load will say why it fails
        "replica/room_0/mesh.ply",
        "replica/room_0/habitat/mesh_semantic.ply",
        "replica/room_0/habitat/mesh_preseg_semantic.ply",
        "replica/room_1/mesh.ply",
    ]
    for name in names:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x")
    found = find_meshes(str(tmp_path))
    assert [str(p.relative_to(tmp_path)) for p in found] == [names[0], names[3], names[4], names[7]]
    assert mesh_labels(found) == ["TEEsavR23oF", "HaxA7YrQdEC", "room_0-mesh", "room_1-mesh"]
    assert find_meshes(str(tmp_path / names[2])) == [tmp_path / names[2]]  # named on its own: taken as it is
    with pytest.raises(InputError, match="only semantic"):
        find_meshes(str(tmp_path / "replica/room_0/habitat"))


def test_cli_set_parses_nested_overrides():
    from actloc.commands.build import parse_overrides as _overrides

    assert _overrides(["map.capture.points=20", "labels.localize.device=cpu", "labels.rolls=[0, 90]"]) == {
        "map": {"capture": {"points": 20}},
        "labels": {"localize": {"device": "cpu"}, "rolls": [0, 90]},
    }


def test_prefect_yaml_declares_the_deployments():
    doc = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    deps = {(d["entrypoint"], d["name"]): d for d in doc["deployments"]}
    assert {("flows.build.build_dataset", "default"), ("flows.build.build_dataset", "from-meshes"), ("flows.train.train_model", "default")} <= set(deps)
    assert all(d["work_pool"]["name"] == "actloc-process" for d in deps.values())
    assert "meshes" in deps[("flows.build.build_dataset", "from-meshes")]["parameters"]
    from flows.build import build_dataset
    from flows.train import train_model

    assert build_dataset.name == "build-dataset" and train_model.name == "train"  # deployment names are flow/deployment


# ------------------------------------------------------------------------------------- flows (slow, real)
@pytest.mark.slow
def test_build_isolates_a_corrupt_mesh_and_fans_out_over_dask(clean_build, mesh_dir):
    root, report, workers = clean_build
    assert report["ok"] == 2 and report["skipped"] == 0
    [bad] = report["failed"]
    assert bad["source"].endswith("broken.glb") and bad["stage"] == "map" and "broken.glb" in bad["reason"]
    assert len(workers) == 2, "the scenes' tasks should run on both Dask workers"
    m = load_version(root, "v1")
    assert len(m["shards"]) == 2 and "broken.glb" in m["notes"]
    s = show(root, "v1")
    assert s["waypoints"] == 8 and s["viewpoints"] == 8 * 18
    assert 0.0 < s["success_rate"]["0.25m/2deg"] < 1.0 and s["upper_bound"]["0.25m/2deg"] > 0
    assert not (root / "work").exists() or not any((root / "work").iterdir()), "work folders are removed once their shard is written"
    assert list((root / "builds").glob("*-v1.json"))


@pytest.mark.slow
def test_build_writes_progress_and_summary_artifacts(clean_build):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["build-summary", "build-progress"])))
    by_key = {a.key: a for a in arts}
    assert {"build-summary", "build-progress"} <= set(by_key)
    md = by_key["build-summary"].data
    assert "Failed scenes" in md and "broken.glb" in md and "| 0.25m/2deg |" in md
    assert float(by_key["build-progress"].data) == 100.0


@pytest.mark.slow
def test_rerun_of_a_finished_build_skips_every_scene(clean_build, mesh_dir):
    from flows.build import build_dataset

    root, first, _ = clean_build
    again = build_dataset(root=str(root), meshes=str(mesh_dir), version="v1", workers=1, **TINY)
    assert again["skipped"] == 2 and again["ok"] == 0 and len(again["failed"]) == 1
    assert again["version"] == "v1"  # the same version, found rather than refused


@pytest.mark.slow
def test_failure_policy(tmp_path, harness):
    from flows.build import BuildFailed, build_dataset

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(BuildFailed, match="1 of 1 scenes failed") as e:
        build_dataset(root=str(tmp_path / "r"), meshes=str(bad), workers=1, **TINY)
    assert e.value.report["version"] is None and e.value.report["failed"][0]["stage"] == "map"
    r = build_dataset(root=str(tmp_path / "r"), meshes=str(bad), workers=1, fail_if="never", **TINY)
    assert r["version"] is None and len(r["failed"]) == 1
    with pytest.raises(InputError, match="fail_if"):
        build_dataset(root=str(tmp_path / "r"), meshes=str(bad), fail_if="sometimes", **TINY)


@pytest.fixture(scope="module")
def path_build(tmp_path_factory, harness, mesh_dir):
    """Both good rooms built with one OMPL path each (sparsely resampled: a room is small), published with room1 to
    train on and room0 held out."""
    from flows.build import build_dataset
    from storage.versions import publish

    root = tmp_path_factory.mktemp("paths")
    over = {"paths": {"spacing_m": 0.5, "min_length_m": 1.0}}
    r = build_dataset(root=str(root), meshes=str(mesh_dir / "room*.glb"), workers=2, paths=1, overrides=over, **TINY)
    shards = {s["scene"].split("-", 1)[1]: s for s in r["per_scene"]}
    splits = {"train": [shards["room1"]["scene_id"]], "test": [shards["room0"]["scene_id"]]}
    publish(root, "held-out", [Path(s["shard"]) for s in shards.values()], splits=splits)
    return root, r, shards


def test_a_build_with_paths_labels_every_path_waypoint(path_build, clean_build):
    root, r, shards = path_build
    assert r["ok"] == 2, r["failed"]
    shard = Path(shards["room0"]["shard"])
    a = ShardArrays(shard)
    p = a.paths
    assert a.has_paths and len(p["xyz"]) >= 3 and set(p["path"]) == {0} and list(p["step"]) == list(range(len(p["xyz"])))
    step = np.linalg.norm(np.diff(p["xyz"], axis=0), axis=1)
    assert np.all(step <= 0.5 + 1e-5) and np.allclose(step[:-1], 0.5, atol=0.05)
    for level in (0, 50):
        t, rot = a.path_errors(level)
        assert t.shape == (len(p["xyz"]), 3, 6) and np.isfinite(t).any()  # every cell of every path waypoint labelled
    status = open_arrays(shard)["path_viewpoints/status"][...]
    assert (status >= 0).all()
    no_paths = next(s for s in clean_build[1]["per_scene"] if s["scene"].endswith("room0"))
    assert no_paths["scene_id"] == a.scene_id and Path(no_paths["shard"]).name != shard.name  # paths address another shard
    assert not ShardArrays(Path(no_paths["shard"])).has_paths


def test_plan_evaluate_scores_every_planner_by_lookup(path_build, tmp_path):
    from model import train

    from .conftest import actloc

    root, _, shards = path_build
    cfg = train.TrainConfig(root=str(root), version="held-out", size="tiny", epochs=1, levels=(0,), registry=str(tmp_path / "models"), val_split="train")
    ckpt = train.main(cfg)["checkpoint"]
    p = actloc("plan", "evaluate", "--root", str(root), "--version", "held-out", "--model", ckpt, "--levels", "0,50", "--out", str(tmp_path / "rep"), "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    n = len(ShardArrays(Path(shards["room0"]["shard"])).paths["xyz"])
    assert res["paths"] == 1 and res["frames"] == 2 * n  # room0's path at two sparsity levels
    m = res["methods"]
    local = {f"{r}_local" for r in ("lwl", "lwl_0.25m2deg", "fif", "max_visibility", "matchable", "gbdt", "prior")}  # each method's local planner
    assert set(m) == {"actloc_dp", "actloc_greedy", "actloc_mahalanobis", "forward_facing", "oracle"} | local
    for name, v in m.items():
        assert v["success"]["0.25m/2deg/30deg"] <= m["oracle"]["success"]["0.25m/2deg/30deg"] + 1e-9, name
        assert v["success"]["0.25m/2deg/30deg"] <= v["success"]["5m/10deg"] + 1e-9, name
    assert set(res["paired"]) == set(m) - {"actloc_dp"}
    assert (tmp_path / "rep" / "plan_report.md").exists() and list((tmp_path / "rep").glob("topdown_*.png"))
    measured = json.loads((tmp_path / "rep" / "plan_results.json").read_text())
    assert measured["lwl_budget_views"] >= 1 and not measured["lwl_budget_given"]
    # a fixed budget (the report then repeats on any machine) is obeyed and said
    p = actloc("plan", "evaluate", "--root", str(root), "--version", "held-out", "--model", ckpt, "--lwl-budget-views", "1", "--out", str(tmp_path / "one"))
    assert p.returncode == 0, p.stderr
    one = json.loads((tmp_path / "one" / "plan_results.json").read_text())
    assert one["lwl_budget_views"] == 1 and one["lwl_budget_given"] and "at most 1 views" in (tmp_path / "one" / "plan_report.md").read_text()


def test_a_registered_method_is_scored_by_both_evaluations(path_build, tmp_path, monkeypatch):
    """Adding a method is one registry entry: a toy that always looks up (the top row, tied) shows in `actloc evaluate`
    with the success its tied cells earn, and in `actloc plan evaluate` as a local planner."""
    from model import train
    from model.methods import methods as M
    from pipeline.contract import success

    from .test_inputs import cli

    class LookUp(M.Method):
        sees = "nothing: it always looks up"

        def score(self, L, w):
            g = np.zeros((L.grid.rows, L.grid.cols))
            g[0] = 1.0
            return {self.name: g}

    monkeypatch.setitem(M.REGISTRY, "look_up", LookUp)
    monkeypatch.setattr(LookUp, "name", "look_up")
    root, _, shards = path_build
    cfg = train.TrainConfig(root=str(root), version="held-out", size="tiny", epochs=1, levels=(0,), registry=str(tmp_path / "models"), val_split="train")
    ckpt = train.main(cfg)["checkpoint"]
    code, out, err = cli(["evaluate", "--root", str(root), "--version", "held-out", "--model", ckpt, "--levels", "0", "--lwl-epochs", "1",
                          "--out", str(tmp_path / "rep"), "--json"])  # fmt: skip
    assert code == 0, err[-2000:]
    res = json.loads(out.strip().splitlines()[-1])
    t, r = ShardArrays(Path(shards["room0"]["shard"])).locmap_errors(0)
    expect = success(t[:, 0], r[:, 0], 0.25, 2.0).mean()  # the top row's cells, tied: the share of them that localize
    assert res["methods"]["look_up"]["0.25m/2deg"] == pytest.approx(expect) and "look_up" in res["paired"]
    assert "- look_up: nothing: it always looks up." in (Path(res["report"]) / "report.md").read_text()
    code, out, err = cli(["plan", "evaluate", "--root", str(root), "--version", "held-out", "--model", ckpt, "--levels", "0",
                          "--lwl-epochs", "1", "--lwl-budget-views", "3", "--count-weight", "16", "--out", str(tmp_path / "plan"), "--json"])  # fmt: skip
    assert code == 0, err[-2000:]
    assert json.loads(out.strip().splitlines()[-1])["config"]["count_weight"] == 16.0
    plan = json.loads(out.strip().splitlines()[-1])["methods"]
    assert "look_up_local" in plan and plan["look_up_local"]["success"]["5m/10deg"] <= plan["oracle"]["success"]["5m/10deg"]


@pytest.mark.slow
def test_killed_build_resumes_and_equals_a_clean_build(tmp_path, server, mesh_dir, clean_build):
    _, env = server
    root = tmp_path / "root"
    cmd = [*ACTLOC, "build", "--root", str(root), "--meshes", str(mesh_dir), "--version", "v1", *TINY_ARGS, "--keep-work", "--json"]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 400

    def recorded(task: str) -> int:  # results Prefect has persisted (its cache): a stage counts as done only from here on
        return len(list((root / ".prefect-cache").glob(f"{task}-*")))

    while recorded("build-map") < 2 or recorded("sample-waypoints") < 2 or not list(root.glob("work/*/labels/viewpoints/chunk-*.parquet")):
        assert p.poll() is None, "the build ended before it could be killed"
        assert time.monotonic() < deadline, "no label chunk appeared in time"
        time.sleep(0.2)
    # mid-labels, a hard kill of everything: the command, the build under it (its own process group, see
    # actloc/lifeline.py), Prefect's temporary server and the Dask workers; resume only once all are gone
    procs = _descendants(p.pid) | {p.pid}
    for q in procs:
        with contextlib.suppress(ProcessLookupError):
            os.kill(q, signal.SIGKILL)
    p.wait()
    gone = time.monotonic() + 60
    while any(_alive(q) for q in procs):
        assert time.monotonic() < gone, "killed processes did not go away"
        time.sleep(0.2)
    done = {f: f.stat().st_mtime_ns for f in root.glob("work/*/labels/viewpoints/chunk-*.parquet")}
    maps = {f: f.stat().st_mtime_ns for f in root.glob("work/*/map/summary.json")}
    assert len(maps) == 2 and done
    finished = len(list(root.glob("scenes/*/*/_SUCCESS.json")))
    assert finished < 2, "killed too late: both scenes were finished"

    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["ok"] + report["skipped"] == 2
    assert report["skipped"] == finished  # a scene whose shard was written is skipped, not recomputed
    assert report["cached_tasks"] >= 2 * (2 - finished), "maps and label plans of the killed build are reused from Prefect's cache"
    assert {f: f.stat().st_mtime_ns for f in maps} == maps, "a finished map was rebuilt"
    assert {f: f.stat().st_mtime_ns for f in done} == done, "a finished label chunk was redone"
    _assert_same_version(clean_build[0], root, "v1")


@pytest.mark.slow
def test_deployment_run_on_a_real_server_and_worker(tmp_path, server):
    _, env = server
    root = tmp_path / "ds"
    prefect = str(Path(sys.executable).with_name("prefect"))
    params = {"root": str(root), "scenes": 1, "rooms": 1, "first_seed": 5, "waypoints": 2, "mapping_points": 8, "grid": [3, 6], "version": "e2e"}
    args = [prefect, "deployment", "run", "build-dataset/default", "--watch", "--watch-timeout", "500"]
    for k, v in params.items():
        args += ["--param", f"{k}={json.dumps(v) if not isinstance(v, str) else v}"]
    out = subprocess.run(args, env=env, cwd=ROOT, capture_output=True, text=True, timeout=560)
    assert out.returncode == 0 and "Completed" in out.stdout, out.stdout[-3000:] + out.stderr[-2000:]
    shown = json.loads(subprocess.run([*ACTLOC, "dataset", "show", "--root", str(root), "e2e", "--json"], capture_output=True, text=True).stdout)
    assert shown["scenes"] == 1 and shown["viewpoints"] == 2 * 18
    listed = subprocess.run([prefect, "deployment", "ls"], env=env | {"COLUMNS": "200"}, capture_output=True, text=True).stdout
    assert {"build-dataset/default", "build-dataset/from-meshes", "train/default", "evaluate/nightly"} <= {w for w in listed.split() if "/" in w}


@pytest.mark.slow
def test_server_stop_kills_what_start_started(tmp_path):
    from flows import server as srv

    state = srv.start(tmp_path / "home", port=0, deploy=False)
    assert srv.status(tmp_path / "home")["running"]
    with pytest.raises(InputError, match="already runs a Prefect server"):
        srv.start(tmp_path / "home", port=0, deploy=False)
    assert set(srv.stop(tmp_path / "home")["stopped"]) == {"server", "worker"}
    for pid in (state["server_pid"], state["worker_pid"]):
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert not srv.status(tmp_path / "home")["running"]


def test_server_stop_returns_when_a_process_that_ignores_term_is_gone(tmp_path):
    """A server slow to stop (here one that ignores SIGTERM) is killed and reaped before `stop` returns."""
    from flows import server as srv

    code = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(120)"
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, start_new_session=True)
    assert p.stdout.readline().strip() == "up"  # SIGTERM is ignored from here on
    home = tmp_path / "home"
    home.mkdir()
    (home / "services.json").write_text(json.dumps({"server_pid": p.pid, "worker_pid": None, "api_url": "http://127.0.0.1:9/api"}))
    assert srv.stop(home, timeout_s=1.0)["stopped"] == ["server"]
    with pytest.raises(ProcessLookupError):
        os.kill(p.pid, 0)


# ------------------------------------------------------------------------------------- fail, don't hang
BLOCK_FLOWS = """
import sys
sys.modules["flows.dag"] = None  # this worker cannot import the tasks' module: they cannot even be unpickled
"""


@pytest.mark.slow
def test_a_task_no_worker_can_start_fails_its_scene_instead_of_hanging(tmp_path, harness, mesh_dir, monkeypatch):
    from distributed import LocalCluster

    from flows import build
    from flows.build import BuildFailed, build_dataset

    monkeypatch.setattr(build, "START_TIMEOUT_S", 10.0)
    block = tmp_path / "block_flows.py"
    block.write_text(BLOCK_FLOWS)
    t0 = time.monotonic()
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None, preload=[str(block)]) as cluster:
        with pytest.raises(BuildFailed) as e:
            build_dataset(root=str(tmp_path / "r"), meshes=str(mesh_dir / "room0.glb"), scheduler=cluster.scheduler_address, **TINY)
    [f] = e.value.report["failed"]
    assert f["stage"] == "prepare" and "could not start on a Dask worker" in f["reason"], f
    assert time.monotonic() - t0 < 120


CRASH_CHUNKS = """
import os
import time
from pathlib import Path

from pipeline.labelling import labels

_real = labels.__dict__.setdefault("_unpatched_label_chunk", labels.label_chunk)  # Dask may run a preload twice
_deaths = Path(os.environ["ACTLOC_TEST_DEATHS"])
if any(_deaths.glob("chunk*")) and not (_deaths / "slow").exists() and not labels.__dict__.get("_slept"):
    # the first workers started after a death register late, as on a loaded machine: past the 15 s after which a
    # LocalCluster closes a lost worker's nanny by default (the build must keep it, or it runs on with no worker)
    labels._slept = True
    time.sleep(20)
    (_deaths / "slow").touch()


def label_chunk(scene_path, map_dirs, out, chunk_id, cfg=labels.LabelConfig()):
    marker = Path(os.environ["ACTLOC_TEST_DEATHS"]) / f"chunk{chunk_id}"
    tries = int(marker.read_text()) if marker.exists() else 0
    marker.write_text(str(tries + 1))
    if chunk_id == 0 or tries == 0:  # chunk 0 kills every worker that runs it; chunk 1 only the first
        os.abort()
    return _real(scene_path, map_dirs, out, chunk_id, cfg)


labels.label_chunk = label_chunk
"""


@pytest.mark.slow
def test_a_worker_death_is_retried_and_a_scene_that_keeps_killing_workers_fails_naming_the_signal(tmp_path, harness, mesh_dir, monkeypatch):
    import dask

    from flows.build import BuildFailed, build_dataset

    (tmp_path / "deaths").mkdir()
    monkeypatch.setenv("ACTLOC_TEST_DEATHS", str(tmp_path / "deaths"))
    crash = tmp_path / "crash_chunks.py"
    crash.write_text(CRASH_CHUNKS)
    with dask.config.set({"distributed.worker.preload": [str(crash)]}):  # the build's own LocalCluster of 2 workers
        with pytest.raises(BuildFailed) as e:
            build_dataset(root=str(tmp_path / "r"), meshes=str(mesh_dir / "room0.glb"), workers=2, **TINY)
    [f] = e.value.report["failed"]
    assert f["stage"] == "chunk" and "every Dask worker that ran it died" in f["reason"] and "SIGABRT" in f["reason"], f
    # run again after its worker died (and once more if a later death took the worker holding its finished result
    # before the driver read it: Dask recomputes a lost result, so the count is at least 2, not exactly 2)
    assert int((tmp_path / "deaths" / "chunk1").read_text()) >= 2, "the chunk whose first worker died was not run again"
    assert int((tmp_path / "deaths" / "chunk0").read_text()) >= 2
    assert (tmp_path / "deaths" / "slow").exists(), "no worker came back after the slow restart"


def test_stage_timeouts_grow_with_the_work():
    from flows.build import stage_timeouts

    small = stage_timeouts(*scene_configs(0, 8, 4, [0], [3, 6], "auto", 1.0, None))
    big = stage_timeouts(*scene_configs(0, 32, 4, [0, 30, 60], [12, 36], "auto", 1.0, None))
    assert big["map"] > small["map"] and big["chunk"] > small["chunk"] and all(v > 0 for v in small.values())


def _descendants(pid: int) -> set[int]:
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killing_actloc_build_leaves_no_process_behind(tmp_path, mesh_dir, sig):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_API")} | {"PREFECT_HOME": str(tmp_path / "ph")}
    root = tmp_path / "root"
    cmd = [*ACTLOC, "build", "--root", str(root), "--meshes", str(mesh_dir / "room0.glb"), *TINY_ARGS]
    p = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    seen: set[int] = set()
    while not list(root.glob("work/*/map/capture/images/*.png")):  # running: Prefect's temporary server and Dask workers are up
        assert p.poll() is None and time.monotonic() < deadline, "the build ended or stalled before it could be killed"
        seen |= _descendants(p.pid)
        time.sleep(0.2)
    seen |= _descendants(p.pid)
    assert len(seen) >= 3, "expected the build, Prefect's server and Dask processes under the command"
    os.kill(p.pid, sig)  # the command only, as `kill` or a closed terminal would
    p.wait()
    deadline = time.monotonic() + 60
    while any(_alive(q) for q in seen) and time.monotonic() < deadline:
        time.sleep(0.5)
    left = [q for q in seen if _alive(q)]
    assert not left, f"left behind: {[(Path('/proc') / str(q) / 'cmdline').read_text().replace(chr(0), ' ')[:120] for q in left]}"


@pytest.mark.integration  # a real Dask cluster, 12 s of sleeping tasks
def test_a_timeout_counts_from_when_a_worker_takes_the_task_not_from_the_queue():
    from distributed import Client, LocalCluster

    from flows.watch import Watch

    class Job:  # what Watch reads of a PrefectDaskFuture
        def __init__(self, f):
            self.wrapped_future = f

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, Client(cluster) as client:
        queued = [Job(client.submit(time.sleep, 1.0, pure=False)) for _ in range(4)]  # the last waits ~3 s, then runs 1 s
        stuck = Job(client.submit(time.sleep, 8.0, pure=False))
        jobs = {j: (None, "chunk", 2.5) for j in [*queued, stuck]}
        watch = Watch(type("Runner", (), {"client": client})(), start_timeout_s=60.0)
        settled = []
        while jobs:
            j = watch.next(jobs, poll_s=0.05)
            jobs.pop(j)
            settled.append((j, watch.reason(j, "chunk", 2.5)))
    assert all(reason is None for j, reason in settled if j in queued)  # queued 3 s, yet none ran past 2.5 s
    [why] = [reason for j, reason in settled if j is stuck]
    assert why and "ran past its 2 s timeout" in why


def test_deaths_say_when_no_nanny_could_be_asked():
    """A nanny answers only while its worker is registered: with none back, "no nanny logged a death" would be false."""
    from distributed import Client, LocalCluster

    from flows.watch import Watch

    with LocalCluster(n_workers=0, processes=True, dashboard_address=None) as cluster, Client(cluster) as client:
        t0 = time.monotonic()
        why = Watch(type("Runner", (), {"client": client})(), start_timeout_s=60.0).deaths(wait_s=1.0)
    assert why == "no worker came back within 1 s, so no nanny could be asked how they died", why
    assert time.monotonic() - t0 >= 1.0  # it waited for a worker to come back before saying so


@pytest.mark.slow
def test_a_stage_past_its_timeout_fails_its_scene(tmp_path, harness, mesh_dir, monkeypatch):
    from flows import build
    from flows.build import BuildFailed, build_dataset, stage_timeouts

    monkeypatch.setattr(build, "GRACE_S", 0.0)
    monkeypatch.setattr(build, "stage_timeouts", lambda *cfgs: stage_timeouts(*cfgs) | {"map": 2.0})  # a map takes > 10 s
    with pytest.raises(BuildFailed) as e:
        build_dataset(root=str(tmp_path / "r"), meshes=str(mesh_dir / "room0.glb"), workers=1, **TINY)
    [f] = e.value.report["failed"]
    assert f["stage"] == "map" and "ran past its 2 s timeout" in f["reason"] and "killed to stop it" in f["reason"], f
    assert not list((tmp_path / "r").glob("work/*/map/summary.json")), "the build waited for the map instead of failing it at its deadline"
