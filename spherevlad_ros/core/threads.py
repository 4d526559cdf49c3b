"""CPU threads: torch owns the parallelism, numpy's BLAS runs on one thread.

numpy's OpenBLAS keeps its own pool of worker threads, which spin for a while after each call (a point-cloud
transform, a descriptor search). Next to torch's OpenMP pool on the same cores the two pools take turns spinning
against each other: a training augmentation (transform, re-voxelisation, projection of 80k points) measured 19 ms
per member with both pools at 2 threads and 5.7 ms with BLAS on one (bench/train.py, "recipe"). The BLAS calls
here are small (N x 3 times 3 x 3, one query against a database), so one thread costs them nothing.
"""

from __future__ import annotations

import torch
from threadpoolctl import threadpool_limits


def limit_blas_threads() -> None:
    """Run numpy's BLAS (OpenBLAS, MKL) on one thread for the rest of the process; idempotent."""
    threadpool_limits(limits=1, user_api="blas")


def set_torch_threads(threads: int | None) -> None:
    """torch's intra-op threads (None: leave torch's default), with numpy's BLAS on one thread either way."""
    if threads is not None:
        if int(threads) < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        torch.set_num_threads(int(threads))
    limit_blas_threads()
