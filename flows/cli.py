"""The `actloc` command line. Every subcommand prints a one-line JSON summary on stdout with --json; logs go to stderr.

Exit codes: 0 ok, 2 bad input (the message names the input and the fix), 3 a stage failed its quality gate.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

log = logging.getLogger("actloc")


def _emit(args, summary: dict, human: str) -> None:
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        print(human)


def _progress(desc: str):
    from tqdm import tqdm

    return lambda it: tqdm(it, desc=desc, unit="img", file=sys.stderr, leave=False, disable=None)


def cmd_scene_generate(args) -> int:
    from pipeline.scenegen import SceneConfig, main

    info = main(SceneConfig(seed=args.seed, rooms=args.rooms, tiled_walls=args.tiled_walls), args.out)
    d = asdict(info)
    _emit(args, d, f"wrote {info.path}: {info.rooms} rooms, {info.triangles} triangles")
    return 0


def cmd_render(args) -> int:
    import cv2

    from pipeline.geometry import Intrinsics
    from pipeline.meshes import load_scene
    from pipeline.render import Renderer

    K = Intrinsics.from_fov(args.width, args.height, args.hfov) if (args.width, args.height, args.hfov) != (320, 320, 60.0) else Intrinsics()
    scene = load_scene(args.scene, up=args.up, unit_scale=args.unit_scale)
    with Renderer(scene, K) as r:
        rgb, depth = r.render_view(args.position, args.yaw, args.pitch, args.roll, depth=args.depth is not None)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    d = {"path": str(args.out), "width": K.width, "height": K.height}
    if args.depth is not None:
        import numpy as np

        np.save(args.depth, depth)
        d["depth"] = str(args.depth)
    _emit(args, d, f"wrote {args.out}")
    return 0


def cmd_map_build(args) -> int:
    import pycolmap

    from pipeline.capture import CaptureConfig
    from pipeline.freespace import MAPPING
    from pipeline.mapping import MapConfig, main
    from pipeline.sfm import SfMConfig

    pycolmap.logging.minloglevel = 1 if args.verbose else 2
    fs = MAPPING if args.clearance is None else replace(MAPPING, clearance=args.clearance)
    cfg = MapConfig(
        up=args.up,
        unit_scale=args.unit_scale,
        capture=CaptureConfig(points=args.points, seed=args.seed, free_space=fs),
        sfm=SfMConfig(pairing=args.pairing, seed=args.seed, **({"mapper": args.mapper} if args.mapper else {})),
    )
    t0 = time.perf_counter()
    s = main(args.scene, args.out, cfg, progress=_progress("render"))
    d = asdict(s)
    d["seconds"] = round(time.perf_counter() - t0, 2)
    d["map"] = str(args.out)
    _emit(
        args,
        d,
        f"map {args.out} ({s.mapper}: {s.mapper_reason}): {s.registered}/{s.images} images, {s.landmarks} landmarks, "
        f"track {s.mean_track_length:.1f}, align median {s.align_median_m * 100:.1f} cm, {d['seconds']} s",
    )
    return 0


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 0,30,60, got {text!r}") from None


def cmd_label(args) -> int:
    from tqdm import tqdm

    from pipeline.geometry import Grid
    from pipeline.labels import LabelConfig, main

    rows, cols = args.grid
    cfg = LabelConfig(
        waypoints=args.waypoints,
        seed=args.seed,
        grid=Grid(rows, cols),
        rolls=tuple(args.rolls),
        sparsity=args.sparsity,
        workers=args.workers,
        up=args.up,
        unit_scale=args.unit_scale,
    )
    s = main(args.scene, args.map, args.out, cfg, progress=lambda it, n: tqdm(it, total=n, desc="label", unit="chunk", file=sys.stderr, disable=None))
    key = "0.25m/2deg"
    _emit(
        args,
        s,
        f"labels {args.out}: {s['waypoints']} waypoints, {s['viewpoints']} viewpoints, success {s['success_rate'][key]:.1%} at {key}, "
        f"upper bound {s['upper_bound'][key]:.1%}, mixed {s['mixed_waypoints_fraction']:.1%}, {s['seconds_per_waypoint']} s/waypoint",
    )
    return 0


def cmd_map_sparsify(args) -> int:
    from pipeline.sparsify import DEFAULT_LEVELS, main

    if args.level is not None:
        s = main(args.map, args.level, args.out, seed=args.seed)
        _emit(args, {**s, "map": str(args.out)}, f"map {args.out}: {s['registered']}/{s['source_registered']} cameras kept, {s['landmarks']} landmarks")
        return 0
    levels = {}
    for lvl in DEFAULT_LEVELS[1:]:  # level 0 is the map itself
        s = main(args.map, lvl, args.out / f"sparsity-{lvl:02d}", seed=args.seed)
        levels[str(lvl)] = {k: s[k] for k in ("registered", "landmarks")} | {"map": str(args.out / f"sparsity-{lvl:02d}")}
    lines = [f"sparsity {k} %: {v['registered']} cameras, {v['landmarks']} landmarks -> {v['map']}" for k, v in levels.items()]
    _emit(args, {"levels": levels}, "\n".join(lines))
    return 0


def cmd_dataset(args) -> int:
    from storage import versions
    from storage.reader import list_shards
    from storage.shards import write_shard

    root = args.root
    op = args.dataset_cmd
    if op == "write":
        d = write_shard(root, args.scene, args.map, args.labels, json.loads(args.config))
        _emit(args, {"shard": str(d)}, f"shard {d}")
    elif op == "publish":
        m = versions.publish(root, args.name, seed=args.seed, notes=args.notes)
        d = {"name": m["name"], "scenes": len(m["shards"]), "splits": {k: len(v) for k, v in m["splits"].items()}}
        _emit(args, d, f"published {m['name']}: {len(m['shards'])} scenes")
    elif op == "ls":
        names = versions.list_versions(root)
        _emit(args, {"versions": names, "shards": len(list_shards(root))}, "\n".join(names) or "(no versions)")
    elif op == "show":
        d = versions.show(root, args.name)
        _emit(args, d, json.dumps(d, indent=1))
    elif op == "diff":
        d = versions.diff(root, args.a, args.b)
        _emit(args, d, json.dumps(d, indent=1))
    elif op == "verify":
        problems = versions.verify(root, args.name)
        _emit(args, {"name": args.name, "ok": not problems, "problems": problems}, "\n".join(problems) or f"{args.name}: all checksums match")
        return 1 if problems else 0
    elif op == "gc":
        removed = versions.gc(root, grace_s=args.grace, dry_run=args.dry_run)
        _emit(args, {"removed": removed, "dry_run": args.dry_run}, "\n".join(removed) or "nothing to remove")
    return 0


def _overrides(pairs: list[str]) -> dict:
    """--set map.capture.points=20 --set labels.localize.ratio=0.8 -> nested dict (values parsed as JSON when they are)."""
    out: dict = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE such as map.capture.points=20, got {pair!r}")
        try:
            v = json.loads(value)
        except json.JSONDecodeError:
            v = value
        d = out
        *parents, leaf = key.split(".")
        for k in parents:
            d = d.setdefault(k, {})
        d[leaf] = v
    return out


def _local_prefect_env() -> None:
    """No server configured: Prefect runs a temporary one; keep it quiet and offline."""
    import os

    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")  # Dask's INFO lines drown the build's own logs


def cmd_build(args) -> int:
    from flows import lifeline

    rc = lifeline.supervise(args.argv)  # the build runs in a child that cannot outlive this command
    if rc is not None:
        return rc
    lifeline.interrupt_on_term()
    _local_prefect_env()
    from flows.build import BuildFailed, build_dataset
    from flows.report import build_markdown

    names = ("root", "version", "scenes", "first_seed", "rooms", "meshes", "up", "unit_scale", "waypoints", "mapping_points", "sparsity", "grid")
    params = {k: getattr(args, k) for k in names + ("workers", "scheduler", "fail_if", "keep_work", "split_seed") if getattr(args, k) is not None}
    if args.set:
        params["overrides"] = _overrides(args.set)
    try:
        report = build_dataset(**params)
        code = 0
    except BuildFailed as e:
        report, code = e.report, 3
        print(f"error: {e}", file=sys.stderr)
    except KeyboardInterrupt:
        print("interrupted: run the same command again to resume (finished scenes, maps and label chunks are kept)", file=sys.stderr)
        return 130
    _emit(args, report, build_markdown(report))
    return code


def cmd_server(args) -> int:
    from flows import server

    if args.server_cmd == "start":
        s = server.start(args.home, port=args.port, worker=not args.no_worker, deploy=not args.no_deploy)
        human = f"Prefect server at {s['api_url']} (pid {s['server_pid']}), worker pid {s['worker_pid']} on pool {s['pool']}.\n"
        human += f"Point the prefect CLI at it:  source {Path(s['home']) / 'prefect.env'}"
    elif args.server_cmd == "stop":
        s = server.stop(args.home)
        human = f"stopped: {', '.join(s['stopped']) or 'nothing was running'}"
    else:
        s = server.status(args.home)
        human = json.dumps(s, indent=1)
    _emit(args, s, human)
    return 0 if args.server_cmd != "status" or s["running"] else 1


def cmd_train(args) -> int:
    from tqdm import tqdm

    from model.train import main, train_config

    names = ("root", "version", "split", "val_split", "threshold", "levels", "size", "variant", "classes", "epochs", "batch_size", "lr", "seed")
    params = {k: getattr(args, k) for k in names + ("device", "registry", "name", "workers") if getattr(args, k) is not None}
    if args.max_landmarks is not None:
        params["max_landmarks"] = args.max_landmarks or None  # 0: no cap
    cfg = train_config(**params)

    def bar(loader, epoch):
        return tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch", file=sys.stderr, leave=False, disable=None)

    def on_epoch(r):
        print(
            f"epoch {r['epoch'] + 1}: loss {r['train_loss']:.4f}/{r['val_loss']:.4f} (train/val), val acc {r['val_accuracy']:.3f}, "
            f"val selection {r['val_selection_success']:.3f} (random {r['val_random']:.3f}, upper bound {r['val_upper_bound']:.3f})",
            file=sys.stderr,
        )

    meta = main(cfg, resume=args.resume, progress=bar, on_epoch=on_epoch)
    d = {k: meta[k] for k in ("checkpoint", "best_epoch", "best_val_selection_success", "parameters", "dataset_version", "epochs_done", "device")}
    d["last"] = meta["metrics"][-1] if meta["metrics"] else {}
    _emit(args, d, f"best checkpoint {d['checkpoint']} (epoch {d['best_epoch']}): val selection success {d['best_val_selection_success']:.1%}")
    return 0


def cmd_predict(args) -> int:
    from model.predict import main

    s = main(args.model, args.map, args.waypoints, args.out, batch_size=args.batch_size, pngs=not args.no_png, device=args.device)
    _emit(args, s, f"LocMaps of {s['waypoints']} waypoints ({s['grid'][0]}x{s['grid'][1]}) in {s['out']}, {s['ms_per_waypoint']} ms/waypoint")
    return 0


def cmd_evaluate(args) -> int:
    from tqdm import tqdm

    from flows.evaluate import resolve
    from model.evaluate import EvalConfig, evaluate
    from model.report import write

    ckpts, version = resolve(str(args.root), str(args.registry), args.model, args.version)
    cfg = EvalConfig(split=args.split, levels=args.levels, lwl_epochs=args.lwl_epochs)
    res = evaluate(args.root, version, ckpts, cfg, progress=lambda it: tqdm(it, desc="evaluate", unit="scene-level", file=sys.stderr, disable=None))
    out = write(res, args.out, cfg.regression_tolerance)
    key = "0.25m/2deg"
    human = [f"report {out / 'report.md'}"]
    human += [
        f"  {m:<16} {100 * v.get(key, float('nan')):5.1f} % at {key}, {res['ms_per_waypoint'].get(m, 0):8.1f} ms/waypoint" for m, v in res["methods"].items()
    ]
    human += [f"  {'upper bound':<16} {100 * res['upper_bound'][key]:5.1f} %"] + [f"  REGRESSION {r}" for r in res["regressions"]]
    keys = ("version", "methods", "upper_bound", "ms_per_waypoint", "latency_vs_grid", "regressions", "report")
    _emit(args, {k: res[k] for k in keys} | {"by_sparsity": {lv: v["methods"] for lv, v in res["levels"].items()}}, "\n".join(human))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="actloc", description="ActLoc: active viewpoint selection for visual localization.")
    ap.add_argument("-v", "--verbose", action="store_true", help="log more (to stderr)")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p, scene=True):
        p.add_argument("--json", action="store_true", help="print a one-line JSON summary on stdout")
        if scene:
            p.add_argument("--up", default="auto", help="up axis of the mesh: auto (y for glb/gltf, else z), x, y, z, -y, ...")
            p.add_argument("--unit-scale", type=float, default=1.0, help="multiply coordinates into metres (0.01 for cm)")

    scene = sub.add_parser("scene", help="procedural indoor scenes").add_subparsers(dest="scene_cmd", required=True)
    g = scene.add_parser("generate", help="generate a procedural scene as GLB")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--rooms", type=int, default=4, help=">= 3 adds the hard zones: a corridor, a plain room, a wall of one repeated tile")
    g.add_argument("--tiled-walls", action="store_true", help="every wall the same repeated tile (folds incremental SfM)")
    g.add_argument("--out", type=Path, required=True)
    common(g, scene=False)
    g.set_defaults(fn=cmd_scene_generate)

    r = sub.add_parser("render", help="render one view of a scene")
    r.add_argument("--scene", type=Path, required=True)
    r.add_argument("--position", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"))
    r.add_argument("--yaw", type=float, default=0.0, help="degrees about +z, 0 looks along +x")
    r.add_argument("--pitch", type=float, default=0.0, help="degrees, positive looks up")
    r.add_argument("--roll", type=float, default=0.0)
    r.add_argument("--width", type=int, default=320)
    r.add_argument("--height", type=int, default=320)
    r.add_argument("--hfov", type=float, default=60.0)
    r.add_argument("--depth", type=Path, default=None, help="also write metric depth as .npy")
    r.add_argument("--out", type=Path, required=True)
    common(r)
    r.set_defaults(fn=cmd_render)

    m = sub.add_parser("map", help="SfM maps").add_subparsers(dest="map_cmd", required=True)
    b = m.add_parser("build", help="capture mapping images and build an SfM map aligned to the ground truth")
    b.add_argument("--scene", type=Path, required=True)
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--points", type=int, default=32, help="mapping points (10 images each)")
    b.add_argument("--pairing", default="covisibility", choices=["covisibility", "spatial", "sequential", "exhaustive"])
    b.add_argument(
        "--mapper",
        default=None,
        help="triangulate (from the capture's poses; the default), incremental (SfM), or auto (incremental, then triangulate if it fails its gate)",
    )
    b.add_argument("--clearance", type=float, default=None, help="metres from geometry for mapping points (default 0.5)")
    common(b)
    b.set_defaults(fn=cmd_map_build)

    sp = m.add_parser("sparsify", help="remove a share of the mapping cameras and the landmarks they alone supported")
    sp.add_argument("--map", type=Path, required=True)
    sp.add_argument("--level", type=int, default=None, help="percent of mapping cameras to remove; omitted: 10..90 into OUT/sparsity-XX")
    sp.add_argument("--out", type=Path, required=True)
    sp.add_argument("--seed", type=int, default=0)
    common(sp, scene=False)
    sp.set_defaults(fn=cmd_map_sparsify)

    lb = sub.add_parser("label", help="localize every LocMap viewpoint at sampled waypoints against a map")
    lb.add_argument("--scene", type=Path, required=True)
    lb.add_argument("--map", type=Path, required=True)
    lb.add_argument("--out", type=Path, required=True)
    lb.add_argument("--waypoints", type=int, default=40)
    lb.add_argument("--seed", type=int, default=0)
    lb.add_argument("--sparsity", type=_int_list, default=(0,), help="sparsity levels in percent, e.g. 0,30,60 (0, the map itself, is always in)")
    lb.add_argument("--grid", type=int, nargs=2, default=(6, 18), metavar=("ROWS", "COLS"), help="LocMap grid: 6 18, 12 36 or 24 72")
    lb.add_argument("--rolls", type=float, nargs="+", default=[0.0], help="roll variants in degrees, e.g. 0 90 -90 180")
    lb.add_argument("--workers", type=int, default=2, help="processes (each with its own EGL context)")
    common(lb)
    lb.set_defaults(fn=cmd_label)

    bd = sub.add_parser("build", help="build a dataset version with the Prefect flow (local; defaults: the flow's)")
    bd.add_argument("--root", help="dataset root (default data/dataset)")
    bd.add_argument("--version", help="version name to publish (default: build-<hash of its shards>)")
    bd.add_argument("--scenes", type=int, help="procedural scenes (default 4)")
    bd.add_argument("--first-seed", type=int, help="seed of the first procedural scene (default 0)")
    bd.add_argument("--rooms", type=int, help="rooms per procedural scene (default 4: with a corridor, a plain room and a wall of one repeated tile)")
    bd.add_argument("--meshes", help="your meshes instead: a folder or a glob such as 'hm3d/**/*.glb'")
    bd.add_argument("--up", help="up axis of the meshes (auto, y, z, ...)")
    bd.add_argument("--unit-scale", type=float, help="multiply mesh coordinates into metres")
    bd.add_argument("--waypoints", type=int, help="waypoints per scene (default 6)")
    bd.add_argument("--mapping-points", type=int, help="mapping points per scene, 10 images each (default 24)")
    bd.add_argument("--sparsity", type=_int_list, help="sparsity levels, e.g. 0,30,60 (default 0,50)")
    bd.add_argument("--grid", type=int, nargs=2, metavar=("ROWS", "COLS"), help="LocMap grid (default 6 18)")
    bd.add_argument("--set", action="append", metavar="KEY=VALUE", help="pipeline override, e.g. map.sfm.max_features=2048 (repeatable)")
    bd.add_argument("--workers", type=int, help="local Dask workers, one core each (default 2)")
    bd.add_argument("--scheduler", help="address of an existing Dask scheduler, e.g. tcp://10.0.0.5:8786")
    bd.add_argument("--fail-if", choices=["all-failed", "any-failed", "never"], help="when the build as a whole fails (default all-failed)")
    bd.add_argument("--keep-work", action="store_const", const=True, help="keep per-scene map/label folders after their shard is written")
    bd.add_argument("--split-seed", type=int, help="seed of the train/val/test scene split")
    common(bd, scene=False)
    bd.set_defaults(fn=cmd_build, up=None, unit_scale=None)

    sv = sub.add_parser("server", help="local Prefect server + worker in the background").add_subparsers(dest="server_cmd", required=True)
    for name, help_ in (("start", "start server, deploy prefect.yaml, start a worker"), ("stop", "stop them by their pids"), ("status", "are they up?")):
        p = sv.add_parser(name, help=help_)
        p.add_argument("--home", type=Path, default=Path(".actloc"), help="state folder (default .actloc)")
        if name == "start":
            p.add_argument("--port", type=int, default=4200, help="loopback port (0: any free port)")
            p.add_argument("--no-worker", action="store_true")
            p.add_argument("--no-deploy", action="store_true")
        common(p, scene=False)
        p.set_defaults(fn=cmd_server)

    tr = sub.add_parser("train", help="train ActLoc on a dataset version into the model registry (defaults: model/train.py)")
    tr.add_argument("--root", help="dataset root (default data/dataset)")
    tr.add_argument("--version", help="dataset version (default 'default')")
    tr.add_argument("--split")
    tr.add_argument("--val-split")
    tr.add_argument("--threshold", type=float, nargs=2, metavar=("M", "DEG"), help="label threshold (default 0.25 2)")
    tr.add_argument("--levels", type=_int_list, help="sparsity levels to sample from, e.g. 0,50")
    tr.add_argument("--size", choices=["tiny", "small", "full"], help="model size (full = the released architecture)")
    tr.add_argument("--variant", choices=["full", "cameras", "landmarks"])
    tr.add_argument("--classes", type=int, choices=[2, 4], help="2: good/bad; 4: error levels")
    tr.add_argument("--max-landmarks", type=int, help="landmark cap per sample (0: none)")
    tr.add_argument("--epochs", type=int)
    tr.add_argument("--batch-size", type=int)
    tr.add_argument("--lr", type=float)
    tr.add_argument("--seed", type=int)
    tr.add_argument("--device", help="auto (CUDA if present, bf16 autocast there), cpu, cuda")
    tr.add_argument("--workers", type=int, help="DataLoader workers")
    tr.add_argument("--registry", help="model registry folder (default models)")
    tr.add_argument("--name", help="run folder under the registry")
    tr.add_argument("--resume", action="store_true", help="continue the run folder's last.pt")
    common(tr, scene=False)
    tr.set_defaults(fn=cmd_train)

    pr = sub.add_parser("predict", help="LocMaps for waypoints of a map: probabilities (npy, zarr) and heatmap PNGs")
    pr.add_argument("--model", type=Path, required=True, help="checkpoint (best.pt of a registry run)")
    pr.add_argument("--map", type=Path, required=True, help="map folder (actloc map build)")
    pr.add_argument("--waypoints", type=Path, required=True, help=".npy, .txt/.csv (x y z per row) or .parquet (x, y, z)")
    pr.add_argument("--out", type=Path, required=True)
    pr.add_argument("--batch-size", type=int, default=16)
    pr.add_argument("--device", default="cpu")
    pr.add_argument("--no-png", action="store_true")
    common(pr, scene=False)
    pr.set_defaults(fn=cmd_predict)

    ev = sub.add_parser("evaluate", help="ActLoc vs LWL, FIF, max-visibility and random on a version's test split; writes a report")
    ev.add_argument("--model", default="latest", help="checkpoint (best.pt), several comma-separated (ablations), or latest (newest in --registry)")
    ev.add_argument("--version", default="latest", help="dataset version, or latest")
    ev.add_argument("--root", type=Path, default=Path("data/dataset"))
    ev.add_argument("--registry", type=Path, default=Path("models"))
    ev.add_argument("--out", type=Path, default=Path("reports"), help="reports folder: the report goes to OUT/<version>/<UTC time>/")
    ev.add_argument("--split", default="test")
    ev.add_argument("--levels", type=_int_list, default=(0, 50), help="sparsity levels for the robustness table")
    ev.add_argument("--lwl-epochs", type=int, default=30)
    common(ev, scene=False)
    ev.set_defaults(fn=cmd_evaluate)

    ds = sub.add_parser("dataset", help="dataset root: shards and immutable versions").add_subparsers(dest="dataset_cmd", required=True)

    def ds_cmd(name, help_):
        p = ds.add_parser(name, help=help_)
        p.add_argument("--root", type=Path, required=True, help="dataset root folder")
        common(p, scene=False)
        p.set_defaults(fn=cmd_dataset)
        return p

    w = ds_cmd("write", "write the shard of one labelled scene (idempotent)")
    w.add_argument("--scene", type=Path, required=True)
    w.add_argument("--map", type=Path, required=True)
    w.add_argument("--labels", type=Path, required=True)
    w.add_argument("--config", default="{}", help="JSON of the pipeline config that made the data (part of the shard id)")
    p = ds_cmd("publish", "publish a version over all complete shards")
    p.add_argument("--name", required=True)
    p.add_argument("--seed", type=int, default=0, help="seed of the scene split")
    p.add_argument("--notes", default="")
    ds_cmd("ls", "list versions")
    ds_cmd("show", "summary of a version").add_argument("name")
    d = ds_cmd("diff", "scenes added/removed/changed between two versions, label statistics side by side")
    d.add_argument("a")
    d.add_argument("b")
    ds_cmd("verify", "check every checksum of a version (exit 1 on problems)").add_argument("name")
    g = ds_cmd("gc", "remove unreferenced shards and crashed writers' leftovers")
    g.add_argument("--grace", type=float, default=3600.0, help="seconds a folder must be untouched before removal")
    g.add_argument("--dry-run", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    from pipeline.errors import InputError, StageFailed

    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("pipeline").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    try:
        return args.fn(args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except StageFailed as e:
        print(f"error: {e}", file=sys.stderr)
        if getattr(args, "json", False):
            print(json.dumps({"passed": False, "stage": e.stage, "reason": e.reason}))
        return 3


if __name__ == "__main__":
    sys.exit(main())
