"""Views of a built home labelled again, as its build labelled them: the same renderer, SIFT, map indexes and PnP
(pipeline.labelling.labels' worker state), at the stored poses or at others. For the label-noise and failure studies, on val
homes built with ``--keep-work`` (their map and level folders kept beside the shard); never on a test home.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.methods.methods import MapLevel
from pipeline.errors import InputError
from pipeline.geometry import Grid
from pipeline.labelling.localize import LocalizeConfig, Result, pose_errors, solve_pnp
from pipeline.maps import features
from storage.reader import ShardArrays


@dataclass
class Home:
    """A val home's shard and the folders its build kept: the scene file, its map per sparsity level."""

    shard: Path
    scene: Path
    map_dirs: dict[int, str]
    cfg: object  # pipeline.labelling.labels.LabelConfig


def home_of(root: Path, shard: Path) -> Home:
    """The kept work of a shard (``<root>/work/<scene_id>-<shard_id>``); InputError when the build removed it."""
    from pipeline.labelling.labels import LabelConfig

    a = ShardArrays(shard)
    work = Path(root) / "work" / f"{a.scene_id}-{Path(shard).name}"
    cfg_file = work / "labels" / "config.json"
    if not cfg_file.exists():
        raise InputError(work, "is not there: the build removed this home's map and labels", "Rebuild the version with `actloc build ... --keep-work`.")
    c = json.loads(cfg_file.read_text())
    cfg = LabelConfig(grid=Grid(**c["grid"]), sparsity=tuple(c["sparsity"]), rolls=tuple(c["rolls"]), localize=LocalizeConfig(**c["localize"]),
                      up=c["up"], unit_scale=c["unit_scale"], render_samples=c["render_samples"])  # fmt: skip
    maps = {lvl: str(work / "map") if lvl == 0 else str(work / "labels" / "maps" / f"sparsity-{lvl:02d}") for lvl in cfg.sparsity}
    return Home(Path(shard), Path(c["scene"]), maps, cfg)


class Relabeller:
    """One home's label machinery in this process (pipeline.labelling.labels' worker state)."""

    def __init__(self, home: Home):
        from pipeline.labelling import labels

        self.home, self._labels = home, labels
        labels._init_worker(str(home.scene), home.map_dirs, home.cfg)
        self.W = labels._W

    def render(self, poses, depth: bool = False):
        return self.W["renderer"].render_many(poses, depth=depth)

    def label(self, poses) -> list[dict[int, tuple[Result, np.ndarray, np.ndarray, np.ndarray]]]:
        """Per pose: {level: (its localization, keypoints, matched query indices, matched landmark indices)}."""
        cfg = self.home.cfg
        sift = self._labels._extractor(self.W["features"])
        frames = self.render(poses)
        feats = [(xy.astype(np.float64), features.unit(d)) for xy, d in (sift.describe(rgb) for rgb, _ in frames)]
        out: list[dict] = [{} for _ in poses]
        for lvl, index in self.W["index"].items():
            matches = index.match_many([d for _, d in feats], cfg.localize.ratio, cfg.localize.probes)
            for k, ((kp, _), (qi, li)) in enumerate(zip(feats, matches, strict=True)):
                out[k][lvl] = (solve_pnp(index, kp, qi, li, cfg.localize), kp, qi, li)
        return out

    @staticmethod
    def errors(res: Result, pose) -> tuple[float, float]:
        return pose_errors(res, *pose)

    def close(self) -> None:
        self._labels.release_worker()


def val_levels(root: Path, version: str, split: str, levels) -> list[tuple[Path, list[MapLevel]]]:
    """The split's shards, each with its MapLevels (refuses a test split: these studies never look at one)."""
    from model.methods.methods import shard_levels
    from storage.versions import load_version, shard_dirs

    if split == "test":
        raise InputError("--split", "is test", "These studies read val (or train) homes only.")
    man = load_version(Path(root), version)
    return [(s, list(shard_levels(s, tuple(levels)))) for s in shard_dirs(Path(root), man, split)]
