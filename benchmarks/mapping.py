"""Mapping at benchmark scale: the SfM gate's pass rate over seeds of the multi-room generator (>= 3 rooms with a
corridor, a plain room and a wall of one repeated tile), and map time per 100 images with today's defaults beside
the previous ones (COLMAP SIFT + incremental SfM) on the same scenes, measured in one run.

    .venv/bin/python -m benchmarks.mapping [--seeds 0-19] [--rooms 4] [--points 24] [--compare 2] [--workers 2]

`--compare N` also maps the first N seeds with the previous settings (slow: incremental SfM on multi-room homes).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from model.reports.tables import print_grid

PREVIOUS = {"extractor": "colmap", "mapper": "incremental", "peak_threshold": 0.004}  # the map settings compared against


def map_one(seed: int, rooms: int, points: int, sfm: dict, tmp: str) -> dict:
    import pycolmap

    from pipeline.errors import StageFailed
    from pipeline.maps import mapping
    from pipeline.maps.capture import CaptureConfig
    from pipeline.maps.mapping import MapConfig
    from pipeline.maps.sfm import SfMConfig
    from pipeline.scenes import scenegen
    from pipeline.scenes.scenegen import SceneConfig

    pycolmap.logging.minloglevel = 2
    d = Path(tmp) / f"seed{seed}-{'-'.join(f'{v}' for v in sfm.values()) or 'default'}"
    scenegen.main(SceneConfig(seed=seed, rooms=rooms), d / "scene.glb")
    cfg = MapConfig(capture=CaptureConfig(points=points, seed=seed), sfm=SfMConfig(num_threads=1, seed=seed, **sfm))
    try:
        mapping.main(d / "scene.glb", d / "map", cfg)
    except StageFailed:
        pass
    s = json.loads((d / "map" / "summary.json").read_text())
    return {"seed": seed, **{k: s.get(k) for k in ("images", "registered", "landmarks", "observed_fraction", "passed", "reason", "mapper", "seconds")}}


def _seeds(spec: str) -> list[int]:
    lo, _, hi = spec.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--rooms", type=int, default=4)
    ap.add_argument("--points", type=int, default=24)
    ap.add_argument("--compare", type=int, default=0, help="also map the first N seeds with the previous settings")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    seeds = _seeds(a.seeds)
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(a.workers, mp_context=get_context("spawn")) as ex:
        now = list(ex.map(map_one, seeds, [a.rooms] * len(seeds), [a.points] * len(seeds), [{}] * len(seeds), [tmp] * len(seeds)))
        k = min(a.compare, len(seeds))
        before = list(ex.map(map_one, seeds[:k], [a.rooms] * k, [a.points] * k, [PREVIOUS] * k, [tmp] * k))
    rows = [(f"seed {r['seed']}", r["mapper"], r["registered"], r["landmarks"], r["observed_fraction"], r["seconds"], r["reason"] or "pass") for r in now]
    print_grid(rows, ("scene", "mapper", "registered", "landmarks", "observed", "s", "gate"), digits=2)
    passed = sum(bool(r["passed"]) for r in now)
    per100 = sum(r["seconds"] for r in now) / sum(r["images"] for r in now) * 100
    summary = [
        (f"gate pass rate, seeds {a.seeds}, {a.rooms} rooms", f"{passed}/{len(now)} = {passed / len(now):.0%}", "target >= 95%"),
        ("map seconds per 100 images (defaults)", per100, ""),
    ]
    if before:
        same = now[: len(before)]
        old100 = sum(r["seconds"] for r in before) / sum(r["images"] for r in before) * 100
        new100 = sum(r["seconds"] for r in same) / sum(r["images"] for r in same) * 100
        summary += [
            (f"previous settings ({PREVIOUS}): pass", f"{sum(bool(r['passed']) for r in before)}/{len(before)}", "same scenes"),
            ("map s/100 images: previous | defaults", f"{old100:.1f} | {new100:.1f}", f"{old100 / new100:.1f}x faster (target >= 2x)"),
        ]
    print_grid(summary, ("figure", "value", "note"))


if __name__ == "__main__":
    main()
