"""Are two builds' shards the same? Their addresses, and every file's sha256 as each shard's _SUCCESS.json records it.

A change that must not move a label (a refactor, a faster stage) is checked this way: build the embedded default
before and after into two roots, then ``actloc dataset diff --builds ROOT_BEFORE ROOT_AFTER [--common]``
(``--common``: only the addresses both hold, e.g. some homes of a root built again into a fresh one).

Two files may differ and are then compared field by field instead: ``map_summary.json`` in its timings only (how
long SfM took) and ``scenes.parquet`` in its ``source`` only (the scene file's path, under each root).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

TIMINGS = {"seconds", "stage_seconds"}


def _without(d, keys: set[str]):
    if isinstance(d, dict):
        return {k: _without(v, keys) for k, v in d.items() if k not in keys}
    return d


def _same_despite(a: Path, b: Path, name: str) -> bool:
    """The two files that legitimately differ between builds, compared without what may differ."""
    if name == "map_summary.json":
        return _without(json.loads(a.read_text()), TIMINGS) == _without(json.loads(b.read_text()), TIMINGS)
    if name == "scenes.parquet":
        import pyarrow.parquet as pq

        ta, tb = pq.read_table(a), pq.read_table(b)
        return ta.drop_columns(["source"]).equals(tb.drop_columns(["source"]))
    return False


def shards(root: Path) -> dict[str, dict]:
    return {f"{p.parent.parent.name}/{p.parent.name}": json.loads(p.read_text()) for p in sorted(Path(root).glob("scenes/*/*/_SUCCESS.json"))}


def compare(a: Path, b: Path, common: bool = False, say: Callable[[str], None] = print) -> bool:
    """``common``: compare only the addresses both roots hold (a second build of some of a root's homes)."""
    A, B = shards(a), shards(b)
    say(f"{a}: {sorted(A)}")
    say(f"{b}: {sorted(B)}")
    keys = sorted(set(A) & set(B)) if common else sorted(A)
    if not keys or (not common and sorted(A) != sorted(B)):
        say("DIFFERENT shard addresses" if keys or not common else "no shard address in common")
        return False
    if common:
        say(f"{len(keys)} addresses in common; {len(A) - len(keys)} only in {a}, {len(B) - len(keys)} only in {b}")
    same = True
    for k in keys:
        fa, fb = A[k]["files"], B[k]["files"]
        diff = sorted(f for f in set(fa) | set(fb) if fa.get(f) != fb.get(f))
        real = [f for f in diff if not (f in fa and f in fb and _same_despite(a / "scenes" / k / f, b / "scenes" / k / f, Path(f).name))]
        say(f"{k}: {len(fa)} files, " + ("bit-identical" if not diff else f"identical but for timings/paths in {diff}" if not real else f"DIFFER: {real}"))
        same &= not real
    return same
