"""Label noise: every cell of some val waypoints labelled again at jittered poses (up to 2 cm per axis and 1 degree in
yaw, pitch and roll, three draws), against the same maps at every level, exactly as the build labelled them
(benchmarks.relabel). How often a cell's outcome flips at each threshold (all cells, and the cells max-visibility,
`matchable` and ActLoc's own answer pick, and the cells that succeeded), and the selection success of a jitter oracle:
a cell chosen from one jittered labelling (ties among its successes), scored on the original labels: what a method
that knew the labels up to this noise could reach. The gap between it and the upper bound is noise no method can learn.

    python -m benchmarks.label_noise --root data/benchmark --version heldout --homes 4 --waypoints 6

Needs the homes' kept work (built with --keep-work). Writes benchmarks/results/label_noise.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.methods import methods as M
from model.methods.metrics import argmax_cells, tied_hits
from pipeline.contract import HEADLINE, THRESHOLDS, success, threshold_key
from pipeline.geometry import pose_from_view

from .relabel import Relabeller, home_of, val_levels

LEVELS = (0, 30, 60, 90)


def jittered(p, yaw: float, pitch: float, rng: np.random.Generator, metres: float, degrees: float):
    dp = rng.uniform(-metres, metres, 3)
    dy, dpi, dr = rng.uniform(-degrees, degrees, 3)
    return pose_from_view(np.asarray(p, np.float64) + dp, yaw + dy, pitch + dpi, dr)


def picks(L: M.MapLevel, w: int, scorers: dict) -> dict[str, int]:
    """The flat cell each scorer picks for waypoint ``w`` (ties drawn as the evaluation draws them)."""
    return {name: int(argmax_cells(s.score(L, w)[row][None])[0]) for name, (s, row) in scorers.items()}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=Path("data/benchmark"))
    ap.add_argument("--version", default="heldout")
    ap.add_argument("--split", default="val")
    ap.add_argument("--homes", type=int, default=4, help="the split's first homes by name")
    ap.add_argument("--waypoints", type=int, default=6, help="each home's first waypoints, every cell of each")
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--metres", type=float, default=0.02)
    ap.add_argument("--degrees", type=float, default=1.0)
    ap.add_argument("--model", type=Path, default=Path("models/pretrained/actloc.pt"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/label_noise.md"))
    args = ap.parse_args(argv)
    from tqdm import tqdm

    scorers = {"max_visibility": (M.MaxVisibility(), "max_visibility"), "matchable": (M.Matchable(), "matchable")}
    scorers["actloc (network)"] = (M.ActLocMethod.load(args.model), "actloc")
    homes = sorted(val_levels(args.root, args.version, args.split, LEVELS), key=lambda h: h[1][0].name)[: args.homes]
    ths = [tuple(t) for t in THRESHOLDS]
    orig, jit, exact, picked, names = [], [], [], [], []  # per (home, waypoint, level): (cells, thresholds) bools
    rng = np.random.default_rng(0)
    for shard, levels in homes:
        home = home_of(args.root, shard)
        rl = Relabeller(home)
        L0 = levels[0]
        cells = L0.grid.cells()
        names.append(L0.name)
        try:
            for w in tqdm(range(min(args.waypoints, len(L0.waypoints))), desc=L0.name):
                x = L0.waypoints[w]
                base = [pose_from_view(x, yaw, pitch) for _, _, yaw, pitch in cells]
                draws = [base] + [[jittered(x, yaw, pitch, rng, args.metres, args.degrees) for _, _, yaw, pitch in cells] for _ in range(args.draws)]
                labelled = [rl.label(poses) for poses in draws]
                for L in levels:
                    ok_o = np.stack([success(L.t_err[w].reshape(-1), L.r_err[w].reshape(-1), *th) for th in ths], axis=1)
                    got = []
                    for poses, lab in zip(draws, labelled, strict=True):
                        e = np.array([rl.errors(lab[c][L.level][0], poses[c]) for c in range(len(cells))])
                        got.append(np.stack([success(e[:, 0], e[:, 1], *th) for th in ths], axis=1))
                    orig.append(ok_o)
                    exact.append(got[0])
                    jit.append(np.stack(got[1:]))
                    picked.append(picks(L, w, scorers))
        finally:
            rl.close()
    OG, E, J = np.stack(orig), np.stack(exact), np.stack(jit)  # (n, cells, th), (n, cells, th), (n, draws, cells, th)
    n, ncell = OG.shape[0], OG.shape[1]
    hk = [threshold_key(*t) for t in ths].index(HEADLINE)
    lines = [f"# Label noise: {n} waypoint-levels ({len(names)} {args.split} homes: {', '.join(names)}; {args.waypoints} waypoints each, "
             f"levels {', '.join(map(str, LEVELS))} %), every cell, {args.draws} jittered draws",
             "", f"Command: `python -m benchmarks.label_noise --root {args.root} --version {args.version} --homes {args.homes} --waypoints {args.waypoints}`",
             f"Jitter: up to {100 * args.metres:g} cm per axis and {args.degrees:g} degree in yaw, pitch and roll (uniform). "
             f"Cells labelled again: {n // len(LEVELS) * ncell} views x {args.draws + 1} labellings, each at {len(LEVELS)} levels.", "",
             f"Relabelled at the stored poses (no jitter), {100 * (E == OG).mean():.2f} % of the outcomes equal the stored labels: the "
             "rest differ when the same pose is labelled again in another process (not bit-reproducible there): a floor under the flips below.", "",
             "## Flip rate: a cell's outcome at a jittered pose differs from its label (%)", "",
             "| cells | " + " | ".join(threshold_key(*t) for t in ths) + " |", "|---" * (len(ths) + 1) + "|"]  # fmt: skip
    flips = J != OG[:, None]
    lines.append("| all | " + " | ".join(f"{100 * flips[..., k].mean():.1f}" for k in range(len(ths))) + " |")
    for name in picked[0]:
        c = np.array([p[name] for p in picked])
        f = flips[np.arange(n), :, c]  # (n, draws, th)
        lines.append(f"| {name}'s pick | " + " | ".join(f"{100 * f[..., k].mean():.1f}" for k in range(len(ths))) + " |")
    ok_cells = OG[..., None, :].repeat(J.shape[1], axis=-2).transpose(0, 2, 1, 3)  # (n, draws, cells, th)
    lines.append("| the cells that succeeded | " + " | ".join(f"{100 * flips[..., k][ok_cells[..., k]].mean():.1f}" for k in range(len(ths))) + " |")
    lines += ["", f"## Selection success at {HEADLINE} on these waypoint-levels (%)", ""]
    upper = OG[:, :, hk].any(axis=1).mean()
    oracle = np.mean([tied_hits(J[:, d, :, hk].astype(float), OG[:, :, hk]).mean() for d in range(J.shape[1])])
    rows = [("upper bound (the original labels)", upper), ("jitter oracle (one jittered labelling picks, the original scores)", oracle)]
    for name in picked[0]:
        c = np.array([p[name] for p in picked])
        rows.append((name, OG[np.arange(n), c, hk].mean()))
    lines += ["| selector | success |", "|---|---|"] + [f"| {k} | {100 * v:.1f} |" for k, v in rows]
    mv = rows[2][1]
    best = max(rows[2:], key=lambda r: r[1])
    pick_flips = [100 * flips[np.arange(n), :, np.array([p[name] for p in picked])][..., hk].mean() for name in picked[0]]
    lines += ["", f"The jitter oracle (a pick at random among one jittered labelling's successes, scored on the original labels) "
              f"reaches {100 * oracle:.1f} %, {100 * (upper - oracle):.1f} points under the upper bound: what this noise costs a selector "
              f"blind to which successes are robust. It is no bound on a method: {best[0]} reaches {100 * best[1]:.1f} % on these "
              f"waypoint-levels by picking cells whose outcome rarely flips (its pick's flip rate above). Label noise thus explains a "
              f"few points of the {100 * (upper - mv):.1f}-point gap between max-visibility and the upper bound (a pick flips in "
              f"{min(pick_flips):.0f}-{max(pick_flips):.0f} % of the draws at {HEADLINE}), not most of it."]  # fmt: skip
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
