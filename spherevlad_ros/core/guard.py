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


@dataclass
class HeaderCheck:
    """What `InputGuard.check_header` decided, for `InputGuard.commit`."""

    stamp: float
    frame_id: str
    verdict: str
    notes: list[IntakeNote]


class StampGuard:
    """Rejects clouds whose stamp repeats or goes backwards, and counts gaps in the stamp sequence.

    A gap is an interval longer than `gap_factor` times the median of the recent intervals: messages lost before
    the node (DDS history overflow, network). The missing count is estimated from the gap length; a gap of more
    than `max_missing` periods is a jump of the clock or a paused sensor, not a loss, and is counted in `jumps`
    instead. A stamp far ahead of the stream (one cloud stamped years ahead) is detected by the clouds that follow:
    when `recover_after` consecutive well-formed clouds have increasing stamps between the stamp before the jump
    and the jump itself, the jump was an outlier; the guard goes back to the stream (counted in `outliers`).

    `inspect(stamp)` decides without changing any state; `commit(stamp, verdict)` records an accepted cloud. A
    cloud rejected for any reason between the two never changes the guard. `check` does both.
    """

    def __init__(self, gap_factor: float = 1.8, window: int = 50, recover_after: int = 3, max_missing: int = 1000):
        self.gap_factor = float(gap_factor)
        self.recover_after = int(recover_after)
        self.max_missing = int(max_missing)
        self._intervals: collections.deque[float] = collections.deque(maxlen=window)
        self.last_stamp: float | None = None
        self.gaps = 0
        self.missing = 0
        self.max_gap = 0.0
        self.jumps = 0
        self.outliers = 0
        self._jump: _Jump | None = None
        self._behind: list[float] = []

    def inspect(self, stamp: float) -> str:
        """ "ok", "behind" (behind a jump: evidence that the jump was an outlier) or "recover"; raises Rejected."""
        if not math.isfinite(stamp):
            raise Rejected("bad_stamp", f"header stamp {stamp} is not finite")
        last = self.last_stamp
        if last is None or stamp > last:
            return "ok"
        if stamp == last:
            raise Rejected("stamp_repeated", f"header stamp {stamp:.6f} repeats the previous cloud's; dropped")
        jump = self._jump
        if jump is not None and stamp > jump.before and (not self._behind or stamp > self._behind[-1]):
            return "recover" if len(self._behind) + 1 >= self.recover_after else "behind"
        raise Rejected(
            "stamp_backwards",
            f"header stamp {stamp:.6f} is {last - stamp:.3f} s before the previous cloud's; dropped "
            "(call ~/reset after restarting a bag)",
        )

    def commit(self, stamp: float, verdict: str) -> str | None:
        """Record a well-formed cloud that `inspect` judged; a note on recovery from an outlier.

        Raises Rejected("stamp_backwards") for a cloud behind a jump that is not yet taken as an outlier.
        """
        if verdict == "behind":
            self._behind.append(stamp)
            last = self.last_stamp if self.last_stamp is not None else stamp
            raise Rejected(
                "stamp_backwards",
                f"header stamp {stamp:.6f} is {last - stamp:.3f} s before the previous cloud's; dropped "
                f"({len(self._behind)} of {self.recover_after} clouds after a stamp jump: then the jump is taken as "
                "an outlier)",
            )
        if verdict == "recover":
            jump = self._jump
            assert jump is not None
            self.gaps -= jump.gaps
            self.missing -= jump.missing
            self.jumps -= jump.jumps
            self.max_gap = jump.max_gap
            if jump.appended and self._intervals:
                self._intervals.pop()
            self.outliers += 1
            skipped = len(self._behind)
            self._jump, self._behind = None, []
            outlier = self.last_stamp
            self.last_stamp = stamp
            return (
                f"stamp {outlier:.6f} was an outlier ahead of the stream: back to the stream at {stamp:.6f} "
                f"({skipped} clouds dropped meanwhile)"
            )
        last = self.last_stamp
        self._behind = []
        if last is None:
            self._jump = _Jump(-math.inf, 0, 0, 0, self.max_gap, False)  # the first stamp may be the outlier
        else:
            dt = stamp - last
            jump = _Jump(last, 0, 0, 0, self.max_gap, False)
            if len(self._intervals) >= 5:
                period = statistics.median(self._intervals)
                if period > 0 and dt > self.gap_factor * period:
                    lost = max(1, round(dt / period) - 1)
                    if lost > self.max_missing:
                        jump.jumps = 1
                    else:
                        jump.gaps, jump.missing = 1, lost
                        self.max_gap = max(self.max_gap, dt)
                    self.gaps += jump.gaps
                    self.missing += jump.missing
                    self.jumps += jump.jumps
                    self._jump = jump
                else:
                    self._jump = None
                    self._intervals.append(dt)
            else:
                jump.appended = True
                self._jump = jump  # no rate known yet: any step may be an outlier
                self._intervals.append(dt)
        self.last_stamp = stamp
        return None

    def check(self, stamp: float) -> str | None:
        """Accept `stamp` (and update the gap counters) or raise Rejected; `inspect` and `commit` in one."""
        return self.commit(stamp, self.inspect(stamp))

    def reset(self) -> None:
        self._intervals.clear()
        self.last_stamp = None
        self._jump, self._behind = None, []


