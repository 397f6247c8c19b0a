"""Training and evaluation stage (torch). Here: the ActLoc network (``actloc``), its inputs, the track masks, training,
the checkpoint registry and provenance. Rooms: ``methods/`` (every method, its baselines, the metric), ``planning/``,
``evaluation/``, ``reports/``, each importing only what is here and the rooms before it. Consumes storage versions
only."""

import pipeline  # noqa: F401, E402  (the system zlib before any pycolmap: pipeline/__init__.py)
