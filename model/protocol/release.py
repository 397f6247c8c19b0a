"""Publish the benchmark's chosen model as the pretrained one (models/pretrained/): its best.pt and what made it.

`make benchmark` runs it (`actloc protocol release`) on the run its recipe choice chose; predict and plan answer with
the result when given no --model."""

from __future__ import annotations

import json
from pathlib import Path

from model.provenance import portable
from model.registry import PRETRAINED, read
from pipeline.atomic import replacing, write_json


def publish(run: Path, recipe: Path, count_weight: float = 0.0, levels=(0, 30, 60, 90)) -> Path:
    """Copy ``run``/best.pt over the pretrained model and write its meta (training scenes, val figure, commit, and the
    test-time count weight val chose, which predict and plan then answer with: model.registry.count_weight_of), and
    beside it the learned baselines fitted on its training version at ``levels`` (model.methods.fitted: evaluating it on homes
    without a train split then needs no training data)."""
    from model.methods import fitted

    run = Path(run)
    read(run / "best.pt")  # a file that is no checkpoint never becomes the pretrained model
    m = json.loads((run / "meta.json").read_text())
    meta = {
        "source": portable(run / "best.pt"),
        "made_by": f"the recipe {portable(recipe)} trained on {m['dataset_version']} (the benchmark's chosen run),"
        f" then actloc protocol release --run {portable(run)}",
        "recipe": json.loads(Path(recipe).read_text()),
        **{k: m[k] for k in ("dataset_version", "root", "train_scenes", "val_scenes", "best_epoch", "best_val_selection_success", "code_version")},
        **{k: m[k] for k in ("train_config", "model_config")},
        "count_weight": float(count_weight),
    }
    PRETRAINED.parent.mkdir(parents=True, exist_ok=True)
    with replacing(PRETRAINED) as tmp:
        tmp.write_bytes((run / "best.pt").read_bytes())
    bundle = fitted.fit_and_save(Path(m["root"]), m["dataset_version"], fitted.beside(PRETRAINED), tuple(levels))
    meta["root"] = portable(m["root"])
    meta["baselines"] = {"file": bundle.name, "levels": list(levels), "fitted_on": m["dataset_version"]}
    write_json(PRETRAINED.parent / "meta.json", meta, indent=1)
    return PRETRAINED