@dataclass
class _Jump:
    """The accepted step that may be an outlier, with what it added to the counters (undone on recovery)."""

    before: float
    gaps: int
    missing: int
    jumps: int
    max_gap: float
    appended: bool


class FrameGuard:
    """Remembers the first frame_id and flags clouds from another frame (`policy` "drop" or "accept")."""

    def __init__(self, policy: str = "drop"):
        self.policy = policy
        self.frame_id: str | None = None

    def check(self, frame_id: str) -> IntakeNote | None:
        """`inspect` and `commit` in one."""
        note = self.inspect(frame_id)
        self.commit(frame_id)
        return note

    def inspect(self, frame_id: str) -> IntakeNote | None:
        """A note (policy accept) or None; raises Rejected (policy drop). Remembers nothing: see `commit`."""
        if self.frame_id is None:
            return None
        if frame_id == self.frame_id:
            return None
        message = f"cloud frame_id {frame_id!r} differs from the first one seen, {self.frame_id!r}"
        if self.policy == "drop":
            raise Rejected("frame_id_changed", message + "; dropped (~/reset to accept a new frame)")
        return IntakeNote("frame_id_changed", message + "; accepted (input.frame_id_change = accept)")

    def commit(self, frame_id: str) -> None:
        """Remember the first frame of a cloud that was accepted."""
        if self.frame_id is None:
            self.frame_id = frame_id

    def reset(self) -> None:
        self.frame_id = None


class InputGuard:
    """Frame, stamp and size rules of `InputConfig`, applied in that order (see the module docstring)."""

    def __init__(self, config: InputConfig | None = None) -> None:
        config = config or InputConfig()
        self.max_points = int(config.max_points)
        self.frames = FrameGuard(config.frame_id_change)
        self.stamps = StampGuard(config.gap_factor)

    def check_header(self, stamp: float, frame_id: str) -> HeaderCheck:
        """Judge a cloud's header without remembering anything, or raise Rejected; `commit` it once the cloud is
        known to be usable, so a rejected cloud never changes the guard."""
        note = self.frames.inspect(str(frame_id))
        stamp = float(stamp)
        return HeaderCheck(stamp, str(frame_id), self.stamps.inspect(stamp), [note] if note is not None else [])

    def commit(self, header: HeaderCheck) -> list[IntakeNote]:
        """Remember the frame and stamp of a usable cloud; its notes. Raises Rejected for a cloud behind a stamp
        jump (see StampGuard)."""
        recovered = self.stamps.commit(header.stamp, header.verdict)
        self.frames.commit(header.frame_id)
        return header.notes + ([IntakeNote("stamp_outlier", recovered)] if recovered else [])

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
