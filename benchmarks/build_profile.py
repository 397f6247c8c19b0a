"""Where a home's build time goes, stage by stage and per view, how far each stage is from its limit on this CPU, and
the changes that brought stages toward it measured beside what they replaced, in one run.

    .venv/bin/python -m benchmarks.build_profile [--catalog-seed 201] [--procedural-seed 0] [--waypoints 4] [--rounds 2]

For one catalog-generator home and one procedural home (generated into a temporary folder, mapped and labelled as a
build maps and labels them: the catalog and benchmark presets, one core per task, all four sparsity levels; fewer
waypoints than a build, per-view figures do not depend on how many) it prints:

  stages   scene, capture (mapping renders + PNGs), SfM extract / match / triangulate, waypoints + sparsified maps, and
           per labelled view render, extract (SIFT of the query), match and PnP over the four levels;
  before   the chunk set-up (scene load, GL context, map indexes) that every label task paid until a worker kept it for
           its next chunk of the same home, and the capture one view at a time (before) against batched renders with
           the PNGs encoded on a thread (now), in rounds ordered ABBA (this machine's speed drifts);
  limits   SIFT on a 320x320 label view: OpenCV's as the map uses it (first octave doubled), its detector alone, and
           COLMAP's with and without the doubled octave (``first_octave`` -1 / 0; OpenCV cannot skip it); a PnP with
           LO-RANSAC over N matches (half of them inliers); a label render (no MSAA) and a mapping render (4x MSAA + depth).

The profile's homes (catalog seed 201, procedural seed 0) are development homes: never a sealed split's.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from model.reports.tables import print_grid


def _configs(preset: str, seed: int, waypoints: int):
    from flows.config import scene_configs
    from flows.presets import get

    p = get(preset)
    return scene_configs(seed, p.mapping_points, waypoints, list(p.sparsity), list(p.grid), "auto", 1.0, p.overrides)[:2]


def _scene(kind: str, seed: int, folder: Path) -> Path:
    if kind == "catalog":
        path = folder / f"catalog{seed}.sh3d"
        cmd = [sys.executable, "-m", "actloc", "scene", "generate", "--generator", "catalog", "--seed", str(seed), "--rooms", str(4 + seed % 4)]
        subprocess.run([*cmd, "--out", str(path)], check=True, stdout=subprocess.DEVNULL)
        return path
    from pipeline.scenes import scenegen

    path = folder / f"procedural{seed}.glb"
    scenegen.main(scenegen.SceneConfig(seed=seed, rooms=4), path)
    return path


def _old_capture(r, views, images: Path) -> None:
    """The capture's loop before: one view rendered, its PNG written, then the next."""
    from pipeline.rendering.render import write_image

    for v in views:
        rgb, _ = r.render_view(v.position, v.yaw_deg, v.pitch_deg, depth=True)
        write_image(images / v.name, rgb)


def _abba(a, b, rounds: int) -> tuple[float, float]:
    """Mean seconds of a() and b() over rounds ordered A B B A."""
    ta, tb = [], []
    for _ in range(rounds):
        for f, acc in ((a, ta), (b, tb), (b, tb), (a, ta)):
            t0 = time.perf_counter()
            f()
            acc.append(time.perf_counter() - t0)
    return float(np.mean(ta)), float(np.mean(tb))


