"""The benchmark's chain as a flow (flows/benchmark.py): its steps in order, a step whose product is there skipped,
and the sealed split never scored twice for the same checkpoints."""

import hashlib
import json
from dataclasses import replace

import pytest

from flows.benchmark import BenchmarkConfig, _scored, steps


def test_the_chain_builds_the_sealed_split_first_scores_each_track_once_and_releases_last():
    names = [s.name for s in steps(BenchmarkConfig())]
    assert names[:3] == ["homes-catalog-heldout", "build-heldout", "build-catalog-heldout"]  # before anything is tuned
    assert names.index("recipe") < names.index("score-procedural") < names.index("score-catalog") < names.index("score-real-stress")
    assert names[-2:] == ["tracks", "release"] and len(names) == len(set(names))


def test_a_tracks_scoring_is_done_exactly_when_its_results_hold_these_checkpoints(tmp_path):
    cfg = BenchmarkConfig(out=str(tmp_path / "results"), models=str(tmp_path / "models"), train_version="v")
    track = cfg.tracks[0]
    done = _scored(cfg, track)
    assert not done()  # no recipe chosen yet
    cfg.recipe.parent.mkdir(parents=True)
    cfg.recipe.write_text(json.dumps({"name": "recipe-20"}))
    shas = {}
    for run, weights in (("recipe-20", b"chosen"), (cfg.ablation, b"paper")):
        (cfg.registry / run).mkdir(parents=True)
        (cfg.registry / run / "best.pt").write_bytes(weights)
        shas[f"{run}/best.pt"] = hashlib.sha256(weights).hexdigest()
    assert not done()  # never scored
    res = tmp_path / "results" / "sealed" / track.name / "results.json"
    res.parent.mkdir(parents=True)
    res.write_text(json.dumps({"provenance": {"checkpoints": shas}}))
    assert done()
    (cfg.registry / "recipe-20" / "best.pt").write_bytes(b"retrained")  # another model: a new method, its own one scoring
    assert not done()


@pytest.mark.usefixtures("harness")
def test_the_flow_runs_a_step_once_and_skips_it_when_rerun(tmp_path):
    from flows.benchmark import benchmark

    cfg = replace(BenchmarkConfig(), heldout_homes=str(tmp_path / "h"), heldout_seeds=(110,))
    assert benchmark(cfg, ("homes-h",)) == {"homes-h": "ran"}
    home = tmp_path / "h" / "catalog110.sh3d"
    assert home.is_file() and home.stat().st_size > 1000
    assert benchmark(cfg, ("homes-h",)) == {"homes-h": "skipped"}
    with pytest.raises(Exception, match="names no step"):
        benchmark(cfg, ("no-such-step",))
