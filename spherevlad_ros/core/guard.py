"""The one input guard: what the node and the replay check before a scan reaches the pipeline.

ROS-free, so it is unit-tested without DDS. Each rejected cloud has a kind (for the counted, rate-limited
warning) and a message naming the problem; rules and kinds are documented in docs/node.md ("Bad input").
"""

from __future__ import annotations

import collections
import dataclasses
import math
import statistics
from dataclasses import dataclass

import numpy as np

from spherevlad_ros.core.config import InputConfig
from spherevlad_ros.core.types import Scan


class Rejected(Exception):
    """A cloud that is not passed on; `kind` names the counter, the message says why."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass
class IntakeNote:
    """A non-fatal remark about an accepted cloud (decimated, times dropped, ...)."""

    kind: str
    message: str


class StampGuard:
    """Rejects clouds whose stamp repeats or goes backwards, and counts gaps in the stamp sequence.

    A gap is an interval longer than `gap_factor` times the median of the recent intervals: messages lost before
    the node (DDS history overflow, network). The missing count is estimated from the gap length.
    """

    def __init__(self, gap_factor: float = 1.8, window: int = 50):
        self.gap_factor = float(gap_factor)
        self._intervals: collections.deque[float] = collections.deque(maxlen=window)
        self.last_stamp: float | None = None
        self.gaps = 0
        self.missing = 0
        self.max_gap = 0.0

    def check(self, stamp: float) -> None:
        """Accept `stamp` (and update the gap counters) or raise Rejected."""
        if not math.isfinite(stamp):
            raise Rejected("bad_stamp", f"header stamp {stamp} is not finite")
        last = self.last_stamp
        if last is not None:
            if stamp == last:
                raise Rejected("stamp_repeated", f"header stamp {stamp:.6f} repeats the previous cloud's; dropped")
            if stamp < last:
                raise Rejected(
                    "stamp_backwards",
                    f"header stamp {stamp:.6f} is {last - stamp:.3f} s before the previous cloud's; dropped "
                    "(call ~/reset after restarting a bag)",
                )
            dt = stamp - last
            if len(self._intervals) >= 5:
                period = statistics.median(self._intervals)
                if period > 0 and dt > self.gap_factor * period:
                    self.gaps += 1
                    self.missing += max(1, round(dt / period) - 1)
                    self.max_gap = max(self.max_gap, dt)
            self._intervals.append(dt)
        self.last_stamp = stamp

    def reset(self) -> None:
        self._intervals.clear()
        self.last_stamp = None


class FrameGuard:
    """Remembers the first frame_id and flags clouds from another frame (`policy` "drop" or "accept")."""

    def __init__(self, policy: str = "drop"):
        self.policy = policy
        self.frame_id: str | None = None

    def check(self, frame_id: str) -> IntakeNote | None:
        if self.frame_id is None:
            self.frame_id = frame_id
            return None
        if frame_id == self.frame_id:
            return None
        message = f"cloud frame_id {frame_id!r} differs from the first one seen, {self.frame_id!r}"
        if self.policy == "drop":
            raise Rejected("frame_id_changed", message + "; dropped (~/reset to accept a new frame)")
        return IntakeNote("frame_id_changed", message + "; accepted (input.frame_id_change = accept)")

    def reset(self) -> None:
        self.frame_id = None


class InputGuard:
    """Frame, stamp and size rules of `InputConfig`, applied in that order (see the module docstring)."""

    def __init__(self, config: InputConfig | None = None) -> None:
        config = config or InputConfig()
        self.max_points = int(config.max_points)
        self.frames = FrameGuard(config.frame_id_change)
        self.stamps = StampGuard(config.gap_factor)

    def check_header(self, stamp: float, frame_id: str) -> list[IntakeNote]:
        """Accept a cloud's header (remembering its frame and stamp) or raise Rejected; notes for accepted ones."""
        note = self.frames.check(str(frame_id))
        self.stamps.check(float(stamp))
        return [note] if note is not None else []

    def limit(self, scan: Scan) -> tuple[Scan, IntakeNote | None]:
        """`scan` decimated (every k-th point) to at most `max_points`, with a note when it was."""
        n = len(scan.points)
        if n <= self.max_points:
            return scan, None
        step = math.ceil(n / self.max_points)
        times = None if scan.times is None else np.ascontiguousarray(scan.times[::step])
        thinned = dataclasses.replace(scan, points=np.ascontiguousarray(scan.points[::step]), times=times)
        note = IntakeNote("cloud_decimated", f"cloud of {n} points decimated by {step} to {len(thinned.points)}")
        return thinned, note

    def reset(self) -> None:
        """Forget the frame and the last stamp (after ~/reset or a restarted bag)."""
        self.frames.reset()
        self.stamps.reset()
