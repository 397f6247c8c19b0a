"""Scene-level scaling of the build flow (4 small scenes, 1 vs 2 Dask workers, fresh roots, one run each)
and Prefect's overhead per task against the work a task wraps.

    .venv/bin/python -m benchmarks.build [--scenes 4] [--waypoints 4] [--noop 40]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from model.reports.tables import print_table


def _noop_latency(n: int) -> float:
    """Seconds per task for a task that does nothing, submitted one at a time through the same Dask runner."""
    from prefect import flow, task
    from prefect_dask import DaskTaskRunner

    @task
    def noop(i: int) -> int:
        return i

    @flow
    def overhead(n: int) -> float:
        with DaskTaskRunner(cluster_kwargs={"n_workers": 1, "threads_per_worker": 1, "dashboard_address": None}) as runner:
            runner.submit(noop, {"i": -1}).wait()  # warm
            t0 = time.perf_counter()
            for i in range(n):
                runner.submit(noop, {"i": i}).wait()
            return (time.perf_counter() - t0) / n

    return overhead(n)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--waypoints", type=int, default=4)
    ap.add_argument("--noop", type=int, default=40)
    args = ap.parse_args()
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    from flows.build import build_dataset

    small = dict(scenes=args.scenes, rooms=1, waypoints=args.waypoints, mapping_points=8, grid=(6, 18), sparsity=(0, 50))
    walls, reports = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            t0 = time.perf_counter()
            reports[workers] = build_dataset(root=f"{tmp}/w{workers}", version="bench", workers=workers, **small)
            walls[workers] = time.perf_counter() - t0
    r = reports[1]
    work = sum(r["stage_seconds"].values())
    per_task = work / r["tasks"]
    noop = _noop_latency(args.noop)
    rows = [
        (f"build, {args.scenes} small scenes, 1 worker", walls[1], f"s ({r['ok']} scenes ok)"),
        (f"build, {args.scenes} small scenes, 2 workers", walls[2], f"s ({reports[2]['ok']} scenes ok)"),
        ("speed-up 2 vs 1 workers", walls[1] / walls[2], "x (target >= 1.6)"),
        ("stage work per task (mean)", per_task, f"s over {r['tasks']} tasks, {work:.0f} s in all"),
        ("Prefect + Dask round trip of a no-op task", 1000 * noop, "ms"),
        ("overhead / mean task", 100 * noop / per_task, "%"),
        ("1-worker wall - stage work", walls[1] - work, "s (start-up, prepare, shards, publish, orchestration)"),
    ]
    print_table(rows, "build-dataset scaling", digits=2)


if __name__ == "__main__":
    main()
