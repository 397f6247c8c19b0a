"""What the readers' integrity check costs: reading every array of a version's shards (what a cold training epoch
or an evaluation reads) with and without `storage.reader.check_arrays` (sha256 of each arrays.zarr file against the
shard's _SUCCESS.json), side by side in alternating rounds.

    .venv/bin/python -m benchmarks.integrity --root data/dataset --version default [--rounds 5]
"""

from __future__ import annotations

import argparse
import time

import zarr

from model.reports.tables import print_table
from storage import reader
from storage.versions import load_version, shard_dirs


def _read_group(g) -> int:
    return sum(a[...].nbytes for _, a in g.arrays()) + sum(_read_group(sub) for _, sub in g.groups())


def _read_all(shard) -> int:
    """Every array of the shard, whole: the bytes a reader decodes."""
    return _read_group(zarr.open_group(shard / "arrays.zarr", mode="r"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    shards = shard_dirs(a.root, load_version(a.root, a.version))
    plain, checked, nbytes = [], [], 0
    for _ in range(a.rounds):
        t = time.perf_counter()
        nbytes = sum(_read_all(s) for s in shards)
        plain.append(time.perf_counter() - t)
        reader._CHECKED.clear()
        t = time.perf_counter()
        for s in shards:
            reader.check_arrays(s)
            _read_all(s)
        checked.append(time.perf_counter() - t)
    p, c = min(plain), min(checked)
    rows = [
        (f"read every array of {len(shards)} shards ({nbytes / 1e6:.1f} MB decoded), ms", 1000 * p, "today's read"),
        ("check + read, ms", 1000 * c, "check_arrays first"),
        ("check + read / read", c / p, f"x, best of {a.rounds} alternating rounds"),
    ]
    print_table(rows, "integrity check cost", digits=2)


if __name__ == "__main__":
    main()
