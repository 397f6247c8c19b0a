"""Pure pipeline stages (no Prefect), one room each: ``scenes/`` (meshes, Sweet Home 3D, generators, free space),
``rendering/``, ``maps/`` (the SfM map), ``labelling/`` (waypoints, localization, sparsification, paths); the modules
here are the core every room and package shares (errors, the label contract, geometry, atomic writes, the frustum
counts, process helpers). Rooms import the core and rooms before them, in that order (tests/test_imports.py).

Importing this package loads the system zlib before pycolmap can. pycolmap's wheel (4.2.1) links its own zlib and
exports its symbols; when pycolmap is what first brings the system libz.so.1 into a process, libz's calls to its own
functions (deflateInit2_, deflateEnd, ...) bind to pycolmap's copy, so every later zlib user in that process
(Python's zlib and zipfile: Sweet Home 3D homes; OpenCV's PNG reads and writes; Mesa) runs half of one zlib and half
of the other: invalid frees and a corrupted heap (`python -c "import pycolmap, zlib; zlib.compress(bytes(99))"`
aborts with `free(): invalid pointer`). Every package of ours imports this one first (tests/test_sfm.py checks it).
"""

import zlib  # noqa: F401  (see above: before any pycolmap)
