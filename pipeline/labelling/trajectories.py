"""Stage: paths through a scene's free space, for planning evaluation (paper §4, "Path Planning Evaluation").

Key locations that cover the free space (farthest-point sampling over it), a seeded OMPL planner (RRTConnect or
RRT*) between consecutive ones, exact solutions only, simplified, resampled by arc length at 20 cm. The camera
flies at a fixed height above the floor; a state is valid when its free-space cell is at least the waypoint
clearance from every surface and in the interior component (the one holding the scene's free-space samples, so
never outside the building). Motions are checked every few centimetres, not at OMPL's 1 % of the extent.

Output (the contract with the label stage and the shard): ``paths.parquet`` with path, step, x, y, z and the unit
tangent tx, ty, tz of every resampled point; ``paths.json`` with the config and per-path lengths or failures.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy import ndimage

from pipeline.contract import PATHS_FILE
from pipeline.errors import InputError
from pipeline.procs import REPO
from pipeline.scenes.freespace import WAYPOINTS, FreeSpace
from pipeline.scenes.meshes import SceneMesh, load_scene

log = logging.getLogger(__name__)
PLANNERS = ("RRTConnect", "RRTstar")


@dataclass(frozen=True)
class PathConfig:
    paths: int = 2  # per scene; key locations = paths + 1
    spacing_m: float = 0.2  # arc length between resampled waypoints (the paper's 20 cm)
    clearance_m: float = WAYPOINTS.clearance  # the label waypoints' clearance
    height_m: float = 1.2  # camera height above the floor (within the label waypoints' 0.4-2.0 m band)
    cell_m: float = 0.05  # free-space grid of the validity checker
    resolution_m: float = 0.03  # motion validity-checking step
    planner: str = "RRTConnect"
    time_s: float = 2.0  # per path
    min_length_m: float = 2.0  # key locations nearer than this are skipped
    seed: int = 0


@dataclass
class FreeGrid:
    """The valid cells of the horizontal slice at height z: mask[i, j] is the cell at origin + (i, j) * cell."""

    origin: np.ndarray  # (2,) x, y of cell (0, 0)'s centre
    cell: float
    z: float
    mask: np.ndarray  # (nx, ny) bool

    def index(self, xy: np.ndarray) -> np.ndarray:
        return np.rint((np.asarray(xy, np.float64) - self.origin) / self.cell).astype(np.int64)

    def valid(self, xy: np.ndarray) -> np.ndarray:
        ij = self.index(np.atleast_2d(xy))
        inside = np.all((ij >= 0) & (ij < self.mask.shape), axis=1)
        out = np.zeros(len(ij), bool)
        out[inside] = self.mask[ij[inside, 0], ij[inside, 1]]
        return out

    def centres(self) -> np.ndarray:
        i, j = np.nonzero(self.mask)
        return self.origin + np.stack([i, j], 1) * self.cell


def free_grid(space: FreeSpace, cfg: PathConfig, seed: int = 0, z: float | None = None) -> FreeGrid:
    """Clear cells (exact distance near the threshold) of the slice at ``z`` (default: ``height_m`` above the main
    storey's floor), kept only in the interior component."""
    lo, hi = space.mesh.bounds
    floor = space.floor_level()
    if z is not None:  # the storey the slice is in: the highest floor below it
        floor = max((h for h, _ in space.storeys() if h <= float(z) - 0.05), default=floor)
    z = floor + cfg.height_m if z is None else float(z)
    height = z - floor
    xs, ys = np.arange(lo[0], hi[0] + cfg.cell_m, cfg.cell_m), np.arange(lo[1], hi[1] + cfg.cell_m, cfg.cell_m)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])
    spacing = cfg.clearance_m / 4
    d, _ = space._surface_tree(spacing).query(pts, distance_upper_bound=cfg.clearance_m + 2 * spacing)
    clear = d >= cfg.clearance_m + 2 * spacing  # surface samples are never nearer than the surface: sure
    near = np.flatnonzero(np.isfinite(d) & (d >= cfg.clearance_m) & ~clear)  # undecided: exact distance
    if len(near):
        clear[near] = space.is_clear(pts[near], cfg.clearance_m)
    mask = clear.reshape(X.shape)
    labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
    anchors = space.sample(32, replace(WAYPOINTS, height=(max(height - 0.3, 0.05), height + 0.3)), seed=seed)
    grid = FreeGrid(np.array([xs[0], ys[0]]), cfg.cell_m, z, mask)
    ij = grid.index(anchors[:, :2])
    ok = np.all((ij >= 0) & (ij < mask.shape), axis=1)
    hit = labels[ij[ok, 0], ij[ok, 1]]
    hit = hit[hit > 0]
    if n == 0 or len(hit) == 0:
        where = f"{cfg.clearance_m} m clear at {height:.2f} m above the floor"
        raise InputError(space.scene.source or "scene", f"has no free space {where}", "Lower paths.clearance_m or paths.height_m.")
    grid.mask = labels == np.bincount(hit).argmax()  # the interior component holding most free-space samples
    return grid


