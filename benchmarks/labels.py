"""Labelling speed and meaning, today's settings beside the previous ones, measured in one run on the same scene,
the same mapping capture and the same waypoints:

  previous  COLMAP SIFT (map and queries, peak threshold 0.004), incremental SfM, inverted file of sqrt(N) clusters,
            4 probed per feature
  now       the defaults: OpenCV SIFT (map and queries, peak threshold 0.006), triangulation from the capture's poses
            keeping two-view tracks, sqrt(N)/4 clusters, 2 probed per feature

Also labels once on an incremental map built with today's SIFT (the mapper alone changed), the check that
triangulated and incremental maps give the same labels (success within +-3 points) behind triangulate's default.

Prints wall seconds per waypoint (6x18 grid = 108 views, roll 0, sparsity 0 and 50, 2 workers) with a
breakdown, success at the headline threshold (0.25 m, 2 deg) on the same waypoints, and map seconds per 100 images.
This machine's speed drifts by 10-20 % within minutes, so the two settings label in rounds ordered ABBA (previous,
now, now, previous for 2 rounds): a drift that is linear in time then weighs on both alike. Times are the rounds' means.

    .venv/bin/python -m benchmarks.labels [--scene S] [--points 14] [--waypoints 12] [--workers 2] [--rounds 2]

Without --scene it generates the 2-room scene of the test suite (seed 11).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.mapping import PREVIOUS
from model.reports.tables import print_grid
from pipeline.contract import HEADLINE
from pipeline.errors import StageFailed

SETTINGS = {
    "previous": (PREVIOUS, {"cluster_scale": 1.0, "probes": 4}),  # PREVIOUS: the map settings compared against (benchmarks.mapping)
    "now": ({}, {}),
}
MAPPER_CHECK = {"mapper": "incremental"}  # today's settings but the mapper: labelled once, success only

RUN = """
import json, sys
from dataclasses import replace
from pipeline.labelling.labels import LabelConfig, main
a = json.loads(sys.argv[1])
cfg = LabelConfig(waypoints=a["n"], workers=a["workers"], chunk=1, seed=7, sparsity=(0, 50))
cfg = replace(cfg, localize=replace(cfg.localize, **a["localize"]))
print(json.dumps(main(a["scene"], a["map"], a["out"], cfg)))
"""


def build_map(capture: Path, out: Path, sfm_settings: dict) -> dict:
    import pycolmap

    from pipeline.maps import sfm
    from pipeline.maps.capture import load_capture, load_depths

    pycolmap.logging.minloglevel = 2
    shutil.copytree(capture, out / "capture")
    K, views = load_capture(out / "capture")
    s = sfm.build_map(out / "capture" / "images", views, K, out, sfm.SfMConfig(**sfm_settings), depths=load_depths(out / "capture"))
    return {"seconds": s.seconds, "images": s.images, "landmarks": s.landmarks, "mapper": s.mapper}


def label(scene: Path, map_dir: Path, out: Path, n: int, workers: int, localize: dict) -> dict:
    arg = json.dumps({"scene": str(scene), "map": str(map_dir), "out": str(out), "n": n, "workers": workers, "localize": localize})
    r = subprocess.run([sys.executable, "-c", RUN, arg], capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def _mean_runs(runs: list[dict]) -> dict:
    """The first run's labels (every run labels the same waypoints the same way) with the runs' mean timings."""
    first = runs[0]
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    timing = {k: mean([r["worker_seconds_per_waypoint"][k] for r in runs]) for k in first["worker_seconds_per_waypoint"]}
    return first | {"seconds_per_waypoint": mean([r["seconds_per_waypoint"] for r in runs]), "worker_seconds_per_waypoint": timing}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path)
    ap.add_argument("--points", type=int, default=14, help="mapping points (10 views each)")
    ap.add_argument("--waypoints", type=int, default=12)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2, help="label runs per setting, in ABBA order (1: one run each)")
    a = ap.parse_args()
    from pipeline.maps.capture import CaptureConfig, capture
    from pipeline.scenes import scenegen
    from pipeline.scenes.meshes import load_scene
    from pipeline.scenes.scenegen import SceneConfig

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = a.scene
        if scene is None:
            scene = tmp / "scene.glb"
            scenegen.main(SceneConfig(seed=11, rooms=2), scene)
        capture(load_scene(scene), tmp / "capture", CaptureConfig(points=a.points))
        maps = {name: build_map(tmp / "capture", tmp / f"map-{name}", sfm) for name, (sfm, _) in SETTINGS.items()}
        runs: dict[str, list[dict]] = {name: [] for name in SETTINGS}
        for k in range(a.rounds):
            for name in list(SETTINGS)[:: 1 if k % 2 == 0 else -1]:  # ABBA: first-order drift cancels
                out = tmp / f"labels-{name}-{k}"
                runs[name].append(label(scene, tmp / f"map-{name}", out, a.waypoints, a.workers, SETTINGS[name][1]))
        res = {name: (maps[name], _mean_runs(runs[name])) for name in SETTINGS}
        try:
            build_map(tmp / "capture", tmp / "map-incremental", MAPPER_CHECK)
            inc = label(scene, tmp / "map-incremental", tmp / "labels-incremental", a.waypoints, a.workers, {})
        except StageFailed as e:  # the incremental map missed its gate: nothing to compare, say why
            inc = e.reason

    (mp, lp), (mn, ln) = res["previous"], res["now"]
    key = HEADLINE
    rows = [
        (
            f"wall s/waypoint, {a.workers} workers",
            lp["seconds_per_waypoint"],
            ln["seconds_per_waypoint"],
            f"{lp['seconds_per_waypoint'] / ln['seconds_per_waypoint']:.2f}x (target >= 3x)",
        ),
    ]
    tp, tn = lp["worker_seconds_per_waypoint"], ln["worker_seconds_per_waypoint"]
    for k in ("render", "extract", "match", "pnp", "total"):
        rows.append((f"  worker s/waypoint: {k}", tp[k], tn[k], f"{tp[k] / tn[k]:.2f}x" if tn[k] else ""))
    for lvl in ("0", "50"):
        sp, sn = lp["by_sparsity"][lvl]["success_rate"][key], ln["by_sparsity"][lvl]["success_rate"][key]
        rows.append((f"success {key}, sparsity {lvl} %", 100 * sp, 100 * sn, f"{100 * (sn - sp):+.1f} points (target within +-3)"))
    for lvl in ("0", "50"):
        if isinstance(inc, str):
            rows.append((f"  now but an incremental map, {lvl} %", "", "", f"gate failed: {inc}"))
            continue
        si, sn = inc["by_sparsity"][lvl]["success_rate"][key], ln["by_sparsity"][lvl]["success_rate"][key]
        rows.append((f"  now but an incremental map, {lvl} %", "", 100 * si, f"triangulated - incremental {100 * (sn - si):+.1f} points"))
    per100 = lambda m: 100 * m["seconds"] / m["images"]  # noqa: E731
    rows += [
        ("map s/100 images (SfM stage)", per100(mp), per100(mn), f"{per100(mp) / per100(mn):.2f}x (target >= 2x)"),
        ("map landmarks", mp["landmarks"], mn["landmarks"], f"{mp['mapper']} | {mn['mapper']}"),
    ]
    per_round = [p["seconds_per_waypoint"] / n["seconds_per_waypoint"] for p, n in zip(runs["previous"], runs["now"], strict=True)]
    if len(per_round) > 1:  # the machine's drift, seen within one run
        rows.insert(1, ("  wall ratio per round", "", "", ", ".join(f"{r:.2f}x" for r in per_round)))
    print(f"{a.waypoints} waypoints x 108 views, the same scene, capture and waypoints; mean of {a.rounds} rounds per setting (ABBA)")
    print_grid(rows, ("figure", "previous", "now", "ratio / difference"), digits=3)


if __name__ == "__main__":
    main()
