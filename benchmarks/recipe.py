"""ActLoc training recipes side by side on one version: each trained on the train split and picked on the val split
(selection success at 0.25 m/2 deg over every trained sparsity level), with its CPU training minutes. The winner
within 45 minutes is the `benchmark` preset's recipe (flows/presets.py); the test split is never read here.

    .venv/bin/python -m benchmarks.recipe --root data/benchmark --version benchmark [--recipes a,b] [--epochs 30]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from benchmarks.table import print_table
from model import train
from model.evaluate import EvalConfig, _split_levels, train_prior
from model.metrics import selection_success
from pipeline.contract import HEADLINE, HEADLINE_THRESHOLD
from storage.versions import load_version

LEVELS = (0, 30, 60, 90)
BASE = {"levels": LEVELS, "max_cameras": 64}
RECIPES = {  # "..., visibility" won on val and is the benchmark preset's (flows/presets.py)
    "small, rotations, 64 cameras": {"size": "small", "rotate": True},
    "small, no rotations, 64 cameras": {"size": "small", "rotate": False},
    "medium, rotations, 64 cameras": {"size": "medium", "rotate": True},
    "small, rotations, all cameras": {"size": "small", "rotate": True, "max_cameras": None},
    "small, rotations, 64 cameras, 4 classes": {"size": "small", "rotate": True, "classes": 4},
    "small, no rotations, 64 cameras, density": {"size": "small", "rotate": False, "density": True},
    "small, no rotations, 64 cameras, visibility": {"size": "small", "rotate": False, "visibility": True},
    "small, no rotations, 64 cameras, visibility, selection loss": {"size": "small", "rotate": False, "visibility": True, "selection_loss": 1.0},
}


def prior_on_val(root: str, version: str) -> float:
    """The floor: the train split's per-cell success map, scored on the val split."""
    m = load_version(root, version)
    cfg = EvalConfig(levels=LEVELS)
    prior = train_prior(root, m, cfg)
    s, t, r = [], [], []
    for L in _split_levels(root, m, "val", LEVELS, cfg):
        s += [prior[L.level]] * len(L.waypoints)
        t.append(L.t_err)
        r.append(L.r_err)
    return selection_success(np.stack(s), np.concatenate(t), np.concatenate(r), (HEADLINE_THRESHOLD,))[HEADLINE]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default="data/benchmark")
    ap.add_argument("--version", default="benchmark")
    ap.add_argument("--recipes", help="comma-separated indices into RECIPES (default: all)")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--registry", default="models/recipes")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))  # 1 when recipes train side by side
    names = list(RECIPES)
    if args.recipes:
        names = [names[int(i)] for i in args.recipes.split(",")]
    rows = [("val selection success, prior (train split's cell map)", 100 * prior_on_val(args.root, args.version), f"% at {HEADLINE}")]
    for name in names:
        settings = BASE | RECIPES[name] | {"epochs": args.epochs}
        cfg = train.train_config(root=args.root, version=args.version, registry=args.registry, name=f"recipe-{list(RECIPES).index(name)}", **settings)
        t0 = time.perf_counter()
        meta = train.main(cfg)
        minutes = (time.perf_counter() - t0) / 60
        last = meta["metrics"][meta["best_epoch"]]
        ref = f"random {100 * last['val_random']:.1f}, UB {100 * last['val_upper_bound']:.1f}"
        note = f"% (best epoch {meta['best_epoch'] + 1}/{args.epochs}, {minutes:.1f} min, {ref})"
        rows.append((f"val selection success, {name}", 100 * meta["best_val_selection_success"], note))
        print_table(rows, f"ActLoc recipes on {args.version} (train -> val), {args.epochs} epochs", digits=1)


if __name__ == "__main__":
    main()
