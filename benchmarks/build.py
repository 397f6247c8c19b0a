"""Scene-level scaling of the build flow (4 small scenes, 1 vs 2 Dask workers, fresh roots, one run each)
and Prefect's overhead per task against the work a task wraps.

    .venv/bin/python -m benchmarks.build [--scenes 4] [--waypoints 4] [--noop 40]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from benchmarks.table import print_table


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
    rows, reports = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            t0 = time.perf_counter()
            reports[workers] = build_dataset(root=f"{tmp}/w{workers}", version="bench", workers=workers, **small)
            wall = time.perf_counter() - t0
            rows.append([f"{workers} worker(s)", f"{wall:.1f} s", f"{reports[workers]['ok']}/{args.scenes} scenes"])
    t1, t2 = (float(r[1].split()[0]) for r in rows)
    rows.append(["speed-up 2 vs 1", f"{t1 / t2:.2f}x", "target >= 1.6x"])
    print_table(["build of small scenes", "wall", ""], rows)

    r = reports[1]
    work = sum(r["stage_seconds"].values())
    per_task = work / r["tasks"]
    noop = _noop_latency(args.noop)
    print_table(
        ["Prefect per task", "seconds", ""],
        [
            ["work per task (mean over the build's tasks)", f"{per_task:.2f}", f"{r['tasks']} tasks, {work:.0f} s of stage work"],
            ["overhead per task (no-op task round trip)", f"{noop:.3f}", f"{100 * noop / per_task:.1f} % of the mean task"],
            ["build wall - stage work (1 worker)", f"{float(rows[0][1].split()[0]) - work:.1f}", "start-up, prepare, shards, publish, Prefect"],
        ],
    )


if __name__ == "__main__":
    main()
