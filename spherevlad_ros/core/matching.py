"""Database search for a new submap: exclude the recent past (time and travelled distance), top-k, threshold."""

from __future__ import annotations

from dataclasses import dataclass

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

    A descriptor of the "l2" metric is searched through the database's index; another (Scan Context) with its
    own `distance_and_yaw`, which may give a yaw per match.
    """
    if len(db) == 0:
        return []
    mask = recent_mask(db, stamp, distance, config, session_start)
    if descriptor.metric != "l2":
        rows = np.flatnonzero(~mask)
        if len(rows) == 0:
            return []
        dist, yaw = descriptor.distance_and_yaw(query, db.descriptors[rows])
        order = np.argsort(dist, kind="stable")[: config.top_k]
        return [
            Match(int(db.ids[rows[i]]), int(rows[i]), float(dist[i]), None if yaw is None else float(yaw[i]))
            for i in order
            if dist[i] <= config.max_distance
        ]
    found = db.search(query, config.top_k, exclude=mask)
    return [
        Match(int(i), db.row_of(int(i)), float(d))
        for i, d in zip(found.ids, found.distances, strict=True)
        if d <= config.max_distance
    ]
