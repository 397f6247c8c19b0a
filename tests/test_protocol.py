"""The protocol's bookkeeping: provenance of every result, the recipe file `make benchmark` trains from, the log of
every test scoring."""

from __future__ import annotations

import json
import subprocess

import pytest

from model import provenance
from model.train import read_recipe, train_config
from pipeline.errors import InputError


def test_provenance_names_the_commit_the_data_and_the_checkpoint(small_version, tmp_path):
    root, name = small_version
    ck = tmp_path / "best.pt"
    ck.write_bytes(b"weights")
    from storage.versions import open_version

    p = provenance.record(open_version(root, name), [ck], argv=["actloc", "evaluate", "--root", "a b"])
    commit = subprocess.run(["git", "-C", str(provenance.REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert p["commit"] == commit and isinstance(p["dirty"], bool)
    manifest = (root / "versions" / f"{name}.json").read_bytes()
    import hashlib

    assert p["manifest_sha256"] == hashlib.sha256(manifest).hexdigest() and p["version"] == name
    assert p["checkpoints"] == {str(ck): hashlib.sha256(b"weights").hexdigest()}
    assert p["command"] == "actloc evaluate --root 'a b'"
    text = "\n".join(provenance.markdown(p))
    assert commit[:12] in text and p["manifest_sha256"] in text


def test_outside_a_checkout_the_commit_is_unknown_not_made_up(tmp_path):
    assert provenance.git_state(tmp_path) == {"commit": None, "dirty": None}


def test_the_scoring_log_appends_one_line_per_scoring(tmp_path):
    log = tmp_path / "results" / "test_log.tsv"
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"train": {"epochs": 3}}))
    p = {"version": "v", "manifest_sha256": "ab" * 32, "commit": "cd" * 20, "dirty": False, "checkpoints": {"m.pt": "ef" * 32}}
    provenance.log_scoring(log, "selection", "test", p, tmp_path / "rep", recipe)
    provenance.log_scoring(log, "planning", "test", p | {"dirty": True}, tmp_path / "rep2")
    rows = [line.split("\t") for line in log.read_text().splitlines()]
    assert rows[0] == list(provenance.LOG_FIELDS) and len(rows) == 3
    first = dict(zip(rows[0], rows[1], strict=True))
    assert first["what"] == "selection" and first["commit"] == "cd" * 6 and first["recipe"].startswith(str(recipe))
    assert dict(zip(rows[0], rows[2], strict=True))["dirty"] == "True"


def test_a_recipe_file_sets_training_settings_only(tmp_path):
    good = tmp_path / "recipe.json"
    good.write_text(json.dumps({"name": "recipe-6", "train": {"size": "small", "levels": [0, 30], "visibility": True, "epochs": 3}}))
    settings, run = read_recipe(good)
    assert run == "recipe-6" and train_config(**settings).levels == (0, 30) and train_config(**settings).visibility
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train": {"root": "elsewhere", "epochs": 3}}))
    with pytest.raises(InputError, match="root"):
        read_recipe(bad)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(InputError, match="not a recipe"):
        read_recipe(tmp_path / "broken.json")
    with pytest.raises(InputError, match="does not exist"):
        read_recipe(tmp_path / "missing.json")


def test_recipes_are_not_compared_on_fewer_than_four_val_homes(small_version, tmp_path, capsys):
    from actloc.cli import main

    root, name = small_version
    assert main(["protocol", "recipe", "--root", str(root), "--version", name, "--out", str(tmp_path)]) == 2  # bad input, before any training
    assert "val homes" in capsys.readouterr().err
    assert not (tmp_path / "recipe.json").exists()


def test_a_recipe_is_chosen_by_the_mean_over_its_val_tracks(small_version, monkeypatch, tmp_path):
    from actloc.cli import main
    from model.protocol import recipes as recipe
    from storage.reader import read_success
    from storage.versions import load_version, publish, shard_dirs

    root, name = small_version
    [test_shard] = shard_dirs(root, load_version(root, name), "test")
    track = f"track-{tmp_path.name}"  # a version whose val home the candidates never saw: the session version's test home
    publish(root, track, [test_shard], splits={"train": [], "val": [read_success(test_shard)["scene_id"]], "test": []})
    monkeypatch.setattr(recipe, "MIN_VAL_HOMES", 2)
    which = list(recipe.RECIPES).index("small, no rotations, 64 cameras, visibility, reliability")
    argv = ["protocol", "recipe", "--root", str(root), "--version", name, "--recipes", str(which), "--epochs", "1", "--levels", "0,50",
            "--registry", str(tmp_path / "m"), "--out", str(tmp_path), "--val-track", f"a={root}:{track}", "--val-track", f"b={root}:{track}"]  # fmt: skip
    assert main([*argv, "--json"]) == 0
    chosen = json.loads((tmp_path / "recipe.json").read_text())
    [(cand, score)] = chosen["candidates"].items()
    ckpt = tmp_path / "m" / chosen["name"] / "best.pt"
    alone = recipe.track_success(ckpt, str(root), track, (0, 50))
    assert recipe.track_success([ckpt, ckpt], str(root), track, (0, 50)) == pytest.approx(alone)  # an ensemble of one model twice
    assert score == pytest.approx(alone) and chosen["chosen_on"]["tracks"] == {"a": f"{root}:{track}", "b": f"{root}:{track}"}
    assert chosen["train"]["reliability"] and chosen["train"]["levels"] == [0, 50]
    table = (tmp_path / "recipes.txt").read_text()
    assert "a val selection success" in table and "mean over the val tracks" in table
    with pytest.raises(InputError, match="NAME=ROOT:VERSION"):
        recipe.parse_track("no-equals-sign")
