"""How far each generator's homes are from real ones, on what matters to ActLoc: does the home map, landmarks per m2
of floor, the share of waypoints with no good view, random's success (the mean
over views) and the upper bound (a waypoint with any good view), at 0.25 m / 2 deg and sparsity 0.

Each home is mapped and labelled as a build does (the same map and label settings for every home), side by side:

  real       Sweet Home 3D homes given as files (the val homes of the real track; never the reserved ones)
  procedural our first generator (pipeline.scenes.scenegen), by seed
  catalog    procedural Sweet Home 3D homes furnished from the program's catalog (pipeline.scenes.homegen), by seed

    .venv/bin/python -m benchmarks.generator_vs_real --real data/sources/sweethome/1BedroomApartmentWithRoundWall.sh3d \\
        data/sources/sweethome/3BedroomHouseWithAttic.sh3d --procedural 1000 1001 --catalog 0 1 [--waypoints 42] \\
        [--area-per-point 2] [--work data/generator_vs_real]

Resumable: a home's map and labels in --work are kept, and a rerun only does what is missing.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

THRESHOLD = "0.25m/2deg"


def home_figures(scene: Path, work: Path, waypoints: int, area_per_point: float) -> dict:
    """Map and label one home (or reuse what ``work`` holds); its figures, or why it has none."""
    from pipeline.errors import StageFailed
    from pipeline.labelling import labels
    from pipeline.labelling.labels import LabelConfig
    from pipeline.maps import mapping
    from pipeline.maps.capture import CaptureConfig
    from pipeline.maps.mapping import MapConfig

    map_dir, label_dir = work / "map", work / "labels"
    if not (map_dir / "summary.json").exists():
        try:
            mapping.main(scene, map_dir, MapConfig(capture=CaptureConfig(area_per_point_m2=area_per_point)))
        except StageFailed:
            pass  # the summary says why
    m = json.loads((map_dir / "summary.json").read_text())
    capture = json.loads((map_dir / "capture" / "capture.json").read_text())
    area = float(capture.get("floor_area_m2", np.nan))
    row = {"scene": scene.stem, "maps": bool(m["passed"]), "landmarks": m.get("landmarks", 0), "floor_m2": area, "images": m.get("images", 0)}
    row["landmarks_per_m2"] = row["landmarks"] / area if area else np.nan
    if not m["passed"]:
        return row | {"why": m.get("reason", "")}
    if not (label_dir / "summary.json").exists():
        labels.main(scene, map_dir, label_dir, LabelConfig(waypoints=waypoints, sparsity=(0,)))
    stats = labels.summarize(label_dir, waypoints, (0,))[0]
    ub = stats["upper_bound"][THRESHOLD]
    return row | {"random": stats["success_rate"][THRESHOLD], "upper_bound": ub, "no_good_view": 1.0 - ub}


def scenes(args, work: Path) -> list[tuple[str, Path]]:
    """(group, scene file) for every home asked for; generated ones are written into ``work`` once."""
    from pipeline.scenes import homegen, scenegen

    out = [("real", Path(p)) for p in args.real]
    for seed in args.procedural:
        p = work / "scenes" / f"procedural{seed}.glb"
        if not p.exists():
            p.parent.mkdir(parents=True, exist_ok=True)
            scenegen.main(scenegen.SceneConfig(seed=seed), p)
        out.append(("procedural", p))
    for seed in args.catalog:
        p = work / "scenes" / f"catalog{seed}.sh3d"
        if not p.exists():
            homegen.main(homegen.HomeConfig(seed=seed), p)
        out.append(("catalog", p))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--real", nargs="*", default=[], help="real homes (.sh3d or any mesh)")
    ap.add_argument("--procedural", nargs="*", type=int, default=[], help="seeds of our first generator")
    ap.add_argument("--catalog", nargs="*", type=int, default=[], help="seeds of the catalog generator")
    ap.add_argument("--waypoints", type=int, default=42)
    ap.add_argument("--area-per-point", type=float, default=5.0, help="m2 of floor per mapping point (the build's default 5)")
    ap.add_argument("--work", type=Path, default=Path("data/generator_vs_real"))
    a = ap.parse_args()
    from pipeline.scenes.sweethome import RESERVED

    if reserved := [p for p in a.real if Path(p).stem in RESERVED]:
        raise SystemExit(f"{', '.join(reserved)}: reserved as the project's external check; never score on them")
    work = a.work / f"app{a.area_per_point:g}_wp{a.waypoints}"
    rows = []
    for group, scene in scenes(a, work):
        rows.append({"group": group, **home_figures(scene, work / group / scene.stem, a.waypoints, a.area_per_point)})
        (work / "figures.json").write_text(json.dumps(rows, indent=1, default=float))
    cols = ("maps", "landmarks", "floor_m2", "landmarks_per_m2", "random", "upper_bound", "no_good_view")
    print(f"{a.waypoints} waypoints a home, one mapping point per {a.area_per_point:g} m2; success at {THRESHOLD}, sparsity 0")
    print(f"{'group':<11} {'scene':<34} " + " ".join(f"{c:>16}" for c in cols))
    for r in rows:
        vals = [("yes" if r["maps"] else "no"), *(r.get(c, np.nan) for c in cols[1:])]
        print(f"{r['group']:<11} {r['scene']:<34} " + " ".join(f"{v:>16}" if isinstance(v, str) else f"{v:>16.3g}" for v in vals))
    print("\nmeans over the homes that map (how many map)")
    for group in dict.fromkeys(r["group"] for r in rows):
        ok = [r for r in rows if r["group"] == group and r["maps"]]
        n = sum(r["group"] == group for r in rows)
        means = " ".join(f"{np.mean([r[c] for r in ok]) if ok else np.nan:>16.3g}" for c in cols[1:])
        print(f"{group:<11} {f'{len(ok)} of {n} map':<34} {'':>16} {means}")
    for r in rows:
        if not r["maps"]:
            print(f"  {r['scene']}: {r['why']}")


if __name__ == "__main__":
    main()
