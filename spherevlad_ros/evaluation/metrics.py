"""Recall@N (N = 1..max_n) and Recall@1% of a retrieval, from descriptor distances and ground-truth positives.

A query counts only when the database holds at least one true match for it (a place within the success
radius); it is correct at N when one of its N nearest database entries is a true match. Recall@1% uses
N = max(1, round(M / 100)) for a database of M (available) entries, as in PointNetVLAD and the SphereVLAD
papers. Entries a query may not match (its own recent past in a single-session drive) carry distance +inf
and count neither for ranking nor for M.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAX_N = 25


def horizontal_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(Q, M) x-y distances between positions a (Q, >=2) and b (M, >=2), metres."""
    a, b = np.asarray(a, np.float64)[:, :2], np.asarray(b, np.float64)[:, :2]
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))


def positives_within(query_positions: np.ndarray, db_positions: np.ndarray, radius: float) -> np.ndarray:
    """(Q, M) bool: database entries within `radius` metres (horizontal distance) of each query."""
    return horizontal_distances(query_positions, db_positions) <= radius


def one_percent_n(database_size: int | np.ndarray) -> np.ndarray | int:
    """N of Recall@1%: max(1, round(M / 100))."""
    m = np.asarray(database_size)
    n = np.maximum(1, np.round(m / 100.0)).astype(np.int64)
    return int(n) if n.ndim == 0 else n


@dataclass
class RecallResult:
    """Recall of one descriptor on one set of queries."""

    recall: np.ndarray
    """(max_n,) fraction of evaluated queries with a true match among their N nearest, N = 1..max_n."""
    recall_1pct: float
    num_queries: int
    """Queries evaluated (those with at least one true match in the database)."""
    num_without_match: int
    """Queries skipped because the database holds no true match for them."""
    database_size: int
    first_correct_rank: np.ndarray = field(repr=False)
    """(num_queries,) 0-based rank of the first true match (a large value when none is reachable)."""

    @property
    def recall_at_1(self) -> float:
        return float(self.recall[0]) if len(self.recall) else float("nan")

    def to_dict(self) -> dict[str, float | int | list[float]]:
        return {
            "recall_at_1": self.recall_at_1,
            "recall_1pct": self.recall_1pct,
            "recall": [float(r) for r in self.recall],
            "queries": self.num_queries,
            "queries_without_match": self.num_without_match,
            "database_size": self.database_size,
        }


def first_correct_ranks(distances: np.ndarray, positives: np.ndarray) -> np.ndarray:
    """(Q,) 0-based rank of the nearest true match of each query (ties broken by database order).

    Ranks are counted among finite distances only; a query whose true matches are all at +inf gets M.
    """
    d = np.asarray(distances, dtype=np.float64)
    pos = np.asarray(positives, dtype=bool)
    if d.shape != pos.shape or d.ndim != 2:
        raise ValueError(f"distances {d.shape} and positives {pos.shape} must be the same (Q, M) shape")
    q, m = d.shape
    if m == 0:
        return np.zeros(q, np.int64)
    usable = pos & np.isfinite(d)
    best = np.where(usable, d, np.inf).min(axis=1)
    first_index = np.argmax(usable & (d == best[:, None]), axis=1)
    # Entries strictly closer than the best true match, plus equal ones earlier in database order.
    closer = (d < best[:, None]).sum(axis=1)
    earlier_ties = ((d == best[:, None]) & (np.arange(m)[None, :] < first_index[:, None])).sum(axis=1)
    ranks = closer + earlier_ties
    return np.where(usable.any(axis=1), ranks, m).astype(np.int64)


def recall_from_distances(distances: np.ndarray, positives: np.ndarray, max_n: int = MAX_N) -> RecallResult:
    """Recall@1..max_n and Recall@1% from (Q, M) distances (+inf = not allowed) and (Q, M) true matches."""
    d = np.asarray(distances, dtype=np.float64)
    pos = np.asarray(positives, dtype=bool)
    if d.ndim != 2 or d.shape != pos.shape:
        raise ValueError(f"distances {d.shape} and positives {pos.shape} must be the same (Q, M) shape")
    if np.isnan(d).any():
        raise ValueError("distances contain NaN")
    has_match = (pos & np.isfinite(d)).any(axis=1)
    d, pos = d[has_match], pos[has_match]
    ranks = first_correct_ranks(d, pos)
    available = np.isfinite(d).sum(axis=1)
    if len(ranks) == 0:
        recall = np.full(max_n, np.nan)
        r1pct = float("nan")
    else:
        recall = np.array([(ranks < n).mean() for n in range(1, max_n + 1)])
        r1pct = float((ranks < one_percent_n(available)).mean())
    return RecallResult(
        recall=recall,
        recall_1pct=r1pct,
        num_queries=int(has_match.sum()),
        num_without_match=int((~has_match).sum()),
        database_size=int(distances.shape[1]) if np.ndim(distances) == 2 else 0,
        first_correct_rank=ranks,
    )


def chance_recall(n: int, positives: int, database_size: int) -> float:
    """Recall@n of a uniformly random ranking with `positives` true matches among `database_size` entries."""
    if positives <= 0:
        return 0.0
    if n >= database_size - positives + 1:
        return 1.0
    # 1 - P(no true match in the first n) = 1 - prod_{i<n} (M - P - i) / (M - i)
    i = np.arange(n)
    return float(1.0 - np.prod((database_size - positives - i) / (database_size - i)))
