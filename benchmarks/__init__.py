"""Measured figures, side by side in one run."""

import pipeline  # noqa: F401  (the system zlib before any pycolmap: pipeline/__init__.py)
