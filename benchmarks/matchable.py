"""Choose `matchable`'s parameters on val: the angle and distance ratio within which a map camera's observation makes
a landmark matchable, and whether map-only occlusion is applied, by selection success at 0.25 m / 2 deg on the val
homes of every track (each track weighing the same), every level pooled. Never reads a test split.

    python -m benchmarks.matchable --track procedural=data/benchmark:heldout --track catalog=data/catalog:catalog-heldout

Prints, and writes to benchmarks/results/matchable.txt, every candidate's val success per track and level, and each
one's paired difference to max-visibility with its 95 % interval (bootstrap over homes, then waypoints).
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from model import observations as O
from model.methods import methods as M
from model.methods.metrics import interval, paired_difference, scene_bootstrap, selection_hits
from model.protocol.recipes import parse_track
from pipeline.contract import HEADLINE_THRESHOLD
from pipeline.frustum import frustum_counts
from storage.versions import load_version

ANGLES = (15.0, 30.0, 45.0, 60.0)
RATIOS = (1.1, 1.25, 1.5, 2.0, 3.0)
OCCLUSION = ((), ("zbuffer",), ("carve",), ("zbuffer", "carve"))
LEVELS = (0, 30, 60, 90)


def candidates() -> list[tuple[float, float, tuple[str, ...]]]:
    return list(itertools.product(ANGLES, RATIOS, OCCLUSION))


def track_scores(root: Path, version: str, split: str, levels=LEVELS, progress=None) -> dict:
    """Per level: every candidate's and max-visibility's LocMaps, the errors and the home of every waypoint."""
    man = load_version(root, version)
    out: dict[int, dict] = {}
    for L in M.split_levels(root, man, split, levels):
        acc = out.setdefault(L.level, {"scores": {}, "t": [], "r": [], "scene": []})
        obs, foot = L.observations("matchable"), O.footprints(L.xyz)
        carved = O.carve(L.xyz, L.center, obs)
        for w in range(len(L.waypoints)):
            x = L.waypoints[w]
            plain = frustum_counts(L.xyz, x, L.grid, L.K).astype(np.float64)
            acc["scores"].setdefault("max_visibility", []).append(plain)
            tests = {"zbuffer": O.unoccluded(L.xyz, x, foot), "carve": O.unblocked(L.xyz, x, carved)}
            for ratio in RATIOS:
                ang = O.observer_angles(L.xyz, L.center, obs, x, ratio)
                for angle, occ in itertools.product(ANGLES, OCCLUSION):
                    keep = ang <= angle
                    for t in occ:
                        keep = keep & tests[t]
                    acc["scores"].setdefault((angle, ratio, occ), []).append(M.count_ties_broken(frustum_counts(L.xyz, x, L.grid, L.K, keep=keep), plain))
            acc["t"].append(L.t_err[w])
            acc["r"].append(L.r_err[w])
            acc["scene"].append(L.scene_id)
            if progress:
                progress()
    return out


def figures(per_level: dict, reps: int = 2000) -> dict:
    """Per level and candidate: success and its difference to max-visibility (paired, with interval)."""
    res: dict = {}
    for lvl, acc in per_level.items():
        t, r = np.stack(acc["t"]), np.stack(acc["r"])
        draws = scene_bootstrap(np.asarray(acc["scene"]), reps, 0)
        base = selection_hits(np.stack(acc["scores"]["max_visibility"]), t, r, HEADLINE_THRESHOLD)
        res[lvl] = {"max_visibility": {"success": float(base.mean()), "interval": list(interval(base, draws))}, "n": len(t)}
        for k, v in acc["scores"].items():
            if k == "max_visibility":
                continue
            h = selection_hits(np.stack(v), t, r, HEADLINE_THRESHOLD)
            res[lvl][k] = {"success": float(h.mean()), "minus_max_visibility": paired_difference(h, base, draws)}
    return res


def _name(k) -> str:
    a, r, o = k
    return f"{a:g} deg, {r:g}x" + "".join(f", {t}" for t in o)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--track", action="append", required=True, help="NAME=ROOT:VERSION (its val split is read)")
    ap.add_argument("--split", default="val")
    ap.add_argument("--out", default="benchmarks/results/matchable.txt")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    tracks = {}
    for spec in args.track:
        name, root, version = parse_track(spec, "--track")
        with tqdm(desc=f"{name} waypoint-levels", unit="wp") as bar:
            tracks[name] = figures(track_scores(Path(root), version, args.split, progress=bar.update))
    mean = {k: float(np.mean([np.average([f[lv][k]["success"] for lv in f], weights=[f[lv]["n"] for lv in f]) for f in tracks.values()]))
            for k in candidates()}  # fmt: skip
    base = float(np.mean([np.average([f[lv]["max_visibility"]["success"] for lv in f], weights=[f[lv]["n"] for lv in f]) for f in tracks.values()]))
    best = max(candidates(), key=lambda k: (round(mean[k], 6), -len(k[2]), -k[0]))  # ties: fewer tests, the narrower angle
    lines = [f"# matchable's parameters chosen on the {args.split} homes of {', '.join(f'{n} ({s})' for n, s in zip(tracks, args.track, strict=True))}",
             "# success at 0.25 m / 2 deg, each level's waypoints pooled per track, tracks weighing the same; command:",
             "# python -m benchmarks.matchable " + " ".join(f"--track {s}" for s in args.track), "",
             f"max-visibility: {100 * base:.1f} %", ""]  # fmt: skip
    for k in sorted(candidates(), key=lambda k: -mean[k]):
        lines.append(f"{_name(k):28s} mean {100 * mean[k]:5.1f} %  ({100 * (mean[k] - base):+.1f} points)" + ("   <- chosen" if k == best else ""))
    for name, f in tracks.items():
        lines += ["", f"## {name}: per level, success and minus max-visibility, paired [95 % interval] (points)"]
        for lv in sorted(f):
            d = f[lv][best]["minus_max_visibility"]
            diff = f"{100 * d['difference']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"
            mv = 100 * f[lv]["max_visibility"]["success"]
            lines.append(f"level {lv:2d} % ({f[lv]['n']} waypoints): max-visibility {mv:.1f} %, chosen {100 * f[lv][best]['success']:.1f} %, difference {diff}")
    chosen = {"max_angle_deg": best[0], "max_ratio": best[1], "occlusion": list(best[2])}
    lines += ["", "chosen: " + json.dumps(chosen)]
    text = "\n".join(lines) + "\n"
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
