"""A build started from the command line must not outlive it.

Without a configured server, Prefect starts a temporary API server as a subprocess and stops it only from
``atexit``, which neither SIGTERM nor SIGKILL runs; Dask adds worker processes. So ``actloc build`` runs the
build in a child process group with a lifeline: the child gets SIGTERM when this process dies, however it
dies (Linux ``PR_SET_PDEATHSIG``), turns SIGTERM into an orderly interrupt (atexit stops Prefect's server,
the Dask cluster closes) and, past a grace period, kills its own group; when the child is gone this process
kills whatever is left in that group.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading

ENV = "ACTLOC_LIFELINE"  # set in the child: it is the build, not the supervisor
GRACE_S = 30.0
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the supervisor's own handlers still forward signals
        pass


def supervise(argv: list[str]) -> int | None:
    """Run ``python -m actloc *argv`` as a child group tied to this process; its exit code. None in the child."""
    if os.environ.get(ENV):
        return None
    child = subprocess.Popen([sys.executable, "-m", "actloc", *argv], env=os.environ | {ENV: "1"}, start_new_session=True, preexec_fn=_die_with_parent)

    def forward(signum, frame) -> None:
        try:
            os.kill(child.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, forward)
    rc = child.wait()
    try:
        os.killpg(child.pid, signal.SIGKILL)  # what it left behind: a temporary server, Dask workers
    except (ProcessLookupError, PermissionError):
        pass
    return rc


def interrupt_on_term(grace_s: float = GRACE_S) -> None:
    """In the child: SIGTERM interrupts like Ctrl-C; if the orderly exit takes longer than ``grace_s``, kill the group."""

    def handler(signum, frame) -> None:
        t = threading.Timer(grace_s, lambda: os.killpg(0, signal.SIGKILL))
        t.daemon = True
        t.start()
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)
