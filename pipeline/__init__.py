"""Pure pipeline stages (no Prefect): scenes, sampling, rendering, SfM.

Importing this package loads the system zlib before pycolmap can. pycolmap's wheel (4.2.1) links its own zlib and
exports its symbols; when pycolmap is what first brings the system libz.so.1 into a process, libz's calls to its own
functions (deflateInit2_, deflateEnd, ...) bind to pycolmap's copy, so every later zlib user in that process
(Python's zlib and zipfile: Sweet Home 3D homes; OpenCV's PNG reads and writes; Mesa) runs half of one zlib and half
of the other: invalid frees and a corrupted heap (`python -c "import pycolmap, zlib; zlib.compress(bytes(99))"`
aborts with `free(): invalid pointer`). Every package of ours imports this one first (tests/test_sfm.py checks it).
"""

import zlib  # noqa: F401  (see above: before any pycolmap)
