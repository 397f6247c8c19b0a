"""The protocol's recipe choice (docs/protocol.md): ActLoc recipes side by side on one version, each trained on the
train split and scored on the val split (selection success at 0.25 m/2 deg over every trained sparsity level), with
its CPU training minutes. The winner is written to benchmarks/results/recipe.json, the file `make benchmark` trains
from; the candidates' val figures go to benchmarks/results/recipes.txt. The test split is never read here.

With ``--val-track NAME=ROOT:VERSION`` (repeatable: the procedural val homes, the real val homes) each candidate's
best checkpoint is also scored on each track's val split, and the recipe is chosen by the mean over those tracks
(each track weighs the same, whatever its number of homes); the training version's own val split then only picks
each candidate's epoch.

    actloc protocol recipe --root data/benchmark --version benchmark [--recipes 1,6] [--epochs 15]
    actloc protocol recipe --root R --version V --val-track procedural=data/benchmark:heldout \
        --val-track real=data/realhomes:realhomes
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from model import train
from model.inputs import SampleConfig, VersionDataset
from model.methods.methods import FitData, train_prior
from model.methods.metrics import selection_success
from model.reports.tables import print_table
from pipeline.atomic import write_json, write_text
from pipeline.contract import HEADLINE, HEADLINE_THRESHOLD
from pipeline.errors import InputError
from storage.versions import Version, open_version, opened

LEVELS = (0, 30, 60, 90)
BASE = {"levels": LEVELS, "max_cameras": 64, "size": "small"}
TRACKS = {"rotate": False, "visibility": True, "reliability": True, "tracks": True}
SEES = TRACKS | {"matchable": True, "readout": "cells", "observation_bias": True}
RECIPES = {
    "small, rotations, 64 cameras": {"rotate": True},
    "small, no rotations, 64 cameras": {"rotate": False},
    "medium, rotations, 64 cameras": {"size": "medium", "rotate": True},
    "small, rotations, all cameras": {"rotate": True, "max_cameras": None},
    "small, rotations, 64 cameras, 4 classes": {"rotate": True, "classes": 4},
    "small, no rotations, 64 cameras, density": {"rotate": False, "density": True},
    "small, no rotations, 64 cameras, visibility": {"rotate": False, "visibility": True},
    "small, no rotations, 64 cameras, visibility, selection loss": {"rotate": False, "visibility": True, "selection_loss": 1.0},
    "small, no rotations, 64 cameras, visibility, redraw": {"rotate": False, "visibility": True, "redraw": True},
    "small, no rotations, 64 cameras, visibility, reliability": {"rotate": False, "visibility": True, "reliability": True},
    "small, no rotations, 64 cameras, visibility, reliability, redraw": {"rotate": False, "visibility": True, "reliability": True, "redraw": True},
    "small, no rotations, 64 cameras, visibility, cell readout": {"rotate": False, "visibility": True, "readout": "cells"},
    "small, no rotations, 64 cameras, visibility, 256 landmarks": {"rotate": False, "visibility": True, "max_landmarks": 256},
    "small, no rotations, 64 cameras, visibility, 512 landmarks": {"rotate": False, "visibility": True, "max_landmarks": 512},
    # the plain recipe with other seeds: the members of a seed ensemble, which benchmarks.tta scores (--model a,b,c)
    "small, no rotations, 64 cameras, visibility, seed 1": {"rotate": False, "visibility": True, "seed": 1},
    "small, no rotations, 64 cameras, visibility, seed 2": {"rotate": False, "visibility": True, "seed": 2},
    # what the map's tracks add (issue "ActLoc that sees it"): per landmark from where the map saw it (with its error and
    # track length), per cell the `matchable` counts, the cell readout biased by both, a loss for selection
    "small, no rotations, 64 cameras, visibility, tracks": TRACKS,
    "small, no rotations, 64 cameras, visibility, matchable grid": {"rotate": False, "visibility": True, "matchable": True},
    "small, no rotations, 64 cameras, visibility, tracks, matchable grid": TRACKS | {"matchable": True},
    "small, no rotations, 64 cameras, visibility, tracks, matchable grid, cell readout, observation bias": SEES,
    "small, no rotations, 64 cameras, visibility, tracks, matchable grid, cell readout, observation bias, selection loss": SEES | {"selection_loss": 1.0},
    "small, no rotations, 64 cameras, visibility, matchable grid, selection loss": {
        "rotate": False,
        "visibility": True,
        "matchable": True,
        "selection_loss": 1.0,
    },
}
MIN_VAL_HOMES = 4  # fewer: a recipe's lead is a handful of waypoints of one or two homes


def prior_on_val(root: str | Version, version: str | None = None, levels: tuple[int, ...] = LEVELS) -> float:
    """The floor: the train split's per-cell success map, scored on the val split."""
    v = opened(root, version)
    data = FitData(v.root, v.manifest, levels)
    prior = train_prior(data)
    s, t, r = [], [], []
    for L in data.levels_of("val"):
        s += [prior[L.level]] * len(L.waypoints)
        t.append(L.t_err)
        r.append(L.r_err)
    return selection_success(np.stack(s), np.concatenate(t), np.concatenate(r), (HEADLINE_THRESHOLD,))[HEADLINE]


