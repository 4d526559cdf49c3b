"""The place-recognition pipeline shared by the rclpy node and the offline replay.

Per scan, in the calling thread: guarded KISS-ICP odometry and the submap builder. Every completed submap
goes into a bounded queue; one worker thread encodes it, searches the database (recent submaps excluded),
verifies the best hits geometrically and reports an accepted loop closure through `on_candidate` (called
from the worker thread). Bad input never raises out of `process_scan`: it is a counted warning.

Stamps, frame ids and cloud sizes are checked before a scan gets here, by the one `InputGuard` that the
`ScanRunner` (core/runner.py) applies for the node and the replay alike.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.backend import make_descriptor
from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.consistency import ConsistencyFilter
from spherevlad_ros.core.database import DatabaseEntry, DescriptorDatabase
from spherevlad_ros.core.geometry import yaw_matrix
from spherevlad_ros.core.matching import find_matches
from spherevlad_ros.core.odometry import GuardedOdometry
from spherevlad_ros.core.submaps import PendingSubmap, Submap, SubmapBuilder
from spherevlad_ros.core.types import LoopCandidate, Scan, ScanResult
from spherevlad_ros.core.verification import VerificationResult, panorama_yaws, prepare_cloud, verify
from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.model.projection import project_numpy


@dataclass
class _Job:
    submap: PendingSubmap
    generation: int
    enqueued: float


def _warm_up(descriptor: Any) -> None:
    """Encode a small synthetic cloud twice: TorchScript optimises on its first calls (about a second each), which
    would otherwise stall the first live submaps, back up the scans and start a run with dropped clouds."""
    rng = np.random.default_rng(0)
    cloud = (rng.standard_normal((2000, 3)) * [15.0, 15.0, 2.0]).astype(np.float32)
    for _ in range(2):
        descriptor.compute(cloud)


class PlaceRecognitionPipeline:
    """See the module docstring. Thread-safe: scans from one thread, services (save/load/reset) from any."""

    def __init__(
        self,
        config: PipelineConfig | None = None,
        descriptor: Descriptor | None = None,
        on_candidate: Callable[[LoopCandidate], None] | None = None,
        on_submap: Callable[[Submap], None] | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.config = config or PipelineConfig()
        self.config.validate()
        self.log = logger or logging.getLogger("spherevlad_ros.pipeline")
        self.trained = True
        if descriptor is None:
            descriptor, self.trained = make_descriptor(self.config.descriptor, self.log)
            _warm_up(descriptor)
        self.descriptor = descriptor
        self.on_candidate = on_candidate
        self.on_submap = on_submap
        self._lock = threading.RLock()  # database, candidates, counters
        self._scan_lock = threading.Lock()  # odometry + builder: one scan at a time, never during reset/load
        self._cv = threading.Condition(threading.Lock())  # the queue
        self._queue: collections.deque[_Job] = collections.deque()
        self._busy = False
        self._closed = False
        self._generation = 0
        self._warnings: collections.Counter[str] = collections.Counter()
        self._encode_ms: list[float] = []
        self._worker_ms: list[float] = []  # dequeue -> done per submap: the latency when nothing waits
        self._latency_ms: list[float] = []
        self.odometry = GuardedOdometry(self.config.odometry)
        self.builder = SubmapBuilder(self.config.submap, deferred=True)  # merged on the worker thread
        self._new_session()
        self._worker = threading.Thread(target=self._run, name="spherevlad-worker", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ state
    def _new_session(self, database: DescriptorDatabase | None = None) -> None:
        self.session = time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
        self.db = database if database is not None else self._empty_database()
        self._session_start = len(self.db)
        self._id_offset = self.db.next_id
        self._candidates: list[LoopCandidate] = []
        self._consistency = ConsistencyFilter(self.config.consistency)
        self._submaps: list[tuple[int, float, np.ndarray]] = []
        self._frames_in = 0
        self._frames_dropped = 0
        self._submaps_dropped = 0
        self._encode_ms.clear()
        self._worker_ms.clear()
        self._latency_ms.clear()

    def _empty_database(self) -> DescriptorDatabase:
        meta = {
            "backend": getattr(self.descriptor, "name", type(self.descriptor).__name__),
            "submap": dataclasses.asdict(self.config.submap),
            "verification_voxel_size": self.config.verification.voxel_size,
            "trained": self.trained,
        }
        return DescriptorDatabase(self.descriptor.dim, self.descriptor.identity, meta, index=self.config.matching.index)

    @property
    def localisation_only(self) -> bool:
        return bool(self.config.matching.localisation_only)

    # ------------------------------------------------------------------ scans (calling thread)
    def process_scan(self, scan: Scan) -> ScanResult:
        """Odometry + submaps for one scan; never raises on bad data (returns accepted=False and a warning)."""
        with self._lock:
            self._frames_in += 1
        try:
            with self._scan_lock:
                return self._process(scan)
        except Exception as exc:  # last line of defence: a bug on odd data must not take the node down
            self.log.exception("scan at %s failed", getattr(scan, "stamp", "?"))
            return self._reject(f"internal_error_{type(exc).__name__}")

    def _reject(self, kind: str) -> ScanResult:
        with self._lock:
            self._frames_dropped += 1
            self._warnings[kind] += 1
        return ScanResult(None, False, kind, [])

    def _process(self, scan: Scan) -> ScanResult:
        # The guard's rules (repeats, order, frames) are applied before; a stamp must still be a number.
        try:
            stamp = float(scan.stamp)
        except (TypeError, ValueError):
            return self._reject("bad_stamp")
        if not np.isfinite(stamp):
            return self._reject("bad_stamp")
        result = self.odometry.register_full(scan.points, scan.times)
        warning = result.warning
        if result.pose is None:
            return self._reject(warning or "odometry_skipped")
        if warning:
            with self._lock:
                self._warnings[warning] += 1
        pose_stamp = stamp + result.time_offset
        completed = self.builder.add(result.points, result.pose, stamp, pose_stamp=pose_stamp)
        ids = [self._enqueue(s) for s in completed]
        return ScanResult(result.pose, True, warning, ids, pose_stamp)

    def flush(self) -> list[int]:
        """Complete the pending submaps (end of a bag); returns their ids."""
        with self._scan_lock:
            return [self._enqueue(s) for s in self.builder.flush()]

    def _enqueue(self, submap: PendingSubmap) -> int:
        submap = dataclasses.replace(submap, id=self._id_offset + submap.id)
        with self._lock:
            self._submaps.append((submap.id, submap.stamp, submap.pose.copy()))
        if self.on_submap is not None:
            try:
                self.on_submap(submap)
            except Exception:
                self.log.exception("on_submap callback failed")
        with self._cv:
            if self.config.worker.block_when_full:
                while len(self._queue) >= self.config.worker.queue_size and not self._closed:
                    self._cv.wait(0.5)
            if len(self._queue) >= self.config.worker.queue_size:
                self._queue.popleft()
                with self._lock:
                    self._submaps_dropped += 1
                    self._warnings["submap_queue_full"] += 1
                self.log.warning("encoding queue full: dropped the oldest waiting submap")
            self._queue.append(_Job(submap, self._generation, time.perf_counter()))
            self._cv.notify_all()
        return submap.id

    # ------------------------------------------------------------------ worker thread
    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                job = self._queue.popleft()
                self._busy = True
                self._cv.notify_all()  # a producer may be waiting for room
            started = time.perf_counter()
            try:
                self._handle(job)
                with self._lock:
                    self._worker_ms.append((time.perf_counter() - started) * 1000.0)
                    del self._worker_ms[:-1000]
            except Exception:
                self.log.exception("submap %d failed in the worker", job.submap.id)
                with self._lock:
                    self._warnings["worker_error"] += 1
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _handle(self, job: _Job) -> None:
        submap = job.submap.build()
        t0 = time.perf_counter()
        desc = np.asarray(self.descriptor.compute(submap.points), dtype=np.float32).reshape(-1)
        encode_ms = (time.perf_counter() - t0) * 1000.0
        if not np.all(np.isfinite(desc)):
            with self._lock:
                self._warnings["descriptor_nonfinite"] += 1
            return
        cloud = prepare_cloud(submap.points, self.config.verification)
        with self._lock:
            if job.generation != self._generation:
                return  # reset or load happened meanwhile
            self._encode_ms.append(encode_ms)
            del self._encode_ms[:-1000]
            matches = find_matches(
                self.db, self.descriptor, desc, submap.stamp, submap.distance, self.config.matching, self._session_start
            )
            hits = [(m, self.db.entry(m.row)) for m in matches]
        candidate = None
        for match, entry in hits[: self.config.verification.max_candidates]:
            candidate = self._verify(submap, cloud, match, entry, job)
            if candidate is not None and not self._consistency.plausible(candidate):
                with self._lock:  # a look-alike too far from where odometry is: try the next hit
                    self._warnings["odometry_implausible"] += 1
                candidate = None
            if candidate is not None:
                break
        with self._lock:
            if job.generation != self._generation:
                return
            if not self.localisation_only:
                entry = DatabaseEntry(
                    stamp=submap.stamp,
                    pose=submap.pose,
                    frame="",
                    session=self.session,
                    distance=submap.distance,
                    stamp_start=float(submap.scan_stamps.min()) if len(submap.scan_stamps) else submap.stamp,
                    stamp_end=float(submap.scan_stamps.max()) if len(submap.scan_stamps) else submap.stamp,
                    id=submap.id,
                    cloud=cloud,
                )
                self.db.add(desc, entry)
            rejected = self._consistency.rejected
            published = self._consistency.submit(candidate, submap.id)
            if self._consistency.rejected > rejected:
                self._warnings["consistency_rejected"] += self._consistency.rejected - rejected
            for accepted in published:
                self._candidates.append(accepted)
                self._latency_ms.append(accepted.latency_ms)
            del self._latency_ms[:-1000]
        for accepted in published:
            if self.on_candidate is not None:
                try:
                    self.on_candidate(accepted)
                except Exception:
                    self.log.exception("on_candidate callback failed")

    def _yaw_hypotheses(self, query: np.ndarray, match: np.ndarray, hint: float | None) -> list[float]:
        if hint is not None:
            return [hint]
        # A SphereVLAD descriptor projects with its model's own settings; other back ends use the defaults.
        project = getattr(getattr(self.descriptor, "model", None), "project", None) or project_numpy
        return panorama_yaws(project(query), project(match), self.config.verification.yaw_candidates)

    def _verify(
        self, submap: Submap, cloud: np.ndarray, match: Any, entry: DatabaseEntry, job: _Job
    ) -> LoopCandidate | None:
        cfg = self.config.verification
        if cfg.enabled:
            if entry.cloud is None or len(entry.cloud) == 0:
                with self._lock:
                    self._warnings["match_without_cloud"] += 1
                return None
            yaws = self._yaw_hypotheses(cloud, entry.cloud, match.yaw)
            result = verify(cloud, entry.cloud, yaws, cfg)
            if not result.accepted:
                self.log.debug("submap %d vs %d rejected: %s", submap.id, entry.id, result.reason)
                with self._lock:
                    self._warnings["verification_rejected"] += 1
                return None
        else:
            yaw = match.yaw if match.yaw is not None else 0.0
            result = VerificationResult(True, yaw_matrix(yaw), 0.0, float("nan"), np.eye(6) * 1e2, yaw)
        return LoopCandidate(
            query_id=submap.id,
            match_id=entry.id,
            query_stamp=submap.stamp,
            match_stamp=entry.stamp,
            descriptor_distance=match.distance,
            fitness=result.fitness,
            rmse=result.rmse,
            relative_pose=result.relative_pose,
            covariance=result.covariance,
            yaw=result.yaw,
            constraint=result.constraint,
            ambiguity=result.ambiguity,
            travelled=submap.distance - entry.distance if entry.session == self.session else float("nan"),
            query_pose=submap.pose.copy(),
            match_pose=np.asarray(entry.pose).copy(),
            verified=cfg.enabled,
            match_session=entry.session,
            latency_ms=(time.perf_counter() - job.enqueued) * 1000.0,
        )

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
        with self._lock:
            return list(self._candidates)

    def submap_poses(self) -> list[tuple[int, float, np.ndarray]]:
        """(id, stamp, T_world_submap) of this session's submaps, in order."""
        with self._lock:
            return list(self._submaps)

    def stats(self) -> dict[str, float | int | str]:
        """Counters for diagnostics."""
        with self._lock:
            encode = self._encode_ms
            out: dict[str, float | int | str] = {
                "frames_in": self._frames_in,
                "frames_dropped": self._frames_dropped,
                "submaps": len(self._submaps),
                "submaps_dropped": self._submaps_dropped,
                "queue_depth": len(self._queue),
                "encode_ms_last": round(encode[-1], 2) if encode else 0.0,
                "encode_ms_mean": round(float(np.mean(encode)), 2) if encode else 0.0,
                "worker_ms_last": round(self._worker_ms[-1], 2) if self._worker_ms else 0.0,
                "worker_ms_mean": round(float(np.mean(self._worker_ms)), 2) if self._worker_ms else 0.0,
                "worker_ms_max": round(float(np.max(self._worker_ms)), 2) if self._worker_ms else 0.0,
                "candidate_latency_ms_mean": round(float(np.mean(self._latency_ms)), 2) if self._latency_ms else 0.0,
                "database_size": len(self.db),
                "candidates": len(self._candidates),
                "device": str(getattr(getattr(self.descriptor, "model", None), "device", "cpu")),
                "backend": str(getattr(self.descriptor, "name", "")),
                "model_trained": int(self.trained),
                "localisation_only": int(self.localisation_only),
                "session": self.session,
            }
            for kind, count in sorted(self._warnings.items()):
                out[f"warnings.{kind}"] = count
            out["warnings_total"] = int(sum(self._warnings.values()))
        return out

    def save_database(self, path: str | Path) -> Path:
        """Write the database atomically to directory `path` (waits for nothing; saves what is stored now)."""
        with self._lock:
            return self.db.save(path)

    def load_database(self, path: str | Path, localisation_only: bool = False) -> int:
        """Replace the database with one saved earlier (same descriptor identity); returns its size.

        New submaps get ids after the loaded ones. With `localisation_only` new submaps are matched
        against it but not added. Raises DatabaseError when the database does not fit this descriptor.
        """
        db = DescriptorDatabase.load(
            path,
            expected_identity=self.descriptor.identity,
            expected_dim=self.descriptor.dim,
            index=self.config.matching.index,
        )
        self._restart(db, localisation_only)
        return len(db)

    def reset(self) -> None:
        """Forget odometry, submaps, the database and the candidates: a fresh session."""
        self._restart()

    def _restart(self, database: DescriptorDatabase | None = None, localisation_only: bool | None = None) -> None:
        """Drop the queued scans, let running work finish, then start a new session (on `database` if given)."""
        with self._scan_lock:
            with self._cv:
                self._queue.clear()
            self.wait_idle()
            with self._lock:
                self._generation += 1
                if localisation_only is not None:
                    self.config.matching.localisation_only = bool(localisation_only)
                self.odometry.reset()
                self.builder.reset()
                self._new_session(database)
                self._warnings.clear()

    def close(self, timeout: float = 5.0) -> None:
        """Finish the queued work (up to `timeout` s) and stop the worker."""
        self.wait_idle(timeout)
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._worker.join(timeout)

    def __enter__(self) -> PlaceRecognitionPipeline:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
