"""The learning curve: nested subsets published as versions, ActLoc and LWL trained on the same homes, resumable."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from model.protocol import learning_curve as lc
from pipeline.errors import InputError
from storage.versions import load_version


def test_subsets_are_nested_by_name_and_extend_when_homes_are_added():
    names = {f"id{i}": f"home{100 + (7 * i) % 12}" for i in range(12)}
    a = lc.nested_subsets(names, (2, 5, 12))
    assert set(a[2]) <= set(a[5]) <= set(a[12]) == set(names)
    assert sorted(names[i] for i in a[2]) == ["home100", "home101"]
    more = names | {f"new{i}": f"home{200 + i}" for i in range(5)}  # homes built later sort after
    assert lc.nested_subsets(more, (2, 5)) == {k: a[k] for k in (2, 5)}
    with pytest.raises(InputError, match="13"):
        lc.nested_subsets(names, (2, 13))


def test_log_fit_recovers_a_log_linear_curve():
    ks = [5, 10, 20, 40]
    f = lc.log_fit(ks, [0.5 + 0.03 * np.log(k) for k in ks], at=90)
    assert f["predicted"] == pytest.approx(0.5 + 0.03 * np.log(90))
    assert f["per_doubling"] == pytest.approx(0.03 * np.log(2))


def test_a_curve_of_one_point_writes_strict_json_and_says_it_has_no_fit():
    """The curve is written after every point: one point has no fit, and no NaN reaches the JSON file."""
    fig = {"success": 0.5, "ci": [0.4, 0.6]}
    row = {m: fig for m in (*lc.METHODS, "upper_bound")} | {"paired": {m: {"difference": 0.1, "low": 0.0, "high": 0.2} for m in lc.PAIRED}}
    summary = lc.summarize({5: {"procedural": {"levels_figures": {"0": row}}}}, 90)
    json.dumps(summary, allow_nan=False)
    assert summary["procedural"]["0"]["fit"]["actloc"]["predicted"] is None
    assert "needs two sizes" in lc.markdown(summary, "t") and "| 5 |" in lc.markdown(summary, "t")


def test_curve_trains_each_subset_once_and_scores_the_test_track(small_version, tmp_path, monkeypatch):
    root0, version = small_version
    root = tmp_path / "store"
    shutil.copytree(root0, root)
    settings = {"size": "tiny", "epochs": 1, "levels": (0, 50), "max_cameras": 16}
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"train": settings}))
    kw = dict(levels=(0, 50), lwl_epochs=2, registry=tmp_path / "models", reports=tmp_path / "reports", out=tmp_path / "out", log=tmp_path / "log.tsv",
              recipe=recipe)  # fmt: skip
    summary = lc.run(root, version, settings, [("test", str(root), version)], (1, 2), **kw, split="test")
    from storage.versions import list_versions

    names = {int(v.split("-")[0][5:]): v for v in list_versions(root) if v.startswith("train")}
    assert sorted(names) == [1, 2]
    one, two = (load_version(root, names[k]) for k in (1, 2))
    assert set(one["splits"]["train"]) < set(two["splits"]["train"]) <= set(load_version(root, version)["splits"]["train"])
    assert one["splits"]["val"] == two["splits"]["val"] == load_version(root, version)["splits"]["val"]
    for sub in (one, two):
        meta = json.loads((tmp_path / "models" / f"curve-{sub['name']}" / "meta.json").read_text())
        assert meta["dataset_version"] == sub["name"]
    t = summary["test"]["0"]
    assert t["sizes"] == [1, 2]
    assert t["max_visibility"][0] == t["max_visibility"][1]  # learns nothing: the same on the same test homes
    assert all(0 <= v["success"] <= u["success"] for v, u in zip(t["actloc"], t["upper_bound"], strict=True))
    for name in ("learning_curve.json", "learning_curve.md", "learning_curve.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    assert "| 2 |" in (tmp_path / "out" / "learning_curve.md").read_text()
    log = (tmp_path / "log.tsv").read_text().splitlines()
    assert len(log) == 1 + 2 and all(str(recipe) in line for line in log[1:])  # header, one scoring per subset, naming the recipe
    best = tmp_path / "models" / f"curve-{names[1]}" / "best.pt"
    before = best.stat().st_mtime_ns
    assert lc.run(root, version, settings, [("test", str(root), version)], (1, 2), **kw, split="test") == json.loads(json.dumps(summary))
    assert best.stat().st_mtime_ns == before  # resumed: nothing trained again
    assert len((tmp_path / "log.tsv").read_text().splitlines()) == 3  # nor scored again
    from storage.versions import publish, shard_dirs

    base = load_version(root, version)
    publish(root, "v1again", shard_dirs(root, base), splits={k: base["splits"][k] for k in ("train", "val", "test")})
    lc.run(root, "v1again", settings, [("test", str(root), version)], (1, 2), **kw, split="test")  # the same homes from another version
    assert best.stat().st_mtime_ns == before and len([v for v in list_versions(root) if v.startswith("train")]) == 2
    run_dir, sub = lc.point(root, "v1again", 2, tmp_path / "models")  # make benchmark's model: the largest point's run
    assert sub == names[2] and (run_dir / "best.pt").exists() and json.loads((run_dir / "meta.json").read_text())["dataset_version"] == sub
    with pytest.raises(InputError, match="no trained run"):
        lc.point(root, version, 1, tmp_path / "elsewhere")  # a registry the curve never trained in
    from model import registry
    from model.protocol import release as pretrained

    for module in (pretrained, registry):
        monkeypatch.setattr(module, "PRETRAINED", tmp_path / "pretrained" / "best.pt")  # not the shipped model
    shipped = pretrained.publish(run_dir, recipe, count_weight=16)  # make benchmark's last step: the largest point becomes the pretrained model
    meta = json.loads((shipped.parent / "meta.json").read_text())
    assert shipped.read_bytes() == (run_dir / "best.pt").read_bytes() and meta["dataset_version"] == sub and sub in meta["made_by"]
    assert meta["count_weight"] == 16.0  # recorded; predict answers with the network's own answer unless asked to weigh
    assert registry.count_weight_of(shipped) == 0.0 and registry.count_weight_of(shipped, 16) == 16.0
