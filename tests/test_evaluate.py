"""Evaluation: metrics with known answers, the baselines' geometry, reports and regression flags, the CLI."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest
import torch
import yaml

from model.methods import baselines as B
from model.methods.metrics import random_expectation, selection_success, upper_bound
from model.reports.report import regressions, write
from pipeline.contract import HEADLINE
from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics

from .conftest import ROOT, actloc

K = Intrinsics()


def _grids(n=50, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 0.6, (n, 6, 18)).astype(np.float32)
    r = rng.uniform(0, 6, (n, 6, 18)).astype(np.float32)
    t[rng.random(t.shape) < 0.2] = np.nan  # failed localizations
    r[np.isnan(t)] = np.nan
    return t, r


def test_oracle_reaches_the_upper_bound_and_random_is_the_mean():
    t, r = _grids()
    ok = (t <= 0.25) & (r <= 2.0)
    oracle = selection_success(ok.astype(float), t, r)
    assert oracle["0.25m/2deg"] == upper_bound(t, r)["0.25m/2deg"] == ok.reshape(len(t), -1).any(1).mean()
    assert random_expectation(t, r)["0.25m/2deg"] == pytest.approx(ok.mean())
    worst = selection_success((~ok).astype(float), t, r)["0.25m/2deg"]
    assert worst == pytest.approx((ok.reshape(len(t), -1).all(1)).mean())  # picks a failing cell whenever there is one
    nan_scores = np.where(ok, np.nan, 1.0)
    assert selection_success(nan_scores, t, r)["0.25m/2deg"] == worst  # NaN scores never win


def test_ties_are_split_evenly_and_favour_no_fixed_cell():
    from model.methods.metrics import argmax_cells, selection_hits

    t = np.full((2, 2, 3), 9.0)
    r = np.full((2, 2, 3), 9.0)
    t[:, 1, 2] = r[:, 1, 2] = 0.0  # only the last cell localizes
    flat = np.zeros((2, 2, 3))  # every cell tied (an all-zero FIF grid)
    np.testing.assert_allclose(selection_hits(flat, t, r, (0.25, 2.0)), [1 / 6, 1 / 6])  # the tied cells' share, not cell 0's miss
    two = flat.copy()
    two[:, 0, 0] = two[:, 1, 2] = 5.0  # two tied best cells, one good
    np.testing.assert_allclose(selection_hits(two, t, r, (0.25, 2.0)), [0.5, 0.5])
    picks = argmax_cells(np.zeros((500, 2, 3)))
    assert set(np.unique(picks)) == set(range(6))  # a tie is drawn among the tied cells
    assert set(np.unique(argmax_cells(np.repeat(two, 250, axis=0)))) == {0, 5}


def test_fif_prefers_well_spread_landmarks():
    rng = np.random.default_rng(0)
    spread = np.column_stack([rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(2, 6, 200)])
    line = np.column_stack([np.zeros(200), np.zeros(200), np.linspace(2, 6, 200)])  # all on the optical axis
    for name, (info, f) in B.FIF_SCORES.items():
        Fs, Fl = info(spread), info(line)
        if not name.endswith("trace"):
            assert f(Fs) > f(Fl) + 1e-6, name
    assert B.FIF_SCORES["min_eig"][1](B.fisher_information(line)) == pytest.approx(0.0, abs=1e-9)
    assert B.FIF_SCORES["pose_min_eig"][1](B.pose_information(line)) == pytest.approx(0.0, abs=1e-9)  # roll about the axis is unseen


def test_pose_information_is_the_projection_jacobians_gram_matrix():
    """Against finite differences of the normalised projection under a small pose change (translation, rotation)."""
    rng = np.random.default_rng(1)
    pc = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 5), rng.uniform(2, 4, 5)])
    eps, F = 1e-6, np.zeros((6, 6))
    for p in pc:
        J = np.zeros((2, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            w = d[3:]
            q = p + d[:3] + np.cross(w, p)
            J[:, k] = (q[:2] / q[2] - p[:2] / p[2]) / eps
        F += J.T @ J
    np.testing.assert_allclose(B.pose_information(pc), F, rtol=1e-4, atol=1e-6)


def test_projection_and_max_visibility_count_only_the_frustum():
    x = np.array([0.0, 0.0, 1.0])
    pts = np.array([[3.0, 0, 1.0], [3.0, 0.5, 1.2], [-3.0, 0, 1.0], [20.0, 0, 1.0], [3.0, 5.0, 1.0]])  # 2 in view along +x
    v = B.project(pts, x, 0.0, 0.0, K)
    assert len(v.uv) == 2
    np.testing.assert_allclose(v.uv[0], [K.cx, K.cy], atol=1e-6)  # straight ahead hits the principal point
    counts = B.max_visibility(pts, x, Grid(), K)
    assert counts[3, 9] == 2 and counts.sum() >= 3  # row 3 is pitch 0, column 9 yaw 0; the one behind shows at yaw 180


def test_lwl_features_bin_a_hand_built_projection():
    uv = np.array([[0.0, 0.0], [5.0, 5.0], [319.0, 319.0]])
    pc = np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0], [0.5, 0.5, 4.0]])
    f = B.lwl_features(B.View(uv, pc), K, bins=30).reshape(5, 30, 30)
    assert f.shape == (5, 30, 30) and np.count_nonzero(f[2]) == 2
    np.testing.assert_allclose(f[:, 0, 0], [2.5 / 320, 2.5 / 320, 2.0, 2.0, 2.0])  # both first points share bin (0, 0)
    np.testing.assert_allclose(f[:, 29, 29], [319 / 320, 319 / 320, 0.5, 0.5, 4.0])
    assert B.lwl_features(B.View(np.zeros((0, 2)), np.zeros((0, 3))), K).shape == (4500,)


def _fake(version="v1", actloc=0.8):
    m = {"actloc": {"0.25m/2deg": actloc, "0.5m/5deg": actloc}, "lwl": {"0.25m/2deg": 0.7, "0.5m/5deg": 0.75}, "random": {"0.25m/2deg": 0.5, "0.5m/5deg": 0.5}}
    ub = {"0.25m/2deg": 0.95, "0.5m/5deg": 0.97}
    return {
        "version": version, "split": "test", "checkpoints": ["models/run/best.pt"], "thresholds": ["0.25m/2deg", "0.5m/5deg"],
        "methods": m, "upper_bound": ub, "ms_per_waypoint": {"actloc": 20.0, "lwl": 500.0, "random": 0.0},
        "levels": {
            "0": {"waypoints": 10, "methods": m, "upper_bound": ub, "per_scene": {"s1": m}},
            "50": {"waypoints": 10, "methods": m, "upper_bound": ub, "per_scene": {}},
        },
        "latency_vs_grid": {"6x18": {"actloc": 20.0, "lwl": 500.0}, "12x36": {"actloc": 21.0, "lwl": 2000.0}},
        "sample_locmaps": [{"scene": "s1", "waypoint": 0, "pred": np.random.rand(6, 18).tolist(), "truth": np.ones((6, 18), bool).tolist()}],
    }  # fmt: skip


def test_reports_and_regression_flags(tmp_path, monkeypatch):
    import time

    from model.reports import report

    first = write(_fake(actloc=0.8), tmp_path, tolerance=0.02)
    assert {"report.md", "results.json", "success_per_threshold.png", "success_vs_sparsity.png", "latency_vs_grid.png", "locmap_0.png"} <= {
        p.name for p in first.iterdir()
    }
    monkeypatch.setattr(report, "_charts", lambda res, out: [])  # the later reports are read for their figures only
    md = (first / "report.md").read_text()
    assert "the paper's numbers (HM3D, SuperPoint" in md and "actloc (paper)" in md and "92.5" in md
    assert "Over all levels together (20 waypoint-levels) at 0.25m/2deg: upper bound 95.0 %, random 50.0 %" in md
    time.sleep(1.1)  # report folders are named by the second
    second = write(_fake(actloc=0.7), tmp_path, tolerance=0.02)
    res = json.loads((second / "results.json").read_text())
    assert res["previous"] == str(first) and res["regressions"] == ["actloc at 0.25m/2deg: 80.0 % -> 70.0 %", "actloc at 0.5m/5deg: 80.0 % -> 70.0 %"]
    assert "Regressions against the previous report" in (second / "report.md").read_text()
    assert regressions(_fake(actloc=0.8), _fake(actloc=0.79), 0.02) == []  # within tolerance
    other = write(_fake(version="v2", actloc=0.1), tmp_path, tolerance=0.02)  # another version never compares with v1
    assert json.loads((other / "results.json").read_text())["regressions"] == []
    time.sleep(1.1)
    val = write(_fake(actloc=0.1) | {"split": "val"}, tmp_path, tolerance=0.02)  # another split of v1: nothing to compare with
    res = json.loads((val / "results.json").read_text())
    assert res["regressions"] == [] and res["previous"] is None
    time.sleep(1.1)
    weighed = _fake(actloc=0.75) | {"inputs": {"actloc": {"test_count_weight": 16.0}}}  # other test-time settings: not comparable
    assert json.loads((write(weighed, tmp_path, tolerance=0.02) / "results.json").read_text())["previous"] is None
    time.sleep(1.1)
    again = json.loads((write(_fake(actloc=0.6), tmp_path, tolerance=0.02) / "results.json").read_text())
    assert again["previous"] == str(second) and again["regressions"][0] == "actloc at 0.25m/2deg: 70.0 % -> 60.0 %"  # the last like it


def test_nightly_evaluation_is_scheduled():
    doc = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    [d] = [d for d in doc["deployments"] if d["entrypoint"] == "flows.evaluate.evaluate_model"]
    assert d["name"] == "nightly" and d["schedules"][0]["cron"] == "0 3 * * *"
    assert d["parameters"] == {"model": "latest", "version": "latest"}


@pytest.mark.slow
def test_evaluate_cli_on_a_real_version(small_version, tmp_path):
    root, name = small_version
    out = actloc("train", "--root", root, "--version", name, "--size", "tiny", "--epochs", "1", "--registry", tmp_path / "m", "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    ckpt = json.loads(out.stdout.strip().splitlines()[-1])["checkpoint"]
    log = tmp_path / "test_log.tsv"
    args = ["evaluate", "--model", ckpt, "--version", name, "--root", root, "--out", tmp_path / "reports", "--lwl-epochs", "2", "--json", "--log", log]
    out = actloc(*args)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(res["methods"]) >= {"actloc", "lwl", "fif", "max_visibility", "matchable", "gbdt", "prior", "random"}
    for pair in ("matchable-max_visibility", "gbdt-max_visibility"):  # what the tracks add to counting, paired
        a, b = pair.split("-")
        for t, d in res["paired_baselines"][pair].items():
            diff = res["methods"][a][t] - res["methods"][b][t]
            assert d["difference"] == pytest.approx(diff) and d["low"] - 1e-9 <= diff <= d["high"] + 1e-9, (pair, t)
    for m, s in res["methods"].items():
        assert set(s) >= {"0.25m/2deg", "0.1m/1deg"} and all(0.0 <= v <= 1.0 for v in s.values()), m
        assert s["0.25m/2deg"] <= res["upper_bound"]["0.25m/2deg"] + 1e-9, m
    assert {"actloc", "lwl", "fif", "max_visibility"} <= set(res["ms_per_waypoint"])
    for m, s in res["methods"].items():  # every success carries its interval, every method its paired difference to ActLoc
        for t, v in s.items():
            lo, hi = res["ci"][m][t]
            assert lo - 1e-9 <= v <= hi + 1e-9, (m, t)
    assert set(res["paired"]) == set(res["methods"]) - {"actloc"}
    for m, by_t in res["paired"].items():
        for t, d in by_t.items():
            diff = res["methods"]["actloc"][t] - res["methods"][m][t]
            assert d["difference"] == pytest.approx(diff) and d["low"] - 1e-9 <= diff <= d["high"] + 1e-9, (m, t)
    assert set(res["latency_vs_grid"]) == {"6x18", "12x36", "24x72"}
    assert (json.loads(actloc(*args).stdout.strip().splitlines()[-1])["regressions"]) == []  # the same model again: nothing regressed
    reports = sorted((tmp_path / "reports" / name).glob("*/report.md"))
    assert len(reports) == 2
    logged = [line.split("\t")[1] for line in log.read_text().splitlines()[1:]]
    assert len(logged) == 2 and all(w.startswith("selection (actloc, ") and "matchable" in w and w.endswith("upper_bound)") for w in logged), logged
    # the baselines alone (their one scoring of a sealed split, before a model's recipe is frozen)
    out = actloc("evaluate", "--model", "none", "--version", name, "--root", root, "--out", tmp_path / "alone", "--lwl-epochs", "2", "--levels", "0",
                 "--json")  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    alone = json.loads(out.stdout.strip().splitlines()[-1])
    assert "actloc" not in alone["methods"] and alone["paired"] == {} and set(alone["paired_baselines"]) == {"matchable-max_visibility", "gbdt-max_visibility"}
    assert alone["methods"]["max_visibility"] == res["by_sparsity"]["0"]["max_visibility"]  # the same waypoints, the same answer
    full = json.loads((reports[0].parent / "results.json").read_text())
    assert full["fif"]["chosen_on"] == "val" and full["fif"]["variant"] in B.FIF_SCORES  # tuned on val, never on test
    assert full["levels"]["0"]["methods"]["fif"]["_variant"] == full["fif"]["variant"]

    # the tracks report: two evaluations side by side, each column its own report's figures and paired differences
    from model.reports import tracks
    from model.reports.formatting import pct, signed_points

    a, b = (r.parent / "results.json" for r in reports)
    md = tracks.main([f"one={a}", f"two={b}", "--out", str(tmp_path / "tracks.md")]).read_text()
    row = next(line for line in md.splitlines() if line.startswith("| lwl |"))  # the first level's table: level 0
    v, (lo, hi), d = res["methods"]["lwl"]["0.25m/2deg"], res["ci"]["lwl"]["0.25m/2deg"], res["paired"]["lwl"]["0.25m/2deg"]
    assert row == f"| lwl | {pct(v)} [{pct(lo)}, {pct(hi)}] | {pct(v)} [{pct(lo)}, {pct(hi)}] | {signed_points(d)} | {signed_points(d)} |", row
    assert "## Sparsity 0 %" in md and "| actloc |" in md and f"ActLoc = {ckpt}" in md

    # a damaged copy of the dataset is refused before anything is scored: a label chunk deleted (it would read as 0 m
    # error, every method at 100 %), or a few bytes of one overwritten (they would decode quietly into other numbers)
    import shutil

    from storage.versions import load_version, shard_dirs

    [test_shard] = shard_dirs(root, load_version(root, name), "test")
    for damage in ("deleted", "overwritten"):
        copy = tmp_path / f"copy-{damage}"
        shutil.copytree(root, copy)
        chunks = sorted((copy / test_shard.relative_to(root) / "arrays.zarr" / "viewpoints").glob("[tr]_err_*/c/0/0/0/0/0"))  # level 0
        assert len(chunks) == 2, chunks
        for c in chunks:
            if damage == "deleted":
                c.unlink()
            else:
                with open(c, "r+b") as f:
                    f.seek(len(c.read_bytes()) // 2)
                    f.write(b"\x00" * 8)
        out = actloc("evaluate", "--model", ckpt, "--version", name, "--root", copy, "--out", tmp_path / "r2", "--lwl-epochs", "2", "--json")
        assert out.returncode == 2, (damage, out.returncode, out.stderr[-2000:])
        assert "is damaged" in out.stderr and "viewpoints/t_err_m" in out.stderr and "dataset verify" in out.stderr, out.stderr[-2000:]
        assert "Traceback" not in out.stderr


@pytest.mark.slow
def test_evaluate_flow_resolves_latest_and_publishes_artifacts(small_version, tmp_path, harness):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    from flows.evaluate import evaluate_model
    from model import train
    from model.train import TrainConfig

    root, name = small_version
    train.main(TrainConfig(root=str(root), version=name, size="tiny", epochs=1, batch_size=4, registry=str(tmp_path / "reg")))
    res = evaluate_model(root=str(root), registry=str(tmp_path / "reg"), reports=str(tmp_path / "rep"), lwl_epochs=1, levels=(0,))
    assert res["version"] == name and res["checkpoints"][0].endswith("best.pt")  # "latest" resolved both
    assert (tmp_path / "rep" / name).is_dir() and set(res["methods"]) >= {"actloc", "lwl", "fif", "max_visibility", "random"}
    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["evaluation-report", "evaluation-success"])))
    assert {"evaluation-report", "evaluation-success"} <= {a.key for a in arts}
    with pytest.raises(InputError, match="no trained model"):
        evaluate_model(root=str(root), registry=str(tmp_path / "empty"), reports=str(tmp_path / "rep"))


def test_every_method_sees_the_same_filtered_landmarks(small_version):
    from model.methods.methods import shard_levels as _levels
    from storage.reader import ShardArrays
    from storage.versions import load_version, shard_dirs

    root, name = small_version
    shard = shard_dirs(root, load_version(root, name), "test")[0]
    a = ShardArrays(shard)
    [L] = list(_levels(shard, (0,), 0.5))
    li, _ = a.subsets(0)
    assert np.all(L.err < 0.5) and len(L.xyz) == int((a.err[li] < 0.5).sum()) < len(li)


def test_evaluation_refuses_a_model_trained_on_its_test_scenes(small_version, tmp_path):
    """A newer version reshuffles the split: a model trained on v1 must not be scored on v2's test scenes."""
    import shutil

    from model import train
    from model.evaluation.evaluate import EvalConfig, evaluate
    from model.train import TrainConfig
    from storage import versions

    src, name = small_version
    root = tmp_path / "root"
    shutil.copytree(src, root)
    v1 = versions.load_version(root, name)
    seed = next(k for k in range(1, 50) if versions._split([e["scene_id"] for e in v1["shards"]], (0.5, 0.25, 0.25), k)["test"] != v1["splits"]["test"])
    v2 = versions.publish(root, "v2", split=(0.5, 0.25, 0.25), seed=seed)
    meta = train.main(TrainConfig(root=str(root), version=name, size="tiny", epochs=1, batch_size=4, registry=str(tmp_path / "reg")))
    assert meta["train_scenes"] == v1["splits"]["train"] and meta["val_scenes"] == v1["splits"]["val"]
    with pytest.raises(InputError, match="trained or validated on 1 of the 1 test scenes"):
        evaluate(root, "v2", [meta["checkpoint"]], EvalConfig(levels=(0,), lwl_epochs=1))
    assert set(v2["splits"]["test"]) <= set(v1["splits"]["train"]) | set(v1["splits"]["val"])


