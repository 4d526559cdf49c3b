"""Keep freed heap memory in the process for reuse (glibc's malloc).

A training step allocates and frees the same large activations every time: the first block's output alone is
23 MB at batch 22, 46 MB for the invariant network's two copies. By default glibc serves blocks of that size
with mmap and unmaps them when they are freed, and it returns free memory at the top of the heap to the OS, so
every step faults the same pages in again: a fifth of the encoder's forward+backward pass at batch 22 on one
thread (`bench/sphere.py --default-allocator`). Serving every block from the heap (no mmap: raising the mmap
threshold would stop at glibc's 32 MiB ceiling) and raising the trim threshold keeps the blocks in the process,
where the next step reuses them. glibc has no other interface for it than mallopt, which torch and numpy do not
wrap, hence ctypes.
"""

from __future__ import annotations

import ctypes
import sys

INFERENCE_HEAP_KEPT = 256 << 20
"""Free heap the node and the command line keep (`retain_freed_memory`): every descriptor's activations are
allocated afresh, and on virtual machines a page faulted in again costs about as much as computing on it (the
64 MiB copy of `bench/sphere.py`: 40 GiB/s into reused memory, 4.5 GiB/s into fresh pages)."""

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def retain_freed_memory(trim_threshold: int = 1 << 30) -> bool:
    """Serve every block from the heap (mmap only where it cannot grow) and keep up to `trim_threshold` bytes of
    free heap in the process.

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
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, trim))


__all__ = ["INFERENCE_HEAP_KEPT", "retain_freed_memory"]
