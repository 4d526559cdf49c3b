"""Keep freed heap memory in the process for reuse (glibc's malloc).

A training step allocates and frees the same large activations every time: the first block's output alone is
23 MB at batch 22. By default glibc serves blocks of that size with mmap and unmaps them when they are freed,
and it returns free memory at the top of the heap to the OS, so every step faults the same pages in again: a
fifth of the encoder's forward+backward pass at batch 22 on one thread (`bench/sphere.py --default-allocator`).
Raising both thresholds keeps the blocks in the heap, where the next step reuses them. glibc has no other
interface for it than mallopt, which torch and numpy do not wrap, hence ctypes.
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 << 20
"""glibc's upper bound for M_MMAP_THRESHOLD on 64-bit: blocks above it are always mmapped."""


def retain_freed_memory(trim_threshold: int = 1 << 30) -> bool:
    """Serve blocks up to 32 MiB from the heap and keep up to `trim_threshold` bytes of free heap in the process.

    For the rest of the process; idempotent. The cost is that the process keeps its peak heap (up to the
    threshold) after a step instead of returning it. Returns False (and changes nothing) where the C library is
    not glibc.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    trim = max(0, min(int(trim_threshold), 2**31 - 1))
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(mallopt(_M_TRIM_THRESHOLD, trim))


__all__ = ["MMAP_THRESHOLD_MAX", "retain_freed_memory"]