def test_homes_without_a_train_split_train_the_baselines_on_the_checkpoints_version(small_version, tmp_path):
    """Your own homes, all test: the learned baselines train where the checkpoint was trained, and the report says so."""
    import shutil

    from model import train
    from model.evaluation.evaluate import EvalConfig, evaluate
    from model.train import TrainConfig
    from storage import versions

    src, name = small_version
    root = tmp_path / "root"
    shutil.copytree(src, root)
    v1 = versions.load_version(root, name)
    test_shards = [e["path"] for e in v1["shards"] if e["scene_id"] in v1["splits"]["test"]]
    hold = versions.publish(root, "hold", [root / p for p in test_shards], splits={"train": [], "val": [], "test": v1["splits"]["test"]})
    meta = train.main(TrainConfig(root=str(root), version=name, size="tiny", epochs=1, batch_size=4, registry=str(tmp_path / "reg")))
    cfg = EvalConfig(levels=(0,), lwl_epochs=1, methods=("lwl", "max_visibility"))
    with pytest.raises(InputError, match="has no train scenes"):
        evaluate(root, "hold", [], cfg)
    res = evaluate(root, "hold", [meta["checkpoint"]], cfg)
    assert res["provenance"]["fit_dataset"]["version"] == name and res["provenance"]["version"] == "hold"
    assert {"actloc", "lwl", "max_visibility"} <= set(res["methods"]) and hold["splits"]["train"] == []
    from model import provenance

    assert f"learned baselines trained on: version `{name}`" in "\n".join(provenance.markdown(res["provenance"]))


