"""Reading shards: which exist, their _SUCCESS.json, and their arrays (the one reader of ``arrays.zarr``'s keys).

Light on purpose (zarr and numpy, no pipeline stage): training and evaluation read datasets without
importing the pipeline's heavy dependencies.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import numpy as np
import zarr

from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics

from .layout import SUCCESS, TMP_PREFIX, check_schema, scenes_dir, sha256_file


def read_success(shard: Path) -> dict:
    """The shard's _SUCCESS.json; InputError when the shard is incomplete or from a newer schema."""
    p = Path(shard) / SUCCESS
    if not p.exists():
        raise InputError(shard, "is not a complete shard (no _SUCCESS.json)", "Rebuild the scene; `actloc dataset gc` removes leftovers.")
    doc = json.loads(p.read_text())
    check_schema(int(doc.get("schema_version", 0)), shard)
    return doc


def list_shards(root: Path) -> list[Path]:
    """Complete shards only (a folder without _SUCCESS.json is invisible)."""
    return sorted(p.parent for p in scenes_dir(root).glob(f"*/*/{SUCCESS}") if not p.parent.name.startswith(TMP_PREFIX))


_CHECKED: set[tuple[str, int, int]] = set()  # shards whose arrays were checked in this process (path, _SUCCESS.json mtime, size)


def check_arrays(shard: Path) -> None:
    """Every file of ``arrays.zarr`` as _SUCCESS.json recorded it: present, with the same sha256.

    Zarr reads a missing chunk as the array's fill value and decodes a damaged one quietly into other numbers, so
    without this a lost label chunk would read as perfect localization. Checked once per shard and process (a read
    of the arrays' files: `benchmarks.integrity` measures it against reading them).
    """
    shard = Path(shard).resolve()
    doc = read_success(shard)
    st = (shard / SUCCESS).stat()
    key = (str(shard), st.st_mtime_ns, st.st_size)
    if key in _CHECKED:
        return
    bad = damaged_files(shard, doc, "arrays.zarr/")
    if bad:
        arrays = sorted({_array_of(b.split(" ")[0]) for b in bad})
        more = f" (and {len(bad) - 3} more)" if len(bad) > 3 else ""
        raise InputError(
            shard,
            f"is damaged: arrays {', '.join(arrays)}: {'; '.join(bad[:3])}{more}",
            "Run `actloc dataset verify` for every damaged file; delete this shard folder and rebuild its scene (`actloc build` "
            "builds only what is missing), then publish a new version.",
        )
    _CHECKED.add(key)


def damaged_files(shard: Path, doc: dict, prefix: str) -> list[str]:
    """The files under ``prefix`` that are missing or differ from the sha256 ``doc`` (_SUCCESS.json) recorded."""
    bad = []
    for rel, sha in doc.get("files", {}).items():
        if rel.startswith(prefix):
            f = Path(shard) / rel
            if not f.is_file():
                bad.append(f"{rel} is missing")
            elif sha256_file(f) != sha:
                bad.append(f"{rel} differs from its checksum")
    return bad


def check_files(shard: Path, prefix: str) -> None:
    """Every file under ``prefix`` (e.g. ``colmap/``) as _SUCCESS.json recorded it; InputError naming the damage."""
    doc = read_success(shard)
    bad = damaged_files(shard, doc, prefix)
    if not any(rel.startswith(prefix) for rel in doc.get("files", {})):
        bad = [f"{prefix} (none recorded)"]
    if bad:
        fix = "Delete this shard folder and rebuild its scene (`actloc build` builds only what is missing), then publish a new version."
        raise InputError(shard, f"is damaged: {'; '.join(bad[:3])}", fix)


def _array_of(rel: str) -> str:
    """arrays.zarr/viewpoints/t_err_m/c/0/0 -> viewpoints/t_err_m (the array a chunk or metadata file belongs to)."""
    parts = rel.split("/")[1:]
    return "/".join(parts[: parts.index("c")] if "c" in parts else parts[:-1]) or "(root)"


def open_arrays(shard: Path) -> zarr.Group:
    """The shard's arrays, checked against its _SUCCESS.json first (a damaged shard is refused, never read)."""
    check_arrays(shard)
    return zarr.open_group(Path(shard) / "arrays.zarr", mode="r")


