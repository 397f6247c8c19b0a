"""`actloc dataset ...`: a dataset root's shards and immutable versions."""

from __future__ import annotations

import json
from pathlib import Path

from actloc.common import add_common, bar, count, emit, fraction, json_object, percent_list
from flows.presets import DEFAULT, PRESETS, get


def _diff_builds(args) -> int:
    """Two roots' shards bit for bit: exit 0 when the same, 1 when not (as ``diff`` and ``cmp`` answer)."""
    from pipeline.errors import InputError
    from storage.compare import compare, shards

    for flag, r in (("a", args.a), ("b", args.b)):
        if not shards(Path(r)):
            raise InputError(f"--builds {flag.upper()}", f"{r} holds no shard (scenes/*/*/_SUCCESS.json)", "Give two dataset roots a build wrote.")
    lines: list[str] = []
    same = compare(Path(args.a), Path(args.b), common=args.common, say=lines.append)
    emit(args, {"a": args.a, "b": args.b, "same": same, "lines": lines}, "\n".join(lines))
    return 0 if same else 1


def run(args) -> int:
    from storage import reader, shards, versions

    root, op = args.root or Path(get(args.preset).root), args.dataset_cmd
    if op == "write":
        d = shards.write_shard(root, args.scene, args.map, args.labels, args.config)
        emit(args, {"shard": str(d)}, f"shard {d}")
    elif op == "publish":
        m = versions.publish(root, args.name, seed=args.seed, notes=args.notes)
        d = {"name": m["name"], "scenes": len(m["shards"]), "splits": {k: len(v) for k, v in m["splits"].items()}}
        emit(args, d, f"published {m['name']}: {len(m['shards'])} scenes")
    elif op == "ls":
        names = versions.list_versions(root)
        emit(args, {"versions": names, "shards": len(reader.list_shards(root))}, "\n".join(names) or "(no versions)")
    elif op == "show":
        d = versions.show(root, args.name)
        emit(args, d, json.dumps(d, indent=1))
    elif op == "diff" and args.builds:
        return _diff_builds(args)
    elif op == "diff":
        d = versions.diff(root, args.a, args.b)
        emit(args, d, json.dumps(d, indent=1))
    elif op == "verify":
        problems = versions.verify(root, args.name)
        emit(args, {"name": args.name, "ok": not problems, "problems": problems}, "\n".join(problems) or f"{args.name}: all checksums match")
        return 2 if problems else 0  # damaged input, as a reader of the damaged shard would say
    elif op == "export":
        from flows import challenge

        progress = bar("rendering waypoints", "waypoint") if args.images else None
        scenes = challenge.export(root, versions.resolve(root, args.version), args.out, args.split, args.level, images=args.images, progress=progress)
        record = json.loads((Path(args.out) / challenge.EXPORT_RECORD).read_text())
        d = {"scenes": [str(s) for s in scenes], "format": args.format, "images": record.get("images", {})}
        lines = [f"wrote {len(scenes)} scenes in the ActLoc challenge layout to {args.out}"]
        for s, v in d["images"].items():
            agree = f"{100 * v.get('agree_with_labels', float('nan')):.1f} % of views' successes as labelled"
            said = f"database.db, results.txt ({agree})" if v["database"] else f"no database.db: {v['why']}"
            lines.append(f"  {s}: {v['mapping_images']} mapping images, {v['views']} views; {said}")
        emit(args, d, "\n".join(lines))
    elif op == "import-actloc":
        from flows import challenge

        d = challenge.import_scenes(args.folder, root, args.name, up=args.up, split=tuple(args.split), seed=args.seed, sparsity=args.sparsity)
        lines = [f"published {d['version']}: {d['scenes']} scenes ({d['splits']})"]
        why = d["level_0_only"]
        lines += [f"  {s}: sparsity levels {','.join(map(str, lv))}" + (f" ({why[s]})" if s in why else "") for s, lv in d["levels"].items()]
        emit(args, d, "\n".join(lines))
    elif op == "gc":
        removed = versions.gc(root, grace_s=args.grace, dry_run=args.dry_run)
        emit(args, {"removed": removed, "dry_run": args.dry_run}, "\n".join(removed) or "nothing to remove")
    return 0