def key_locations(grid: FreeGrid, k: int, seed: int = 0) -> np.ndarray:
    """``k`` cells that cover the free space: farthest-point sampling from a seeded first cell."""
    c = grid.centres()
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(c)))]
    d = np.linalg.norm(c - c[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(c - c[chosen[-1]], axis=1))
    return c[chosen]


def _silence_nanobind_at_exit() -> None:
    """OMPL's nanobind bindings print hundreds of 'leaked' lines at interpreter exit (harmless, upstream)."""

    def quiet():
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), 2)
        except OSError:
            pass

    atexit.register(quiet)


def plan_lines(grid: FreeGrid, pairs: list[tuple[np.ndarray, np.ndarray]], cfg: PathConfig) -> list[np.ndarray | None]:
    """OMPL between each pair, in a fresh process: OMPL's random generator is process-wide and can be seeded only
    before its first use, so a seeded, reproducible run needs its own process (a subprocess: Dask's daemonic
    workers may not fork multiprocessing children)."""
    import pickle
    import subprocess
    import sys
    import tempfile

    if cfg.planner not in PLANNERS:
        raise InputError("paths.planner", f"is {cfg.planner!r}", f"Use one of {', '.join(PLANNERS)}.")
    top = str(REPO)
    env = os.environ | {"PYTHONPATH": os.pathsep.join([top, *filter(None, [os.environ.get("PYTHONPATH")])])}
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.pkl", Path(tmp) / "out.pkl"
        src.write_bytes(pickle.dumps((grid, pairs, cfg)))
        cmd = [sys.executable, "-m", __name__, str(src), str(dst)]
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60 + 3 * cfg.time_s * len(pairs))
        if r.returncode or not dst.exists():
            raise RuntimeError(f"OMPL planning process failed ({r.returncode}): {r.stderr[-2000:]}")
        return pickle.loads(dst.read_bytes())


def _plan_in_child(grid: FreeGrid, pairs, cfg: PathConfig) -> list[np.ndarray | None]:
    from ompl import util as ou

    _silence_nanobind_at_exit()
    ou.setLogLevel(ou.LOG_ERROR)
    ou.RNG.setSeed(int(cfg.seed) + 1)  # OMPL treats 0 as "no seed"
    return [_plan_between(grid, a, b, cfg) for a, b in pairs]


def _plan_between(grid: FreeGrid, a: np.ndarray, b: np.ndarray, cfg: PathConfig) -> np.ndarray | None:
    """A simplified collision-free polyline (n, 2) from a to b, or None without an exact solution in time."""
    from ompl import base as ob
    from ompl import geometric as og

    space = ob.RealVectorStateSpace(2)
    lo, hi = grid.origin, grid.origin + (np.array(grid.mask.shape) - 1) * grid.cell
    bounds = ob.RealVectorBounds(2)
    for i in range(2):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(lambda s: bool(grid.valid(np.array([s[0], s[1]]))[0]))
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(cfg.resolution_m / float(np.max(hi - lo)))  # a fraction of the extent
    start, goal = space.allocState(), space.allocState()
    for i in range(2):
        start[i], goal[i] = float(a[i]), float(b[i])
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(og.RRTConnect(si) if cfg.planner == "RRTConnect" else og.RRTstar(si))
    ss.solve(cfg.time_s)
    if not ss.haveExactSolutionPath():
        return None
    ss.simplifySolution(cfg.time_s)
    path = ss.getSolutionPath()
    return np.array([[path.getState(i)[0], path.getState(i)[1]] for i in range(path.getStateCount())])


