"""ms per waypoint of every evaluated method at 6x18, 12x36, 24x72 and at 10k/50k/150k landmarks, side by side
in one run, ActLoc with and without its visibility input (paper: ActLoc 108 ms at every grid on an RTX 4090; LWL 8.3 s -> 27.5 s -> 104 s).

    .venv/bin/python -m benchmarks.evaluate [--size full] [--cap 128]

Synthetic maps (landmarks uniform in a 30 x 30 x 3 m floor, 80 cameras); weights do not change the timings.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from benchmarks.model import _scene
from model.actloc import ActLoc, ActLocConfig
from model.methods import baselines as B
from model.methods.methods import ActLocMethod, LearningWhereToLook, MapLevel, baselines, timed_scores
from model.reports.tables import print_table
from model.train import MODEL_SIZES, TrainConfig
from pipeline.geometry import Grid, Intrinsics


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="full", choices=sorted(MODEL_SIZES))
    ap.add_argument("--cap", type=int, default=128)
    args = ap.parse_args()
    torch.set_num_threads(2)
    rows = []
    lwl = LearningWhereToLook()
    lwl.models = {"lwl": B.LWL().eval()}  # untrained weights: the time does not depend on them
    fif, maxvis = (m for m in baselines(("fif", "max_visibility")))
    for n, grids in ((50_000, ((6, 18), (12, 36), (24, 72))), (10_000, ((6, 18),)), (150_000, ((6, 18),))):
        xyz, rgb, err, c, q = _scene(n, 80)
        for r, k in grids:
            L = MapLevel("synthetic", 0, xyz, rgb, err, c, q, np.array([[15.0, 15.0, 1.2]]), np.zeros((1, r, k)), np.zeros((1, r, k)), Grid(r, k), Intrinsics())
            actloc = ActLocMethod(ActLoc(ActLocConfig(rows=r, cols=k, **MODEL_SIZES[args.size])), TrainConfig(size=args.size, max_landmarks=args.cap))
            seeing = ActLoc(ActLocConfig(rows=r, cols=k, visibility=True, **MODEL_SIZES[args.size]))  # + the per-cell landmark count
            with_vis = ActLocMethod(seeing, TrainConfig(size=args.size, max_landmarks=args.cap, visibility=True), name="actloc_visibility")
            methods = [actloc, with_vis, lwl, fif, maxvis]
            timed_scores(methods, L, 0)  # warm
            _, secs = timed_scores(methods, L, 0)
            for m, s in secs.items():
                rows.append((f"{m}, {r}x{k}, {n // 1000}k landmarks", 1000 * s, "ms per waypoint"))
    by = {name: v for name, v, _ in rows}
    rows.append(("lwl / actloc at 6x18, 50k", by["lwl, 6x18, 50k landmarks"] / by["actloc, 6x18, 50k landmarks"], "x"))
    rows.append(("lwl 24x72 / 6x18 (paper: 12.5x)", by["lwl, 24x72, 50k landmarks"] / by["lwl, 6x18, 50k landmarks"], "x"))
    rows.append(("actloc 24x72 / 6x18 (paper: 1.0x)", by["actloc, 24x72, 50k landmarks"] / by["actloc, 6x18, 50k landmarks"], "x"))
    rows.append(("actloc_visibility 24x72 / 6x18", by["actloc_visibility, 24x72, 50k landmarks"] / by["actloc_visibility, 6x18, 50k landmarks"], "x"))
    print_table(rows, f"methods on this CPU (ActLoc {args.size}, cap {args.cap})", digits=1)


if __name__ == "__main__":
    main()
