"""Failure anatomy: on val homes, every waypoint where max-visibility's pick fails and another cell succeeds, why.

From the label's own record: the pick's SIFT features, matches, inliers, whether it registered and its errors. From
geometry: how many of the landmarks it counted the query really sees (the mesh's depth rendered at the pick's pose:
a diagnostic, never a method's input) and how many a map camera observed within 30 degrees of the query's ray
(the map's tracks). A table of causes with counts, and six pictures: the pick's render with the landmarks it counted
and sees (green), counted but hidden (red) and the query's keypoints matched to the map (blue).

    python -m benchmarks.failures --track procedural=data/benchmark:heldout --track catalog=data/catalog:catalog-heldout

Needs the homes' kept work for the pictures (built with --keep-work). Writes benchmarks/results/failures.md and
benchmarks/results/failures/*.png.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from model import observations as O
from model.methods import methods as M
from model.methods.metrics import argmax_cells
from pipeline.contract import HEADLINE_THRESHOLD, STATUSES, success
from pipeline.geometry import in_view, pixels, pose_from_view

from .recipe import parse_track
from .relabel import Relabeller, home_of, val_levels

FEW_FEATURES = 150  # a view this poor in SIFT features sees a blank or near surface
MOSTLY_HIDDEN = 0.5  # less than this share of the counted landmarks truly visible
SEEN_LIKE = 0.25  # less than this share observed by a map camera within 30 degrees / 2x: a viewpoint the map never saw


def true_visible(pc: np.ndarray, depth: np.ndarray, K) -> np.ndarray:
    """Camera-frame points that the rendered depth shows (no surface in front by more than 5 cm or 3 %)."""
    uv = np.round(pixels(pc, K)).astype(int)
    u = np.clip(uv[:, 0], 0, depth.shape[1] - 1)
    v = np.clip(uv[:, 1], 0, depth.shape[0] - 1)
    d = depth[v, u]
    return pc[:, 2] <= d + np.maximum(0.05, 0.03 * pc[:, 2])


def cause(rec: dict, visible: float, seen: float) -> str:
    if rec["n_features"] < FEW_FEATURES:
        return f"blank view (< {FEW_FEATURES} SIFT features)"
    if visible < MOSTLY_HIDDEN:
        return f"counted landmarks mostly hidden (< {MOSTLY_HIDDEN:.0%} truly visible)"
    if seen < SEEN_LIKE:
        return f"a viewpoint the map never saw (< {SEEN_LIKE:.0%} observed within 30 deg)"
    if rec["status"] == "ok":
        return "registered, error above the threshold"
    return "matches do not register (features, visible, seen before)"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--track", action="append", required=True, help="NAME=ROOT:VERSION")
    ap.add_argument("--split", default="val")
    ap.add_argument("--level", type=int, default=0)
    ap.add_argument("--pictures", type=int, default=6)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/failures.md"))
    args = ap.parse_args(argv)
    import cv2
    from tqdm import tqdm

    pics = args.out.parent / "failures"
    pics.mkdir(parents=True, exist_ok=True)
    rows, drawn, n_waypoints, drawn_causes = [], 0, 0, Counter()
    for spec in args.track:
        track, root, version = parse_track(spec, "--track")
        for shard, levels in tqdm(val_levels(Path(root), version, args.split, (args.level,)), desc=track):
            [L] = levels
            cols = ("waypoint", "row", "col", "sparsity", "status", "n_features", "n_matches", "n_inliers", "t_err_m", "r_err_deg")
            t = pq.read_table(shard / "viewpoints.parquet", columns=list(cols)).to_pydict()
            vp = {
                (t["waypoint"][k], t["row"][k], t["col"][k]): {c: t[c][k] for c in cols[4:]}
                for k in range(len(t["waypoint"]))
                if t["sparsity"][k] == args.level
            }
            rl, obs = None, L.observations("failures")
            for w in range(len(L.waypoints)):
                n_waypoints += 1
                ok = success(L.t_err[w], L.r_err[w], *HEADLINE_THRESHOLD)
                c = int(argmax_cells(M.MaxVisibility().score(L, w)["max_visibility"][None])[0])
                i, j = divmod(c, L.grid.cols)
                if ok[i, j] or not ok.any():
                    continue
                rec = dict(vp[(w, i, j)])
                rec["status"] = STATUSES[rec["status"]] if not isinstance(rec["status"], str) else rec["status"]
                _, _, yaw, pitch = L.grid.cells()[c]
                R, t = pose_from_view(L.waypoints[w], yaw, pitch)
                pc = np.asarray(L.xyz, np.float64) @ R.T + t
                m = in_view(pc, L.K)
                if rl is None:
                    rl = Relabeller(home_of(Path(root), shard))
                rgb, depth = rl.render([(R, t)], depth=True)[0]
                vis = true_visible(pc[m], depth, L.K)
                ang = O.observer_angles(L.xyz, L.center, obs, L.waypoints[w], 2.0)[m]
                best = np.unravel_index(int(np.argmax(ok)), ok.shape)  # a cell that succeeds, for the table
                row = {"track": track, "home": L.name, "waypoint": w, "counted": int(m.sum()), "visible": float(vis.mean()) if m.any() else 0.0,
                       "seen30": float((ang <= 30).mean()) if m.any() else 0.0, "median_angle": float(np.median(ang)) if m.any() else 180.0,
                       "pitch": pitch, "success_pitch": float(L.grid.pitches()[best[0]]), **rec}  # fmt: skip
                row["cause"] = cause(rec, row["visible"], row["seen30"])
                rows.append(row)
                if drawn < args.pictures and drawn_causes[row["cause"]] < 2:  # pictures of several causes
                    drawn_causes[row["cause"]] += 1
                    lab = rl.label([(R, t)])[0][args.level]
                    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
                    uv = pixels(pc[m], L.K)
                    for (u, v), s in zip(uv.astype(int), vis, strict=True):
                        cv2.circle(img, (int(u), int(v)), 2, (0, 200, 0) if s else (0, 0, 255), -1)
                    _, kp, qi, _ = lab
                    for u, v in kp[qi].astype(int):
                        cv2.circle(img, (int(u), int(v)), 4, (255, 80, 0), 1)
                    title = f"{L.name} wp {w}: {row['cause']}; {rec['n_features']} feats, {rec['n_matches']} matches, {rec['n_inliers']} inliers"
                    cv2.putText(img, title[:90], (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
                    cv2.imwrite(str(pics / f"failure_{drawn}.png"), img)
                    rows[-1]["picture"] = f"failures/failure_{drawn}.png"
                    drawn += 1
            if rl is not None:
                rl.close()
    counts = Counter(r["cause"] for r in rows)
    lines = [f"# Failure anatomy: max-visibility's failed picks where another cell succeeds ({args.split} homes, level {args.level} %)", "",
             "Command: `python -m benchmarks.failures " + " ".join(f"--track {t}" for t in args.track) + "`", "",
             f"{len(rows)} of {n_waypoints} waypoints: max-visibility's pick fails at 0.25 m / 2 deg where the upper bound succeeds.", "",
             "| cause (first that applies) | waypoints | share |", "|---|---|---|"]  # fmt: skip
    lines += [f"| {k} | {v} | {100 * v / max(len(rows), 1):.0f} % |" for k, v in counts.most_common()]
    if rows:
        reg = sum(r["status"] == "ok" for r in rows)
        blank = [r for r in rows if r["n_features"] < FEW_FEATURES]
        hidden = sum(r["visible"] < MOSTLY_HIDDEN for r in blank)
        lines += ["", f"Of the {len(blank)} blank views, {hidden} see less than {MOSTLY_HIDDEN:.0%} of the landmarks they counted (a near "
                  "surface the map holds few landmarks of, with the landmarks behind it counted): the cause under the blank view."]  # fmt: skip
        lines += ["", f"Registered at all: {reg} of {len(rows)}. Median over these picks: {np.median([r['n_features'] for r in rows]):.0f} SIFT features, "
                  f"{np.median([r['n_inliers'] for r in rows]):.0f} inliers, {np.median([r['counted'] for r in rows]):.0f} landmarks counted of which "
                  f"{100 * np.median([r['visible'] for r in rows]):.0f} % truly visible and {100 * np.median([r['seen30'] for r in rows]):.0f} % observed by a "
                  f"map camera within 30 deg (median angle {np.median([r['median_angle'] for r in rows]):.0f} deg). Pick pitch: "
                  + ", ".join(f"{p:+.0f} deg {n}" for p, n in sorted(Counter(r["pitch"] for r in rows).items())) + "."]  # fmt: skip
        lines += ["", "| track | home | waypoint | cause | features | matches | inliers | status | counted | visible | seen within 30 deg | picture |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in rows:
            pic = f"[png]({r['picture']})" if "picture" in r else ""
            lines.append(f"| {r['track']} | {r['home']} | {r['waypoint']} | {r['cause']} | {r['n_features']} | {r['n_matches']} | {r['n_inliers']} | "
                         f"{r['status']} | {r['counted']} | {100 * r['visible']:.0f} % | {100 * r['seen30']:.0f} % | {pic} |")  # fmt: skip
    text = "\n".join(lines) + "\n"
    print("\n".join(lines[: 14 + len(counts)]))
    args.out.write_text(text)


if __name__ == "__main__":
    main()
