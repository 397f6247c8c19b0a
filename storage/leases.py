"""Leases on a dataset root: a running build holds one, and `gc` deletes no unpublished shard while any is live.

A build writes finished shards long before it publishes the version that references them; without a lease, a `gc`
run in between would take them for leftovers. A lease is a file under ``<root>/leases/`` naming its holder (host,
pid); it is live while that process runs (same host) or while its holder keeps touching it (another host sharing
the root).
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from pipeline.atomic import write_json
from pipeline.procs import alive

HEARTBEAT_S = 60.0
STALE_S = 10 * HEARTBEAT_S  # a lease of another host untouched this long is a dead holder's


def leases_dir(root: Path) -> Path:
    return Path(root) / "leases"


@contextmanager
def hold(root: Path, what: str) -> Iterator[Path]:
    """Hold a lease on ``root`` for the duration of the block (removed after, also on error)."""
    d = leases_dir(root)
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{uuid.uuid4().hex[:12]}.json"
    write_json(path, {"what": what, "host": socket.gethostname(), "pid": os.getpid(), "since": time.time()})
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(HEARTBEAT_S):
            try:
                os.utime(path)
            except OSError:
                return

    t = threading.Thread(target=beat, name="actloc-lease", daemon=True)
    t.start()
    try:
        yield path
    finally:
        stop.set()
        path.unlink(missing_ok=True)


def live(root: Path) -> list[dict]:
    """The live leases on ``root`` (dead holders' files are removed)."""
    out = []
    for p in sorted(leases_dir(root).glob("*.json")):
        try:
            doc = json.loads(p.read_text())
            age = time.time() - p.stat().st_mtime
        except (OSError, ValueError):
            continue
        here = doc.get("host") == socket.gethostname()
        if (here and alive(int(doc.get("pid", -1)))) or (not here and age < STALE_S):
            out.append(doc | {"lease": str(p)})
        else:
            p.unlink(missing_ok=True)
    return out
