"""The place-recognition pipeline shared by the rclpy node and the offline replay: the algorithm, synchronous.

Two stages. Per scan (`add_scan`): guarded KISS-ICP odometry and the submap builder; it returns the submaps the
scan completed. Per completed submap (`add_submap`): encode it, search the database (recent submaps excluded),
verify the best hits geometrically, store it, and report an accepted loop closure through `on_candidate`.
`process_scan` runs both in the calling thread. The node and the replay run the submap stage on a thread of its
own behind a bounded queue (`ThreadedPipeline`, core/worker.py), so encoding never holds up odometry. Bad input
never raises: it is a counted warning.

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
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.backend import make_descriptor
from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.consistency import ConsistencyFilter
from spherevlad_ros.core.database import DatabaseEntry, DescriptorDatabase
from spherevlad_ros.core.geometry import yaw_matrix
from spherevlad_ros.core.matching import Match, find_matches, shifted_views
from spherevlad_ros.core.odometry import GuardedOdometry
from spherevlad_ros.core.submaps import SIDES, PendingSubmap, Submap, SubmapBuilder
from spherevlad_ros.core.types import LoopCandidate, Scan, ScanResult
from spherevlad_ros.core.verification import VerificationResult, panorama_yaws, prepare_cloud, verify
from spherevlad_ros.descriptors.base import Descriptor


def _warm_up(descriptor: Descriptor) -> None:
    """Encode a small synthetic cloud twice: TorchScript optimises on its first calls (about a second each), which
    would otherwise stall the first live submaps, back up the scans and start a run with dropped clouds."""
    rng = np.random.default_rng(0)
    cloud = (rng.standard_normal((2000, 3)) * [15.0, 15.0, 2.0]).astype(np.float32)
    for _ in range(2):
        descriptor.compute(cloud)


def _recent(values: list[float], value: float, keep: int = 1000) -> None:
    """Append `value`, keeping the last `keep` values."""
    values.append(value)
    del values[:-keep]


class PlaceRecognitionPipeline:
    """See the module docstring. The scan stage runs in one thread at a time, the submap stage in one thread at a
    time (the same or another). The database, the candidates and the counters are behind a lock, so `stats`,
    `candidates`, `submap_poses` and `save_database` may be called from any thread; `reset` and `load_database`
    must not overlap either stage (`ThreadedPipeline` and `ScanRunner` serialise them)."""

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
        self._warnings: collections.Counter[str] = collections.Counter()
        self._encode_ms: list[float] = []
        self._submap_ms: list[float] = []  # the whole submap stage: the latency when nothing waits
        self._latency_ms: list[float] = []
        self.odometry = GuardedOdometry(self.config.odometry)
        self.builder = SubmapBuilder(self.config.submap, deferred=True)  # merged in the submap stage
        self._new_session()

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
        self._encode_ms.clear()
        self._submap_ms.clear()
        self._latency_ms.clear()

    def _empty_database(self) -> DescriptorDatabase:
        meta = {
            "backend": self.descriptor.name,
            "submap": dataclasses.asdict(self.config.submap),
            "verification_voxel_size": self.config.verification.voxel_size,
            "trained": self.trained,
        }
        return DescriptorDatabase(self.descriptor.dim, self.descriptor.identity, meta, index=self.config.matching.index)

    @property
    def localisation_only(self) -> bool:
        return bool(self.config.matching.localisation_only)

    def count_warning(self, kind: str, n: int = 1) -> None:
        """Count `n` warnings of `kind` (stats' `warnings.<kind>`)."""
        with self._lock:
            self._warnings[kind] += n

    # ------------------------------------------------------------------ both stages
    def process_scan(self, scan: Scan) -> ScanResult:
        """Both stages for one scan, in the calling thread; never raises on bad data."""
        result, completed = self.add_scan(scan)
        for submap in completed:
            self.add_submap(submap, time.perf_counter())
        return result

    def flush(self) -> list[int]:
        """Complete the pending submaps (end of a bag) and run the submap stage on them; returns their ids."""
        completed = self.complete_submaps()
        for submap in completed:
            self.add_submap(submap, time.perf_counter())
        return [s.id for s in completed]

    # ------------------------------------------------------------------ scan stage
    def add_scan(self, scan: Scan) -> tuple[ScanResult, list[PendingSubmap]]:
        """Odometry + submaps for one scan: its result and the submaps it completed (for `add_submap`).

        Never raises on bad data (returns accepted=False and a warning).
        """
        with self._lock:
            self._frames_in += 1
        try:
            return self._process(scan)
        except Exception as exc:  # last line of defence: a bug on odd data must not take the node down
            self.log.exception("scan at %s failed", getattr(scan, "stamp", "?"))
            return self._reject(f"internal_error_{type(exc).__name__}"), []

    def complete_submaps(self) -> list[PendingSubmap]:
        """Complete the submaps still being built (end of a bag), as `add_scan` returns them."""
        return [self._completed(s) for s in self.builder.flush()]

    def _reject(self, kind: str) -> ScanResult:
        with self._lock:
            self._frames_dropped += 1
            self._warnings[kind] += 1
        return ScanResult(None, False, kind, [])

    def _process(self, scan: Scan) -> tuple[ScanResult, list[PendingSubmap]]:
        # The guard's rules (repeats, order, frames) are applied before; a stamp must still be a number.
        try:
            stamp = float(scan.stamp)
        except (TypeError, ValueError):
            return self._reject("bad_stamp"), []
        if not np.isfinite(stamp):
            return self._reject("bad_stamp"), []
        result = self.odometry.register_full(scan.points, scan.times)
        warning = result.warning
        if result.pose is None:
            return self._reject(warning or "odometry_skipped"), []
        if warning:
            self.count_warning(warning)
        pose_stamp = stamp + result.time_offset
        completed = [
            self._completed(s) for s in self.builder.add(result.points, result.pose, stamp, pose_stamp=pose_stamp)
        ]
        return ScanResult(result.pose, True, warning, [s.id for s in completed], pose_stamp), completed

    def _completed(self, submap: PendingSubmap) -> PendingSubmap:
        """A completed submap with its session id, recorded and handed to `on_submap`."""
        submap = dataclasses.replace(submap, id=self._id_offset + submap.id)
        with self._lock:
            self._submaps.append((submap.id, submap.stamp, submap.pose.copy()))
        self._notify(self.on_submap, submap, "on_submap")
        return submap

    def _notify(self, callback: Callable[[Any], None] | None, item: object, name: str) -> None:
        """Hand `item` to a consumer's callback (if set): its bug is logged, never raised here."""
        if callback is None:
            return
        try:
            callback(item)
        except Exception:  # a consumer's bug (publishing, bookkeeping) must not stop the pipeline
            self.log.exception(f"{name} callback failed")  # one message per callback (the node rate-limits by it)

    # ------------------------------------------------------------------ submap stage
    def add_submap(
        self, submap: PendingSubmap, completed: float | None = None, one_sided: bool = True, shifted: bool = True
    ) -> list[LoopCandidate]:
        """Encode, search, verify and store one completed submap; returns the loop closures it published.

        `completed`: the `time.perf_counter()` at which the submap was handed over (candidates' latency counts
        from it; default now). A worker falling behind skips this submap's extra views: `shifted=False` its
        shifted centres (`matching.shifted_queries_m`, counted as `shifted_skipped`), `one_sided=False` its
        one-sided cuts as well (`matching.one_sided_queries`, counted as `one_sided_skipped`). Never raises: a
        failure is logged and counted (`worker_error`).
        """
        started = time.perf_counter()
        try:
            when = started if completed is None else completed
            matching = self.config.matching
            shifted = shifted and one_sided
            if not one_sided and matching.one_sided_queries:
                self.count_warning("one_sided_skipped")
            if not shifted and matching.shifted_queries_m > 0:
                self.count_warning("shifted_skipped")
            cuts = self._one_sided(submap) if one_sided else []
            built = submap.build()
            centres = (
                shifted_views(built.points, matching.shifted_queries_m, matching.shifted_rings)
                if shifted and len(built.points)
                else []
            )
            published = self._match(built, cuts, when, centres)
        except Exception:  # a bug on one submap must not stop the stage (or the worker thread running it)
            self.log.exception("submap %d failed in the worker", submap.id)
            self.count_warning("worker_error")
            return []
        with self._lock:
            _recent(self._submap_ms, (time.perf_counter() - started) * 1000.0)
        for accepted in published:
            self._notify(self.on_candidate, accepted, "on_candidate")
        return published

    def _one_sided(self, submap: PendingSubmap) -> list[np.ndarray]:
        """Points of the submap's one-sided cuts that differ from it (`matching.one_sided_queries`)."""
        if not self.config.matching.one_sided_queries:
            return []
        cuts = [submap.side(side) for side in SIDES]
        return [points for points in (cut.build().points for cut in cuts if cut is not None) if len(points)]

    def _match(
        self, submap: Submap, one_sided: list[np.ndarray], completed: float, shifted: list[np.ndarray]
    ) -> list[LoopCandidate]:
        """Encode the submap and its extra views (one-sided cuts: searched and stored; shifted centres: searched),
        search, verify and store it."""
        t0 = time.perf_counter()
        desc = np.asarray(self.descriptor.compute(submap.points), dtype=np.float32).reshape(-1)
        views, stored = desc[None], 0
        extra = [*one_sided, *shifted]
        if extra and np.all(np.isfinite(desc)):
            more = np.asarray(self.descriptor.compute_batch(extra), dtype=np.float32).reshape(len(extra), -1)
            finite = np.all(np.isfinite(more), axis=1)
            if not finite.all():
                self.count_warning("descriptor_nonfinite", int((~finite).sum()))  # that view is not searched
            stored = int(finite[: len(one_sided)].sum())
            views = np.concatenate([views, more[finite]])
        encode_ms = (time.perf_counter() - t0) * 1000.0
        if not np.all(np.isfinite(desc)):
            self.count_warning("descriptor_nonfinite")
            return []
        cloud = prepare_cloud(submap.points, self.config.verification)
        with self._lock:
            _recent(self._encode_ms, encode_ms)
            matches = find_matches(
                self.db,
                self.descriptor,
                views,
                submap.stamp,
                submap.distance,
                self.config.matching,
                self._session_start,
            )
            hits = [(m, self.db.entry(m.row)) for m in matches]
        candidate = None
        for match, entry in hits[: self.config.verification.max_candidates]:
            candidate = self._verify(submap, cloud, match, entry, completed)
            if candidate is not None and not self._consistency.plausible(candidate):
                self.count_warning("odometry_implausible")  # a look-alike too far from where odometry is: next hit
                candidate = None
            if candidate is not None:
                break
        with self._lock:
            if not self.localisation_only:
                self.db.add(desc, self._entry(submap, cloud, views[1 : 1 + stored] if stored else None))
            rejected = self._consistency.rejected
            published = self._consistency.submit(candidate, submap.id)
            if self._consistency.rejected > rejected:
                self._warnings["consistency_rejected"] += self._consistency.rejected - rejected
            for accepted in published:
                self._candidates.append(accepted)
                _recent(self._latency_ms, accepted.latency_ms)
        return published

    def _entry(self, submap: Submap, cloud: np.ndarray, views: np.ndarray | None = None) -> DatabaseEntry:
        stamps = submap.scan_stamps
        return DatabaseEntry(
            views=views,
            stamp=submap.stamp,
            pose=submap.pose,
            frame="",
            session=self.session,
            distance=submap.distance,
            stamp_start=float(stamps.min()) if len(stamps) else submap.stamp,
            stamp_end=float(stamps.max()) if len(stamps) else submap.stamp,
            id=submap.id,
            cloud=cloud,
        )

    def _yaw_hypotheses(self, query: np.ndarray, match: np.ndarray, hint: float | None) -> list[float]:
        if hint is not None:
            return [hint]
        panorama = self.descriptor.panorama
        return panorama_yaws(panorama(query), panorama(match), self.config.verification.yaw_candidates)

    def _verify(
        self, submap: Submap, cloud: np.ndarray, match: Match, entry: DatabaseEntry, completed: float
    ) -> LoopCandidate | None:
        cfg = self.config.verification
        if cfg.enabled:
            if entry.cloud is None or len(entry.cloud) == 0:
                self.count_warning("match_without_cloud")
                return None
            yaws = self._yaw_hypotheses(cloud, entry.cloud, match.yaw)
            result = verify(cloud, entry.cloud, yaws, cfg)
            if not result.accepted:
                self.log.debug("submap %d vs %d rejected: %s", submap.id, entry.id, result.reason)
                self.count_warning("verification_rejected")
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
            latency_ms=(time.perf_counter() - completed) * 1000.0,
        )

    # ------------------------------------------------------------------ queries and services
    def candidates(self) -> list[LoopCandidate]:
        """All loop candidates accepted so far (this session)."""
        with self._lock:
            return list(self._candidates)

    def submap_poses(self) -> list[tuple[int, float, np.ndarray]]:
        """(id, stamp, T_world_submap) of this session's submaps, in order."""
        with self._lock:
            return list(self._submaps)

    def stats(self) -> dict[str, float | int | str]:
        """Counters for diagnostics (`submaps_dropped` and `queue_depth` are the worker's: 0 here)."""
        with self._lock:
            encode, submap_ms, latency = self._encode_ms, self._submap_ms, self._latency_ms
            out: dict[str, float | int | str] = {
                "frames_in": self._frames_in,
                "frames_dropped": self._frames_dropped,
                "submaps": len(self._submaps),
                "submaps_dropped": 0,
                "queue_depth": 0,
                "encode_ms_last": round(encode[-1], 2) if encode else 0.0,
                "encode_ms_mean": round(float(np.mean(encode)), 2) if encode else 0.0,
                "worker_ms_last": round(submap_ms[-1], 2) if submap_ms else 0.0,
                "worker_ms_mean": round(float(np.mean(submap_ms)), 2) if submap_ms else 0.0,
                "worker_ms_max": round(float(np.max(submap_ms)), 2) if submap_ms else 0.0,
                "candidate_latency_ms_mean": round(float(np.mean(latency)), 2) if latency else 0.0,
                "database_size": len(self.db),
                "candidates": len(self._candidates),
                "device": str(self.descriptor.device),
                "backend": str(self.descriptor.name),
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

    def read_database(self, path: str | Path) -> DescriptorDatabase:
        """A database saved earlier, checked against this descriptor (DatabaseError when it does not fit)."""
        return DescriptorDatabase.load(
            path,
            expected_identity=self.descriptor.identity,
            expected_dim=self.descriptor.dim,
            index=self.config.matching.index,
        )

    def load_database(self, path: str | Path, localisation_only: bool = False) -> int:
        """Replace the database with one saved earlier (same descriptor identity); returns its size.

        New submaps get ids after the loaded ones. With `localisation_only` new submaps are matched
        against it but not added. Raises DatabaseError when the database does not fit this descriptor.
        """
        db = self.read_database(path)
        self.reset(db, localisation_only)
        return len(db)

    def reset(self, database: DescriptorDatabase | None = None, localisation_only: bool | None = None) -> None:
        """Forget odometry, submaps, the database and the candidates: a fresh session (on `database` if given)."""
        with self._lock:
            if localisation_only is not None:
                self.config.matching.localisation_only = bool(localisation_only)
            self.odometry.reset()
            self.builder.reset()
            self._new_session(database)
            self._warnings.clear()
