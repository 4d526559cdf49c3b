"""Training augmentation: random yaw and small translations of a submap.

Two ways to turn a submap:

- exact column rolls of its precomputed panorama: the projection's column is linear in the azimuth, so turning
  the points by yaw = 2 pi k / 2b about z moves every pixel by -k columns (the min-max normalisation is
  unchanged). Costs a memory copy, so every tuple element gets one.
- re-projection of its points at a continuous yaw and a small (x, y) translation, which rolls cannot express
  (sub-column yaw, parallax). Costs a projection (a few ms), so it is applied with a probability. With
  `revoxel` the turned points are voxel-downsampled again in their new frame first, as the evaluation's
  queries re-cropped from a map are: a voxel grid turned by a yaw other than a multiple of 90 deg keeps other
  centroids (measured on held-out submaps: descriptor distance 0.14 at 45 deg from re-voxelisation alone).

Why continuous yaw matters: the network is exactly invariant only to turns by multiples of 45 deg (its last
SO(3) grids have 8 azimuth samples at bandwidth 4). An exact one-column roll (5.6 deg) of a held-out
panorama moved the shipped 70-minute model's descriptor by 0.28 on average, half the distance to the nearest
other place (docs/model_card.md), so invariance between the grid's symmetries has to be learnt.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from spherevlad_ros.core.geometry import yaw_matrix
from spherevlad_ros.core.submaps import voxel_downsample
from spherevlad_ros.model.projection import ProjectionConfig, project_points


def roll_panorama(panorama: torch.Tensor, k: int) -> torch.Tensor:
    """Panorama (..., 2b, 2b) of the same points turned by yaw 2 pi k / 2b about z (exact, a column roll)."""
    return torch.roll(panorama, shifts=-int(k), dims=-1)


def roll_yaw(k: int, bandwidth: int) -> float:
    """Yaw in radians that a roll by k columns stands for."""
    return 2.0 * math.pi * k / (2 * bandwidth)


def transform_points(points: np.ndarray, yaw: float, translation: np.ndarray | None = None) -> np.ndarray:
    """Points seen from a frame moved by translation (x, y[, z]) and turned by -yaw: p' = R(yaw) (p - t).

    Computed in float64 on contiguous coordinate rows (a turn about z mixes only x and y): the same float32 result
    as the 3 x 3 matmul, in less than half its time on a training-sized cloud.
    """
    rows = np.ascontiguousarray(np.asarray(points)[:, :3].T, dtype=np.float64)
    if translation is not None:
        rows -= np.pad(np.asarray(translation, np.float64), (0, 3 - len(translation)))[:, None]
    rot = yaw_matrix(yaw)
    out = np.empty((rows.shape[1], 3), np.float32)
    out[:, 0] = rot[0, 0] * rows[0] + rot[0, 1] * rows[1]
    out[:, 1] = rot[1, 0] * rows[0] + rot[1, 1] * rows[1]
    out[:, 2] = rows[2]
    return out


@dataclass
class AugmentConfig:
    """Random yaw for every element (column rolls), continuous yaw + translation re-projection with a probability."""

    roll: bool = True
    reproject_probability: float = 0.2
    max_translation: float = 1.0
    """Half width (m) of the uniform (x, y) translation applied when re-projecting."""
    revoxel: float = 0.0
    """Voxel size (m) the re-projected points are downsampled to again in their turned frame (0: not)."""
    revoxel_choices: tuple[float, ...] = ()
    """Density augmentation: each re-projection draws its re-voxelisation size from these (0: keep the points);
    when given, it replaces `revoxel`."""
    keep_fraction: float = 1.0
    """Density augmentation: each re-projection keeps a random share in [keep_fraction, 1] of the points."""
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)

    def __post_init__(self) -> None:
        if not 0.0 <= self.reproject_probability <= 1.0:
            raise ValueError("reproject_probability must be in [0, 1]")
        if self.max_translation < 0.0:
            raise ValueError("max_translation must be >= 0")
        if self.revoxel < 0.0:
            raise ValueError("revoxel must be >= 0")
        self.revoxel_choices = tuple(float(v) for v in self.revoxel_choices)
        if any(not math.isfinite(v) or v < 0.0 for v in self.revoxel_choices):
            raise ValueError("revoxel_choices must be finite sizes >= 0")
        if not 0.0 < self.keep_fraction <= 1.0:
            raise ValueError("keep_fraction must be in (0, 1]")


class Augmenter:
    """Draws one augmented panorama of a submap from its precomputed panorama (and its points when re-projecting)."""

    def __init__(self, config: AugmentConfig | None = None):
        self.config = config or AugmentConfig()

    def __call__(
        self,
        panorama: torch.Tensor,
        rng: np.random.Generator,
        points: Callable[[], np.ndarray | None] | None = None,
    ) -> torch.Tensor:
        """Augmented (2b, 2b) panorama; `points` returns the submap's points (or None) only when needed."""
        cfg = self.config
        if points is not None and cfg.reproject_probability > 0.0 and rng.random() < cfg.reproject_probability:
            pts = points()
            if pts is not None and len(pts) > 0:
                yaw = rng.uniform(0.0, 2.0 * math.pi) if cfg.roll else 0.0
                shift = rng.uniform(-cfg.max_translation, cfg.max_translation, size=2)
                if cfg.keep_fraction < 1.0:
                    keep = rng.random(len(pts)) < rng.uniform(cfg.keep_fraction, 1.0)
                    pts = pts.compress(keep, axis=0) if keep.any() else pts  # 6x faster than pts[keep]
                moved = transform_points(pts, yaw, shift)
                voxel = float(rng.choice(cfg.revoxel_choices)) if cfg.revoxel_choices else cfg.revoxel
                if voxel > 0.0:
                    moved = voxel_downsample(moved, voxel)
                return project_points(torch.from_numpy(moved), cfg.projection)
        if cfg.roll:
            return roll_panorama(panorama, int(rng.integers(0, panorama.shape[-1])))
        return panorama
