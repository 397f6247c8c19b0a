"""Keep freed memory in the process for the next image instead of handing it back to the kernel.

SIFT builds a fresh float scale space (~20 MB for a 2x-upsampled 320x320 view) for every image and frees it
after. glibc returns the freed top of its heap to the kernel once more than 2x its mmap threshold is free, so
the next image faults every page in again: measured here, a quarter of OpenCV SIFT's time was the kernel
zeroing pages (perf: page faults and the memory cgroup's locks), more with two workers faulting at once.
Raising the trim threshold keeps up to that much freed memory mapped; what a process holds is bounded by its
peak plus that amount. Linux/glibc only; a no-op elsewhere.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
TRIM_MB = 256  # freed memory kept per process: ~10 views' scale spaces of headroom, little next to a map index
MMAP_MB = 32  # glibc's ceiling: blocks below it come from the (kept) heap, not from fresh mmaps


def keep_freed_memory(trim_mb: int = TRIM_MB, mmap_mb: int = MMAP_MB) -> bool:
    """Set glibc's trim and mmap thresholds for this process (and the processes it forks); True if applied."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other libcs have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, mmap_mb << 20)) & bool(mallopt(M_TRIM_THRESHOLD, trim_mb << 20))
