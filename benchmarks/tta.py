"""Test-time averaging, chosen on val: one checkpoint's (or a seed ensemble's) val selection success on each val track with ``draws``
landmark subsamples x ``turns`` yaw turns of the world averaged (``ActLocMethod.predict``), and what it costs per
waypoint as a ratio to a single pass, measured side by side in this run. The test split is never read.

    .venv/bin/python -m benchmarks.tta --model models/catalog/recipe-6/best.pt --settings 1x1,4x1,1x3,4x3 \\
        --val-track procedural=data/benchmark:heldout-val --val-track real=data/realhomes:realhomes
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from benchmarks.recipe import LEVELS, parse_track, track_success
from benchmarks.table import print_table
from pipeline.contract import HEADLINE
from pipeline.errors import InputError


def parse_settings(text: str) -> list[tuple[int, int]]:
    try:
        out = [tuple(int(v) for v in s.split("x")) for s in text.split(",")]
    except ValueError:
        out = []
    if not out or any(len(s) != 2 or min(s) < 1 for s in out):
        raise InputError("--settings", f"is {text!r}", "Give DRAWSxTURNS pairs, e.g. 1x1,4x1,1x3.")
    return out  # type: ignore[return-value]


def latency(checkpoint: Path, track: tuple[str, str, str], level: int, settings, waypoints: int = 16) -> dict[tuple[int, int], float]:
    """ms per waypoint of ``predict`` (one waypoint per call, as evaluation runs it) for each setting, side by side on
    the same waypoints of one val home, after a warm-up."""
    from model.methods import ActLocMethod, split_levels
    from storage.versions import load_version

    _, root, version = track
    L = next(iter(split_levels(Path(root), load_version(root, version), "val", (level,))))
    m = ActLocMethod.load(checkpoint)
    out = {}
    for draws, turns in dict.fromkeys(settings):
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
    ap.add_argument("--settings", default="1x1,4x1,1x3,4x3", help="DRAWSxTURNS pairs (default %(default)s)")
    ap.add_argument("--levels", default=",".join(map(str, LEVELS)))
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    tracks, settings = [parse_track(t) for t in args.val_track], parse_settings(args.settings)
    models = [Path(m) for m in args.model.split(",") if m]
    levels = tuple(int(v) for v in args.levels.split(","))
    ms = latency(models[0], tracks[0], levels[0], [(1, 1), *settings])  # per member
    rows = []
    for draws, turns in settings:
        per = {name: track_success(models, root, version, levels, draws, turns) for name, root, version in tracks}
        for name, v in per.items():
            rows.append((f"{name} val, {draws} draws x {turns} turns", 100 * v, f"% at {HEADLINE}"))
        each = len(models) * ms[draws, turns]
        cost = f"{each:.0f} ms/waypoint, {each / ms[1, 1]:.1f}x a single pass"
        rows.append((f"mean over the val tracks, {draws} draws x {turns} turns", 100 * float(np.mean(list(per.values()))), f"% ({cost})"))
    title = f"Test-time averaging of {args.model} ({len(models)} model(s)) on {', '.join(n for n, _, _ in tracks)} val, levels {list(levels)}"
    print_table(rows, title, digits=1)


if __name__ == "__main__":
    main()
