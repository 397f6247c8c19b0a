"""The label contract between the pipeline (which writes labels) and its readers (storage, model, reports).

Labels are stored as continuous pose errors; a success is derived at read time for any threshold. This module
holds everything a reader needs to agree on: the thresholds and their keys, the headline threshold, the
localization statuses, the success rule and the names inside a label folder. It imports only numpy, so reading a
dataset never pulls in the pipeline's heavy dependencies (pycolmap, trimesh, OpenCV, OpenGL).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# Success thresholds (metres, degrees): the paper's four plus the benchmark's fine one.
THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 0.4), (0.1, 1.0), (0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
HEADLINE_THRESHOLD: tuple[float, float] = (0.25, 2.0)  # the paper's headline and the default training label
COARSE_THRESHOLD: tuple[float, float] = (5.0, 10.0)  # the loosest: the view localizes at all (planning's rule-free figure)
PAPER_THRESHOLDS = THRESHOLDS[1:]  # the four the paper reports
GRID_SHAPE: tuple[int, int] = (6, 18)  # the LocMap grid, pitch rows x yaw columns (20 degree cells), the paper's
DEFAULT_LEVELS: tuple[int, ...] = (0, 50)  # sparsity levels of the embedded default: the full map and half of it
# landmarks every reader keeps (ActLoc's input and every baseline's map; the paper filters "following LWL")
MAX_REPROJ_ERROR_PX = 0.5


def threshold_key(t_m: float, r_deg: float) -> str:
    """The name of a threshold as used in every JSON summary, e.g. ``threshold_key(0.25, 2)``."""
    return f"{t_m:g}m/{r_deg:g}deg"


HEADLINE = threshold_key(*HEADLINE_THRESHOLD)

STATUS_OK, STATUS_FEW_MATCHES, STATUS_PNP_FAILED = "ok", "too_few_matches", "pnp_failed"
STATUSES = (STATUS_OK, STATUS_FEW_MATCHES, STATUS_PNP_FAILED)  # stored as their index (int8) in shards


def success(t_err: np.ndarray, r_err: np.ndarray, t_m: float, r_deg: float) -> np.ndarray:
    """Binary labels derived from the stored errors (NaN = failed = not a success)."""
    with np.errstate(invalid="ignore"):
        return (t_err <= t_m) & (r_err <= r_deg)


# A label folder (pipeline.labelling.labels writes it, storage.shards turns it into a shard):
#   waypoints.parquet  waypoint, x, y, z
#   viewpoints/chunk-XXXXX.parquet  one row per (waypoint, roll, cell, sparsity level)
#   timing/chunk-XXXXX.json  maps/sparsity-XX/  maps/levels.json  waypoint_success.parquet  summary.json  config.json
#   features/chunk-XXXXX.npz  a chunk's views rendered and described before its map existed (gone once it is labelled)
WAYPOINTS_FILE = "waypoints.parquet"
VIEWPOINTS_DIR = "viewpoints"
TIMING_DIR = "timing"
MAPS_DIR = "maps"
LEVELS_FILE = "levels.json"  # in maps/: written once every sparsified map of the folder is built
FEATURES_DIR = "features"
PATHS_DIR = "paths"  # inside a label folder: the scene's paths, their points labelled as a label folder of their own
PATHS_FILE = "paths.parquet"  # path, step, x, y, z, tx, ty, tz


def chunk_name(chunk_id: int, suffix: str = ".parquet") -> str:
    return f"chunk-{chunk_id:05d}{suffix}"


def viewpoint_files(labels_dir: Path) -> list[Path]:
    """The finished viewpoint chunks of a label folder, in order."""
    return sorted((Path(labels_dir) / VIEWPOINTS_DIR).glob("chunk-*.parquet"))


def read_waypoints(path: Path, dtype=np.float64) -> np.ndarray:
    """(N, 3) waypoints from .npy, .txt/.csv (x y z per line, or the ActLoc challenge's ``id x y z``) or .parquet
    (columns x, y, z; a label folder's file)."""
    return read_waypoint_ids(path, dtype)[1]


def _number(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def _text_rows(path: Path) -> tuple[list[str] | None, np.ndarray]:
    """Rows of a text file of waypoints: '#' comments (whole lines or after the values), blank lines, a UTF-8 BOM and a
    header line (``x y z``, ``id,x,y,z``) skipped; four columns: the first is an id (a name or a whole number, each
    once: it names the waypoint's pose in estimate.txt)."""
    lines = [line.split("#", 1)[0] for line in Path(path).read_text(encoding="utf-8-sig").splitlines()]
    rows = [line.replace(",", " ").split() for line in lines if line.strip()]
    if rows and not any(_number(v) for v in rows[0]):  # a header line
        rows = rows[1:]
    if rows and all(len(r) == 4 for r in rows):
        ids = [r[0] for r in rows]
        if bad := [i for i, v in enumerate(ids) if _number(v) and not v.isdigit()]:  # 1.5 x y z: a coordinate too many, not a name
            raise ValueError(f"ids must be names or whole numbers, not {[ids[i] for i in bad[:3]]} (rows {bad[:10]}): is a row's first value a coordinate?")
        if len(set(ids)) < len(ids):
            raise ValueError(f"ids repeat ({sorted({v for v in ids if ids.count(v) > 1})[:5]}): each waypoint needs its own")
        return ids, np.array([[float(v) for v in r[1:]] for r in rows])
    if rows and not all(len(r) == 3 for r in rows):
        raise ValueError(f"rows have {sorted({len(r) for r in rows})} columns, not 3 (x y z) or 4 (id x y z)")
    return None, np.array([[float(v) for v in r] for r in rows]).reshape(-1, 3)


def read_waypoint_ids(path: Path, dtype=np.float64) -> tuple[list[str], np.ndarray]:
    """Waypoint ids (the file's first column where it has one, else row numbers) and (N, 3) positions."""
    from .errors import InputError

    path, ids = Path(path), None
    if not path.is_file():
        raise InputError(path, "does not exist", "Pass a .npy, .txt/.csv or .parquet file of x y z waypoints.")
    try:
        if path.suffix == ".npy":
            w = np.load(path)
        elif path.suffix == ".parquet":
            import pyarrow.parquet as pq

            t = pq.read_table(path, columns=["x", "y", "z"])
            w = np.column_stack([t.column(c).to_numpy() for c in ("x", "y", "z")])
        else:
            ids, w = _text_rows(path)
        w = np.asarray(w, dtype)
    except (ValueError, KeyError, OSError) as e:
        raise InputError(path, f"cannot be read as waypoints ({e})", "Pass a .npy, .txt/.csv (x y z per row) or .parquet (x, y, z) file.") from None
    if w.ndim == 2 and not len(w):
        raise InputError(path, "holds no waypoints (no row of numbers)", "Waypoints are rows of x y z (metres, z up), or id x y z.")
    if w.ndim != 2 or w.shape[1] != 3:
        raise InputError(path, f"holds an array of shape {w.shape}", "Waypoints are rows of x y z (metres, z up).")
    if bad := np.flatnonzero(~np.isfinite(w).all(axis=1)).tolist():
        raise InputError(path, f"has non-finite coordinates (NaN or inf) in rows {bad[:10]}", "Give every waypoint finite x y z (metres, z up).")
    return (ids if ids else [str(i) for i in range(len(w))]), w
