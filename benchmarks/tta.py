"""Test-time settings, chosen on val: one checkpoint's (or a seed ensemble's) val selection success on each val track with ``draws``
landmark subsamples x ``turns`` yaw turns of the world averaged (``ActLocMethod.predict``), and what it costs per
waypoint as a ratio to a single pass, measured side by side in this run; with a count weight ``wW``, the answer's odds
times ((1 + n) / (1 + n_max)) ** W, n the landmarks in a cell's view (``model.methods.methods.count_weighted``), max-visibility's val figures
beside as the reference it tends to. The test split is never read.

    .venv/bin/python -m benchmarks.tta --model models/catalog/recipe-6/best.pt --settings 1x1,4x1,1x3,1x1w0.5 \\
        --val-track procedural=data/benchmark:heldout-val --val-track real=data/realhomes:realhomes
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from model.protocol.recipes import LEVELS, parse_track, track_success, val_success
from model.reports.tables import print_table
from pipeline.contract import HEADLINE
from pipeline.errors import InputError


def parse_settings(text: str) -> list[tuple[int, int, float]]:
    """DRAWSxTURNS, optionally with wWEIGHT (the count weight, ``model.methods.methods.count_weighted``): 1x1,1x3,1x1w0.5."""
    out = []
    try:
        for s in text.split(","):
            dt, _, w = s.partition("w")
            d, t = (int(v) for v in dt.split("x"))
            out.append((d, t, float(w) if w else 0.0))
    except ValueError:
        out = []
    if not out or any(min(d, t) < 1 or not np.isfinite(w) or w < 0 for d, t, w in out):
        raise InputError("--settings", f"is {text!r}", "Give DRAWSxTURNS pairs, each optionally with a count weight wW >= 0, e.g. 1x1,4x1,1x3,1x1w0.5.")
    return out


def max_visibility_success(root: str, version: str, levels: tuple[int, ...]) -> float:
    """Max-visibility's selection success on a version's val split: the reference a large count weight tends to."""
    from model.methods.methods import baselines

    (mv,) = baselines(("max_visibility",))
    return val_success(root, version, levels, lambda L: np.stack([mv.score(L, w)[mv.name] for w in range(len(L.waypoints))]))


def latency(checkpoint: Path, track: tuple[str, str, str], level: int, settings, waypoints: int = 16) -> dict[tuple[int, int], float]:
    """ms per waypoint of ``predict`` (one waypoint per call, as evaluation runs it) for each setting, side by side on
    the same waypoints of one val home, after a warm-up."""
    from model.methods.methods import ActLocMethod, split_levels
    from storage.versions import load_version

    _, root, version = track
    L = next(iter(split_levels(Path(root), load_version(root, version), "val", (level,))))
    m = ActLocMethod.load(checkpoint)
    out = {}
    for draws, turns in dict.fromkeys(settings):  # the count weight costs one count per waypoint: not timed
        m.draws, m.turns = draws, turns
        m.probabilities(L, 0)  # warm
        t0 = time.perf_counter()
        for w in range(min(waypoints, len(L.waypoints))):
            m.probabilities(L, w)
        out[draws, turns] = 1000 * (time.perf_counter() - t0) / min(waypoints, len(L.waypoints))
    return out


def main() -> None:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="a checkpoint (best.pt); several comma-separated: a seed ensemble (the mean of their answers)")
    ap.add_argument("--val-track", action="append", default=[], required=True, help="NAME=ROOT:VERSION (repeatable)")
    ap.add_argument("--settings", default="1x1,4x1,1x3,4x3", help="DRAWSxTURNS pairs, each optionally wWEIGHT, a count weight (default %(default)s)")
    ap.add_argument("--levels", default=",".join(map(str, LEVELS)))
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    tracks, settings = [parse_track(t) for t in args.val_track], parse_settings(args.settings)
    models = [Path(m) for m in args.model.split(",") if m]
    levels = tuple(int(v) for v in args.levels.split(","))
    ms = latency(models[0], tracks[0], levels[0], [(1, 1), *[(d, t) for d, t, _ in settings]])  # per member
    per = {name: max_visibility_success(root, version, levels) for name, root, version in tracks}
    rows = [(f"{name} val, max-visibility (reference)", 100 * v, f"% at {HEADLINE}") for name, v in per.items()]
    rows.append(("mean over the val tracks, max-visibility (reference)", 100 * float(np.mean(list(per.values()))), "%"))
    for draws, turns, weight in settings:
        what = f"{draws} draws x {turns} turns" + (f", count weight {weight:g}" if weight else "")
        per = {name: track_success(models, root, version, levels, draws, turns, weight) for name, root, version in tracks}
        for name, v in per.items():
            rows.append((f"{name} val, {what}", 100 * v, f"% at {HEADLINE}"))
        each = len(models) * ms[draws, turns]
        cost = f"{each:.0f} ms/waypoint, {each / ms[1, 1]:.1f}x a single pass" + (", + one count" if weight else "")
        rows.append((f"mean over the val tracks, {what}", 100 * float(np.mean(list(per.values()))), f"% ({cost})"))
    title = f"Test-time settings of {args.model} ({len(models)} model(s)) on {', '.join(n for n, _, _ in tracks)} val, levels {list(levels)}"
    print_table(rows, title, digits=1)


if __name__ == "__main__":
    main()
