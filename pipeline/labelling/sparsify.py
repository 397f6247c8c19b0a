"""Sparsified maps (paper appendix): remove x % of the mapping cameras (seeded) and every landmark
then observed by fewer than 2 remaining cameras. The result is a map folder like any other."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.atomic import building, swap_in
from pipeline.errors import InputError
from pipeline.maps import features
from pipeline.maps.capture import load_capture
from pipeline.maps.colmap_import import landmark_arrays
from pipeline.maps.map_files import check_map
from pipeline.maps.sfm import camera_arrays

DEFAULT_LEVELS = tuple(range(0, 100, 10))


def _source(map_dir: Path) -> Path:
    """The original (unsparsified) map behind map_dir: it holds the SfM database and the capture."""
    cfg = map_dir / "sparsify.json"
    return Path(json.loads(cfg.read_text())["source"]) if cfg.exists() else map_dir.resolve()


def main(map_dir: Path, level: int, out: Path, seed: int = 0) -> dict:
    """Write the map at ``level`` % sparsity into ``out``; returns its summary."""
    map_dir, out = Path(map_dir), Path(out)
    check_map(map_dir)
    if not 0 <= level < 100:
        raise InputError("--level", f"must be a percentage in [0, 100), got {level}", "Use e.g. 30 to remove 30 % of the mapping cameras.")
    source = _source(map_dir)
    database, capture = source / "sfm_work" / "database.db", source / "capture"
    if not database.exists():
        imported = json.loads((map_dir / "summary.json").read_text()).get("mapper") == "import"
        fix = ("It was imported from a COLMAP model: sparsify that model with COLMAP and import each level, or build the map from its mesh "
               "with `actloc map build`." if imported else "Rebuild the map with `actloc map build`.")  # fmt: skip
        raise InputError(map_dir, "has no SfM database (sfm_work/database.db) to take landmark descriptors from", fix)
    rec = pycolmap.Reconstruction(map_dir / "colmap")
    reg = sorted(rec.reg_image_ids())
    rng = np.random.default_rng([seed, level])
    remove = rng.choice(reg, size=int(round(level / 100 * len(reg))), replace=False)
    for image_id in remove.tolist():
        rec.deregister_frame(rec.images[image_id].frame_id)
    for pid in [pid for pid, p in rec.points3D.items() if p.track.length() < 2]:
        rec.delete_point3D(pid)
    tmp = building(out)  # swapped in once whole: a stopped run leaves the old map or none
    (tmp / "colmap").mkdir()
    rec.write(tmp / "colmap")
    _, views = load_capture(capture)
    np.savez(tmp / "landmarks.npz", **landmark_arrays(rec, database))
    np.savez(tmp / "cameras.npz", **camera_arrays(rec, views))
    (tmp / "capture").mkdir()
    shutil.copy(capture / "capture.json", tmp / "capture" / "capture.json")
    features.save(tmp, features.load(source))  # a first-class map: the same SIFT as its source
    (tmp / "sparsify.json").write_text(json.dumps({"source": str(source), "level": level, "seed": seed, "removed_images": len(remove)}))
    summary = {
        "images": len(views),
        "registered": rec.num_reg_images(),
        "landmarks": rec.num_points3D(),
        "mean_reproj_error_px": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan"),
        "sparsity": level,
        "source_registered": len(reg),
        "passed": True,
        "reason": "",
    }
    (tmp / "summary.json").write_text(json.dumps(summary, indent=1))
    swap_in(tmp, out)
    return summary
