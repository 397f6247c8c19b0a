"""Build parameters -> the typed pipeline configs of one scene; nested overrides with errors that name the key."""

from __future__ import annotations

import logging
from dataclasses import asdict, fields, is_dataclass, replace
from pathlib import Path

from pipeline.errors import DISK_FULL_FIX, InputError
from pipeline.geometry import Grid
from pipeline.labelling.labels import LabelConfig
from pipeline.labelling.trajectories import PathConfig
from pipeline.maps.capture import CaptureConfig
from pipeline.maps.mapping import MapConfig
from pipeline.maps.sfm import SfMConfig

FAIL_POLICIES = ("all-failed", "any-failed", "never")
log = logging.getLogger(__name__)
RUNTIME_ONLY = {"workers", "chunk", "num_threads"}  # change speed, not data: left out of the shard address
# Map quality gates decide whether a map is kept, never what it holds: left out too, so a shard built under one gate is
# found under another (its map_summary.json keeps the figures the gate judged)
GATES = {"min_landmarks", "min_mean_track_length", "max_mean_reproj_error_px", "min_image_observations", "min_image_features"}
GATES |= {"min_observed_fraction", "max_align_median_m", "min_registered_fraction"}


def deep_merge(base: dict, over: dict) -> dict:
    """``base`` with ``over`` laid on it key by key (nested dicts merged, other values replaced): a preset's
    overrides under the command line's."""
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def apply_overrides(cfg, overrides: dict, where: str = "overrides"):
    """``replace`` on nested frozen dataclasses from a nested dict; lists become tuples where the field is a tuple."""
    if not overrides:
        return cfg
    if not isinstance(overrides, dict):
        raise InputError(where, f"must be a mapping of field names, got {overrides!r}", "Pass e.g. {'capture': {'points': 20}}.")
    names = {f.name: f for f in fields(cfg)}
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            raise InputError(f"{where}.{key}", "is not a setting", f"Use one of: {', '.join(sorted(names))}.")
        cur = getattr(cfg, key)
        if is_dataclass(cur) and isinstance(value, dict):
            changes[key] = apply_overrides(cur, value, f"{where}.{key}")
        elif isinstance(cur, tuple) and isinstance(value, list):
            changes[key] = tuple(value)
        else:
            changes[key] = value
    try:
        return replace(cfg, **changes)
    except (TypeError, ValueError) as e:
        raise InputError(where, f"could not be applied ({e})", "Check the names and types of the overridden settings.") from None


def scene_configs(
    seed: int,
    mapping_points: int,
    waypoints: int,
    sparsity: list[int],
    grid: list[int],
    up: str,
    unit_scale: float,
    overrides: dict | None,
    paths: int = 0,
) -> tuple[MapConfig, LabelConfig, PathConfig]:
    """The map, label and path configs of one scene: one core per task (the scheduler supplies the parallelism)."""
    overrides = overrides or {}
    unknown = set(overrides) - {"map", "labels", "paths"}
    if unknown:
        raise InputError(f"overrides.{sorted(unknown)[0]}", "is not a stage", "Override 'map', 'labels' or 'paths' settings.")
    if paths < 0:
        raise InputError("paths", f"must be >= 0, got {paths}", "Use 0 (no paths) or a count per scene.")
    m = MapConfig(up=up, unit_scale=unit_scale, capture=CaptureConfig(points=mapping_points, seed=seed), sfm=SfMConfig(num_threads=1, seed=seed))
    lab = LabelConfig(waypoints=waypoints, seed=seed, grid=Grid(*grid), sparsity=tuple(sorted({0, *sparsity})), workers=1, up=up, unit_scale=unit_scale)
    pc = apply_overrides(PathConfig(paths=paths, seed=seed), overrides.get("paths"), "overrides.paths")
    return apply_overrides(m, overrides.get("map"), "overrides.map"), apply_overrides(lab, overrides.get("labels"), "overrides.labels"), pc