def resample(polyline: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing`` of arc length from the start (and the end), with the unit tangent of their segment."""
    p = np.asarray(polyline, np.float64)
    seg = np.diff(p, axis=0)
    keep = np.linalg.norm(seg, axis=1) > 1e-9
    p = np.vstack([p[:1], p[1:][keep]])
    seg = np.diff(p, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    at = np.arange(0.0, s[-1], spacing)
    if s[-1] - at[-1] > 1e-6:
        at = np.append(at, s[-1])
    pts = np.column_stack([np.interp(at, s, p[:, k]) for k in range(p.shape[1])])
    k = np.clip(np.searchsorted(s, at, side="right") - 1, 0, len(seg) - 1)
    tangent = seg[k] / np.linalg.norm(seg[k], axis=1, keepdims=True)
    return pts, tangent


def plan_trajectories(scene: SceneMesh, cfg: PathConfig = PathConfig()) -> tuple[pa.Table, dict]:
    """The scene's paths table and a report (per path: length or why it failed)."""
    space = FreeSpace(scene)
    grid = free_grid(space, cfg, cfg.seed)
    keys = key_locations(grid, cfg.paths + 1, cfg.seed)
    cols: dict[str, list] = {k: [] for k in ("path", "step", "x", "y", "z", "tx", "ty", "tz")}
    report = {"free_cells": int(grid.mask.sum()), "z": grid.z, "paths": []}
    far = [i for i in range(cfg.paths) if np.linalg.norm(keys[i + 1] - keys[i]) >= cfg.min_length_m]
    lines = dict(zip(far, plan_lines(grid, [(keys[i], keys[i + 1]) for i in far], cfg), strict=True))
    for i in range(cfg.paths):
        if i not in lines:
            report["paths"].append({"path": i, "failed": f"key locations {np.linalg.norm(keys[i + 1] - keys[i]):.2f} m apart"})
            continue
        line = lines[i]
        if line is None:
            report["paths"].append({"path": i, "failed": f"no exact solution in {cfg.time_s} s ({cfg.planner})"})
            continue
        pts, tan = resample(line, cfg.spacing_m)
        n = len(pts)
        cols["path"] += [i] * n
        cols["step"] += list(range(n))
        for k, name in enumerate("xy"):
            cols[name] += pts[:, k].tolist()
            cols["t" + name] += tan[:, k].tolist()
        cols["z"] += [grid.z] * n
        cols["tz"] += [0.0] * n
        report["paths"].append({"path": i, "length_m": round(float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1))), 3), "waypoints": n})
    types = {"path": pa.int32(), "step": pa.int32()}
    table = pa.table({k: pa.array(v, type=types.get(k, pa.float32())) for k, v in cols.items()})
    return table, report


def main(scene_path: Path, out: Path, cfg: PathConfig = PathConfig(), up: str = "auto", unit_scale: float = 1.0) -> dict:
    """Plan ``cfg.paths`` paths of a scene into ``out`` (paths.parquet, paths.json); returns the report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table, report = plan_trajectories(load_scene(Path(scene_path), up=up, unit_scale=unit_scale), cfg)
    pq.write_table(table, out / PATHS_FILE)
    report |= {"config": asdict(cfg), "scene": str(scene_path)}
    (out / "paths.json").write_text(json.dumps(report, indent=1))
    log.info("%s: %d paths, %d waypoints", scene_path, sum("waypoints" in p for p in report["paths"]), table.num_rows)
    return report


if __name__ == "__main__":  # the planning process of plan_lines
    import pickle
    import sys

    grid_, pairs_, cfg_ = pickle.loads(Path(sys.argv[1]).read_bytes())
    Path(sys.argv[2]).write_bytes(pickle.dumps(_plan_in_child(grid_, pairs_, cfg_)))
