"""What LIO-SAM's external loop input does with our `[t_query, t_match]` pairs, played offline.

The rules follow `mapOptmization.cpp` of LIO-SAM's ROS 2 branch (`loopInfoHandler`,
`detectLoopClosureExternal`, `loopClosureThread`, `saveFrame`):

- the subscription is best effort with depth 1: a pair that arrives before the callback took the previous one
  replaces it;
- the callback keeps the newest `buffer` (5) pairs;
- the loop thread wakes at `loopClosureFrequency` (1 Hz) and takes the oldest pair;
- a pair closer in time than `historyKeyframeSearchTimeDiff` (30 s) is discarded;
- `t_cur` goes to the first keyframe at or after it (the newest keyframe when none is), `t_prev` to the last
  keyframe at or before it (the first keyframe when none is); keyframes are the clouds that moved more than
  `surroundingkeyframeAddingDistThreshold` (1 m) or turned more than `surroundingkeyframeAddingAngleThreshold`
  (0.2 rad) from the previous keyframe, and only those made by the time the pair is taken count;
- a pair that maps to one keyframe twice, or whose current keyframe already has a loop, is discarded.

LIO-SAM then runs its own ICP between the two keyframes (fitness <= `historyKeyframeFitnessScore`); that step
needs its maps and is not played here, so `accepted` counts the pairs that reach it.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from spherevlad_ros.core.pacing import paced_times


@dataclass(frozen=True)
class LioSamParams:
    """LIO-SAM's defaults (config/params.yaml of its ROS 2 branch)."""

    time_diff: float = 30.0
    rate_hz: float = 1.0
    buffer: int = 5
    keyframe_distance: float = 1.0
    keyframe_angle: float = 0.2
    callback_s: float = 1e-3
    """A pair arriving sooner than this after the previous one finds it untaken (depth 1) and replaces it."""


@dataclass
class LioSamOutcome:
    """Pairs offered, the (current, previous) keyframe indices accepted, and why the others were discarded."""

    offered: int = 0
    accepted: list[tuple[int, int]] = field(default_factory=list)
    discarded: Counter = field(default_factory=Counter)


def keyframe_stamps(stamps: Sequence[float], poses: Sequence[np.ndarray], params: LioSamParams) -> np.ndarray:
    """Stamps of the clouds LIO-SAM keeps as keyframes (the first cloud, then each that moved or turned enough)."""
    kept: list[float] = []
    last: np.ndarray | None = None
    for stamp, pose in zip(stamps, poses, strict=True):
        pose = np.asarray(pose, dtype=np.float64)
        if last is not None:
            delta = np.linalg.inv(last) @ pose
            angles = np.abs(Rotation.from_matrix(delta[:3, :3]).as_euler("xyz"))
            if np.linalg.norm(delta[:3, 3]) < params.keyframe_distance and angles.max() < params.keyframe_angle:
                continue
        kept.append(float(stamp))
        last = pose
    return np.asarray(kept)


def play_loop_input(
    pairs: Sequence[tuple[float, float, float]],
    keyframes: np.ndarray,
    params: LioSamParams | None = None,
) -> LioSamOutcome:
    """Offer `(arrival, t_cur, t_prev)` pairs (arrival on the stamps' clock) to LIO-SAM's loop input."""
    params = params or LioSamParams()
    outcome = LioSamOutcome(offered=len(pairs))
    arrivals = sorted(pairs, key=lambda p: p[0])
    if not arrivals:
        return outcome
    delivered: list[tuple[float, float, float]] = []
    for pair in arrivals:
        if delivered and pair[0] - delivered[-1][0] < params.callback_s:
            delivered.pop()
            outcome.discarded["replaced_depth_1"] += 1
        delivered.append(pair)
    buffer: deque[tuple[float, float]] = deque()
    period = 1.0 / params.rate_hz
    tick = delivered[0][0]
    used: set[int] = set()
    i = 0
    while i < len(delivered) or buffer:
        tick += period
        while i < len(delivered) and delivered[i][0] <= tick:
            buffer.append(delivered[i][1:])
            i += 1
            while len(buffer) > params.buffer:
                buffer.popleft()
                outcome.discarded["buffer_overflow"] += 1
        if not buffer:
            continue
        t_cur, t_prev = buffer.popleft()
        reason = _check(t_cur, t_prev, keyframes[keyframes <= tick], used, params)
        if isinstance(reason, str):
            outcome.discarded[reason] += 1
        else:
            used.add(reason[0])
            outcome.accepted.append(reason)
    return outcome


def _check(
    t_cur: float, t_prev: float, keys: np.ndarray, used: set[int], params: LioSamParams
) -> str | tuple[int, int]:
    """detectLoopClosureExternal: the keyframe pair, or why the pair is discarded."""
    if abs(t_cur - t_prev) < params.time_diff:
        return "time_diff"
    if len(keys) < 2:
        return "too_few_keyframes"
    after = np.flatnonzero(keys >= t_cur)
    key_cur = int(after[0]) if len(after) else len(keys) - 1
    before = np.flatnonzero(keys <= t_prev)
    key_pre = int(before[-1]) if len(before) else 0
    if key_cur == key_pre:
        return "same_keyframe"
    if key_cur in used:
        return "keyframe_has_loop"
    return key_cur, key_pre


def lio_sam_summary(
    candidates: Sequence, stamps: np.ndarray, poses: np.ndarray, interval: float = 1.0, latency: float = 0.3
) -> dict[str, object]:
    """How many of a replay's closures LIO-SAM's loop input would take, keyframes from ground-truth `poses`.

    Each pair is taken as ready `latency` s after its query stamp and published `interval` s apart at least
    (`lio_loop.min_interval` of config/lio_sam.yaml).
    """
    params = LioSamParams()
    ok = np.isfinite(poses).all(axis=(1, 2))
    keys = keyframe_stamps(np.asarray(stamps)[ok], poses[ok], params)
    ordered = sorted(candidates, key=lambda c: c.query_stamp)
    ready = [c.query_stamp + latency for c in ordered]
    pairs = [(t, c.query_stamp, c.match_stamp) for t, c in zip(paced_times(ready, interval), ordered, strict=True)]
    outcome = play_loop_input(pairs, keys, params)
    return {"offered": outcome.offered, "accepted": len(outcome.accepted), "discarded": dict(outcome.discarded)}