class ShardArrays:
    """One shard's arrays: the map (landmarks, cameras) read into memory, the labels left on disk (read per waypoint).

    Label arrays are shaped (level, waypoint, roll, row, col); ``level_index`` and ``roll0`` locate a level and
    the roll-0 LocMap by value (rolls are stored sorted, so with (0, 90, -90, 180) index 0 is -90 degrees).
    """

    def __init__(self, shard: Path):
        g = open_arrays(shard)
        self.path, self._group, self._subsets = Path(shard), g, {}
        self.scene_id: str = g.attrs["scene_id"]
        self.levels: list[int] = list(g.attrs["levels"])
        self.rolls: list[float] = [float(r) for r in g.attrs.get("rolls", [0.0])]
        self.grid, self.intrinsics = Grid(**g.attrs["grid"]), Intrinsics(**g.attrs["intrinsics"])
        self.n_waypoints: int = g["waypoints/xyz"].shape[0]
        self.t_err, self.r_err, self.status = g["viewpoints/t_err_m"], g["viewpoints/r_err_deg"], g["viewpoints/status"]
        if 0.0 not in self.rolls:
            raise InputError(shard, f"has no roll-0 labels (rolls {self.rolls})", "Label with roll 0 among the rolls (the LocMap is roll 0).")
        self.roll0 = self.rolls.index(0.0)

    # the map, read on first use (counting a version's samples needs none of it)
    @cached_property
    def xyz(self) -> np.ndarray:
        return self._group["landmarks/xyz"][:]

    @cached_property
    def rgb(self) -> np.ndarray:
        return self._group["landmarks/rgb"][:]

    @cached_property
    def err(self) -> np.ndarray:
        return self._group["landmarks/error"][:]

    @cached_property
    def track_len(self) -> np.ndarray:
        return self._group["landmarks/track_len"][:]

    @cached_property
    def center(self) -> np.ndarray:
        return self._group["cameras/center"][:]

    @cached_property
    def q(self) -> np.ndarray:
        return self._group["cameras/qvec"][:]

    @cached_property
    def waypoints(self) -> np.ndarray:
        return self._group["waypoints/xyz"][:]

    @cached_property
    def name(self) -> str:
        """A person's name for the scene: its source file's stem (a procedural home's seed, a mesh's file name)."""
        import pyarrow.parquet as pq

        f = self.path / "scenes.parquet"
        src = pq.read_table(f, columns=["source"]).column("source")[0].as_py() if f.exists() else ""
        return Path(src).stem.removesuffix(".basis") if src else self.scene_id

    @cached_property
    def point3D_id(self) -> np.ndarray:
        """Each landmark's point3D id in the shard's SfM model (``colmap/``)."""
        return self._group["landmarks/point3D_id"][:]

    @cached_property
    def observations(self) -> tuple[np.ndarray, np.ndarray]:
        """(landmark, camera) index pairs of the map's tracks, sorted by landmark: which camera observed which
        landmark, read from the shard's SfM model (``colmap/``, checked against _SUCCESS.json first)."""
        from pipeline.maps.observations import read_observations

        check_files(self.path, "colmap/")
        lm, cam = read_observations(self.path / "colmap", self.point3D_id)
        if (cam >= len(self.center)).any():
            raise InputError(self.path, "has an SfM model whose registered images are not the shard's cameras", "Rebuild the scene.")
        return lm, cam

    def level_index(self, level: int) -> int:
        if level not in self.levels:
            raise InputError(self.path, f"has no labels at sparsity {level} % (has {self.levels})", "Build the dataset with that sparsity level.")
        return self.levels.index(level)

    def subsets(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the landmarks and cameras that remain at a sparsity level (read once: samples ask per waypoint)."""
        if level not in self._subsets:
            self.level_index(level)
            self._subsets[level] = self._group[f"sparsity/{level}/landmark_index"][:], self._group[f"sparsity/{level}/camera_index"][:]
        return self._subsets[level]

    def locmap_errors(self, level: int, waypoints=slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """Translation and rotation errors of the roll-0 LocMap, (waypoint, row, col) (or (row, col) for one waypoint)."""
        k = self.level_index(level)
        return self.t_err[k, waypoints, self.roll0], self.r_err[k, waypoints, self.roll0]

    @property
    def has_paths(self) -> bool:
        return "paths" in self._group

    @cached_property
    def paths(self) -> dict[str, np.ndarray]:
        """The scene's planned paths: path id, step, xyz and unit tangent per path waypoint (empty without paths)."""
        if not self.has_paths:
            return {"path": np.zeros(0, np.int32), "step": np.zeros(0, np.int32), "xyz": np.zeros((0, 3), np.float32), "tangent": np.zeros((0, 3), np.float32)}
        return {k: self._group[f"paths/{k}"][:] for k in ("path", "step", "xyz", "tangent")}

    def path_errors(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """Translation and rotation errors of every path waypoint's roll-0 LocMap, (path waypoint, row, col)."""
        if not self.has_paths:
            raise InputError(self.path, "has no paths", "Build the dataset with paths (actloc build --paths N).")
        k = self.level_index(level)
        return self._group["path_viewpoints/t_err_m"][k, :, self.roll0], self._group["path_viewpoints/r_err_deg"][k, :, self.roll0]

    def locmap_status(self, level: int, waypoint: int) -> np.ndarray:
        return self.status[self.level_index(level), waypoint, self.roll0]
