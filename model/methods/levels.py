"""What every method is given: a shard's map at one sparsity level with the landmark filter all methods share
(``MapLevel``), read by shard, by split or by version, and what a method may learn from (``FitData``). Apart from the
methods (model.methods.methods), so that a method's training (model.methods.lwl_training) reads them without importing the registry."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from model.observations import Observations
from pipeline.contract import MAX_REPROJ_ERROR_PX
from pipeline.geometry import Grid, Intrinsics
from pipeline.maps.observations import restrict
from storage.reader import ShardArrays
from storage.versions import shard_dirs


@dataclass
class MapLevel:
    """One shard at one sparsity level: the map every method sees and the stored errors that score it."""

    scene_id: str
    level: int
    xyz: np.ndarray
    rgb: np.ndarray
    err: np.ndarray
    center: np.ndarray
    q: np.ndarray
    waypoints: np.ndarray
    t_err: np.ndarray  # (n, H, W), roll 0
    r_err: np.ndarray
    grid: Grid
    K: Intrinsics
    name: str = ""  # the scene as a person knows it (source file stem), for titles
    track: np.ndarray | None = None  # the landmarks' track lengths (what ActLoc's reliability input reads)
    # the map's tracks (model.observations.Observations), or a function that reads them on first use: most methods
    # never do, and reading a model's tracks costs a fraction of a second per map
    obs: Observations | Callable[[], Observations] | None = None

    def with_grid(self, grid: Grid) -> MapLevel:
        return replace(self, grid=grid)

    def observations(self, method: str) -> Observations:
        """The level's tracks; InputError when the map carries none (a method that reads them names itself)."""
        if self.obs is None:
            from pipeline.errors import InputError

            fix = "Give a map with its SfM model (a built map, a shard, or `--colmap MODEL`), or use a method that reads no tracks."
            raise InputError(self.name or self.scene_id, f"has no tracks (which camera saw which landmark), which {method} reads", fix)
        if callable(self.obs):
            self.obs = self.obs()
        return self.obs


def shared_map(a: ShardArrays, level: int, max_reproj_error_px: float = MAX_REPROJ_ERROR_PX) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the landmarks (below the reprojection-error filter) and cameras of a level: what every method sees."""
    li, ci = a.subsets(level)
    return li[a.err[li] < max_reproj_error_px], ci


def map_level(a: ShardArrays, level: int, waypoints: np.ndarray, t: np.ndarray, r: np.ndarray, max_reproj_error_px: float) -> MapLevel:
    li, ci = shared_map(a, level, max_reproj_error_px)

    def obs() -> Observations:
        return Observations(*restrict(*a.observations, li, ci, len(a.xyz), len(a.center)))

    lm = a.xyz[li], a.rgb[li], a.err[li]
    return MapLevel(a.scene_id, level, *lm, a.center[ci], a.q[ci], waypoints, t, r, a.grid, a.intrinsics, a.name, a.track_len[li], obs)


def shard_levels(shard: Path, levels: tuple[int, ...], max_reproj_error_px: float = MAX_REPROJ_ERROR_PX) -> Iterator[MapLevel]:
    """The shard at each of ``levels`` it was labelled at (others are skipped)."""
    a = ShardArrays(shard)
    for lvl in levels:
        if lvl in a.levels:
            yield map_level(a, lvl, a.waypoints, *a.locmap_errors(lvl), max_reproj_error_px)


def split_levels(root: Path, manifest: dict, split: str, levels: tuple[int, ...], max_reproj_error_px: float = MAX_REPROJ_ERROR_PX) -> Iterator[MapLevel]:
    """Every shard of a split at each of ``levels``, with the landmark filter every method shares."""
    for shard in shard_dirs(root, manifest, split):
        yield from shard_levels(shard, tuple(levels), max_reproj_error_px)


@dataclass(frozen=True)
class FitData:
    """What a method may learn from: a version's train and val splits at the evaluated levels."""

    root: Path
    manifest: dict
    levels: tuple[int, ...]
    train_split: str = "train"
    val_split: str = "val"
    max_reproj_error_px: float = MAX_REPROJ_ERROR_PX
    lwl_epochs: int = 300
    seed: int = 0

    def levels_of(self, split: str, levels: tuple[int, ...] | None = None) -> Iterator[MapLevel]:
        yield from split_levels(self.root, self.manifest, split, self.levels if levels is None else levels, self.max_reproj_error_px)

    @property
    def has_val(self) -> bool:
        return bool(self.manifest["splits"].get(self.val_split))
