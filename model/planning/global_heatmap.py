"""The paper's global score heatmap (appendix, "Global Score Heatmap"): dense waypoints at 0.5 m above the floor over
the free space, the model at each, the mean of its five best cells as one score per place, drawn over the floor plan."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.labelling import trajectories
from pipeline.scenes.freespace import FreeSpace
from pipeline.scenes.meshes import SceneMesh


def dense_waypoints(scene: SceneMesh, height_m: float = 0.5, spacing_m: float = 0.25, clearance_m: float = 0.3) -> np.ndarray:
    """Free-space places on a ``spacing_m`` lattice at ``height_m`` above the floor, inside the building."""
    grid = trajectories.free_grid(FreeSpace(scene), trajectories.PathConfig(height_m=height_m, clearance_m=clearance_m))
    step = max(int(round(spacing_m / grid.cell)), 1)
    keep = np.zeros_like(grid.mask)
    keep[::step, ::step] = True
    i, j = np.nonzero(grid.mask & keep)
    xy = grid.origin + np.stack([i, j], 1) * grid.cell
    return np.column_stack([xy, np.full(len(xy), grid.z)])


def top_k_score(prob: np.ndarray, k: int = 5) -> np.ndarray:
    """(n, H, W) -> (n,) mean of each LocMap's k best cells."""
    flat = np.asarray(prob).reshape(len(prob), -1)
    return np.sort(flat, axis=1)[:, -k:].mean(1)


def draw(xyz: np.ndarray, score: np.ndarray, landmarks: np.ndarray, path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    ax.scatter(landmarks[:, 0], landmarks[:, 1], s=0.2, c="0.75", rasterized=True)
    sc = ax.scatter(xyz[:, 0], xyz[:, 1], c=score, s=14, marker="s", cmap="magma", vmin=0, vmax=1)
    fig.colorbar(sc, ax=ax, label="mean of the 5 best LocMap cells")
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)", title=title or f"global localization score at {xyz[0, 2]:.2f} m")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(
    scene_path: Path, map_dir: Path, checkpoint: Path, out: Path, height_m: float = 0.5, spacing_m: float = 0.25, up: str = "auto", unit_scale: float = 1.0
) -> dict:
    from model.methods.predict import Predictor
    from pipeline.scenes.meshes import load_scene

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    xyz = dense_waypoints(load_scene(Path(scene_path), up=up, unit_scale=unit_scale), height_m, spacing_m)
    predictor = Predictor(Path(checkpoint), Path(map_dir))
    score = top_k_score(predictor(xyz))
    np.save(out / "heatmap_xyz.npy", xyz)
    np.save(out / "heatmap_score.npy", score)
    draw(xyz, score, predictor.xyz, out / "global_heatmap.png")
    return {"places": len(xyz), "mean_score": float(score.mean()), "out": str(out)}
