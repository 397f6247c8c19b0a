"""Whether a process still runs, by pid (what a lease holder or a recorded server is judged by), where the checkout is,
and a process's own thread pools."""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# The project's checkout (the folder pipeline/ is in): named here, in the core that does not move, so that a stage
# module's place inside pipeline/ is not written into its code
REPO = Path(__file__).resolve().parents[1]


def alive(pid: int) -> bool:
    """True while the process runs; a zombie (exited, not yet reaped by its parent) counts as gone."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True  # no procfs: kill(0) is all we know


def thread_pool(workers: int, name: str) -> ThreadPoolExecutor:
    """A pool of ``workers`` threads named ``name``, made once per process: a forked worker (Dask's, Prefect's)
    inherits its parent's pools without their threads, and a pool without its threads never runs what it is given."""
    return _thread_pool(workers, name, os.getpid())


@functools.lru_cache(maxsize=16)
def _thread_pool(workers: int, name: str, pid: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(workers, thread_name_prefix=name)
