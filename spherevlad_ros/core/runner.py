"""The threaded runner in front of the pipeline, shared by the node and the offline replay.

The caller's thread (the subscription callback, or the replay's bag loop) hands over each cloud: the one
`InputGuard` checks its header, the cloud is converted and limited in size, and it joins a bounded intake
queue. One processing thread takes scans from the queue and runs the pipeline's scan stage (`process_scan`:
odometry and submaps); the pipeline's worker thread (`ThreadedPipeline`, core/worker.py) encodes and matches.
Live, a full queue drops its oldest scan (counted); offline (`block_when_full`) the caller waits for room, so no
scan is lost.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from spherevlad_ros.core.config import InputConfig, WorkerConfig
from spherevlad_ros.core.guard import HeaderCheck, InputGuard, IntakeNote, Rejected
from spherevlad_ros.core.pipeline import PlaceRecognitionPipeline
from spherevlad_ros.core.types import Scan, ScanResult
from spherevlad_ros.core.worker import ThreadedPipeline

Warn = Callable[[str, str], Any]


def apply_switch_interval(config: WorkerConfig) -> None:
    """Set the process's thread switch interval from `config` (0 leaves it alone); see WorkerConfig."""
    if config.switch_interval > 0:
        sys.setswitchinterval(config.switch_interval)


