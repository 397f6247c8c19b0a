"""The `actloc` command line (`actloc ...` or `python -m actloc ...`): one module per command under commands/."""

import pipeline  # noqa: F401, E402  (the system zlib before any pycolmap: pipeline/__init__.py)
