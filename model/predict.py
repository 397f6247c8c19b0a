"""Stage: LocMaps for waypoints of a map with a trained checkpoint -> probabilities (npy + zarr) and heatmap PNGs."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.contract import read_waypoints
from pipeline.geometry import Grid
from pipeline.sfm import load_cameras, load_landmarks
from storage.dataset import collate, inference_item

from . import registry
from .train import p_good, sample_config, train_config, view_camera


class Predictor:
    """A checkpoint plus one map's arrays; predicts LocMaps for batches of waypoints."""

    def __init__(self, checkpoint: Path, map_dir: Path, device: str = "cpu", max_landmarks: int | None = None):
        self.model, ck = registry.load(Path(checkpoint), device)
        self.device = torch.device(device)
        self.train_cfg = tc = train_config(**ck["train_config"])
        self.sample = sample_config(tc, max_landmarks=tc.max_landmarks if max_landmarks is None else max_landmarks)
        lm, cams = load_landmarks(Path(map_dir)), load_cameras(Path(map_dir))
        self.xyz, self.rgb, self.err = lm["xyz"], lm["rgb"], lm["error"]
        self.center, self.q = cams["center"], cams["qvec"]
        self.grid, self.camera = view_camera(self.model.cfg)

    def inputs(self, waypoints: np.ndarray) -> dict:
        items = []
        for i, x in enumerate(waypoints):
            rng = np.random.default_rng([self.sample.seed, i])
            items.append(inference_item(self.xyz, self.rgb, self.err, self.center, self.q, x, self.sample, rng, self.grid, self.camera))
        return {k: v.to(self.device) for k, v in collate(items).items()}

    @torch.no_grad()
    def __call__(self, waypoints: np.ndarray, batch_size: int = 16) -> np.ndarray:
        out = []
        for s in range(0, len(waypoints), batch_size):
            b = self.inputs(waypoints[s : s + batch_size])
            out.append(p_good(self.model(b), self.train_cfg).cpu().numpy())
        return np.concatenate(out).astype(np.float32)


def draw_locmap(ax, fig, values: np.ndarray, grid: Grid, title: str = "", label: str = "P(localizes well)", mark_argmax: bool = True) -> None:
    """One LocMap on matplotlib axes: yaw and pitch in degrees, a colour bar, the argmax marked."""
    pitch, yaw = grid.pitches(), grid.yaws()
    hy, hp = grid.yaw_step_deg / 2, grid.pitch_step_deg / 2
    im = ax.imshow(values, vmin=0, vmax=1, cmap="viridis", aspect="auto", extent=(yaw[0] - hy, yaw[-1] + hy, pitch[-1] - hp, pitch[0] + hp))
    if mark_argmax:
        r, c = np.unravel_index(int(np.argmax(values)), values.shape)
        ax.plot(yaw[c], pitch[r], "r*", ms=12, label="argmax")
        ax.legend(loc="lower right", fontsize=7)
    ax.set(xlabel="yaw (deg, 0 = +x)", ylabel="pitch (deg)", title=title)
    fig.colorbar(im, ax=ax, label=label)


def heatmap_png(prob: np.ndarray, grid: Grid, path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 2.9))
    draw_locmap(ax, fig, prob, grid, title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(checkpoint: Path, map_dir: Path, waypoints_file: Path, out: Path, batch_size: int = 16, pngs: bool = True, device: str = "cpu") -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    wp = read_waypoints(waypoints_file, np.float32)
    t0 = time.perf_counter()
    pred = Predictor(checkpoint, map_dir, device)
    prob = pred(wp, batch_size)
    seconds = time.perf_counter() - t0
    np.save(out / "locmaps.npy", prob)
    np.save(out / "waypoints.npy", wp)
    import zarr

    g = zarr.open_group(out / "locmaps.zarr", mode="w", zarr_format=3)
    g.create_array("p_good", data=prob, chunks=(min(len(prob), 256), *prob.shape[1:]))
    g.create_array("waypoints", data=wp)
    g.attrs.update({"grid": [pred.grid.rows, pred.grid.cols], "checkpoint": str(checkpoint), "map": str(map_dir)})
    if pngs:
        (out / "png").mkdir(exist_ok=True)
        for i, p in enumerate(prob):
            heatmap_png(p, pred.grid, out / "png" / f"waypoint-{i:04d}.png", f"waypoint {i} at ({wp[i, 0]:.2f}, {wp[i, 1]:.2f}, {wp[i, 2]:.2f})")
    best = [np.unravel_index(int(np.argmax(p)), p.shape) for p in prob]
    yaws, pitches = pred.grid.yaws(), pred.grid.pitches()
    summary = {
        "waypoints": len(wp),
        "grid": [pred.grid.rows, pred.grid.cols],
        "out": str(out),
        "best_viewpoint": [{"yaw_deg": float(yaws[c]), "pitch_deg": float(pitches[r]), "p": float(prob[i][r, c])} for i, (r, c) in enumerate(best)],
        "ms_per_waypoint": round(1000 * seconds / len(wp), 2),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
