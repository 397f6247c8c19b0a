"""The signal study: which per-cell features tell a cell that localizes from one that does not (model.methods.cell_features'
groups A, the count and pitch; B, what ActLoc's inputs can give; C, what the map's tracks give), measured by a
LightGBM model per group set under leave-one-home-out cross-validation over the given homes (train and val only:
never a test split).

    python -m benchmarks.signal --track procedural=data/benchmark:heldout --track catalog=data/catalog:catalog-heldout

Scores, per track and pooled: the within-waypoint ranking AUC (all cells, and the cells that see at least half the
waypoint's most landmarks, where counting cannot decide), and selection success at 0.25 m / 2 deg paired with
max-visibility on the same waypoints, with 95 % intervals (bootstrap over homes, then waypoints); the unlearned rules
(the count, the matchable count) beside them; the features' gain importances. Writes benchmarks/results/signal.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.methods import methods as M
from model.methods.cell_features import GROUPS, names
from model.methods.metrics import interval, paired_difference, scene_bootstrap, tied_hits
from model.protocol.recipes import parse_track
from storage.versions import load_version

SETS = (("A",), ("A", "B"), ("A", "C"), ("A", "B", "C"))
LEVELS = (0, 30, 60, 90)
CV_PARAMS = M.GBDT_PARAMS | {"n_estimators": 200}  # fixed: no stopping on the held-out home


def auc_within(scores: np.ndarray, ok: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per waypoint (rows), the ranking AUC of its cells (ties count half); NaN where one class is absent."""
    from scipy.stats import rankdata

    out = np.full(len(scores), np.nan)
    for i in range(len(scores)):
        s, y = scores[i], ok[i]
        if mask is not None:
            s, y = s[mask[i]], y[mask[i]]
        npos, nneg = int(y.sum()), int((~y).sum())
        if npos and nneg:
            rk = rankdata(s)
            out[i] = (rk[y].sum() - npos * (npos + 1) / 2) / (npos * nneg)
    return out


def load(tracks: list[str], splits: tuple[str, ...], levels=LEVELS):
    """Every cell of every waypoint-level of the tracks' homes: features of all groups, success, and per waypoint
    its track, home and level; the plain and matchable counts (the unlearned rules)."""
    from tqdm import tqdm

    X, y, rows = [], [], []
    for spec in tracks:
        name, root, version = parse_track(spec, "--track")
        man = load_version(Path(root), version)
        for split in splits:
            for L in tqdm(list(M.split_levels(Path(root), man, split, levels)), desc=f"{name} {split} map levels"):
                f, ok, _ = M.cell_table([L], ("A", "B", "C"))
                n = L.grid.rows * L.grid.cols
                X.append(f.reshape(-1, n, f.shape[1]))
                y.append(ok.reshape(-1, n))
                rows += [(name, L.name or L.scene_id, L.level)] * len(L.waypoints)
    return np.concatenate(X), np.concatenate(y), rows


