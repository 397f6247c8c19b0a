"""Dataset versions: immutable manifests of shard ids with checksums, a seeded split by scene, notes.

Readers open a version, never a folder glob. Publishing an existing name is refused.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.atomic import create_exclusive
from pipeline.errors import InputError

from .layout import SCHEMA_VERSION, SUCCESS, TMP_PREFIX, check_schema, code_version, scenes_dir, sha256_file, versions_dir
from .reader import list_shards, read_success

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def _split(scene_ids: list[str], fractions: tuple[float, float, float], seed: int) -> dict[str, list[str]]:
    """Seeded split of scenes (never of waypoints); every split gets a scene once there are enough."""
    ids = sorted(scene_ids)
    order = [ids[i] for i in np.random.default_rng(seed).permutation(len(ids))]
    n = len(ids)
    n_val = int(round(fractions[1] * n)) if n >= 3 else 0
    n_test = int(round(fractions[2] * n)) if n >= 3 else 0
    if n >= 3:  # a split asked for gets a scene even when its fraction rounds to none
        n_val, n_test = (max(n_val, 1) if fractions[1] > 0 else 0), (max(n_test, 1) if fractions[2] > 0 else 0)
    return {"train": sorted(order[n_val + n_test :]), "val": sorted(order[:n_val]), "test": sorted(order[n_val : n_val + n_test])}


def _given_split(ids: list[str], splits: dict[str, list[str]], name: str) -> dict[str, list[str]]:
    given = [i for v in splits.values() for i in v]
    if sorted(given) != sorted(ids) or set(splits) - {"train", "val", "test"}:
        raise InputError(name, "has a split that does not put each of its scenes in exactly one of train, val, test", "List every scene id once.")
    return {k: sorted(splits.get(k, [])) for k in ("train", "val", "test")}


def publish(
    root: Path,
    name: str,
    shards: list[Path] | None = None,
    split=(0.8, 0.1, 0.1),
    seed: int = 0,
    notes: str = "",
    config: dict | None = None,
    splits: dict[str, list[str]] | None = None,
) -> dict:
    """Publish ``name`` over the given complete shards (default: all complete shards of the root).

    The scenes are split at random by ``split`` fractions and ``seed``, or as ``splits`` says ({"train": [scene ids],
    "val": [...], "test": [...]}, e.g. a dataset's official split): every scene in exactly one split."""
    root = Path(root)
    if not NAME.match(name):
        raise InputError(name, "is not a valid version name", "Use letters, digits, '.', '_' and '-' (e.g. v1 or 2026-12-hm3d).")
    shards = list_shards(root) if shards is None else [Path(s) for s in shards]
    if not shards:
        raise InputError(root, "has no complete shards to publish", "Build some scenes first (actloc label, then write shards).")
    entries = []
    for s in shards:
        doc = read_success(s)
        entries.append(
            {
                "scene_id": doc["scene_id"],
                "shard_id": doc["shard_id"],
                "path": str(Path(s).resolve().relative_to(root.resolve())),
                "success_sha256": sha256_file(Path(s) / SUCCESS),
            }
        )
    ids = [e["scene_id"] for e in entries]
    if len(set(ids)) != len(ids):
        raise InputError(name, "would hold two shards of the same scene", "Publish one configuration per scene.")
    manifest = {
        "name": name,
        "schema_version": SCHEMA_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "code_version": code_version(),
        "config": config or {},
        "notes": notes,
        "split_seed": seed,
        "splits": _split(ids, tuple(split), seed) if splits is None else _given_split(ids, splits, name),
        "shards": sorted(entries, key=lambda e: e["scene_id"]),
    }
    versions_dir(root).mkdir(parents=True, exist_ok=True)
    path = versions_dir(root) / f"{name}.json"
    try:  # whole or not at all, and never over a published version
        create_exclusive(path, json.dumps(manifest, indent=1).encode())
    except FileExistsError:
        raise InputError(name, "is already published; versions are immutable", "Choose a new name.") from None
    return manifest


def load_version(root: Path, name: str) -> dict:
    path = versions_dir(root) / f"{name}.json"
    if not path.exists():
        known = ", ".join(list_versions(root)) or "none"
        raise InputError(name, f"is no version in {root} (known: {known})", "Check the name with `actloc dataset ls`.")
    try:
        m = json.loads(path.read_text())
        if not isinstance(m, dict) or not isinstance(m.get("shards"), list) or not isinstance(m.get("splits"), dict):
            raise ValueError("not a version manifest")
    except ValueError as e:
        fix = f"Move it aside and publish the version again (`actloc dataset publish` or the build); its shards are untouched ({e})."
        raise InputError(path, "is damaged (not a version manifest: an interrupted write of an older actloc?)", fix) from None
    check_schema(int(m.get("schema_version", 0)), path)
    return m


def list_versions(root: Path) -> list[str]:
    return sorted(p.stem for p in versions_dir(root).glob("*.json") if not p.name.startswith("."))  # not a writer's temporary file


def latest(root: Path) -> str:
    """The name of the most recently published version."""
    names = list_versions(root)
    if not names:
        raise InputError(root, "has no published versions", "Build one first: actloc build (or build-dataset/default).")
    return max(names, key=lambda n: load_version(root, n)["created"])


def resolve(root: Path, version: str) -> str:
    """``latest`` -> the newest version's name; any other name as it is."""
    return latest(root) if version == "latest" else version


def shard_dirs(root: Path, manifest: dict, split: str | None = None) -> list[Path]:
    """The shard folders of a version (optionally of one split), checked against the manifest."""
    keep = None if split is None else set(manifest["splits"][split])
    out = []
    for e in manifest["shards"]:
        if keep is not None and e["scene_id"] not in keep:
            continue
        d = Path(root) / e["path"]
        if sha256_file(d / SUCCESS) != e["success_sha256"]:
            raise InputError(d, f"does not match version {manifest['name']!r} (its _SUCCESS.json changed)", "Run `actloc dataset verify`.")
        out.append(d)
    return out


@dataclass(frozen=True)
class Version:
    """A published version opened once (``open_version``): its manifest read and checked, its shards' _SUCCESS.json
    checked against it, and what every reader asks of it (shards by split, scene ids, the manifest's sha256), so that
    evaluation, training, fitting and provenance take this object instead of a root each opens again. A shard's
    arrays are checked by their reader on first read (``storage.reader.check_arrays``), as before."""

    root: Path
    name: str
    manifest: dict = field(repr=False)
    manifest_sha256: str
    _shards: dict[str, Path] = field(repr=False)  # scene id -> shard folder, each checked once

    @property
    def splits(self) -> dict[str, list[str]]:
        return self.manifest["splits"]

    def shards(self, split: str | None = None) -> list[Path]:
        """The shard folders of the version (of one split: in the manifest's order, as ``shard_dirs``)."""
        keep = None if split is None else set(self.splits.get(split, []))
        return [d for i, d in self._shards.items() if keep is None or i in keep]


def open_version(root: Path, name: str = "latest") -> Version:
    """``name`` (``latest``: the newest) of ``root``, opened once; an InputError names a missing version, a damaged
    manifest or a shard that no longer matches it, before any work."""
    root = Path(root)
    name = resolve(root, name)
    manifest = load_version(root, name)
    dirs = shard_dirs(root, manifest)
    shards = {e["scene_id"]: d for e, d in zip(manifest["shards"], dirs, strict=True)}
    return Version(root, name, manifest, sha256_file(versions_dir(root) / f"{name}.json"), shards)


def opened(root: Path | Version, name: str | None = "latest") -> Version:
    """``root`` when it is a ``Version`` already open (a caller passing one down), else ``open_version(root, name)``."""
    return root if isinstance(root, Version) else open_version(Path(root), name)


def _stats(root: Path, manifest: dict) -> dict:
    from pipeline.contract import THRESHOLDS, threshold_key

    wp = vp = 0
    succ = {threshold_key(*t): 0 for t in THRESHOLDS}
    anyw = dict.fromkeys(succ, 0)
    for d in shard_dirs(root, manifest):
        doc = read_success(d)
        wp += doc["counts"]["waypoints"]
        vp += doc["labels"]["viewpoints"]
        for k, v in doc["labels"]["successes"].items():
            succ[k] = succ.get(k, 0) + v
        for k, v in doc["labels"].get("waypoints_any_success", {}).items():
            anyw[k] = anyw.get(k, 0) + v
    return {
        "waypoints": wp,
        "viewpoints": vp,
        "success_rate": {k: (v / vp if vp else float("nan")) for k, v in succ.items()},
        "upper_bound": {k: (v / wp if wp else float("nan")) for k, v in anyw.items()},  # waypoints where any viewpoint succeeds
    }


def show(root: Path, name: str) -> dict:
    m = load_version(root, name)
    return {
        "name": name,
        "scenes": len(m["shards"]),
        **_stats(root, m),
        "splits": {k: len(v) for k, v in m["splits"].items()},
        "created": m["created"],
        "code_version": m["code_version"],
        "notes": m["notes"],
    }


def diff(root: Path, a: str, b: str) -> dict:
    ma, mb = load_version(root, a), load_version(root, b)
    sa = {e["scene_id"]: e["shard_id"] for e in ma["shards"]}
    sb = {e["scene_id"]: e["shard_id"] for e in mb["shards"]}
    return {
        "a": a,
        "b": b,
        "added": sorted(set(sb) - set(sa)),
        "removed": sorted(set(sa) - set(sb)),
        "changed": sorted(k for k in set(sa) & set(sb) if sa[k] != sb[k]),
        "stats": {a: _stats(root, ma), b: _stats(root, mb)},
    }


def verify(root: Path, name: str) -> list[str]:
    """Every checksum of every shard of the version; returns the problems found (empty: all good)."""
    m = load_version(root, name)
    problems = []
    for e in m["shards"]:
        d = Path(root) / e["path"]
        if not (d / SUCCESS).exists():
            problems.append(f"{d}: missing {SUCCESS}")
            continue
        if sha256_file(d / SUCCESS) != e["success_sha256"]:
            problems.append(f"{d / SUCCESS}: checksum differs from the version manifest")
            continue
        for rel, sha in json.loads((d / SUCCESS).read_text())["files"].items():
            f = d / rel
            if not f.exists():
                problems.append(f"{f}: missing")
            elif sha256_file(f) != sha:
                problems.append(f"{f}: checksum mismatch (corrupted or truncated)")
    return problems


def gc(root: Path, grace_s: float = 3600.0, dry_run: bool = False) -> list[str]:
    """Remove shards no version references and crashed writers' leftovers older than the grace period.

    Nothing while a build holds a lease on the root: its finished shards are unreferenced until it publishes."""
    from .leases import live

    root = Path(root)
    if held := live(root):
        who = "; ".join(f"{h['what']} (host {h['host']}, pid {h['pid']})" for h in held)
        raise InputError(root, f"is in use by a running build ({who}): its shards are not published yet", "Run gc once the build has ended.")
    referenced = {(Path(root) / e["path"]).resolve() for n in list_versions(root) for e in load_version(root, n)["shards"]}
    now = time.time()
    removed = []
    for scene in scenes_dir(root).glob("*"):
        for d in scene.iterdir():
            old = now - d.stat().st_mtime > grace_s
            leftover = d.name.startswith(TMP_PREFIX) or not (d / SUCCESS).exists()
            if old and (leftover or d.resolve() not in referenced):
                removed.append(str(d))
                if not dry_run:
                    shutil.rmtree(d, ignore_errors=True)
    return removed