def test_a_models_fitted_baselines_let_it_be_scored_against_every_baseline_without_its_training_data(small_version, tmp_path):
    """--save-baselines keeps what the learned baselines learned; beside the checkpoint, an evaluation of homes without
    a train split reads it when the checkpoint's training version is not on the machine, and scores every method as
    the fitted ones did (LWL in float16: within a waypoint's worth). A file fitted on the evaluated scenes, at other
    levels, or damaged is refused by name."""
    import shutil
    from pathlib import Path

    from model import train
    from model.evaluation.evaluate import EvalConfig, evaluate
    from model.methods import fitted
    from model.train import TrainConfig
    from storage import versions

    src, name = small_version
    root = tmp_path / "root"
    shutil.copytree(src, root)
    v1 = versions.load_version(root, name)
    test_shards = [e["path"] for e in v1["shards"] if e["scene_id"] in v1["splits"]["test"]]
    versions.publish(root, "hold", [root / p for p in test_shards], splits={"train": [], "val": [], "test": v1["splits"]["test"]})
    meta = train.main(TrainConfig(root=str(root), version=name, size="tiny", epochs=1, batch_size=4, registry=str(tmp_path / "reg")))
    ck, saved = Path(meta["checkpoint"]), tmp_path / "fits" / "baselines.pt"
    cfg = dict(levels=(0, 50), lwl_epochs=1, latency_grids=(), heatmaps=0)
    fit = evaluate(root, "hold", [ck], EvalConfig(**cfg, save_baselines=str(saved)))
    doc = fitted.load(saved)
    assert {"lwl", "fif", "gbdt", "prior"} <= set(doc["states"]) and doc["fit"]["version"] == name and doc["fit"]["levels"] == [0, 50]
    (root / "versions" / f"{name}.json").rename(tmp_path / "away.json")  # the training version is not on this machine
    with pytest.raises(InputError, match="not on this machine") as e:
        evaluate(root, "hold", [ck], EvalConfig(**cfg))
    assert "--baselines" in e.value.fix
    shutil.copy(saved, fitted.beside(ck))
    res = evaluate(root, "hold", [ck], EvalConfig(**cfg))
    assert res["provenance"]["fit_dataset"]["baselines_file"] == str(fitted.beside(ck)) and res["provenance"]["fit_dataset"]["version"] == name
    assert set(res["methods"]) == set(fit["methods"]) and res["lwl"]["from"] == str(fitted.beside(ck))
    for lvl, got in res["levels"].items():
        want = fit["levels"][lvl]["methods"]
        for m, v in got["methods"].items():
            if m.startswith("lwl"):
                assert abs(v[HEADLINE] - want[m][HEADLINE]) <= 1 / got["waypoints"] + 1e-9, (m, lvl)
            else:
                assert v == want[m], (m, lvl)  # the same state, the same answers
    bad = dict(doc, fit=dict(doc["fit"], levels=[0]))
    torch.save({k: v for k, v in bad.items() if k not in ("path", "sha256")}, tmp_path / "level0.pt")
    with pytest.raises(InputError, match=r"fitted at sparsity 0 %, not \[50\]"):
        evaluate(root, "hold", [ck], EvalConfig(**cfg, baselines=str(tmp_path / "level0.pt")))
    (tmp_path / "away.json").rename(root / "versions" / f"{name}.json")
    with pytest.raises(InputError, match="was fitted on 2 train scenes"):
        evaluate(root, name, [], EvalConfig(**cfg, split="train", baselines=str(saved)))
    (tmp_path / "junk.pt").write_bytes(b"not torch")
    with pytest.raises(InputError, match="cannot be read as fitted baselines"):
        evaluate(root, "hold", [ck], EvalConfig(**cfg, baselines=str(tmp_path / "junk.pt")))


