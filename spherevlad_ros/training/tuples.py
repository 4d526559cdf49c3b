"""Training tuple mining: 1 anchor, positives (< 8 m), negatives (> 16 m) and one other negative, as in the paper.

Submaps are indexed 0..M-1 with world positions and a place group (a drive or a world): two submaps of
different groups are never positives and always valid negatives, because different worlds are different places.
Submaps between the two radii (8..16 m) are ambiguous and are used as neither.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

SIBLING_RADIUS = 1e-3
"""Metres within which two submaps of one group share their key pose (cuts of one drive at the same pose)."""


@dataclass(frozen=True)
class TupleConfig:
    """Sizes and radii of a training tuple (the paper's: 2 positives < 8 m, 18 negatives > 16 m, 1 other)."""

    positive_radius: float = 8.0
    negative_radius: float = 16.0
    num_positives: int = 2
    num_negatives: int = 18
    self_positives: bool = True
    """Pad missing positives with the anchor itself (augmentation makes it a distinct view): needed for places
    seen once, such as the short real KITTI sequences, which have no natural revisit."""
    sibling_views: float = 0.0
    """Probability that the anchor's second view (the consistency term's) is another cut of the same key pose
    (`data.half_windows`, `data.extra_windows`: the same place from fewer scans) instead of the anchor again, where
    it has one: the term then pulls the descriptors of the two cuts together."""
    real_anchor_repeat: int = 1
    """Tuples each real submap (KITTI, a user's dataset) anchors per epoch: a few dozen real submaps among
    thousands of simulated ones are otherwise almost never an anchor."""
    real_negatives: int = 0
    """Of a real anchor's negatives, up to this many drawn from the other real places (the rest as usual): random
    negatives are almost all simulated, so real scans of different places are otherwise never held apart."""


@dataclass(frozen=True)
class TrainingTuple:
    """Submap indices of one tuple."""

    anchor: int
    positives: np.ndarray
    negatives: np.ndarray
    other: int

    def indices(self) -> np.ndarray:
        """All indices in the order anchor, positives, negatives, other (the layout the loss expects)."""
        return np.concatenate([[self.anchor], self.positives, self.negatives, [self.other]]).astype(np.int64)


class TupleMiner:
    """Finds positives and negatives of every submap once (k-d tree), then draws tuples from them with a given rng."""

    def __init__(
        self,
        positions: np.ndarray,
        groups: np.ndarray | None = None,
        config: TupleConfig | None = None,
        real: np.ndarray | None = None,
    ):
        positions = np.asarray(positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] not in (2, 3) or len(positions) == 0:
            raise ValueError(f"positions must be (M, 2) or (M, 3) with M > 0, got {positions.shape}")
        if not np.all(np.isfinite(positions)):
            raise ValueError("positions contain non-finite values")
        self.config = config or TupleConfig()
        if not self.config.positive_radius < self.config.negative_radius:
            raise ValueError("positive_radius must be smaller than negative_radius")
        if not 0.0 <= self.config.sibling_views <= 1.0:
            raise ValueError(f"sibling_views must be in [0, 1], got {self.config.sibling_views}")
        if self.config.real_anchor_repeat < 1 or not 0 <= self.config.real_negatives <= self.config.num_negatives:
            raise ValueError("real_anchor_repeat must be >= 1 and real_negatives in [0, num_negatives]")
        self.positions = positions
        self.groups = np.zeros(len(positions), np.int64) if groups is None else np.asarray(groups, np.int64)
        if self.groups.shape != (len(positions),):
            raise ValueError("groups must have one entry per position")
        self.real = np.zeros(len(positions), bool) if real is None else np.asarray(real, bool)
        if self.real.shape != (len(positions),):
            raise ValueError("real must have one entry per position")
        empty = np.empty(0, np.int64)
        self._near_pos: list[np.ndarray] = [empty] * len(positions)
        self._near_neg: list[np.ndarray] = [empty] * len(positions)  # closer than negative_radius, same group
        self._siblings: list[np.ndarray] = [empty] * len(positions)  # same group, same key pose
        for g in np.unique(self.groups):
            members = np.flatnonzero(self.groups == g)
            tree = cKDTree(positions[members])
            pos = tree.query_ball_point(positions[members], self.config.positive_radius)
            near = tree.query_ball_point(positions[members], self.config.negative_radius)
            same = tree.query_ball_point(positions[members], SIBLING_RADIUS)
            for local, idx in enumerate(members):
                self._near_pos[idx] = _others(members, pos[local], idx)
                self._near_neg[idx] = np.sort(members[np.asarray(near[local], np.int64)])
                self._siblings[idx] = _others(members, same[local], idx)
        self._all = np.arange(len(positions))

    def __len__(self) -> int:
        return len(self.positions)

    def siblings(self, idx: int) -> np.ndarray:
        """Other submaps of the same group at the same key pose (within SIBLING_RADIUS): other cuts of its scans."""
        return self._siblings[idx]

    def view_of(self, anchor: int, rng: np.random.Generator) -> int:
        """The submap whose augmentation is the anchor's second view: a sibling with probability sibling_views."""
        siblings = self._siblings[anchor]
        if self.config.sibling_views > 0.0 and len(siblings) and rng.random() < self.config.sibling_views:
            return int(rng.choice(siblings))
        return int(anchor)

    def positives(self, idx: int) -> np.ndarray:
        """Other submaps of the same group within positive_radius of submap idx."""
        return self._near_pos[idx]

    def negative_mask(self, idx: int) -> np.ndarray:
        """Boolean mask of the submaps that are negatives of submap idx (further than negative_radius)."""
        mask = np.ones(len(self), bool)
        mask[self._near_neg[idx]] = False
        return mask

    def anchors(self) -> np.ndarray:
        """Submaps that can anchor a tuple (enough positives, or self padding, and enough negatives), each real one
        `real_anchor_repeat` times."""
        cfg = self.config
        ok = []
        for i in range(len(self)):
            n_neg = len(self) - len(self._near_neg[i])
            has_pos = len(self._near_pos[i]) >= cfg.num_positives or (cfg.self_positives and cfg.num_positives > 0)
            if has_pos and n_neg >= cfg.num_negatives + 1:
                ok.extend([i] * (cfg.real_anchor_repeat if self.real[i] else 1))
        return np.asarray(ok, np.int64)

    def sample(self, anchor: int, rng: np.random.Generator) -> TrainingTuple:
        """One tuple for anchor; the other negative is a negative of the anchor and of every chosen negative."""
        cfg = self.config
        pos = self._near_pos[anchor]
        if len(pos) >= cfg.num_positives:
            positives = rng.choice(pos, cfg.num_positives, replace=False)
        elif cfg.self_positives:
            positives = np.concatenate([pos, np.full(cfg.num_positives - len(pos), anchor)])
        else:
            raise ValueError(f"submap {anchor} has {len(pos)} positives, {cfg.num_positives} needed")
        neg_mask = self.negative_mask(anchor)
        candidates = self._all[neg_mask]
        if len(candidates) < cfg.num_negatives + 1:
            raise ValueError(f"submap {anchor} has {len(candidates)} negatives, {cfg.num_negatives + 1} needed")
        real = self.real[candidates] if cfg.real_negatives and self.real[anchor] else None
        if real is not None and real.any():
            k = min(cfg.real_negatives, int(real.sum()))
            first = rng.choice(candidates[real], k, replace=False)
            rest = rng.choice(np.setdiff1d(candidates, first), cfg.num_negatives - k, replace=False)
            negatives = np.concatenate([first, rest])
        else:
            negatives = rng.choice(candidates, cfg.num_negatives, replace=False)
        other_mask = neg_mask.copy()
        for n in negatives:
            other_mask[self._near_neg[n]] = False
        others = self._all[other_mask]
        if len(others) == 0:  # tiny data sets: fall back to an anchor negative not among the chosen ones
            others = np.setdiff1d(candidates, negatives)
        other = int(rng.choice(others))
        return TrainingTuple(int(anchor), positives.astype(np.int64), negatives.astype(np.int64), other)


def _others(members: np.ndarray, hits: list[int], idx: int) -> np.ndarray:
    """Sorted submap indices of a k-d tree hit list (local to `members`), without submap idx itself."""
    found = members[np.asarray(hits, np.int64)]
    return np.sort(found[found != idx])
