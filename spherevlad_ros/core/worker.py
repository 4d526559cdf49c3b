"""The pipeline with its submap stage on a worker thread, behind a bounded queue: what the node and the replay run.

The caller's thread (the `ScanRunner`'s processing thread) runs the scan stage, odometry and submaps
(`PlaceRecognitionPipeline.add_scan`); every completed submap joins a bounded queue and one worker thread runs the
submap stage on it (`add_submap`: encode, match, verify, store), reporting closures through the pipeline's
`on_candidate` from that thread. When the queue is full the oldest waiting submap is dropped (counted), or with
`worker.block_when_full` the caller waits for room. Services (save, load, reset) may come from any thread.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.pipeline import PlaceRecognitionPipeline
from spherevlad_ros.core.submaps import PendingSubmap
from spherevlad_ros.core.types import LoopCandidate, Scan, ScanResult


@dataclass
class _Job:
    submap: PendingSubmap
    enqueued: float


class ThreadedPipeline:
    """`pipeline` with its submap stage on the thread "spherevlad-worker" (see the module docstring)."""

    def __init__(self, pipeline: PlaceRecognitionPipeline) -> None:
        self.pipeline = pipeline
        self._scan_lock = threading.Lock()  # the scan stage: one scan at a time, never during reset/load
        self._cv = threading.Condition(threading.Lock())  # the queue
        self._queue: collections.deque[_Job] = collections.deque()
        self._busy = False
        self._closed = False
        self._dropped = 0
        self._thread = threading.Thread(target=self._run, name="spherevlad-worker", daemon=True)
        self._thread.start()

    @property
    def config(self) -> PipelineConfig:
        return self.pipeline.config

    @property
    def trained(self) -> bool:
        return self.pipeline.trained

    # ------------------------------------------------------------------ scans (calling thread)
    def process_scan(self, scan: Scan) -> ScanResult:
        """The scan stage for one scan; its completed submaps are queued. Never raises on bad data."""
        with self._scan_lock:
            result, completed = self.pipeline.add_scan(scan)
            for submap in completed:
                self._enqueue(submap)
        return result

    def flush(self) -> list[int]:
        """Complete the pending submaps (end of a bag) and queue them; returns their ids."""
        with self._scan_lock:
            completed = self.pipeline.complete_submaps()
            for submap in completed:
                self._enqueue(submap)
        return [s.id for s in completed]

    def _enqueue(self, submap: PendingSubmap) -> None:
        worker = self.pipeline.config.worker
        with self._cv:
            if worker.block_when_full:
                while len(self._queue) >= worker.queue_size and not self._closed:
                    self._cv.wait(0.5)
            if len(self._queue) >= worker.queue_size:
                self._queue.popleft()
                self._dropped += 1
                self.pipeline.count_warning("submap_queue_full")
                self.pipeline.log.warning("encoding queue full: dropped the oldest waiting submap")
            self._queue.append(_Job(submap, time.perf_counter()))
            self._cv.notify_all()

    # ------------------------------------------------------------------ worker thread
    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                job = self._queue.popleft()
                worker = self.pipeline.config.worker
                # a quarter of the queue waiting (one submap at the default 4): this one skips its shifted centres
                # (four encodings); half of it: its one-sided cuts too (two more), to catch up before the queue
                # drops submaps
                waiting = 0 if worker.block_when_full else len(self._queue)
                behind = waiting >= max(1, worker.queue_size // 2)
                hurry = waiting >= max(1, worker.queue_size // 4)
                self._busy = True
                self._cv.notify_all()  # a producer may be waiting for room
            try:
                self.pipeline.add_submap(job.submap, job.enqueued, one_sided=not behind, shifted=not hurry)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    # ------------------------------------------------------------------ queries and services
    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until every queued submap is processed; False on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while self._queue or self._busy:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._cv.wait(remaining)
        return True

    def candidates(self) -> list[LoopCandidate]:
        """All loop candidates accepted so far (this session)."""
        return self.pipeline.candidates()

    def submap_poses(self) -> list[tuple[int, float, np.ndarray]]:
        """(id, stamp, T_world_submap) of this session's submaps, in order."""
        return self.pipeline.submap_poses()

    def stats(self) -> dict[str, float | int | str]:
        """The pipeline's counters, with the queue's (`submaps_dropped`, `queue_depth`)."""
        out = self.pipeline.stats()
        with self._cv:
            out.update(submaps_dropped=self._dropped, queue_depth=len(self._queue))
        return out

    def save_database(self, path: str | Path) -> Path:
        """Write the database atomically to directory `path` (waits for nothing; saves what is stored now)."""
        return self.pipeline.save_database(path)

    def load_database(self, path: str | Path, localisation_only: bool = False) -> int:
        """`PlaceRecognitionPipeline.load_database`, after the queued submaps are dropped and the running one ends."""
        db = self.pipeline.read_database(path)
        self._restart(lambda: self.pipeline.reset(db, localisation_only))
        return len(db)

    def reset(self) -> None:
        """Forget odometry, submaps, the database and the candidates: a fresh session."""
        self._restart(self.pipeline.reset)

    def _restart(self, start: Callable[[], None]) -> None:
        """Drop the queued submaps, let the running one finish, then `start` a new session."""
        with self._scan_lock:
            with self._cv:
                self._queue.clear()
            self.wait_idle()
            with self._cv:
                self._dropped = 0
            start()

    def close(self, timeout: float = 5.0) -> None:
        """Finish the queued work (up to `timeout` s) and stop the worker."""
        self.wait_idle(timeout)
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout)

    def __enter__(self) -> ThreadedPipeline:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