def parse_track(text: str, flag: str = "--val-track") -> tuple[str, str, str]:
    name, sep, where = text.partition("=")
    root, sep2, version = where.rpartition(":")
    if not sep or not sep2 or not name or not root or not version:
        raise InputError(flag, f"is {text!r}", "Give NAME=ROOT:VERSION, e.g. real=data/realhomes:realhomes.")
    return name, root, version


def track_success(
    checkpoint, root: str | Version, version: str | None, levels: tuple[int, ...], draws: int = 1, turns: int = 1, count_weight: float = 0.0
) -> float:
    """A checkpoint's selection success at the headline threshold on a version's val split, over ``levels``, with
    ``draws`` x ``turns`` test-time averaging and ``count_weight`` (``ActLocMethod.predict``); several checkpoints (a
    list: a seed ensemble) are scored by the mean of their answers (weighed by the count once, after the mean)."""
    from model.methods.methods import ActLocMethod, check_unseen, count_weighted

    v = opened(root, version)
    members = []
    for ck in checkpoint if isinstance(checkpoint, list | tuple) else [checkpoint]:
        m = ActLocMethod.load(ck)
        m.draws, m.turns = draws, turns
        check_unseen(m, ck, v.manifest, "val")
        members.append(m)

    def answer(L) -> np.ndarray:
        mean = np.mean([m.on(L, range(len(L.waypoints))) for m in members], axis=0)
        return count_weighted(mean, members[0].visibility(L.xyz, L.err, L.waypoints), count_weight) if count_weight else mean

    return val_success(v, None, levels, answer)


def val_success(root: str | Version, version: str | None, levels: tuple[int, ...], answer) -> float:
    """Selection success at the headline threshold on a version's val split over ``levels``, of ``answer``: a
    MapLevel -> (waypoints, H, W) scores (an ActLoc, max-visibility, ...)."""
    from model.methods.levels import shard_levels

    v = opened(root, version)
    p, t, r = [], [], []
    for L in (L for shard in v.shards("val") for L in shard_levels(shard, tuple(levels))):
        p.append(answer(L))
        t.append(L.t_err)
        r.append(L.r_err)
    if not p:
        raise InputError(f"--val-track {v.root}:{v.name}", f"has no val waypoints at levels {list(levels)}", "Give a version with a val split at those levels.")
    return selection_success(np.concatenate(p), np.concatenate(t), np.concatenate(r), (HEADLINE_THRESHOLD,))[HEADLINE]


