"""Plan one path for a user: an OMPL path between two points of a scene's free space, the model's LocMap at every
20 cm step and the Viterbi planner under the 30 degree limit; writes viewpoints.parquet and a top-down picture."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from model.methods.predict import Predictor
from pipeline.atomic import write_json
from pipeline.errors import InputError
from pipeline.labelling import trajectories
from pipeline.scenes.freespace import FreeSpace
from pipeline.scenes.meshes import load_scene

from . import planning as P


def main(
    scene_path: Path,
    map_dir: Path,
    checkpoint: Path,
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    out: Path,
    cfg: trajectories.PathConfig = trajectories.PathConfig(),
    plan: P.PlanConfig = P.PlanConfig(),
    up: str = "auto",
    unit_scale: float = 1.0,
) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene = load_scene(Path(scene_path), up=up, unit_scale=unit_scale)
    grid = trajectories.free_grid(FreeSpace(scene), cfg, cfg.seed, z=start[2])
    for name, p in (("--from", start), ("--to", goal)):
        if not grid.valid(np.asarray(p[:2]))[0]:
            why = f"{cfg.clearance_m} m from every surface, inside the building"
            raise InputError(name, f"{tuple(p)} is not in the free space ({why})", "Pick a point in the open.")
    line = trajectories.plan_lines(grid, [(np.asarray(start[:2], float), np.asarray(goal[:2], float))], cfg)[0]
    if line is None:
        raise InputError("--to", f"{tuple(goal)} cannot be reached from {tuple(start)} in {cfg.time_s} s ({cfg.planner})", "Check that a door connects them.")
    pts2, tan2 = trajectories.resample(line, cfg.spacing_m)
    xyz = np.column_stack([pts2, np.full(len(pts2), grid.z)])
    predictor = Predictor(Path(checkpoint), Path(map_dir), count_weight=plan.count_weight)
    summary, _ = _plan(predictor, xyz, tan2, out, plan)
    summary["length_m"] = round(float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1))), 3)
    write_json(out / "summary.json", summary, indent=1, allow_nan=False)
    return summary


def follow(
    map_dir: Path | None, checkpoint: Path | None, waypoints_file: Path, out: Path, colmap: Path | None = None, up: str = "auto", scale: float = 1.0,
    plan: P.PlanConfig = P.PlanConfig(),
) -> dict:  # fmt: skip
    """Plan the views along the given waypoints, in their order (the released ``demo_multi`` case): a map folder or a
    COLMAP model (imported into OUT/map), waypoints in its frame; writes viewpoints.parquet, path.png and the
    challenge's estimate.txt (the chosen poses in the model's frame)."""
    from model import registry
    from model.methods.predict import ESTIMATE, check_source, refuse_off_map, source_map, write_estimate
    from pipeline.contract import read_waypoint_ids
    from pipeline.maps.colmap_import import to_world

    out = Path(out)
    check_source(map_dir, colmap)
    ids, wp = read_waypoint_ids(waypoints_file)
    if len(wp) < 2:
        raise InputError(waypoints_file, f"holds {len(wp)} waypoint", "A path needs at least two waypoints (or use `actloc predict`).")
    checkpoint = Path(checkpoint) if checkpoint is not None else registry.pretrained()
    registry.read(checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    map_dir, frame = source_map(map_dir, colmap, out, up, scale)
    xyz = to_world(wp, frame)
    refuse_off_map(waypoints_file, xyz, map_dir)  # a path through unmapped space plans views of nothing
    step = np.diff(xyz[:, :2], axis=0)
    tangents = np.vstack([step, step[-1:]])
    summary, t = _plan(Predictor(checkpoint, map_dir, count_weight=plan.count_weight), xyz, tangents, out, plan)
    write_estimate(out / ESTIMATE, ids, xyz, t["yaw_deg"].to_numpy(), t["pitch_deg"].to_numpy(), frame)
    summary |= {"length_m": round(float(np.sum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))), 3), "estimate": str(out / ESTIMATE)}
    write_json(out / "summary.json", summary, indent=1, allow_nan=False)
    return summary


def _plan(predictor: Predictor, xyz: np.ndarray, tangents: np.ndarray, out: Path, plan: P.PlanConfig) -> tuple[dict, pa.Table]:
    """LocMaps along ``xyz`` and the Viterbi views under the turn limit; viewpoints.parquet and path.png; the summary
    and the viewpoints table."""
    t0 = time.perf_counter()
    prob = predictor(np.asarray(xyz, np.float32))
    g = predictor.grid
    turn = P.turn_angles(g)
    cells = P.viterbi(prob, turn, plan.max_turn_deg, P.cell_steps(g), plan.viterbi_lam, hard=True)  # a robot's camera turns <= the limit
    ms = 1000 * (time.perf_counter() - t0) / len(xyz)
    r, c = np.divmod(cells, g.cols)
    table = pa.table({
        "step": np.arange(len(xyz), dtype=np.int32), "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "tx": tangents[:, 0], "ty": tangents[:, 1],
        "yaw_deg": g.yaws()[c].astype(np.float32), "pitch_deg": g.pitches()[r].astype(np.float32),
        "p_success": prob.reshape(len(xyz), -1)[np.arange(len(xyz)), cells].astype(np.float32),
    })  # fmt: skip
    pq.write_table(table, out / "viewpoints.parquet")
    _picture(predictor.xyz, xyz, g.yaws()[c], table.column("p_success").to_numpy(), out / "path.png")
    turns = P.turns_along(cells, turn)
    return {
        "waypoints": len(xyz), "mean_p_success": float(table.column("p_success").to_numpy().mean()),
        "max_turn_deg": float(turns.max()) if len(turns) else 0.0, "ms_per_waypoint": round(ms, 2), "out": str(out),
        "count_weight": predictor.actloc.count_weight,
    }, table  # fmt: skip


def _picture(landmarks: np.ndarray, xyz: np.ndarray, yaw_deg: np.ndarray, p: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    near = landmarks[np.abs(landmarks[:, 2] - xyz[0, 2]) < 1.0]
    ax.scatter(near[:, 0], near[:, 1], s=0.2, c="0.7", rasterized=True)
    # the home, not its stray landmarks: the path and the bulk of the map (1st-99th percentile) with a margin
    lo = np.minimum(xyz[:, :2].min(axis=0), np.percentile(near[:, :2], 1, axis=0) if len(near) else np.inf) - 0.5
    hi = np.maximum(xyz[:, :2].max(axis=0), np.percentile(near[:, :2], 99, axis=0) if len(near) else -np.inf) + 0.5
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.plot(xyz[:, 0], xyz[:, 1], "-", c="0.3", lw=0.8)
    q = ax.quiver(xyz[:, 0], xyz[:, 1], np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg)), p, cmap="viridis", clim=(0, 1), scale=25, width=0.004)
    fig.colorbar(q, ax=ax, label="predicted P(localizes well) of the chosen view")
    step = float(np.median(np.linalg.norm(np.diff(xyz, axis=0), axis=1))) if len(xyz) > 1 else 0.0
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)", title=f"planned view directions (top-down, {len(xyz)} waypoints, median step {100 * step:.0f} cm)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