def test_intervals_treat_scenes_as_the_unit_and_differences_as_paired():
    from model.methods.metrics import interval, paired_difference, scene_bootstrap

    scenes = np.repeat(["a", "b"], 200)
    hits = np.r_[np.ones(200), np.zeros(200)]  # one scene always succeeds, the other never: 400 waypoints, but 2 scenes
    draws = scene_bootstrap(scenes, reps=500, seed=0)
    lo, hi = interval(hits, draws)
    assert lo <= 0.05 and hi >= 0.95, "a waypoint-level bootstrap would claim 0.5 +- 0.05 here"
    assert interval(np.full(400, 0.3), draws) == pytest.approx((0.3, 0.3))
    other = hits.copy()
    other[:10] = 0  # the same waypoints, 10 worse
    d = paired_difference(hits, other, draws)
    assert d["difference"] == pytest.approx(10 / 400) and 0 <= d["low"] <= d["high"] < 0.1  # paired: the scene spread cancels
    assert interval(other, draws)[1] - interval(other, draws)[0] > 0.9  # unpaired, each method's own interval spans it all


def test_the_prior_is_the_training_splits_success_per_cell(small_version):
    from model.evaluation.evaluate import EvalConfig
    from model.methods.methods import train_prior
    from pipeline.contract import success
    from storage.reader import ShardArrays
    from storage.versions import load_version, open_version, shard_dirs

    root, name = small_version
    manifest = load_version(root, name)
    prior = train_prior(EvalConfig(levels=(0, 50)).fit_data(open_version(root, name)))
    for lvl in (0, 50):
        grids = [success(*ShardArrays(d).locmap_errors(lvl), 0.25, 2.0) for d in shard_dirs(root, manifest, "train")]
        expect = np.concatenate(grids).mean(axis=0)
        np.testing.assert_allclose(prior[lvl], expect)
        assert prior[lvl].shape == (3, 6) and 0 < prior[lvl].mean() < 1


