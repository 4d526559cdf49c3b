"""Everything between a PointCloud2 arriving and the pipeline seeing it: checks, conversion, a bounded queue.

ROS-free (duck-typed messages) so it is unit-tested without DDS. Each rejected cloud has a kind (for the counted,
rate-limited warning) and a message naming the problem.
"""

from __future__ import annotations

import collections
import math
import statistics
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from spherevlad_ros.errors import PointCloudError
from spherevlad_ros.pipeline.pipeline import Scan
from spherevlad_ros.pointcloud import read_cloud


class Rejected(Exception):
    """A cloud the node does not pass on; `kind` names the counter, the message says why."""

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


def message_to_scan(msg: Any, max_points: int) -> tuple[Scan, list[IntakeNote]]:
    """Convert a PointCloud2 to a pipeline Scan (non-finite points removed, decimated above max_points).

    Raises Rejected("bad_cloud" | "empty_cloud", ...) for clouds that cannot be used.
    """
    notes: list[IntakeNote] = []
    try:
        cloud = read_cloud(msg, remove_nonfinite=True)
    except PointCloudError as exc:
        kind = "empty_cloud" if "zero points" in str(exc) or "no finite point" in str(exc) else "bad_cloud"
        raise Rejected(kind, f"unusable PointCloud2: {exc}") from exc
    except (AttributeError, TypeError, ValueError, OverflowError, MemoryError) as exc:
        raise Rejected("bad_cloud", f"unusable PointCloud2: {type(exc).__name__}: {exc}") from exc
    xyz, times = cloud.xyz, cloud.times
    if cloud.num_removed:
        notes.append(IntakeNote("nonfinite_points", f"{cloud.num_removed} points with NaN/Inf coordinates removed"))
    for text in cloud.warnings:
        notes.append(IntakeNote("point_times", text))
    n = xyz.shape[0]  # read_cloud raised if no finite point is left
    if n > max_points:
        step = math.ceil(n / max_points)
        xyz = xyz[::step]
        times = None if times is None else times[::step]
        notes.append(IntakeNote("cloud_decimated", f"cloud of {n} points decimated by {step} to {xyz.shape[0]}"))
    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    return Scan(stamp=cloud.stamp, points=xyz, times=times, frame_id=cloud.frame_id), notes


class IntakeQueue:
    """Bounded FIFO of scans between the subscription callback and the processing thread.

    When full, the oldest waiting scan is dropped (counted): under overload the node keeps up with the newest
    data and its memory stays bounded.
    """

    def __init__(self, maxsize: int):
        self._items: collections.deque[Scan] = collections.deque()
        self._maxsize = int(maxsize)
        self._cond = threading.Condition()
        self.dropped = 0
        self.max_depth = 0

    def put(self, item: Scan) -> Scan | None:
        """Enqueue; returns the dropped oldest item when the queue was full."""
        with self._cond:
            dropped = None
            if len(self._items) >= self._maxsize:
                dropped = self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.max_depth = max(self.max_depth, len(self._items))
            self._cond.notify()
            return dropped

    def get(self, timeout: float) -> Scan | None:
        """Oldest item, or None after `timeout` seconds."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def clear(self) -> int:
        with self._cond:
            n = len(self._items)
            self._items.clear()
            return n

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)
