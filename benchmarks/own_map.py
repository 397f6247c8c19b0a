"""Your own map, measured: importing a 100k-point COLMAP model (beside pycolmap reading it alone) and predicting
LocMaps on it with the pretrained model (ms per waypoint).

The model is written here, in COLMAP's binary format by pycolmap: a 20 x 12 m floor of 300 upright cameras on a
lawnmower path, each landmark seen by 3 of them. Run: python -m benchmarks.own_map [--points 100000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_model(folder: Path, points: int, cameras: int = 300, seed: int = 0) -> None:
    import pycolmap

    from pipeline.geometry import pose_from_view

    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0, 640, 480)
    rec.add_camera_with_trivial_rig(cam)
    xyz = rng.uniform([0, 0, 0], [20, 12, 2.8], size=(points, 3))
    owners = rng.integers(0, cameras, size=(points, 3))
    centres = np.stack([np.linspace(1, 19, cameras), 6 + 5 * np.sin(np.linspace(0, 12 * np.pi, cameras)), np.full(cameras, 1.4)], axis=1)
    for i in range(cameras):
        R, t = pose_from_view(centres[i], 30.0 * i % 360 - 180, -10.0)
        mine = np.flatnonzero((owners == i).any(axis=1))
        im = pycolmap.Image(name=f"img{i:04d}.jpg", keypoints=rng.uniform([0, 0], [640, 480], size=(len(mine), 2)), camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    slot = np.zeros(cameras, int)
    for k in range(points):
        track = pycolmap.Track()
        for i in sorted(set(owners[k].tolist())):
            track.add_element(int(i) + 1, int(slot[i]))
            slot[i] += 1
        rec.add_point3D(xyz[k], track, rng.integers(0, 255, 3).astype(np.uint8))
    folder.mkdir(parents=True, exist_ok=True)
    rec.write(str(folder))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--waypoints", type=int, default=64)
    a = ap.parse_args()
    import pycolmap

    from model.methods import predict
    from pipeline.maps.colmap_import import import_colmap

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        t0 = time.perf_counter()
        synthetic_model(d / "model", a.points)
        print(f"wrote a {a.points}-point model in {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        pycolmap.Reconstruction(str(d / "model"))
        read = time.perf_counter() - t0
        t0 = time.perf_counter()
        s = import_colmap(d / "model", d / "map")
        imported = time.perf_counter() - t0
        print(f"pycolmap reads it in {read:.2f} s; actloc map import {imported:.2f} s ({imported / read:.1f}x the read alone), {s['landmarks']} landmarks")
        wp = np.random.default_rng(1).uniform([1, 1, 0.8], [19, 11, 2.0], size=(a.waypoints, 3))
        np.savetxt(d / "wp.txt", wp)
        for _ in range(2):  # the second run is warm (torch's first call pays its start-up)
            out = predict.main(None, d / "map", d / "wp.txt", d / "pred", pngs=False)
        print(f"predict with the pretrained model: {out['ms_per_waypoint']} ms per waypoint ({a.waypoints} waypoints, {s['landmarks']} landmarks, CPU)")


if __name__ == "__main__":
    main()