def check_build(given: dict) -> dict:
    """Every parameter of a build checked before Prefect, Dask or any scene starts (a typo costs no start-up and no
    traceback): ranges, conflicts, the split, the version name, the root, the overrides. ``given``: the flow's
    parameters as passed (None = not given); returns them filled from the preset."""
    import math

    from flows import presets
    from pipeline.geometry import UP_AXES
    from storage.versions import NAME

    p = presets.fill(given.get("preset") or "default", given, presets.BUILD_FIELDS)
    meshes = given.get("meshes")
    if meshes:
        if clash := [k for k in ("scenes", "first_seed", "seeds", "rooms", "val_seeds", "test_seeds") if given.get(k) not in (None, ())]:
            flags = ", ".join("--" + k.replace("_", "-") for k in clash)
            raise InputError(flags, "choose procedural scenes, but --meshes is given too", "Build either --meshes or procedural scenes.")
    elif not p.get("seeds") and p["scenes"] < 1:
        raise InputError("--scenes", f"must be >= 1, got {p['scenes']}", "Ask for at least one procedural scene.")
    for k, low in (("first_seed", 0), ("rooms", 1), ("waypoints", 1), ("mapping_points", 1), ("paths", 0), ("workers", 1), ("split_seed", 0)):
        if k == "workers" and given.get("scheduler"):
            continue
        if not isinstance(p[k], int) or p[k] < low:
            raise InputError(f"{k} (--{k.replace('_', '-')})", f"must be an integer >= {low}, got {p[k]!r}", "Pass a count in range.")
    if bad := [s for s in p["sparsity"] if not 0 <= s < 100]:
        raise InputError("--sparsity", f"has levels {bad} outside 0..99 %", "Give percentages of the map to remove, e.g. 0,30,60,90.")
    Grid(*p["grid"])
    split = tuple(p["split"])
    if len(split) != 3 or any(not math.isfinite(f) or f < 0 for f in split) or abs(sum(split) - 1.0) > 1e-6:
        raise InputError("--split", f"is {list(split)}, which does not sum to 1", "Give three fractions >= 0 that sum to 1, e.g. 0.8 0.1 0.1.")
    if set(p["val_seeds"]) & set(p["test_seeds"]):
        raise InputError("--val-seeds/--test-seeds", f"share seeds {sorted(set(p['val_seeds']) & set(p['test_seeds']))}", "List each held-out seed once.")
    version = given.get("version")
    if version is not None and not NAME.match(str(version)):
        raise InputError("--version", f"is {version!r}", "Use letters, digits, '.', '_' and '-' (no path separators), starting with a letter or digit.")
    up, unit_scale = given.get("up") or "auto", given.get("unit_scale", 1.0)
    if up != "auto" and up.lower() not in UP_AXES:
        raise InputError("--up", f"is {up!r}", f"Use auto or one of {', '.join(UP_AXES)}.")
    if unit_scale is not None and (not math.isfinite(unit_scale) or unit_scale <= 0):
        raise InputError("--unit-scale", f"is {unit_scale}", "Give a positive factor into metres, e.g. 0.01 for centimetres.")
    if p["fail_if"] not in FAIL_POLICIES:
        raise InputError("fail_if (--fail-if)", f"is {p['fail_if']!r}", f"Use one of {', '.join(FAIL_POLICIES)}.")
    scene_configs(0, p["mapping_points"], p["waypoints"], list(p["sparsity"]), list(p["grid"]), up, unit_scale or 1.0, given.get("overrides"), p["paths"])
    check_writable(Path(p["root"]), "--root")
    return p


def check_writable(folder: Path, what: str) -> None:
    """``folder`` exists as a folder we can write in, or can be made, on a disk with room: refused before any work
    (and before Prefect starts) otherwise."""
    import errno
    import os
    import tempfile

    folder = Path(folder)
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(what, f"{folder}: {probe} is not a folder", "Give a folder path.")
    try:
        with tempfile.TemporaryFile(dir=probe) as f:
            f.write(bytes(4096))  # a data block: a full disk takes an empty file, not this
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        full = e.errno in (errno.ENOSPC, errno.EDQUOT)
        fix = DISK_FULL_FIX if full else "Give a folder you can write to."
        raise InputError(what, f"{folder} cannot be written ({e.strerror})", fix) from None


def _strip(d):
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if k not in RUNTIME_ONLY | GATES}
    return d


def shard_config(map_cfg: MapConfig, label_cfg: LabelConfig, path_cfg: PathConfig | None = None) -> dict:
    """What addresses a shard: every setting that changes its data (paths only when there are any, so a shard
    without paths keeps its address)."""
    paths = {"paths": asdict(path_cfg)} if path_cfg is not None and path_cfg.paths > 0 else {}
    return _strip({"map": asdict(map_cfg), "labels": asdict(label_cfg)} | paths)


def jsonable(obj):
    """Dataclasses as dicts, tuples as lists: for cache keys and reports."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return asdict(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(type(obj).__name__)
