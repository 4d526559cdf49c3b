"""The values that flow through the pipeline: scans in, scan results and loop candidates out."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spherevlad_ros.core.jsonsafe import json_safe

_MATRICES = ("relative_pose", "covariance", "query_pose", "match_pose")


@dataclass
class Scan:
    """One LiDAR scan: header stamp (s), points (N, 3) float32 in the sensor frame, per-point times or None."""

    stamp: float
    points: np.ndarray
    times: np.ndarray | None = None
    frame_id: str = ""


@dataclass
class ScanResult:
    """Outcome of one scan: its pose (None when skipped), whether it was used, a warning kind, new submaps."""

    pose: np.ndarray | None
    accepted: bool
    warning: str | None
    new_submap_ids: list[int] = field(default_factory=list)
    pose_stamp: float | None = None
    """When the pose holds: the stamp plus the sweep time of the last point when deskewed (else the stamp)."""


@dataclass
class LoopCandidate:
    """A verified loop closure between two submaps.

    relative_pose is T_match_query (query submap frame -> match submap frame); covariance is 6x6 in the order
    x, y, z, roll, pitch, yaw; query_pose / match_pose are the submaps' T_world_submap (the match's in the
    map frame of its own session when it came from a loaded database). Stamps are the key scans' stamps.
    """

    query_id: int
    match_id: int
    query_stamp: float
    match_stamp: float
    descriptor_distance: float
    fitness: float
    rmse: float
    relative_pose: np.ndarray
    covariance: np.ndarray
    yaw: float
    query_pose: np.ndarray
    match_pose: np.ndarray
    verified: bool = True
    match_session: str = ""
    latency_ms: float = 0.0
    """Time from the submap's completion to this candidate, milliseconds (including any wait for consistency)."""
    constraint: float = float("nan")
    """Weakest horizontal constraint of the ICP alignment (VerificationResult.constraint)."""
    ambiguity: float = float("nan")
    """Fitness kept when the alignment slides along its weakest axis (VerificationResult.ambiguity)."""
    travelled: float = float("nan")
    """Metres travelled between the match and the query submap (NaN when the match is of another session)."""

    def to_dict(self, fields: tuple[str, ...] | None = None, *, flat: bool = False) -> dict[str, Any]:
        """JSON-ready dict of `fields` (all by default): matrices as nested lists (row-major flat lists when
        `flat`), NaN/Inf as None."""
        names = fields or tuple(f.name for f in dataclasses.fields(self))
        out: dict[str, Any] = {}
        for name in names:
            value = getattr(self, name)
            if name in _MATRICES:
                matrix = np.asarray(value, dtype=np.float64)
                value = matrix.reshape(-1).tolist() if flat else matrix.tolist()
            out[name] = value
        return json_safe(out)


@dataclass
class DatabaseEntry:
    """What is known about one stored submap besides its descriptor."""

    stamp: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    """T_world_submap (gravity aligned) in the map frame of its session."""
    frame: str = ""
    session: str = ""
    distance: float = 0.0
    """Travelled distance at the key pose (metres), for excluding recent submaps."""
    cloud: np.ndarray | None = field(default=None, repr=False)
    """Points (M, 3) float32 in the submap frame kept for verification (persisted), or None."""
    stamp_start: float = math.nan
    stamp_end: float = math.nan
    id: int = -1
    """-1 = assigned by `add`; a value >= the database's next id is kept (ids only ever increase)."""
    views: np.ndarray | None = field(default=None, repr=False)
    """Descriptors (V, dim) float32 of the submap's one-sided cuts (`matching.one_sided_queries`), searched as
    this entry too (persisted), or None."""
