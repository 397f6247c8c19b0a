"""The model registry: a folder of training runs, ``<registry>/<run>/{best.pt, last.pt, meta.json, curves.png}``.

Saving is atomic (a killed run never leaves half a checkpoint), loading checks that the file is a checkpoint,
and ``latest`` / ``resolve`` are the lookups the CLI and the flows share.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch

from pipeline.atomic import write_with
from pipeline.errors import InputError

from .actloc import ActLoc, ActLocConfig

CHECKPOINT_KEYS = ("model", "model_config", "train_config")
# The benchmark's chosen model, committed (make benchmark refreshes it): what predict and plan use without --model.
PRETRAINED = Path(__file__).resolve().parents[1] / "models" / "pretrained" / "actloc.pt"


def pretrained() -> Path:
    if not PRETRAINED.is_file():
        raise InputError(
            "--model", f"not given, and the pretrained model {PRETRAINED} is missing", "Pass --model CKPT, or run `make benchmark` (it refreshes it)."
        )
    return PRETRAINED


def count_weight_of(checkpoint: Path, given: float | None = None) -> float:
    """The test-time count weight a checkpoint answers with: ``given`` when the user asks for one, else none (0):
    `actloc` is the network's own answer; a count-weighted one is asked for by name (``--count-weight``) and labelled
    as such. The pretrained model's meta.json still records the weight val chose for it (model.protocol.release)."""
    return 0.0 if given is None else float(given)


def save(state: dict, path: Path) -> None:
    """Whole or not at all (temporary file, fsync, rename)."""
    write_with(Path(path), lambda f: torch.save(state, f))


FIX = "Pass best.pt of a run under the model registry (actloc train writes it), or 'latest'."


def _check_file(path: Path) -> Path:
    if not Path(path).is_file():
        raise InputError(path, "is not a checkpoint file", FIX)
    return Path(path)


def read(path: Path, device: str = "cpu") -> dict:
    """A checkpoint's dict; InputError naming the file when it is missing or not an ActLoc checkpoint."""
    path = _check_file(path)
    try:
        ck = torch.load(path, map_location=device, weights_only=False)
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, RuntimeError, ValueError, AttributeError, ModuleNotFoundError) as e:
        raise InputError(path, f"is not an ActLoc checkpoint ({type(e).__name__})", FIX) from None
    if not isinstance(ck, dict) or any(k not in ck for k in CHECKPOINT_KEYS):
        raise InputError(path, "is a torch file but not an ActLoc checkpoint (no model/model_config/train_config)", FIX)
    return ck


def load(path: Path, device: str = "cpu") -> tuple[ActLoc, dict]:
    """The model of a checkpoint, in eval mode, and the checkpoint's dict."""
    ck = read(path, device)
    # a checkpoint from before query_cells had one query per cell at any grid
    model = ActLoc(ActLocConfig(**{"query_cells": 0, **ck["model_config"]})).to(device)
    model.load_state_dict(ck["model"])
    model.eval()
    return model, ck


def latest(registry: Path) -> Path:
    """The newest best.pt of the registry."""
    found = sorted(Path(registry).glob("*/best.pt"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise InputError(registry, "holds no trained model (no */best.pt)", "Train one first: actloc train (or the train/default deployment).")
    return found[-1]


def resolve(registry: Path, model: str) -> list[Path]:
    """Comma-separated checkpoint paths, ``latest`` (the registry's newest) or ``pretrained`` -> checkpoint files
    (each checked to be a file); ``none``: no checkpoint (the baselines alone)."""
    if model == "none":
        return []
    named = {"latest": lambda: latest(Path(registry)), "pretrained": pretrained}
    return [named[m]() if m in named else _check_file(m) for m in model.split(",") if m]