def profile_home(kind: str, seed: int, waypoints: int, rounds: int, work: Path) -> tuple[list[tuple], list[tuple], list]:
    """(stage rows, before/now rows, the gray label views) of one home."""
    from pipeline.labelling import labels
    from pipeline.maps import mapping
    from pipeline.maps.capture import load_capture, render_views
    from pipeline.rendering.render import Renderer
    from pipeline.scenes.meshes import load_scene

    t0 = time.perf_counter()
    scene_path = _scene(kind, seed, work)
    t_scene = time.perf_counter() - t0
    map_cfg, lab_cfg = _configs("catalog" if kind == "catalog" else "benchmark", seed, waypoints)
    t0 = time.perf_counter()
    s = mapping.main(scene_path, work / "map", map_cfg)
    t_map = time.perf_counter() - t0
    sfm = s.stage_seconds
    n_img = s.images
    t_capture = t_map - s.seconds
    lab = labels.main(scene_path, work / "map", work / "labels", replace(lab_cfg, workers=1))
    per_wp = lab["worker_seconds_per_waypoint"]
    views = lab["viewpoints"] / lab["waypoints"]
    levels = len(lab["sparsity_levels"])
    plan = lab["seconds"] - per_wp["total"] * lab["waypoints"]
    rows = [
        (kind, "scene", t_scene, "", "generated"),
        (kind, "capture", t_capture, f"{1e3 * t_capture / n_img:.1f} ms/image", f"{n_img} mapping images: load, free space, render, PNG"),
        (kind, "sfm extract", sfm["extract"], f"{1e3 * sfm['extract'] / n_img:.1f} ms/image", "SIFT, one thread"),
        (kind, "sfm match", sfm["match"], f"{1e3 * sfm['match'] / max(s.pairs, 1):.2f} ms/pair", f"{s.pairs} pairs"),
        (kind, "sfm triangulate", sfm.get("triangulate", 0.0), "", f"{s.landmarks} landmarks"),
        (kind, "waypoints + levels", plan, "", f"sampling, {levels - 1} sparsified maps (in labels.main)"),
    ]
    for k in ("render", "extract", "match", "pnp"):
        note = f"over {levels} levels" if k in ("match", "pnp") else "one per view"
        rows.append((kind, f"label {k}", per_wp[k] * lab["waypoints"], f"{1e3 * per_wp[k] / views:.2f} ms/view", note))

    # before / now: the chunk set-up a task paid each time, and the capture loop
    map_dirs = {0: str(work / "map"), **{lvl: str(work / "labels" / "maps" / f"sparsity-{lvl:02d}") for lvl in lab["sparsity_levels"] if lvl}}
    setups = []
    for _ in range(3):
        labels.release_worker()
        t0 = time.perf_counter()
        labels._init_worker(str(scene_path), map_dirs, replace(lab_cfg, workers=1))
        setups.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    labels._init_worker(str(scene_path), map_dirs, replace(lab_cfg, workers=1))  # kept: what a worker's next chunk pays
    kept = time.perf_counter() - t0
    labels.release_worker()
    chunks = -(-42 // lab_cfg.chunk)
    before = [
        (
            kind,
            "chunk set-up",
            float(np.median(setups)),
            kept,
            float(np.median(setups)) / max(kept, 1e-6),
            f"s per chunk; x{chunks} chunks of a 42-waypoint home",
        ),
    ]
    K, mviews = load_capture(work / "map" / "capture")
    mviews = mviews[:180]
    scene = load_scene(scene_path, up=map_cfg.up, unit_scale=map_cfg.unit_scale)
    out = work / "capture-bench"
    out.mkdir()
    with Renderer(scene, K) as r:
        old, new = _abba(lambda: _old_capture(r, mviews, out), lambda: render_views(r, mviews, out, map_cfg.capture.depth_stride), rounds)
    before.append((kind, "capture render + PNG", 1e3 * old / len(mviews), 1e3 * new / len(mviews), old / new, f"ms per mapping image ({len(mviews)} images)"))

    from pipeline.geometry import pose_from_view

    wp = labels._waypoints(work / "labels")[:2]
    import cv2

    with Renderer(scene, K, samples=lab_cfg.render_samples) as r:
        gray = [
            cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) for p in wp for rgb, _ in r.render_many([pose_from_view(p, y, pi) for _, _, y, pi in lab_cfg.grid.cells()])
        ]
    return rows, before, gray


