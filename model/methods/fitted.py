"""Learned baselines fitted once and kept in a file: what an evaluation needs of a training version, without it.

An evaluation compares ActLoc with every registered method; the learned ones (LWL, the prior, FIF's chosen variant,
gbdt) train on a version's train/val splits. A pretrained model ships them beside it (``models/pretrained/
baselines.pt``), so a user can evaluate it against every baseline on homes of their own that hold no train split and
without its training data: ``actloc evaluate`` reads the file beside the checkpoint when the checkpoint's training
version is not on the machine, or the file ``--baselines`` names; ``--save-baselines`` writes one. The file names the
version, scenes and levels it was fitted on: an evaluation of any of those scenes, or of a level it was not fitted
at, is refused."""

from __future__ import annotations

import json
import logging
import pickle
import zipfile
from pathlib import Path

import torch

from model.provenance import portable
from pipeline.errors import InputError
from storage.layout import sha256_file

from . import methods as M

log = logging.getLogger(__name__)

FILE = "baselines.pt"  # beside a checkpoint: its learned baselines
FORMAT = "actloc-baselines/1"


def _plain(d: dict) -> dict:
    """A fit's report as JSON values (numpy scalars become floats), which a weights-only load reads."""
    return json.loads(json.dumps(d, default=float))


def save(path: Path, fitted: list[M.Method], fits: dict, root: Path, manifest: dict, levels, provenance: dict) -> Path:
    """Write the fitted state of every method in ``fitted`` that keeps one, and what it was fitted on."""
    from pipeline.atomic import write_with

    states = {m.name: s for m in fitted if (s := m.state()) is not None}
    doc = {
        "format": FORMAT,
        "fit": {
            "root": portable(root), "version": manifest["name"], "levels": [int(x) for x in levels], "provenance": _plain(provenance),
            "scenes": sorted({s for k in ("train", "val") for s in manifest["splits"].get(k, [])}),
        },
        "states": states,
        "fits": {m.name: _plain(fits.get(m.name) or {}) for m in fitted if m.name in states},
    }  # fmt: skip
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_with(Path(path), lambda f: torch.save(doc, f))
    return Path(path)


def load(path: Path) -> dict:
    """A baselines file; InputError naming it when it is missing, damaged or something else."""
    path = Path(path)
    fix = "Pass the baselines.pt an evaluation wrote (--save-baselines), or --fit-root/--fit-version to fit them."
    if not path.is_file():
        raise InputError(path, "does not exist", fix)
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, RuntimeError, ValueError) as e:
        raise InputError(path, f"cannot be read as fitted baselines ({type(e).__name__})", fix) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(path, f"is not a file of fitted baselines ({FORMAT})", fix)
    return doc | {"path": str(path), "sha256": sha256_file(path)}


def beside(checkpoint: Path) -> Path:
    return Path(checkpoint).parent / FILE


def apply(doc: dict, others: list[M.Method], manifest: dict, split: str, levels) -> dict:
    """Give each method its fitted state from ``doc`` (a method that learns and is not there is refused); returns
    each one's fit report, marked with the file. Refused, before any scoring: an evaluated scene the baselines
    trained or chose on, a level they were not fitted at."""
    fit, path = doc["fit"], doc["path"]
    if seen := set(fit["scenes"]) & set(manifest["splits"].get(split, [])):
        what = f"was fitted on {len(seen)} {split} scenes of {manifest['name']!r} (version {fit['version']!r} trains or chooses on them)"
        raise InputError(path, what, "Evaluate other scenes, or fit the baselines on a version without them.")
    if missing := sorted(set(levels) - set(fit["levels"])):
        have = ",".join(map(str, fit["levels"]))
        raise InputError(path, f"was fitted at sparsity {have} %, not {missing}", f"Evaluate at those levels (--levels {have}), or fit the baselines again.")
    fits = {}
    for m in others:
        if m.name in doc["states"]:
            m.load_state(doc["states"][m.name])
            fits[m.name] = dict(doc["fits"].get(m.name, {})) | {"from": path}
        elif m.learns or type(m).state is not M.Method.state:
            raise InputError(path, f"holds no fitted {m.name!r}", "Fit the baselines with --fit-root/--fit-version, or save them again with it.")
        else:
            fits[m.name] = m.fit(None)  # a method that learns nothing (its fit reads no data)
    log.info("learned baselines from %s (fitted on version %s of %s)", path, fit["version"], fit["root"])
    return fits


def fit_and_save(root: Path, version: str, out: Path, levels=(0,), lwl_epochs: int = 300, names: tuple[str, ...] | None = None) -> Path:
    """``fit_and_save_version`` of ``version`` of ``root``, opened here."""
    from storage.versions import open_version

    return fit_and_save_version(open_version(Path(root), version), out, levels, lwl_epochs, names)


def fit_and_save_version(v, out: Path, levels=(0,), lwl_epochs: int = 300, names: tuple[str, ...] | None = None) -> Path:
    """Fit every registered method (or ``names``) on ``version``'s train/val splits at ``levels``, as an evaluation
    fits them, and write the file (a model's release step: ``models/pretrained/baselines.pt``)."""
    from model import provenance

    data = M.FitData(v.root, v.manifest, tuple(levels), lwl_epochs=lwl_epochs)
    others = M.baselines(names)
    fits = {m.name: m.fit(data) for m in others}
    return save(Path(out), others, fits, v.root, v.manifest, levels, provenance.record(v))


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=fit_and_save.__doc__)
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--version", required=True, help="the version the model trained on")
    ap.add_argument("--levels", type=lambda t: [int(x) for x in t.split(",")], default=[0], help="sparsity levels the evaluations ask for (0,30,60,90)")
    ap.add_argument("--lwl-epochs", type=int, default=300)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    print(f"fitted baselines: {fit_and_save(a.root, a.version, a.out, tuple(a.levels), a.lwl_epochs)}")


if __name__ == "__main__":
    main()