class IntakeQueue:
    """Bounded FIFO of scans between the caller's thread and the processing thread.

    When full, `put` drops the oldest waiting scan (counted) or, with `block`, waits for room.
    """

    def __init__(self, maxsize: int):
        self._items: collections.deque[Scan] = collections.deque()
        self.maxsize = int(maxsize)
        self._cond = threading.Condition()
        self.dropped = 0
        self.max_depth = 0

    def put(self, item: Scan, block: bool = False) -> Scan | None:
        """Enqueue; returns the dropped oldest item when the queue was full (never with `block`)."""
        with self._cond:
            while block and len(self._items) >= self.maxsize:
                self._cond.wait(0.5)
            dropped = None
            if len(self._items) >= self.maxsize:
                dropped = self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.max_depth = max(self.max_depth, len(self._items))
            self._cond.notify_all()
            return dropped

    def get(self) -> Scan | None:
        """Oldest item, or None when there is none (no waiting: `wait_for_item` waits)."""
        with self._cond:
            item = self._items.popleft() if self._items else None
            self._cond.notify_all()
            return item

    def wait_for_item(self, timeout: float) -> None:
        """Block until an item is queued, `wake` is called or `timeout` seconds pass."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)

    def clear(self) -> int:
        with self._cond:
            n = len(self._items)
            self._items.clear()
            self._cond.notify_all()
            return n

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


def warning_kind(text: str) -> str:
    """Counter name for a pipeline warning: the pipeline reports kinds ("times_constant", "too_few_points")."""
    kind = text.strip().split(":")[0].strip()
    if kind and len(kind) <= 60 and kind.replace("_", "").replace(".", "").isalnum():
        return f"pipeline.{kind}"
    return "pipeline.other"


class ScanRunner:
    """Guard, intake queue and processing thread in front of `pipeline` (see the module docstring).

    `warn(kind, message)` receives every rejected cloud, note and pipeline warning (a WarningCounter's `warn`);
    `on_result(scan, result)` is called from the processing thread after each scan; `on_reset()` from the
    caller's thread after a reset on a backwards time jump (`InputConfig.reset_on_time_jump`). `lock` serialises the
    pipeline between the processing thread and services (save, load, reset). The runner sets the thread switch
    interval of `worker` for the process (its two threads and the pipeline's worker share one interpreter).
    """

    def __init__(
        self,
        pipeline: PlaceRecognitionPipeline | ThreadedPipeline,
        config: InputConfig,
        warn: Warn,
        on_result: Callable[[Scan, ScanResult], None] | None = None,
        *,
        block_when_full: bool = False,
        worker: WorkerConfig | None = None,
        on_reset: Callable[[], None] | None = None,
    ) -> None:
        self.pipeline = pipeline
        self.guard = InputGuard(config)
        self.reset_on_time_jump = float(config.reset_on_time_jump)
        self.on_reset = on_reset
        self.time_jump_resets = 0
        self.queue = IntakeQueue(config.queue_size)
        self.warn = warn
        self.on_result = on_result
        self.block_when_full = block_when_full
        self.lock = threading.RLock()
        self.submitted = 0
        self.rejected = 0
        self.scans_processed = 0
        self.process_ms = 0.0
        self.last_stamp = 0.0
        self._busy = False
        self._idle = threading.Condition()
        apply_switch_interval(worker or WorkerConfig())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="spherevlad-processing", daemon=True)
        self._thread.start()

    def submit(
        self, header: Callable[[], tuple[float, str]], convert: Callable[[], tuple[Scan, list[IntakeNote]]]
    ) -> bool:
        """Check a cloud's header, convert it, limit its size and queue it; False when it was rejected.

        `header()` gives (stamp, frame_id) and `convert()` the scan and notes (io.pointcloud.cloud_header and
        message_to_scan for a PointCloud2); either may raise Rejected. Never raises on bad input.
        """
        self.submitted += 1
        try:
            stamp, frame_id = header()
            checked = self._check_header(stamp, frame_id)
            scan, more = convert()
            scan, limited = self.guard.limit(scan)
            notes = self.guard.commit(checked) + more + ([limited] if limited is not None else [])
        except Rejected as rej:
            self.rejected += 1
            self.warn(rej.kind, str(rej))
            return False
        for note in notes:
            self.warn(note.kind, note.message)
        dropped = self.queue.put(scan, block=self.block_when_full)
        if dropped is not None:
            self.warn(
                "intake_dropped",
                f"processing is behind: dropped the waiting cloud of stamp {dropped.stamp:.3f} "
                f"(input.queue_size = {self.queue.maxsize})",
            )
        return True

    def _check_header(self, stamp: float, frame_id: str) -> HeaderCheck:
        """The guard's verdict; with `reset_on_time_jump`, a stamp that far back resets first and is then judged
        afresh (a cloud behind a single far-ahead stamp is the guard's outlier case and is not rejected here)."""
        try:
            return self.guard.check_header(stamp, frame_id)
        except Rejected as rej:
            last = self.guard.stamps.last_stamp
            if rej.kind != "stamp_backwards" or self.reset_on_time_jump <= 0 or last is None:
                raise
            if last - float(stamp) < self.reset_on_time_jump:
                raise
        with self.lock:
            waiting = self.reset()
            self.time_jump_resets += 1
            if self.on_reset is not None:
                self.on_reset()
        self.warn(
            "time_jump_reset",
            f"header stamp {float(stamp):.6f} is {last - float(stamp):.3f} s before the previous cloud's "
            f"(input.reset_on_time_jump = {self.reset_on_time_jump:g}): reset, {waiting} waiting clouds dropped",
        )
        return self.guard.check_header(stamp, frame_id)

    def _loop(self) -> None:
        while not self._stop.is_set():
            # wait outside the idle lock: holding it while blocked would starve `wait_idle` of it
            self.queue.wait_for_item(0.1)
            with self._idle:
                scan = self.queue.get()
                self._busy = scan is not None
            if scan is None:
                continue
            start = time.perf_counter()
            try:
                self._process(scan)
            finally:
                self.process_ms = (time.perf_counter() - start) * 1e3
                with self._idle:
                    self._busy = False
                    self._idle.notify_all()

    def _process(self, scan: Scan) -> None:
        with self.lock:
            result = self.pipeline.process_scan(scan)  # never raises
        self.scans_processed += 1
        self.last_stamp = scan.stamp
        if result.warning:
            what = "cloud skipped" if not result.accepted else "cloud used"
            self.warn(
                warning_kind(result.warning),
                f"pipeline: {result.warning} ({what}, stamp {scan.stamp:.3f}, {len(scan.points)} points)",
            )
        if self.on_result is not None:
            try:
                self.on_result(scan, result)
            except Exception as exc:  # a consumer's bug (publishing, bookkeeping) must not stop the thread
                self.warn("internal_error", f"processing a result failed: {type(exc).__name__}: {exc}")

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until every queued scan went through the pipeline's odometry; False on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._idle:
            while len(self.queue) or self._busy:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._idle.wait(0.05 if remaining is None else min(remaining, 0.05))
        return True

    def reset(self) -> int:
        """Forget the waiting scans, the guard's frame and stamps, and the pipeline's session; returns how many
        scans were waiting."""
        with self.lock:
            waiting = self.queue.clear()
            self.pipeline.reset()
            self.guard.reset()
        return waiting

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def stats(self) -> dict[str, float | int]:
        """The runner's counters (the node's /diagnostics names)."""
        stamps = self.guard.stamps
        return {
            "scans_processed": self.scans_processed,
            "rejected": self.rejected,
            "intake_dropped": self.queue.dropped,
            "intake_queue_depth": len(self.queue),
            "intake_queue_max_depth": self.queue.max_depth,
            "stamp_gaps": stamps.gaps,
            "frames_missing_estimate": stamps.missing,
            "max_stamp_gap_s": stamps.max_gap,
            "stamp_jumps": stamps.jumps,
            "stamp_outliers": stamps.outliers,
            "time_jump_resets": self.time_jump_resets,
            "process_ms_last": self.process_ms,
        }

    def close(self, timeout: float = 10.0) -> None:
        """Stop the processing thread (the scans still waiting are not processed). Idempotent."""
        self._stop.set()
        self.queue.wake()
        self._thread.join(timeout)
