"""The descriptor interface shared by the evaluator and the live pipeline."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Descriptor(Protocol):
    """A global descriptor of a submap (points in its gravity-aligned frame, float32 (N, 3))."""

    name: str
    """Back-end name: "spherevlad++", "spherevlad" or "scancontext"."""
    dim: int
    """Length of the flattened descriptor vector."""
    identity: str
    """What makes two descriptors comparable (model sha256, or the Scan Context settings); databases store it."""

    def compute(self, points: np.ndarray) -> np.ndarray:
        """Descriptor of one submap, float32 (dim,)."""
        ...

    def compute_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """Descriptors of several submaps, float32 (B, dim)."""
        ...

    def distance(self, query: np.ndarray, database: np.ndarray) -> np.ndarray:
        """Distance from one descriptor (dim,) to each row of database (M, dim): float64 (M,), smaller is closer."""
        ...
