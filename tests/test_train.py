"""Training stage on a real (small) dataset version: registry contents, resume, the CLI, predict, the flow."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model import registry
from model.train import TrainConfig, argmax_success, main, targets
from pipeline.errors import InputError

from .conftest import actloc

pytestmark = pytest.mark.slow


def _cfg(small_version, tmp_path, **kw) -> TrainConfig:
    root, name = small_version
    return TrainConfig(**{"root": str(root), "version": name, "size": "tiny", "epochs": 2, "batch_size": 4, "registry": str(tmp_path / "models"), **kw})


def test_selection_metric_and_multiclass_targets():
    prob = torch.tensor([[[0.1, 0.9], [0.2, 0.3]], [[0.8, 0.1], [0.1, 0.1]]])
    label = torch.tensor([[[0, 1], [0, 0]], [[0, 1], [1, 1]]], dtype=torch.bool)
    assert argmax_success(prob, label).tolist() == [True, False]
    t = torch.tensor([[0.05, 0.2, 0.4, 3.0, float("nan")]])
    r = torch.tensor([[0.5, 1.5, 4.0, 1.0, float("nan")]])
    batch = {"t_err": t, "r_err": r, "label": torch.zeros_like(t, dtype=torch.bool)}
    assert targets(batch, TrainConfig(classes=4)).tolist() == [[0, 1, 2, 3, 3]]


def test_selection_loss_ranks_the_cells_that_localize_and_skips_waypoints_with_none():
    from model.train import selection_loss

    cfg = TrainConfig()
    label = torch.tensor([[[0, 1], [0, 0]], [[0, 0], [0, 0]]], dtype=torch.bool)  # waypoint 1: no cell localizes
    logits = torch.zeros(2, 2, 2, 2, requires_grad=True)  # (B, classes, H, W): every cell at p = 0.5
    loss = selection_loss(logits, label, cfg)
    assert float(loss.detach()) == pytest.approx(np.log(4))  # uniform over 4 cells, one of them the target
    loss.backward()
    g = logits.grad[:, 1]  # d loss / d good-class logit
    assert g[0, 0, 1] < 0 and (g[0].flatten()[[0, 2, 3]] > 0).all()  # raise the cell that localizes, lower the rest
    assert (logits.grad[1] == 0).all()  # a waypoint with no good cell carries no ranking
    ranked = torch.zeros(2, 2, 2, 2)
    ranked[0, 1, 0, 1] = 3.0  # the good cell first
    assert float(selection_loss(ranked, label, cfg)) < float(loss.detach())
    assert float(selection_loss(torch.zeros(1, 2, 2, 2), label[1:], cfg)) == 0.0


def test_train_writes_registry_and_resume_continues(small_version, tmp_path, monkeypatch):
    cfg = _cfg(small_version, tmp_path)
    meta = main(cfg)
    run = tmp_path / "models" / "v1-tiny-full-c2-s0"
    assert {"best.pt", "last.pt", "meta.json", "curves.png"} <= {p.name for p in run.iterdir()}
    saved = json.loads((run / "meta.json").read_text())
    assert saved["dataset_version"] == "v1" and saved["parameters"] > 0 and saved["epochs_done"] == 2 and saved["code_version"]
    assert len(saved["metrics"]) == 2 and 0.0 <= saved["best_val_selection_success"] <= 1.0
    assert meta["checkpoint"].endswith("best.pt")

    model, ck = registry.load(run / "last.pt")  # round trip: same outputs as the state dict it came from
    ref = torch.load(run / "last.pt", weights_only=False)
    assert all(torch.equal(v, ref["model"][k]) for k, v in model.state_dict().items())

    longer = TrainConfig(**{**cfg.__dict__, "epochs": 3})
    before = (run / "best.pt").read_bytes()
    with pytest.raises(InputError, match=r"other settings \(epochs 2 -> 3\).*--name"):
        main(longer, resume=True)  # a different config never resumes silently
    with pytest.raises(InputError, match=r"other settings \(epochs 2 -> 3\)"):
        main(longer)  # nor overwrites the run
    with pytest.raises(InputError, match="--resume"):
        main(cfg)  # the same settings again: refused unless resumed
    monkeypatch.chdir(tmp_path)
    again = main(TrainConfig(**{**cfg.__dict__, "registry": "models"}), resume=True)  # the registry named relatively: the same run
    assert again["epochs_done"] == 2 and (run / "best.pt").read_bytes() == before


def test_resume_equals_an_uninterrupted_run(small_version, tmp_path):
    full = main(_cfg(small_version, tmp_path / "a", epochs=3))
    half = _cfg(small_version, tmp_path / "b", epochs=3)
    stop = {"n": 0}

    def interrupt(row):
        stop["n"] += 1
        if stop["n"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        main(half, on_epoch=interrupt)
    resumed = main(half, resume=True)
    assert resumed["epochs_done"] == 3
    a = [m["train_loss"] for m in full["metrics"]]
    b = [m["train_loss"] for m in resumed["metrics"]]
    np.testing.assert_allclose(b, a, rtol=1e-5)
    again = main(half, resume=True)  # a finished run resumes to nothing (make benchmark reruns train --resume)
    assert again["epochs_done"] == 3 and again["best_epoch"] == resumed["best_epoch"] and again["checkpoint"] == resumed["checkpoint"]


def test_train_and_predict_cli(small_version, small_map, tmp_path):
    root, name = small_version
    out = actloc("train", "--root", root, "--version", name, "--size", "tiny", "--epochs", "1", "--registry", tmp_path / "m", "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    d = json.loads(out.stdout.strip().splitlines()[-1])
    wp = tmp_path / "wp.txt"
    np.savetxt(wp, [[1.0, 1.0, 1.2], [2.0, 1.5, 0.8], [0.5, 2.5, 1.6]])
    out = actloc("predict", "--model", d["checkpoint"], "--map", small_map[0], "--waypoints", wp, "--out", tmp_path / "pred", "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    s = json.loads(out.stdout.strip().splitlines()[-1])
    prob = np.load(tmp_path / "pred" / "locmaps.npy")
    assert prob.shape == (3, 3, 6) and ((prob >= 0) & (prob <= 1)).all() and s["waypoints"] == 3
    assert len(list((tmp_path / "pred" / "png").glob("*.png"))) == 3
    bad = actloc("predict", "--model", d["checkpoint"], "--map", small_map[0], "--waypoints", tmp_path / "none.npy", "--out", tmp_path / "p2")
    assert bad.returncode == 2 and "none.npy" in bad.stderr
    # a waypoint 1 km off the map is refused (or, when asked, predicted and flagged); a NaN one is refused
    far = tmp_path / "far.txt"
    np.savetxt(far, [[1.0, 1.0, 1.2], [1000.0, 1.0, 1.2]])
    bad = actloc("predict", "--model", d["checkpoint"], "--map", small_map[0], "--waypoints", far, "--out", tmp_path / "p3")
    assert bad.returncode == 2 and "lie off the map" in bad.stderr and "rows [1]" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr[-2000:]
    out = actloc("predict", "--model", d["checkpoint"], "--map", small_map[0], "--waypoints", far, "--out", tmp_path / "p3", "--allow-off-map", "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    s = json.loads(out.stdout.strip().splitlines()[-1])
    assert s["off_map"] == 1 and [b["off_map"] for b in s["best_viewpoint"]] == [False, True]
    json.loads((tmp_path / "p3" / "summary.json").read_text())
    nan = tmp_path / "nan.txt"
    nan.write_text("1 1 1.2\nnan 1 1.2\n")
    bad = actloc("predict", "--model", d["checkpoint"], "--map", small_map[0], "--waypoints", nan, "--out", tmp_path / "p4")
    assert bad.returncode == 2 and "non-finite" in bad.stderr and not (tmp_path / "p4").exists(), bad.stderr[-2000:]
    bad = actloc("predict", "--model", d["checkpoint"], "--map", tmp_path / "nomap", "--waypoints", wp, "--out", tmp_path / "p5")
    assert bad.returncode == 2 and "is not a map folder" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr[-2000:]


def test_train_flow_logs_and_publishes_artifacts(small_version, tmp_path, harness):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    from flows.train import train_model

    root, name = small_version
    meta = train_model(root=str(root), version=name, settings={"size": "tiny", "epochs": 1, "batch_size": 4}, registry=str(tmp_path / "reg"), name="flow")
    assert (tmp_path / "reg" / "flow" / "best.pt").exists() and meta["epochs_done"] == 1
    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["train-summary", "train-metrics"])))
    assert {"train-summary", "train-metrics"} <= {a.key for a in arts}
    md = next(a for a in arts if a.key == "train-summary").data
    assert "validation selection success" in md and "flow" in md


def test_a_density_model_trains_saves_and_scores_with_its_seventh_feature(small_version, tmp_path):
    from model.methods.methods import ActLocMethod

    cfg = TrainConfig(**{**_cfg(small_version, tmp_path).__dict__, "density": True, "epochs": 1, "max_landmarks": 32})
    meta = main(cfg)
    scorer = ActLocMethod.load(Path(meta["checkpoint"]))
    assert scorer.sample.density and scorer.model.cfg.landmark_features == 7


def test_train_config_keeps_an_explicit_no_cap():
    from model.train import train_config

    assert train_config(max_landmarks=None, levels=[0, 30]).max_landmarks is None  # None means no cap, not "the default"
    assert train_config(levels=[0, 30]).levels == (0, 30) and train_config().max_landmarks == TrainConfig().max_landmarks
    with pytest.raises(TypeError, match="unknown training settings"):
        train_config(epoch=3)


def test_plan_one_path_and_the_global_heatmap_cli(small_version, small_map, tmp_path):
    import pyarrow.parquet as pq

    from model.planning import planning
    from pipeline.geometry import Grid
    from pipeline.labelling import trajectories
    from pipeline.scenes.freespace import FreeSpace
    from pipeline.scenes.meshes import load_scene

    ckpt = main(_cfg(small_version, tmp_path, epochs=1))["checkpoint"]
    scene = small_map[0].parent / "scene.glb"
    grid = trajectories.free_grid(FreeSpace(load_scene(scene)), trajectories.PathConfig())
    a, b = trajectories.key_locations(grid, 2, seed=0)  # the two rooms' far ends
    ends = [*map(str, a), str(grid.z), *map(str, b), str(grid.z)]
    out = actloc("plan", "--scene", scene, "--map", small_map[0], "--model", ckpt, "--from", *ends[:3], "--to", *ends[3:], "--out", tmp_path / "p",
                 "--count-weight", "2", "--json")  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads((tmp_path / "p" / "summary.json").read_text())["count_weight"] == 2.0
    t = pq.read_table(tmp_path / "p" / "viewpoints.parquet")
    xyz = np.column_stack([t.column(c).to_numpy() for c in "xyz"])
    assert np.allclose(np.linalg.norm(np.diff(xyz, axis=0), axis=1)[:-1], 0.2, atol=0.02) and np.allclose(xyz[-1, :2], b, atol=1e-4)
    model, _ = registry.load(ckpt)
    g = Grid(model.cfg.rows, model.cfg.cols)
    cells = [int(np.flatnonzero(np.isclose(g.pitches(), p))[0]) * g.cols + int(np.flatnonzero(np.isclose(g.yaws(), y))[0])
             for y, p in zip(t.column("yaw_deg").to_numpy(), t.column("pitch_deg").to_numpy(), strict=True)]  # fmt: skip
    assert planning.turns_along(np.array(cells), planning.turn_angles(g)).max() <= 30.0 + 1e-6
    assert (tmp_path / "p" / "path.png").stat().st_size > 0
    bad = actloc("plan", "--scene", scene, "--map", small_map[0], "--model", ckpt, "--from", "99", "99", ends[2], "--to", *ends[3:], "--out", tmp_path / "q")
    assert bad.returncode == 2 and "--from" in bad.stderr and "free space" in bad.stderr
    hm = actloc("plan", "heatmap", "--scene", scene, "--map", small_map[0], "--model", ckpt, "--out", tmp_path / "h", "--json")
    assert hm.returncode == 0, hm.stderr[-2000:]
    score = np.load(tmp_path / "h" / "heatmap_score.npy")
    assert json.loads(hm.stdout.strip().splitlines()[-1])["places"] == len(score) > 20 and ((score >= 0) & (score <= 1)).all()


def test_a_visibility_model_trains_and_predicts_with_its_camera(small_version, small_map, tmp_path):
    """The checkpoint records the label views' camera, which inference needs to count landmarks per cell."""
    from model.inputs import VersionDataset, visibility_input
    from model.methods.methods import ActLocMethod
    from model.methods.predict import Predictor
    from pipeline.geometry import Grid

    cfg = TrainConfig(**{**_cfg(small_version, tmp_path).__dict__, "visibility": True, "epochs": 1, "max_landmarks": 32})
    meta = main(cfg)
    scorer = ActLocMethod.load(Path(meta["checkpoint"]))
    cam = VersionDataset(*small_version).camera
    assert scorer.sample.visibility and scorer.model.cfg.camera == (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    predict = Predictor(Path(meta["checkpoint"]), small_map[0])
    assert predict.actloc.count_weight == 0.0  # no weight but the pretrained model's unless asked for
    wp = np.array([[1.0, 1.0, 1.2], [2.0, 1.5, 0.8]])
    a = predict(wp)
    assert a.shape == (2, 3, 6) and np.isfinite(a).all()
    vis = predict.inputs(wp)["visibility"].numpy()
    assert vis.shape == (2, 3, 6) and vis.max() > 0
    np.testing.assert_allclose(vis[1], visibility_input(predict.xyz, predict.err, wp[1], Grid(3, 6), cam))
    # the count weight reaches predict: a large one picks a cell that sees the most landmarks, and the answer there stays
    counted = predict.actloc.visibility(predict.xyz, predict.err, wp).reshape(2, -1)
    weighed = Predictor(Path(meta["checkpoint"]), small_map[0], count_weight=1e4)(wp).reshape(2, -1)
    most = counted.max(axis=1)
    assert all(counted[i, weighed[i].argmax()] == most[i] for i in range(2))
    assert all(np.isclose(weighed[i].max(), a.reshape(2, -1)[i][counted[i] == most[i]].max(), rtol=1e-3) for i in range(2))
    wfile = tmp_path / "wp.txt"
    np.savetxt(wfile, wp)
    out = actloc("predict", "--model", meta["checkpoint"], "--map", small_map[0], "--waypoints", wfile, "--out", tmp_path / "w", "--count-weight", "1e4",
                 "--json")  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    np.testing.assert_allclose(np.load(tmp_path / "w" / "locmaps.npy").reshape(2, -1), weighed, rtol=1e-5)
    summary = json.loads((tmp_path / "w" / "summary.json").read_text())
    assert summary["count_weight"] == 1e4 and summary["method"] == "actloc_counted" and "p" not in summary["best_viewpoint"][0]


def test_redraw_draws_a_new_subsample_each_epoch_and_the_same_one_again_for_the_same_epoch(small_version):
    from model.inputs import SampleConfig, VersionDataset

    def landmarks(redraw: bool, epoch: int, cap: int | None = 16) -> list[np.ndarray]:
        ds = VersionDataset(*small_version, cfg=SampleConfig(max_landmarks=cap, redraw=redraw))
        ds.set_epoch(epoch)
        return [ds[i]["landmarks"].numpy() for i in range(len(ds))]

    fixed0, fixed1 = landmarks(False, 0), landmarks(False, 1)
    assert all(np.array_equal(a, b) for a, b in zip(fixed0, fixed1, strict=True))  # without redraw: every epoch alike
    new0, new1, again1 = landmarks(True, 0), landmarks(True, 1), landmarks(True, 1)
    capped = [i for i, a in enumerate(landmarks(False, 0, cap=None)) if len(a) > 16]  # more landmarks in the crop than the cap
    assert capped, "the small version should have samples above the cap"
    assert any(not np.array_equal(new0[i], new1[i]) for i in capped), "redraw gave epoch 1 the subsample of epoch 0"
    assert all(np.array_equal(a, b) for a, b in zip(new1, again1, strict=True))  # seeded: the same epoch draws the same


def test_a_reliability_model_reads_each_landmarks_error_and_track_length_in_training_evaluation_and_predict(small_version, small_map, tmp_path):
    from model.inputs import SampleConfig, model_inputs
    from model.methods.methods import ActLocMethod, split_levels
    from model.methods.predict import Predictor
    from pipeline.maps.map_files import load_landmarks
    from storage.versions import load_version

    lm = load_landmarks(small_map[0])
    x = lm["xyz"][:50].mean(0)
    cfg = SampleConfig(reliability=True)
    feats, _ = model_inputs(lm["xyz"], lm["rgb"], lm["error"], np.zeros((1, 3)), np.ones((1, 4)), x, cfg, track=lm["track_len"])
    plain, _ = model_inputs(lm["xyz"], lm["rgb"], lm["error"], np.zeros((1, 3)), np.ones((1, 4)), x, SampleConfig())
    keep = (lm["error"] < 0.5) & np.all(np.abs(lm["xyz"] - x) <= np.array([4.0, 4.0, 2.0]), axis=1)
    assert feats.shape == (plain.shape[0], 8) and np.array_equal(feats[:, :6], plain)
    np.testing.assert_allclose(feats[:, 6], lm["error"][keep] / 0.5, rtol=1e-6)
    np.testing.assert_allclose(feats[:, 7], np.log2(lm["track_len"][keep]) / 8, rtol=1e-6)
    with pytest.raises(ValueError, match="track lengths"):
        model_inputs(lm["xyz"], lm["rgb"], lm["error"], np.zeros((1, 3)), np.ones((1, 4)), x, cfg)

    meta = main(TrainConfig(**{**_cfg(small_version, tmp_path).__dict__, "reliability": True, "epochs": 1, "max_landmarks": 32}))
    scorer = ActLocMethod.load(Path(meta["checkpoint"]))
    assert scorer.sample.reliability and scorer.model.cfg.landmark_features == 8
    root, name = small_version
    L = next(split_levels(root, load_version(root, name), "test", (0,)))
    assert L.track is not None and len(L.track) == len(L.xyz)
    p = scorer.score(L, 0)["actloc"]
    assert p.shape == (L.grid.rows, L.grid.cols) and np.isfinite(p).all()
    assert np.isfinite(Predictor(Path(meta["checkpoint"]), small_map[0])(np.array([[1.0, 1.0, 1.2]]))).all()


def test_a_tracks_model_trains_on_a_versions_tracks_and_predicts_from_a_maps_colmap_model(small_version, small_map, tmp_path):
    """Training reads each shard's tracks (restricted to the sample's sparsity level), evaluation a level's, predict
    the map folder's own SfM model; a rotated sample's matchable counts are the unturned ones rolled."""
    import shutil

    from model.inputs import VersionDataset
    from model.methods.methods import ActLocMethod, split_levels
    from model.methods.predict import Predictor
    from storage.versions import load_version

    kw = {"tracks": True, "matchable": True, "readout": "cells", "observation_bias": True, "epochs": 1, "max_landmarks": 32, "levels": (0, 50)}
    cfg = TrainConfig(**{**_cfg(small_version, tmp_path).__dict__, **kw})
    from model.train import sample_config

    plain, turned = (VersionDataset(*small_version, cfg=sample_config(cfg, rotate=r)) for r in (False, True))
    a, b = plain[1], turned[1]
    assert a["landmarks"].shape[1] == 6 + 7 and a["matchable"].shape == (3, *a["label"].shape) and a["matchable"].max() > 0
    np.testing.assert_array_equal(b["matchable"].numpy(), np.roll(a["matchable"].numpy(), b["yaw_shift"], axis=2))
    meta = main(cfg)
    scorer = ActLocMethod.load(Path(meta["checkpoint"]))
    assert scorer.reads_tracks and scorer.model.cfg.bias_columns and scorer.model.cfg.matchable == 3
    root, name = small_version
    L = next(split_levels(root, load_version(root, name), "test", (50,)))
    p = scorer.score(L, 0)["actloc"]
    assert p.shape == (L.grid.rows, L.grid.cols) and np.isfinite(p).all()
    wp = np.array([[1.0, 1.0, 1.2]])
    assert np.isfinite(Predictor(Path(meta["checkpoint"]), small_map[0])(wp)).all()
    bare = tmp_path / "bare"
    shutil.copytree(small_map[0], bare, ignore=shutil.ignore_patterns("colmap"))
    with pytest.raises(InputError, match="tracks"):
        Predictor(Path(meta["checkpoint"]), bare)