def register(sub) -> None:
    ds = sub.add_parser("dataset", help="dataset root: shards and immutable versions").add_subparsers(dest="dataset_cmd", required=True)

    def cmd(name, help_):
        p = ds.add_parser(name, help=help_)
        p.add_argument("--root", type=Path, help=f"dataset root folder (default: the preset's, {DEFAULT.root})")
        p.add_argument("--preset", default=DEFAULT.name, help=f"named defaults: {', '.join(PRESETS)}")
        add_common(p, scene=False)
        p.set_defaults(fn=run)
        return p

    w = cmd("write", "write the shard of one labelled scene (idempotent)")
    w.add_argument("--scene", type=Path, required=True)
    w.add_argument("--map", type=Path, required=True)
    w.add_argument("--labels", type=Path, required=True)
    w.add_argument("--config", default={}, type=json_object, help="JSON of the pipeline config that made the data (part of the shard id)")
    p = cmd("publish", "publish a version over all complete shards")
    p.add_argument("--name", required=True)
    p.add_argument("--seed", type=int, default=0, help="seed of the scene split")
    p.add_argument("--notes", default="")
    cmd("ls", "list versions")
    cmd("show", "summary of a version").add_argument("name")
    d = cmd("diff", "scenes added/removed/changed between two versions, label statistics side by side; with --builds, two roots' shards bit for bit")
    d.add_argument("a", help="a version (with --builds: a dataset root)")
    d.add_argument("b", help="another version (with --builds: another dataset root)")
    d.add_argument(
        "--builds", action="store_true",
        help="compare two roots' shards: their addresses and every file's sha256 (timings and source paths aside); exit 1 when they differ",
    )  # fmt: skip
    d.add_argument("--common", action="store_true", help="with --builds: only the shard addresses both roots hold")
    cmd("verify", "check every checksum of a version (exit 2 on problems)").add_argument("name")
    e = cmd("export", "write a version's labels in the ActLoc challenge's layout (its evaluation scripts read our errors)")
    e.add_argument("--format", choices=["actloc"], default="actloc")
    e.add_argument("--version", default="latest")
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--split", choices=["train", "val", "test"], help="only this split's scenes (default: all)")
    e.add_argument("--level", type=count, default=0, help="sparsity level whose errors are written (default 0)")
    e.add_argument(
        "--images", action="store_true",
        help="also render every view and mapping image again from the scene's mesh, with the model's database.db and each waypoint's "
             "results.txt (what the challenge's localization scripts and import-actloc --sparsity read; minutes per home)",
    )  # fmt: skip
    im = cmd("import-actloc", "the ActLoc challenge's training data (reference SfM, views, pose_errors.txt) as shards and a version")
    im.add_argument("folder", type=Path, help="its training_data folder, or one scene folder")
    im.add_argument("--name", required=True, help="the version to publish")
    im.add_argument("--up", default="auto", help="the SfM's up axis (default auto: from its cameras)")
    im.add_argument("--split", type=fraction, nargs=3, default=[0.8, 0.1, 0.1], metavar=("TRAIN", "VAL", "TEST"))
    im.add_argument("--seed", type=int, default=0, help="seed of the scene split")
    im.add_argument(
        "--sparsity", type=lambda t: "auto" if t == "auto" else percent_list(t), default="auto",
        help="levels, e.g. 0,30,60,90; levels > 0 localize the views' images again against our sparsified maps and need the SfM "
        "database with the model's descriptors (default auto: 0,30,60,90 where the scene allows it, else 0 alone)",
    )  # fmt: skip
    g = cmd("gc", "remove unreferenced shards and crashed writers' leftovers")
    g.add_argument("--grace", type=float, default=3600.0, help="seconds a folder must be untouched before removal")
    g.add_argument("--dry-run", action="store_true")
