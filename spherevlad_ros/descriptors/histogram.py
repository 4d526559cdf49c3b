"""Range/height histogram: the evaluator's floor, rotation invariant by construction.

The descriptor is the 2-D histogram of the points' horizontal range (distance from the z axis) and height in
the submap's gravity-aligned frame, flattened and L2-normalised. A yaw about the origin changes neither range
nor height, so it is exactly invariant to heading; it knows nothing about where around the robot a structure
is, which is what a learned descriptor must beat. Heights outside the height range are clipped into the
outermost bins, so every point within `max_range` counts.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from spherevlad_ros.descriptors.base import L2Distances, default_panorama, finite_xyz, stack_each


class HistogramDescriptor(L2Distances):
    """Range x height histogram behind the `Descriptor` interface (float32 unit vector, range-major)."""

    name = "histogram"
    device = "cpu"

    def __init__(
        self,
        range_bins: int = 20,
        max_range: float = 50.0,
        height_bins: int = 12,
        min_height: float = -3.0,
        max_height: float = 9.0,
    ) -> None:
        if range_bins < 1 or height_bins < 1 or not max_range > 0 or not max_height > min_height:
            raise ValueError(
                f"invalid histogram shape: range_bins={range_bins} max_range={max_range} "
                f"height_bins={height_bins} heights [{min_height}, {max_height}]"
            )
        self.range_edges = np.linspace(0.0, float(max_range), int(range_bins) + 1)
        self.height_edges = np.linspace(float(min_height), float(max_height), int(height_bins) + 1)
        self.dim = int(range_bins) * int(height_bins)
        self.identity = f"histogram:r{range_bins}:R{max_range:g}:h{height_bins}:{min_height:g}:{max_height:g}"

    def compute(self, points: np.ndarray) -> np.ndarray:
        """Histogram of one cloud (N, >=3) in its own frame: float32 (dim,), unit norm (zeros when empty)."""
        pts = finite_xyz(points)
        r = np.hypot(pts[:, 0], pts[:, 1])
        z = np.clip(pts[:, 2], self.height_edges[0], self.height_edges[-1])
        hist, _, _ = np.histogram2d(r, z, bins=(self.range_edges, self.height_edges))
        flat = hist.ravel()
        norm = np.linalg.norm(flat)
        return (flat / norm if norm > 0 else flat).astype(np.float32)

    def compute_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """Histograms of several clouds: float32 (B, dim)."""
        return stack_each(self, clouds)

    def panorama(self, points: np.ndarray) -> np.ndarray:
        """The default spherical projection (the histogram has none of its own)."""
        return default_panorama(points)
