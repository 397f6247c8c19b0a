"""Orchestration: the Prefect flows, their deployments and presets (the only place that knows Prefect)."""

import pipeline  # noqa: F401, E402  (the system zlib before any pycolmap: pipeline/__init__.py)