def _lwl_views(n: int = 1800, bins: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Views laid out as LWL's features (5 channels x bins, channel-major), a third of the bins empty, and a rare label
    that the depth of bin 0 decides: (per-bin features (n, bins^2, 5), X, y)."""
    rng = np.random.default_rng(0)
    f = rng.normal([0.5, 0.5, 0.0, 0.0, 3.0], [0.2, 0.2, 1.0, 1.0, 0.5], (n, bins * bins, 5)).astype(np.float32)
    f[..., 4] = np.abs(f[..., 4]) + 0.2  # depth > 0 where a bin is occupied
    f[rng.random((n, bins * bins)) < 0.33] = 0.0  # empty bins
    X = np.transpose(f, (0, 2, 1)).reshape(n, -1)
    return f, X, X[:, 4 * bins * bins] > 3.6


def test_lwl_trains_as_its_reference_standardised_per_channel_and_picked_by_val_selection():
    """Features laid out as LWL's (5 channels x bins), a third of the bins empty: the standardisation is per channel
    over occupied bins only (the reference's), the kept epoch is the best by val selection success, and the rare
    class is found (balanced loss)."""
    f, X, y = _lwl_views()
    val_ok = y[1200:].reshape(-1, 6)  # 100 val waypoints of 6 views each
    m, info = B.train_lwl(X[:1200], y[:1200], (X[1200:], val_ok), epochs=300, patience=5, lr=1e-3)
    occ = f[:1200, :, 4] > 0
    np.testing.assert_allclose(m.mean.numpy(), f[:1200][occ].mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(m.std.numpy(), f[:1200][occ].std(0), rtol=1e-3, atol=1e-4)
    assert info["epochs_run"] < 300 and info["val_selection_success"] == max(info["val_history"])
    assert info["val_history"][info["best_epoch"]] == info["val_selection_success"]
    assert info["val_selection_success"] == pytest.approx(B.val_selection_success(m, X[1200:], val_ok))  # the kept weights
    with torch.inference_mode():
        pred = m(torch.from_numpy(X[1200:])).numpy() > 0
        empty = m.standardise(torch.zeros(1, X.shape[1]))
    yv = y[1200:]
    assert (pred[yv]).mean() > 0.7 and (~pred[~yv]).mean() > 0.7  # balanced: the rare class is found too
    assert torch.count_nonzero(empty) == 0  # an empty bin stays at 0 after the standardisation
    assert isinstance(m.net[0], torch.nn.Dropout) and m.net[0].p == 0.5  # dropout on the input too


def test_a_killed_lwl_training_resumes_to_the_weights_of_an_uninterrupted_one(tmp_path):
    """The state written after each epoch (model, Adam, both RNGs, the best epoch so far) carries a training over a
    kill: 3 epochs, then a new call for 6, ends bit for bit where 6 epochs in one go end; another training's state
    (other settings) is not resumed."""
    _, X, y = _lwl_views()
    val = (X[1200:], y[1200:].reshape(-1, 6))
    kw = dict(epochs=6, patience=50, lr=1e-3)
    whole, info_whole = B.train_lwl(X[:1200], y[:1200], val, **kw)
    part = tmp_path / "lwl.partial.pt"
    B.train_lwl(X[:1200], y[:1200], val, **(kw | {"epochs": 3}), resume=part)
    assert torch.load(part, weights_only=False)["progress"]["epoch"] == 2  # killed after its third epoch
    resumed, info = B.train_lwl(X[:1200], y[:1200], val, **kw, resume=part)
    assert info == info_whole and len(info["val_history"]) == 6
    assert all(torch.equal(a, b) for a, b in zip(whole.state_dict().values(), resumed.state_dict().values(), strict=True))
    fresh, _ = B.train_lwl(X[:1200], y[:1200], val, **kw, seed=1)
    other, _ = B.train_lwl(X[:1200], y[:1200], val, **kw, seed=1, resume=part)  # the seed-0 state is not this one's
    assert all(torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), other.state_dict().values(), strict=True))


def test_lwl_trains_on_the_threads_omp_num_threads_asks_for_else_every_core(monkeypatch):
    from model.methods.lwl_training import training_threads

    before = torch.get_num_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    torch.set_num_threads(3)
    with training_threads():
        assert torch.get_num_threads() == 1  # make curve's one thread is kept on a busy machine
    assert torch.get_num_threads() == 3
    monkeypatch.delenv("OMP_NUM_THREADS")
    torch.set_num_threads(1)
    with training_threads():
        assert torch.get_num_threads() == len(os.sched_getaffinity(0))
    assert torch.get_num_threads() == 1
    torch.set_num_threads(before)


def test_lwl_reads_a_cache_a_read_only_root_ships_and_caches_a_new_one_in_the_users_folder(small_version, tmp_path, monkeypatch):
    """A dataset shared read-only can be evaluated: LWL's weights go to $XDG_CACHE_HOME/actloc/lwl instead."""
    import shutil

    from model.evaluation.evaluate import EvalConfig
    from model.methods import lwl_training as L
    from storage.versions import open_version

    root, name = small_version
    v = open_version(root, name)
    cfg = EvalConfig(levels=(0,), lwl_epochs=1, seed=11)
    users = tmp_path / "xdg" / "actloc" / "lwl"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(L, "_writable", lambda d: not str(d).startswith(str(root)))  # the root as if mounted read-only
    _, info = L.train_lwl_on(cfg.fit_data(v))
    shipped = root / "cache" / "lwl" / f"{info['cache_key']}.pt"
    assert (users / shipped.name).is_file() and not shipped.exists()
    shipped.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(users / shipped.name, shipped)  # as if the root came with it
    _, again = L.train_lwl_on(cfg.fit_data(v))
    assert again["cached"] and not (users / shipped.name).exists()
    shipped.unlink()


def test_lwl_is_trained_once_per_version_and_settings(small_version, tmp_path):
    from model.evaluation.evaluate import EvalConfig
    from model.methods.lwl_training import drop_stale_spills, lwl_views, spill_path, train_lwl_on
    from storage.versions import open_version

    root, name = small_version
    v = open_version(root, name)
    manifest = v.manifest
    cfg = EvalConfig(levels=(0,), lwl_epochs=1, seed=7)
    m1, info1 = train_lwl_on(cfg.fit_data(v))
    m2, info2 = train_lwl_on(cfg.fit_data(v))
    assert "cached" not in info1 and info2["cached"] and info2["views"] == info1["views"]
    assert not list((root / "cache" / "lwl").glob("*.partial.pt"))  # the resume files go once the cache is written
    assert not list((root / "cache" / "lwl").glob(".tmp-*"))  # and the mapped features file once training ends
    stale, live = spill_path(root, 2**22 + 1), spill_path(root, os.getpid())  # a killed training's file, a running one's
    stale.write_bytes(b"x"), live.write_bytes(b"x")
    drop_stale_spills(root)
    assert not stale.exists() and live.exists()
    live.unlink()
    assert set(m1) == {"lwl", "lwl_0.25m2deg"}  # at the reference's threshold and at ours
    for k in m1:
        assert all(torch.equal(a, b) for a, b in zip(m1[k].state_dict().values(), m2[k].state_dict().values(), strict=True))
    data = cfg.fit_data(v)
    mapped, in_memory = lwl_views(data, "train", into=tmp_path / "x.npy"), lwl_views(data, "train")
    assert isinstance(mapped[0], np.memmap) and all(np.array_equal(a, b, equal_nan=True) for a, b in zip(mapped[:3], in_memory[:3], strict=True))
    _, info3 = train_lwl_on(EvalConfig(levels=(0,), lwl_epochs=2, seed=7).fit_data(v))
    assert "cached" not in info3  # other settings train again
    # a shard rebuilt under the same version name (another shard id) trains it again
    first = manifest["splits"]["train"][0]
    changed = dict(manifest, shards=[dict(e, shard_id="f" * 16) if e["scene_id"] == first else e for e in manifest["shards"]])
    _, info4 = train_lwl_on(cfg.fit_data(replace(v, manifest=changed)))
    assert "cached" not in info4


def test_predict_scores_a_map_with_a_registered_method_that_needs_no_data(small_map, tmp_path):
    """`actloc predict --method max_visibility`: the registry's method on a map folder, the same files as a
    checkpoint's; a method that learns from a dataset is refused before any work."""
    from model.methods.methods import MAX_REPROJ_ERROR_PX
    from pipeline.frustum import frustum_counts
    from pipeline.geometry import Grid, Intrinsics
    from pipeline.maps.map_files import load_landmarks

    from .test_inputs import cli

    wp = tmp_path / "wp.txt"
    np.savetxt(wp, [[1.0, 1.0, 1.2], [2.0, 1.5, 0.8]])
    code, out, err = cli(["predict", "--method", "max_visibility", "--map", str(small_map[0]), "--waypoints", str(wp), "--out", str(tmp_path / "p"), "--json"])
    assert code == 0, err[-2000:]
    s = json.loads(out.strip().splitlines()[-1])
    got = np.load(tmp_path / "p" / "locmaps.npy")
    lm = load_landmarks(small_map[0])
    seen = lm["xyz"][lm["error"] < MAX_REPROJ_ERROR_PX]
    np.testing.assert_array_equal(got[1], frustum_counts(seen, np.loadtxt(wp)[1], Grid(), Intrinsics()))
    assert s["method"] == "max_visibility" and len(list((tmp_path / "p" / "png").glob("*.png"))) == 2 == s["pngs"]
    code, out, err = cli(["predict", "--method", "max_visibility", "--map", str(small_map[0]), "--waypoints", str(wp), "--out", str(tmp_path / "p1"),
                          "--pngs", "1", "--json"])  # fmt: skip
    assert code == 0 and len(list((tmp_path / "p1" / "png").glob("*.png"))) == 1 and np.load(tmp_path / "p1" / "locmaps.npy").shape[0] == 2
    code, _, err = cli(["predict", "--method", "lwl", "--map", str(small_map[0]), "--waypoints", str(wp), "--out", str(tmp_path / "q"), "--json"])
    assert code == 2 and "learns from a dataset" in err and not (tmp_path / "q").exists()
    code, _, err = cli(["predict", "--model", str(wp), "--method", "fif", "--map", str(small_map[0]), "--waypoints", str(wp), "--out", str(tmp_path / "r")])
    assert code == 2 and "--model/--method" in err
    code, _, err = cli(["predict", "--method", "fif", "--count-weight", "4", "--map", str(small_map[0]), "--waypoints", str(wp), "--out", str(tmp_path / "s")])
    assert code == 2 and "--count-weight" in err and not (tmp_path / "s").exists()  # the weight is ActLoc's: refused before any work


def test_test_time_settings_reach_the_evaluation_and_its_report(small_version, tmp_path):
    """Averaging over draws and turns, and the count weight: a large one selects as max-visibility does."""
    from model.evaluation import evaluate
    from model.train import TrainConfig, main

    root, name = small_version
    meta = main(TrainConfig(root=str(root), version=name, size="tiny", epochs=1, registry=str(tmp_path / "m"), levels=(0, 50), visibility=True))
    cfg = evaluate.EvalConfig(levels=(0, 50), methods=("max_visibility",), latency_grids=(), heatmaps=0, tta=(2, 3))
    res = evaluate.evaluate(root, name, [meta["checkpoint"]], cfg)
    assert res["inputs"]["actloc"]["test_draws"] == 2 and res["inputs"]["actloc"]["test_turns"] == 3
    assert "2 subsample draws x 3 yaw turns" in res["sees"]["actloc"]
    plain = evaluate.evaluate(root, name, [meta["checkpoint"]], evaluate.EvalConfig(levels=(0, 50), methods=("max_visibility",), latency_grids=(), heatmaps=0))
    assert plain["inputs"]["actloc"]["test_turns"] == 1 and "yaw turns" not in plain["sees"]["actloc"]
    assert plain["methods"]["max_visibility"] == res["methods"]["max_visibility"]  # the baselines are untouched
    assert plain["inputs"]["actloc"]["test_count_weight"] == 0 and "**" not in plain["sees"]["actloc"]
    cfg = dict(levels=(0, 50), methods=("max_visibility",), latency_grids=(), heatmaps=0)
    heavy = evaluate.evaluate(root, name, [meta["checkpoint"]], evaluate.EvalConfig(**cfg, count_weight=1e4))
    assert heavy["inputs"]["actloc"]["test_count_weight"] == 1e4 and "** 10000" in heavy["sees"]["actloc"]
    assert any(lv["methods"]["actloc"] != lv["methods"]["max_visibility"] for lv in plain["levels"].values())
    for level, own in zip(heavy["levels"].values(), plain["levels"].values(), strict=True):  # max-visibility's choices
        assert level["methods"]["actloc_counted"] == level["methods"]["max_visibility"]
        assert level["methods"]["actloc"] == own["methods"]["actloc"]  # `actloc` stays the network's own answer
    assert "actloc_counted" not in plain["methods"] and "actloc_counted" in heavy["ci"]


def test_evaluate_refuses_levels_it_has_not_a_fit_root_alone_and_a_meaningless_count_weight(small_version, tmp_path):
    from .test_inputs import cli

    root, name = small_version
    base = ["evaluate", "--model", "pretrained", "--version", name, "--root", str(root), "--out", str(tmp_path / "r")]
    for levels in ("7", "0,7"):
        code, _, err = cli([*base, "--levels", levels])
        assert code == 2 and "[7] %" in err and "not labelled at" in err and "0,50" in err and "Traceback" not in err, err[-1500:]
    code, _, err = cli([*base, "--fit-root", "/nonexistent"])
    assert code == 2 and "--fit-root" in err and "--fit-version" in err
    code, _, err = cli([*base, "--count-weight", "1e9"])
    assert code == 2 and "--count-weight" in err
    assert not (tmp_path / "r").exists()
