"""Labelling speed, measured side by side in one run: per-waypoint time for a 6x18 grid with a breakdown
(render / extract / match / PnP / other), the share of everything that is not feature extraction,
the throughput of 2 workers against 1, and peak memory for a small and a 4x larger run.

    .venv/bin/python -m benchmarks.labels [--scene S --map M] [--waypoints 6]

Without --scene/--map it builds the 2-room map of the test suite first (about a minute).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.table import print_table

RUN = """
import json, sys
from pipeline.labels import LabelConfig, main
s = main(sys.argv[1], sys.argv[2], sys.argv[3], LabelConfig(waypoints=int(sys.argv[4]), workers=int(sys.argv[5]), chunk=1, seed=7))
print(json.dumps(s))
"""


def label(scene: Path, map_dir: Path, out: Path, n: int, workers: int) -> tuple[dict, float]:
    """Run labelling in a child process; returns its summary and the peak RSS (MiB) of all children so far."""
    r = subprocess.run([sys.executable, "-c", RUN, str(scene), str(map_dir), str(out), str(n), str(workers)], capture_output=True, text=True, check=True)
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return json.loads(r.stdout.strip().splitlines()[-1]), peak


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", type=Path)
    ap.add_argument("--map", type=Path)
    ap.add_argument("--waypoints", type=int, default=6)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene, map_dir = a.scene, a.map
        if scene is None or map_dir is None:
            from pipeline.mapping import MapConfig
            from pipeline.mapping import main as build_map
            from pipeline.scenegen import SceneConfig
            from pipeline.scenegen import main as generate_scene

            scene = tmp / "scene.glb"
            generate_scene(SceneConfig(seed=11, rooms=2), scene)
            cfg = MapConfig()
            build_map(scene, tmp / "map", MapConfig(capture=type(cfg.capture)(points=14)))
            map_dir = tmp / "map"
        n = a.waypoints
        one, peak_small = label(scene, map_dir, tmp / "w1", n, 1)
        two, _ = label(scene, map_dir, tmp / "w2", n, 2)
        _, peak_large = label(scene, map_dir, tmp / "w2big", 4 * n, 2)

    t = one["worker_seconds_per_waypoint"]
    other = max(t["total"] - t["render"] - t["extract"] - t["match"] - t["pnp"], 0.0)
    rows = [
        ("1 worker: wall s/waypoint", one["seconds_per_waypoint"], ""),
        ("  render", t["render"], f"{t['render'] / t['total']:.0%}"),
        ("  extract (SIFT)", t["extract"], f"{t['extract'] / t['total']:.0%}"),
        ("  match (2D-3D, torch)", t["match"], f"{t['match'] / t['total']:.0%}"),
        ("  PnP (pycolmap)", t["pnp"], f"{t['pnp'] / t['total']:.0%}"),
        ("  other", other, f"{other / t['total']:.0%}"),
        ("not extraction / total", 1 - t["extract"] / t["total"], "target < 25%"),
        ("2 workers: wall s/waypoint", two["seconds_per_waypoint"], ""),
        ("throughput 2 workers / 1 worker", one["seconds_per_waypoint"] / two["seconds_per_waypoint"], "target >= 1.6x"),
        (f"peak RSS MiB, {n} waypoints (1 worker)", peak_small, ""),
        (f"peak RSS MiB, {4 * n} waypoints (2 workers)", peak_large, f"{peak_large / peak_small:.2f}x of the small run"),
        ("success at 0.25m/2deg (1 worker run)", one["success_rate"]["0.25m/2deg"], ""),
    ]
    print_table(rows, "figure (6x18 grid)", digits=3)


if __name__ == "__main__":
    main()
