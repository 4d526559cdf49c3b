"""Consistency of loop closures before they are published: pairwise (PCM-style) checks against odometry.

Two closures (query a -> match a) and (query b -> match b) agree when the loop they close with the odometry
between the two queries and between the two matches is nearly the identity: T_a^-1 * D_m * T_b = D_q. True
closures along one revisit agree with each other; a false closure on a repetitive street slides to another
offset for each query, and its neighbours do not agree with it. A closure waits (`ConsistencyConfig.window`
query submaps at most) until `min_support` others agree, then it is published; otherwise it is dropped.

Before that, a closure within one session must be plausible for odometry: the correction it asks of the
odometry (where the closure puts the query submap versus where odometry does) must fit a drift budget that grows
with the distance travelled between the two visits. A look-alike building a block away on a repetitive street
asks for tens of metres; odometry that drifts a few percent never needs that much.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from spherevlad_ros.core.config import ConsistencyConfig


def loop_error(
    a_relative: np.ndarray,
    a_query: np.ndarray,
    a_match: np.ndarray,
    b_relative: np.ndarray,
    b_query: np.ndarray,
    b_match: np.ndarray,
) -> tuple[float, float, float]:
    """(translation m, rotation deg, odometry length m) of the loop two closures close with odometry.

    `*_relative` are T_match_query, `*_query` / `*_match` the submaps' odometry poses T_world_submap.
    """
    d_query = np.linalg.inv(a_query) @ b_query
    d_match = np.linalg.inv(a_match) @ b_match
    error = np.linalg.inv(d_query) @ np.linalg.inv(a_relative) @ d_match @ b_relative
    cos = np.clip((np.trace(error[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    length = float(np.linalg.norm(d_query[:3, 3]) + np.linalg.norm(d_match[:3, 3]))
    return float(np.linalg.norm(error[:3, 3])), math.degrees(math.acos(cos)), length


def odometry_correction(candidate: Any) -> float:
    """Horizontal distance (m) between where odometry puts the query submap and where the closure puts it."""
    error = np.linalg.inv(candidate.relative_pose) @ np.linalg.inv(candidate.match_pose) @ candidate.query_pose
    return float(np.linalg.norm(error[:2, 3]))


@dataclass
class _Held:
    candidate: Any
    query: int
    arrived: float
    support: int = 0
    published: bool = False


class ConsistencyFilter:
    """Holds verified closures until enough neighbours agree; `submit` returns the closures to publish now.

    Candidates are LoopCandidate-like: query_id, match_id, match_session, relative_pose, query_pose,
    match_pose, travelled (m between the visits; NaN across sessions) and latency_ms (raised by the time a
    closure waited). Not thread-safe (the worker owns it).
    """

    def __init__(self, config: ConsistencyConfig | None = None, clock: Callable[[], float] = time.perf_counter):
        self.config = config or ConsistencyConfig()
        self.clock = clock
        self._held: list[_Held] = []
        self.rejected = 0
        """Closures dropped because no neighbour agreed with them in time."""
        self.implausible = 0
        """Closures dropped because they asked odometry for a larger correction than its drift allows."""
        self.waits: collections.deque[tuple[int, int]] = collections.deque(maxlen=1000)
        """(query id of a published closure, query id whose closure let it through), the latest 1000."""

    def agree(self, a: Any, b: Any) -> bool:
        """Whether two closures close a consistent loop with odometry (same match session only)."""
        if a.query_id == b.query_id or a.match_session != b.match_session:
            return False
        t, r, length = loop_error(
            a.relative_pose, a.query_pose, a.match_pose, b.relative_pose, b.query_pose, b.match_pose
        )
        cfg = self.config
        return t <= cfg.max_translation + cfg.drift * length and r <= cfg.max_rotation

    def plausible(self, candidate: Any) -> bool:
        """Whether the correction a closure asks of odometry fits the drift budget (other sessions: always)."""
        cfg = self.config
        travelled = float(getattr(candidate, "travelled", math.nan))
        if cfg.mode == "off" or cfg.odometry_drift < 0 or not math.isfinite(travelled):
            return True
        return odometry_correction(candidate) <= cfg.odometry_slack + cfg.odometry_drift * abs(travelled)

    def submit(self, candidate: Any | None, query_id: int) -> list[Any]:
        """Record the outcome of query submap `query_id` (a verified closure or None); closures to publish now.

        An implausible closure (see `plausible`) is counted in `implausible` and treated as none; the pipeline
        checks `plausible` itself first, so that the next database hit can be verified instead.
        """
        if self.config.mode == "off":
            return [] if candidate is None else [candidate]
        if candidate is not None and not self.plausible(candidate):
            self.implausible += 1
            candidate = None
        now = self.clock()
        window = self.config.window
        out: list[Any] = []
        if candidate is not None:
            new = _Held(candidate, query_id, now)
            for held in self._held:
                if abs(held.query - query_id) <= window and self.agree(held.candidate, candidate):
                    held.support += 1
                    new.support += 1
            self._held.append(new)
            for held in self._held:
                if not held.published and held.support >= self.config.min_support:
                    held.published = True
                    held.candidate.latency_ms += (now - held.arrived) * 1000.0
                    self.waits.append((held.query, query_id))
                    out.append(held.candidate)
        kept = []
        for held in self._held:
            if query_id - held.query < window:
                kept.append(held)
            elif not held.published:
                self.rejected += 1
        self._held = kept
        return out

    @property
    def waiting(self) -> int:
        """Closures verified but not yet published."""
        return sum(not h.published for h in self._held)
