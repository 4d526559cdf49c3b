"""Database search for a new submap: exclude the recent past (time and travelled distance), top-k, threshold."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from spherevlad_ros.core.config import MatchingConfig
from spherevlad_ros.core.database import DescriptorDatabase
from spherevlad_ros.descriptors.base import Descriptor


@dataclass
class Match:
    """One accepted database hit: its id and row, descriptor distance, and a yaw hint when the descriptor has one."""

    id: int
    row: int
    distance: float
    yaw: float | None = None


SHIFT_DIRECTIONS = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
"""Unit directions (x ahead, y left, in the submap frame) of the centres of `shifted_views`."""


def shifted_views(points: np.ndarray, shift: float, rings: int = 1) -> list[np.ndarray]:
    """The cloud (N, >=3) seen from centres k * `shift` metres ahead of, behind, left and right of its origin for k =
    1..`rings`: one translated copy per ring and `SHIFT_DIRECTIONS` (none for `shift` <= 0), extra columns kept."""
    if shift <= 0.0:
        return []
    views = []
    for ring in range(1, rings + 1):
        for dx, dy in SHIFT_DIRECTIONS:
            view = np.array(points, dtype=np.float32, copy=True)
            view[:, 0] -= np.float32(dx * shift * ring)
            view[:, 1] -= np.float32(dy * shift * ring)
            views.append(view)
    return views


def recent_mask(
    db: DescriptorDatabase, stamp: float, distance: float, config: MatchingConfig, session_start: int = 0
) -> np.ndarray:
    """Rows that are too recent to be a loop closure: of this session (rows >= session_start) and either
    younger than `exclude_recent_s` or less than `exclude_recent_m` of travel before the query."""
    rows = np.arange(len(db))
    same_session = rows >= session_start
    too_new = (db.stamps > stamp - config.exclude_recent_s) | (
        db.distances_travelled > distance - config.exclude_recent_m
    )
    return same_session & too_new


def _yaw_at(yaw: np.ndarray | None, i: int) -> float | None:
    return None if yaw is None else float(yaw[i])


def _take_closer(dist: np.ndarray, yaw: np.ndarray | None, at: np.ndarray, d: np.ndarray, d_yaw: Any) -> None:
    """dist[at[j]] = d[j] (and its yaw) where that is closer; of several closer ones at one place, the first
    of the closest."""
    best = np.full(len(dist), np.inf)
    np.minimum.at(best, at, d)
    hit = np.flatnonzero((d == best[at]) & (d < dist[at]))[::-1]  # reversed: the first one is written last
    dist[at[hit]] = d[hit]
    if yaw is not None and d_yaw is not None:
        yaw[at[hit]] = np.asarray(d_yaw, np.float64)[hit]


def find_matches(
    db: DescriptorDatabase,
    descriptor: Descriptor,
    query: np.ndarray,
    stamp: float,
    distance: float,
    config: MatchingConfig,
    session_start: int = 0,
) -> list[Match]:
    """Top-k database entries within `max_distance` of `query`, closest first, recent ones excluded.

    `query` is one descriptor (D,) or several views of the same submap (V, D) (its one-sided cuts and shifted
    centres, see `MatchingConfig.one_sided_queries` and `shifted_queries_m`): an entry's distance is then the
    smallest over the views. A descriptor of
    the "l2" metric is searched through the database's index; another (Scan Context) with its own
    `distance_and_yaw`, which may give a yaw per match.
    """
    if len(db) == 0:
        return []
    views = np.asarray(query).reshape(-1, np.asarray(query).shape[-1]) if np.ndim(query) > 1 else [query]
    mask = recent_mask(db, stamp, distance, config, session_start)
    if descriptor.metric != "l2":
        rows = np.flatnonzero(~mask)
        if len(rows) == 0:
            return []
        allowed = ~mask
        cut_rows = db.view_rows
        cut_keep = allowed[cut_rows] if len(cut_rows) else np.zeros(0, bool)
        where = np.full(len(db), -1, np.int64)
        where[rows] = np.arange(len(rows))
        best_dist, best_yaw = None, None
        for view in views:
            dist, yaw = descriptor.distance_and_yaw(view, db.descriptors[rows])
            dist = np.asarray(dist, dtype=np.float64)
            yaw = None if yaw is None else np.asarray(yaw, dtype=np.float64)
            if cut_keep.any():  # the entries' own one-sided cuts, each at its entry's place
                cd, cy = descriptor.distance_and_yaw(view, db.view_descriptors[cut_keep])
                _take_closer(dist, yaw, where[cut_rows[cut_keep]], np.asarray(cd, np.float64), cy)
            if best_dist is None:
                best_dist, best_yaw = dist, yaw
                continue
            closer = dist < best_dist
            best_dist = np.where(closer, dist, best_dist)
            if best_yaw is not None and yaw is not None:
                best_yaw = np.where(closer, yaw, best_yaw)
        order = np.argsort(best_dist, kind="stable")[: config.top_k]
        return [
            Match(int(db.ids[rows[i]]), int(rows[i]), float(best_dist[i]), _yaw_at(best_yaw, i))
            for i in order
            if best_dist[i] <= config.max_distance
        ]
    best: dict[int, float] = {}
    for view in views:
        found = db.search(view, config.top_k, exclude=mask)
        for i, d in zip(found.ids, found.distances, strict=True):
            if d <= config.max_distance and d < best.get(int(i), np.inf):
                best[int(i)] = float(d)
    ranked = sorted(best.items(), key=lambda item: item[1])[: config.top_k]
    return [Match(i, db.row_of(i), d) for i, d in ranked]