def cross_validate(X: np.ndarray, y: np.ndarray, homes: np.ndarray, cols: list[int], threads: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-home-out predictions (waypoints, cells) of a LightGBM model on feature columns ``cols``, and the
    summed gain importance of each column over the folds."""
    pred = np.zeros(y.shape, np.float64)
    gain = np.zeros(len(cols))
    F = X[:, :, cols]
    for h in np.unique(homes):
        tr, te = homes != h, homes == h
        model = M.train_gbdt(F[tr].reshape(-1, len(cols)), y[tr].reshape(-1), None, CV_PARAMS, threads)
        pred[te] = model.methods.predict(F[te].reshape(-1, len(cols)), num_threads=threads).reshape(int(te.sum()), -1)
        gain += model.feature_importance("gain")
    return pred, gain


def summarise(score: np.ndarray, y: np.ndarray, base_hits: np.ndarray, dense: np.ndarray, draws) -> dict:
    h = tied_hits(score, y)
    return {
        "auc": float(np.nanmean(auc_within(score, y))),
        "auc_dense": float(np.nanmean(auc_within(score, y, dense))),
        "success": float(h.mean()),
        "success_ci": interval(h, draws),
        "minus_max_visibility": paired_difference(h, base_hits, draws),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--track", action="append", required=True, help="NAME=ROOT:VERSION")
    ap.add_argument("--splits", default="train,val", help="the splits whose homes are cross-validated (never test)")
    ap.add_argument("--out", default="benchmarks/results/signal.md")
    args = ap.parse_args(argv)
    splits = tuple(s for s in args.splits.split(",") if s)
    if "test" in splits:
        raise SystemExit("the signal study never reads a test split")
    X, y, rows = load(args.track, splits)
    allnames = names(("A", "B", "C"))
    track = np.array([r[0] for r in rows])
    homes = np.array([f"{r[0]}/{r[1]}" for r in rows])
    count = X[:, :, allnames.index("log_count")]
    dense = count >= np.log1p(0.5 * np.expm1(count).max(axis=1, keepdims=True))
    whole = np.rint(np.expm1(X[:, :, [allnames.index("seen30"), allnames.index("log_count")]].astype(np.float64)))  # the counts, from log1p
    scores = {"count (max-visibility)": count, "matchable count (30 deg, 2x)": M.count_ties_broken(whole[..., 0][:, None], whole[..., 1][:, None])[:, 0]}
    gains = {}
    for s in SETS:
        cols = [allnames.index(n) for g in s for n in GROUPS[g]]
        scores["gbdt " + "+".join(s)], gains["+".join(s)] = cross_validate(X, y, homes, cols)
        print("done", s, flush=True)
    lines = [f"# The signal study: leave-one-home-out over {len(np.unique(homes))} homes ({', '.join(args.track)}; splits {', '.join(splits)})", "",
             "Command: `python -m benchmarks.signal " + " ".join(f"--track {t}" for t in args.track) + f" --splits {args.splits}`", "",
             f"{len(y)} waypoint-levels x {y.shape[1]} cells, levels {', '.join(map(str, LEVELS))} %; success at 0.25 m / 2 deg. AUC: within a waypoint, "
             "averaged over waypoints with both outcomes; dense: only the cells that see at least half the waypoint's most landmarks. "
             "Differences: selection success minus max-visibility's on the same waypoints, points "
             "[95 % interval, bootstrap over homes then waypoints].", ""]  # fmt: skip
    for t in [*np.unique(track).tolist(), "all"]:
        m = np.ones(len(y), bool) if t == "all" else track == t
        draws = scene_bootstrap(homes[m], 2000, 0)
        base = tied_hits(count[m], y[m])
        upper = y[m].any(axis=1).mean()
        lines += [f"## {t} ({m.sum()} waypoint-levels, {len(np.unique(homes[m]))} homes; upper bound {100 * upper:.1f} %)", "",
                  "| scorer | AUC | AUC dense | success % [95 %] | minus max-visibility |", "|---|---|---|---|---|"]  # fmt: skip
        for k, sc in scores.items():
            f = summarise(sc[m], y[m], base, dense[m], draws)
            d = f["minus_max_visibility"]
            lo, hi = f["success_ci"]
            diff = f"{100 * d['difference']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"
            lines.append(f"| {k} | {f['auc']:.3f} | {f['auc_dense']:.3f} | {100 * f['success']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {diff} |")
        lines.append("")
    lines += ["## Gain importances (summed over folds, share of each model's total)", ""]
    for k, g in gains.items():
        cols = [n for grp in k.split("+") for n in GROUPS[grp]]
        share = g / max(g.sum(), 1e-12)
        top = sorted(zip(cols, share, strict=True), key=lambda p: -p[1])
        lines.append(f"- {k}: " + ", ".join(f"{n} {100 * v:.0f} %" for n, v in top if v >= 0.01))
    text = "\n".join(lines) + "\n"
    print(text)
    Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