def main(args: argparse.Namespace) -> dict:
    """Train each candidate, score it on val, write the winner (``actloc protocol recipe``'s flags are ``args``)."""
    tracks = [parse_track(t) for t in args.val_track]
    levels = tuple(int(v) for v in args.levels.split(","))
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    own = open_version(Path(args.root), args.version)
    track_versions = {name: open_version(Path(root), version) for name, root, version in tracks}  # each opened once
    val_homes = own.splits.get("val", [])
    if tracks:
        val_homes = [h for v in track_versions.values() for h in v.splits.get("val", [])]
        val_homes += own.splits.get("val", []) if args.own_val_track else []
    if len(val_homes) < MIN_VAL_HOMES:
        raise InputError(f"version {args.version}", f"has {len(val_homes)} val homes", f"The protocol compares recipes on >= {MIN_VAL_HOMES}: add val seeds.")
    names = list(RECIPES)
    if args.recipes:
        names = [names[int(i)] for i in args.recipes.split(",")]
    where = ", ".join([f"{n} ({r}:{v})" for n, r, v in tracks] + ([f"{args.own_val_track} (its own val split)"] if args.own_val_track else []))
    where = where if tracks else "its val split"
    title = f"ActLoc recipes trained on {args.version}, chosen on {where} ({len(val_homes)} val homes), {args.epochs} epochs"
    rows = [("val selection success, prior (train split's cell map)", 100 * prior_on_val(own, None, levels), f"% at {HEADLINE}")]
    scores: dict[str, dict] = {}
    samples = len(VersionDataset(own.root, own, "train", SampleConfig(levels=levels)))  # per epoch, every candidate
    for name in names:
        settings = BASE | RECIPES[name] | {"epochs": args.epochs, "levels": levels}
        run = f"recipe-{list(RECIPES).index(name)}"
        cfg = train.train_config(root=args.root, version=args.version, registry=args.registry, name=run, **settings)
        t0 = time.perf_counter()
        meta = train.main(cfg, resume=True)  # a candidate trained before is reused (same settings), never overwritten
        minutes = (time.perf_counter() - t0) / 60
        minutes = max(minutes, sum(samples / m["samples_per_s"] for m in meta["metrics"]) / 60)  # a reused run: its own epochs
        last = meta["metrics"][meta["best_epoch"]]
        ref = f"random {100 * last['val_random']:.1f}, UB {100 * last['val_upper_bound']:.1f}"
        note = f"% (best epoch {meta['best_epoch'] + 1}/{args.epochs}, {minutes:.1f} min, {ref}; {args.registry}/{run})"
        rows.append((f"val selection success, {name}", 100 * meta["best_val_selection_success"], note))
        chosen_by = meta["best_val_selection_success"]
        per_track = {args.own_val_track: meta["best_val_selection_success"]} if args.own_val_track else {}
        for tname, troot, tversion in tracks:
            per_track[tname] = track_success(Path(meta["checkpoint"]), track_versions[tname], None, levels)
            rows.append((f"  {tname} val selection success, {name}", 100 * per_track[tname], f"% ({troot}:{tversion})"))
        if tracks:
            chosen_by = float(np.mean(list(per_track.values())))
            rows.append((f"  mean over the val tracks, {name}", 100 * chosen_by, "% (what the choice compares)"))
        every = {k: getattr(cfg, k) for k in train.RECIPE_FIELDS}  # all of them: the preset's own settings must not leak in
        scores[name] = {"val_selection_success": chosen_by, "run": run, "train": every, "minutes": round(minutes, 1), "tracks": per_track}
        print_table(rows, title, digits=1)
    best = max(scores, key=lambda k: scores[k]["val_selection_success"])
    recipe = {
        "recipe": best, "name": scores[best]["run"], "train": scores[best]["train"],
        "chosen_on": {"version": args.version, "split": "val", "homes": sorted(val_homes), "metric": f"selection success at {HEADLINE}",
                      "tracks": {n: f"{r}:{v}" for n, r, v in tracks} | ({args.own_val_track: f"{args.root}:{args.version} (own val)"}
                                                                                if args.own_val_track else {})},
        "candidates": {k: v["val_selection_success"] for k, v in scores.items()},
    }  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "recipe.json", recipe, indent=1)
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        print_table(rows, title, digits=1)
    write_text(args.out / "recipes.txt", buf.getvalue() + f"chosen: {best} -> {args.out / 'recipe.json'}\n")
    print(f"chosen on val: {best} -> {args.out / 'recipe.json'}")
    return recipe
