"""Training and evaluation stage (torch): the ActLoc model, its checkpoint registry, baselines, metrics, evaluation and
reports. Consumes storage versions only. Path planning is not built yet."""

import pipeline  # noqa: F401, E402  (the system zlib before any pycolmap: pipeline/__init__.py)
