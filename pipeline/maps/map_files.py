"""The map folder's arrays (landmarks.npz, cameras.npz), read with numpy alone: what every reader of a map needs,
without the SfM stack (pycolmap, cv2) that wrote them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry import camera_center, rotation_from_quat

LANDMARKS_FILE = "landmarks.npz"
DESCRIPTOR_DIM = 128  # SIFT: the columns of landmarks.npz's descriptor and of every query's


def check_map(map_dir: Path) -> dict:
    """The map's summary; InputError when the folder is no map or the map failed its quality gate."""
    map_dir = Path(map_dir)
    summary = map_dir / "summary.json"
    if not summary.exists() or not (map_dir / LANDMARKS_FILE).exists():
        raise InputError(map_dir, "is not a map folder (no summary.json / landmarks.npz)", "Build one with `actloc map build --scene SCENE --out DIR`.")
    s = json.loads(summary.read_text())
    if not s.get("passed", False):
        reason = s.get("reason", "unknown")
        raise InputError(map_dir, f"map failed its quality gate ({reason})", "Rebuild it with more mapping points (--points) or use another scene.")
    return s


def load_landmarks(map_dir: Path) -> dict[str, np.ndarray]:
    with np.load(Path(map_dir) / LANDMARKS_FILE) as z:
        return {k: z[k] for k in z.files}


def load_cameras(map_dir: Path) -> dict[str, np.ndarray]:
    """Registered map cameras; adds 'center' (world) computed from the stored cam_from_world."""
    with np.load(Path(map_dir) / "cameras.npz") as z:
        d = {k: z[k] for k in z.files}
    d["center"] = np.array([camera_center(rotation_from_quat(q), t) for q, t in zip(d["qvec"], d["tvec"], strict=True)]).reshape(-1, 3)
    return d
