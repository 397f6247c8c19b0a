"""Dataset root: scene shards, immutable versions, verification, readers (the pipeline -> model contract)."""

import pipeline  # noqa: F401, E402  (the system zlib before any pycolmap: pipeline/__init__.py)
