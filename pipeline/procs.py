"""Whether a process still runs, by pid (what a lease holder or a recorded server is judged by), and where the checkout is."""

from __future__ import annotations

import os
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
