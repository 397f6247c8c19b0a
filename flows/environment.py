"""Prefect's and Dask's settings for a build run from the command line: the one place outside a flow that knows them.

Prefect reads its settings when it is imported, so these are set before any flow module is.
"""

from __future__ import annotations

import os


def local_prefect_env() -> None:
    """No server configured: Prefect runs a temporary one; keep it quiet and offline."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")  # Dask's INFO lines drown the build's own logs
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")  # a first start migrates its database: slow on a busy machine