def sift_limits(gray: list[np.ndarray], peak_threshold: float, max_features: int) -> list[tuple]:
    import cv2
    import pycolmap

    from pipeline.maps import features

    cv2.setNumThreads(1)
    cfg = features.FeatureConfig(max_features=max_features, peak_threshold=peak_threshold)
    ex = features.Extractor(cfg)

    def timed(f) -> tuple[float, float]:
        t0 = time.perf_counter()
        n = sum(f(g) for g in gray)
        return 1e3 * (time.perf_counter() - t0) / len(gray), n / len(gray)

    ocv = ex._sift
    rows = [
        ("opencv SIFT (the map's: doubled first octave)", *timed(lambda g: len(ex.extract_gray(g)[0]))),
        ("  its detector alone (pyramid + extrema)", *timed(lambda g: len(ocv.detect(g, None)))),
    ]
    for first in (-1, 0):
        opts = features.colmap_sift_options(cfg, 1)
        opts.sift.first_octave = first
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            cs = pycolmap.Sift(opts, device=pycolmap.Device.cpu)
        what = "doubled first octave" if first < 0 else "no doubled octave"
        rows.append((f"colmap SIFT ({what})", *timed(lambda g, cs=cs: len(cs.extract(np.ascontiguousarray(g.astype(np.float32) / 255.0))[0]))))
    return rows


def pnp_limit(ns=(30, 100, 300, 1000), reps: int = 40) -> list[tuple]:
    """LO-RANSAC + refinement over N synthetic 2D-3D matches, half of them inliers (1 px noise), as localize.solve_pnp."""
    import pycolmap

    from pipeline.geometry import Intrinsics, pose_from_view
    from pipeline.labelling.localize import LocalizeConfig

    K, cfg = Intrinsics(), LocalizeConfig()
    cam = pycolmap.Camera(model="PINHOLE", width=K.width, height=K.height, params=K.colmap_params())
    rng = np.random.default_rng(0)
    R, t = pose_from_view(np.zeros(3), 0.0, 0.0)
    rows = []
    for n in ns:
        z = rng.uniform(1, 6, n)
        uv = rng.uniform(0, [K.width, K.height], (n, 2))
        cam_pts = np.c_[(uv[:, 0] - K.cx) / K.fx * z, (uv[:, 1] - K.cy) / K.fy * z, z]
        world = (cam_pts - t) @ R  # R^T (X - t)
        obs = uv + rng.normal(0, 1, (n, 2))
        obs[n // 2 :] = rng.uniform(0, [K.width, K.height], (n - n // 2, 2))
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = cfg.ransac_max_error_px
        est.ransac.max_num_trials = cfg.ransac_max_trials
        t0 = time.perf_counter()
        for _ in range(reps):
            pycolmap.estimate_and_refine_absolute_pose(obs, world, cam, est)
        rows.append((f"PnP LO-RANSAC + refine, {n} matches (50 % inliers)", 1e3 * (time.perf_counter() - t0) / reps, float(n)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--catalog-seed", type=int, default=201)
    ap.add_argument("--procedural-seed", type=int, default=0)
    ap.add_argument("--waypoints", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    import pycolmap

    pycolmap.logging.minloglevel = 2
    stages, before, gray = [], [], []
    with tempfile.TemporaryDirectory(prefix="build-profile-") as tmp:
        for kind, seed in (("catalog", a.catalog_seed), ("procedural", a.procedural_seed)):
            work = Path(tmp) / kind
            work.mkdir()
            rows, b, g = profile_home(kind, seed, a.waypoints, a.rounds, work)
            stages += rows
            before += b
            gray += g
    print("Stages of one home (one core, this process)")
    print_grid([(k, st, sec, unit, note) for k, st, sec, unit, note in stages], ("home", "stage", "seconds", "per unit", "note"))
    print("\nBefore / now, side by side in this run")
    print_grid(before, ("home", "what", "before", "now", "ratio", "unit"), digits=3)
    from pipeline.maps.features import FeatureConfig

    fc = FeatureConfig()
    print(f"\nLimits on this CPU, one thread ({len(gray)} label views of both homes; renders: the stages above)")
    rows = [(w, ms, f"{kp:.0f} keypoints/view") for w, ms, kp in sift_limits(gray, fc.peak_threshold, fc.max_features)]
    rows += [(w, ms, "") for w, ms, _ in pnp_limit()]
    print_grid(rows, ("limit", "ms", "note"))
    print(json.dumps({"stages": stages, "before_now": before}, default=str), file=sys.stderr)


if __name__ == "__main__":
    main()
