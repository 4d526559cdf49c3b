"""The panorama's ring key appended to a descriptor, as a model file and the trainer compute it.

The ring key is the panorama's mean over azimuth, one value per row: with the height signal, the mean height of
each range ring (Scan Context's ring key). It is the same for every column roll of the panorama, so appending it
keeps the invariant network's exact roll invariance.
"""

from __future__ import annotations

import math

import torch


def append_ring_key(descriptors: torch.Tensor, panoramas: torch.Tensor, weight: float) -> torch.Tensor:
    """[d, w k] / sqrt(1 + w^2) for unit descriptors d [B, D] of panoramas [B, 1, H, W] (k: unit ring keys [B, H]),
    unit vectors of D + H values."""
    ring = panoramas.mean(3).flatten(1)
    ring = ring / torch.linalg.vector_norm(ring, 2.0, [1], True).clamp_min(1e-12)
    scale = 1.0 / math.sqrt(1.0 + weight * weight)
    return torch.cat([descriptors, ring * weight], 1) * scale
