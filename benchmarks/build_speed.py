"""Whole builds, before and now, side by side in one run: one catalog-generator home and one procedural home built by
`actloc build` (2 Dask workers, a fresh root each, the catalog and benchmark presets, 42 waypoints x 0/30/60/90 %)
with the code of a git revision (before: a worktree of it, on PYTHONPATH) and with the working tree's (now), in
rounds ordered A B B A (this machine's speed drifts by 10-20 % within minutes). Prints each build's wall seconds (the
command, Prefect's start included), the flow's own seconds and its stage worker-seconds, the ratios before / now, and
whether the two builds' shards are bit-identical (storage.compare, `actloc dataset diff --builds`: a change that must not move a label).

    .venv/bin/python -m benchmarks.build_speed --before REV [--rounds 1] [--homes catalog,procedural] [--waypoints 42]
        [--catalog-seed 201] [--procedural-seed 0]   (several seeds, comma-separated: one build of several homes)

The default homes (catalog seed 201, procedural seed 0) are development homes: never a sealed split's. Val homes
(``--catalog-seed 110 --procedural-seed 1007``) check that a change keeps the labels of the homes recipes are chosen
on; a test home is never built here.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from model.reports.tables import print_grid
from storage.compare import compare

REPO = Path(__file__).resolve().parent.parent
STAGES = ("map", "plan", "render", "extract", "match", "pnp")


def _homes(kind: str, seeds: str, folder: Path) -> list[str]:
    """The build arguments of the homes (catalog homes are generated once into ``folder``, as `make catalog` does)."""
    if kind == "procedural":
        return ["--preset", "benchmark", "--seeds", seeds]
    for seed in map(int, seeds.split(",")):
        home = folder / "catalog" / f"catalog{seed}.sh3d"
        if not home.exists():
            home.parent.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, "-m", "actloc", "scene", "generate", "--generator", "catalog", "--seed", str(seed), "--rooms", str(4 + seed % 4)]
            subprocess.run([*cmd, "--out", str(home)], check=True, stdout=subprocess.DEVNULL, cwd=REPO)
    return ["--preset", "catalog", "--meshes", str(folder / "catalog")]


def _build(tree: Path, args: list[str], root: Path, waypoints: int) -> dict:
    from pipeline.scenes.sweethome import CATALOG_DIRS, CATALOG_ENV

    # a worktree has no virtualenv of its own: both read Sweet Home 3D's catalog where this one's set-up put it
    env = os.environ | {"PYTHONPATH": str(tree), CATALOG_ENV: ":".join(str(p) for p in CATALOG_DIRS if p.exists())}
    cmd = [sys.executable, "-m", "actloc", "build", *args, "--root", str(root), "--version", "speed", "--split", "1", "0", "0"]
    cmd += ["--waypoints", str(waypoints), "--json"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    report = json.loads(r.stdout.strip().splitlines()[-1])
    return {"wall": wall, "flow": report["seconds"], **report["stage_seconds"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", required=True, help="git revision whose code builds 'before'")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--homes", default="catalog,procedural")
    ap.add_argument("--waypoints", type=int, default=42)
    ap.add_argument("--catalog-seed", default="201", help="seeds, comma-separated (one build of them all); catalog110, 111 are val homes")
    ap.add_argument("--procedural-seed", default="0", help="seeds, comma-separated; 1007, 1012, 1018, 1019 are the benchmark's val homes")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="build-speed-") as tmp:
        tmp = Path(tmp)
        old = tmp / "before"
        subprocess.run(["git", "worktree", "add", "--detach", str(old), a.before], cwd=REPO, check=True, capture_output=True)
        try:
            rows, same = [], []
            for kind in a.homes.split(","):
                args = _homes(kind, a.catalog_seed if kind == "catalog" else a.procedural_seed, tmp)
                runs: dict[str, list[dict]] = {"before": [], "now": []}
                for i in range(a.rounds):
                    for k, (name, tree) in enumerate((("before", old), ("now", REPO), ("now", REPO), ("before", old))):
                        root = tmp / f"{kind}-{name}-{i}-{k}"
                        runs[name].append(_build(tree, args, root, a.waypoints) | {"root": root})
                        print(f"{kind} {name}: {runs[name][-1]['wall']:.1f} s", file=sys.stderr, flush=True)
                same.append((kind, compare(runs["before"][0]["root"], runs["now"][0]["root"])))
                mean = {n: {k: sum(r[k] for r in rs) / len(rs) for k in ("wall", "flow", *STAGES)} for n, rs in runs.items()}
                for key in ("wall", "flow", *STAGES):
                    b, n = mean["before"][key], mean["now"][key]
                    rows.append((kind, key, b, n, b / n if n else float("nan")))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=REPO, capture_output=True)
    print(f"\nbefore = {a.before}, now = the working tree; seconds, means of {2 * a.rounds} builds each (ABBA)")
    print("wall: the command; flow: the flow's own; map ... pnp: worker-seconds of the stage summed over tasks")
    print_grid(rows, ("home", "figure", "before", "now", "before/now"))
    for kind, ok in same:
        print(f"{kind}: shards {'bit-identical' if ok else 'DIFFERENT'} before and now")


if __name__ == "__main__":
    main()
