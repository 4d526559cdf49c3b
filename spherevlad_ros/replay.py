"""Offline replay of a bag through the same runner, guard and pipeline as the live node.

Loop closures go to CSV/JSON; with ground truth the replay also reports their precision/recall, the ATE of
odometry before/after a pose graph with the closures, and a trajectory plot (spherevlad_ros/evaluation/).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from spherevlad_ros.core.backend import UNTRAINED_NOTE
from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.guard import Rejected
from spherevlad_ros.core.jsonsafe import json_safe
from spherevlad_ros.core.pipeline import PlaceRecognitionPipeline
from spherevlad_ros.core.ratelimit import WarningCounter
from spherevlad_ros.core.runner import ScanRunner
from spherevlad_ros.core.types import LoopCandidate
from spherevlad_ros.core.worker import ThreadedPipeline
from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.evaluation.closures import GT_RADIUS, GroundTruth, evaluate_closures, pose_graph_ate, write_closures
from spherevlad_ros.evaluation.lio_sam import lio_sam_summary
from spherevlad_ros.evaluation.plots import plot_replay
from spherevlad_ros.evaluation.trajectory import write_tum
from spherevlad_ros.io.bags import BagCorruptError, BagInfo, bag_info, iter_messages
from spherevlad_ros.io.pointcloud import cloud_header, message_to_scan

LOG = logging.getLogger("spherevlad_ros.replay")


@dataclass
class ReplayResult:
    candidates: list[LoopCandidate]
    submaps: list[tuple[int, float, np.ndarray, float]]
    stats: dict[str, Any]
    evaluation: dict[str, Any] | None = None
    ate: dict[str, Any] | None = None
    lio_sam: dict[str, Any] | None = None
    files: list[Path] = field(default_factory=list)
    scans: int = 0
    unreadable: int = 0
    wall_s: float = 0.0
    pose_topics: list[str] = field(default_factory=list)
    truth: tuple[np.ndarray, np.ndarray] | None = None
    """(stamps, poses) of the ground truth where the submap key poses hold."""
    corrupt: str | None = None
    """Why the bag ended early (its storage is damaged); the results cover the messages read before."""


@dataclass
class _Recorder:
    """What the replay keeps beside the pipeline: cloud stamps in bag order, submap distances and pose stamps."""

    stamps: list[float] = field(default_factory=list)
    distances: dict[int, float] = field(default_factory=dict)
    pose_stamps: dict[int, float] = field(default_factory=dict)

    def submap(self, submap: Any) -> None:
        self.distances[int(submap.id)] = float(submap.distance)
        if getattr(submap, "pose_stamp", None) is not None:
            self.pose_stamps[int(submap.id)] = float(submap.pose_stamp)


def replay(
    bag: str | Path,
    topic: str,
    config: PipelineConfig | None = None,
    *,
    poses: str | None = None,
    database: str | Path | None = None,
    localisation_only: bool = False,
    out: str | Path | None = None,
    rate: float | None = None,
    descriptor: Descriptor | None = None,
    progress: bool = True,
    gt_radius: float = GT_RADIUS,
    plot: bool = True,
    logger: logging.Logger | None = None,
) -> ReplayResult:
    """Run the node's runner and pipeline over a bag; see the module docstring. `config` is not modified.

    `rate`: None = as fast as possible (the queues wait instead of dropping), else a real-time factor (1.0 =
    real time; the queues drop like the live node's). `poses`: a TUM/KITTI pose file or a pose topic of the
    bag. `database`: a prior database to load first.
    """
    config = (config or PipelineConfig()).copy()
    config.worker.block_when_full = rate is None
    log = logger or LOG
    info = bag_info(bag, topic)
    info.require_clouds()
    truth = GroundTruth.from_spec(poses, info.bag) if poses else None
    record = _Recorder()
    pipeline = ThreadedPipeline(
        PlaceRecognitionPipeline(config, descriptor=descriptor, on_submap=record.submap, logger=log)
    )
    if not pipeline.trained:
        log.warning(UNTRAINED_NOTE)
    warnings = WarningCounter(log.warning, period=5.0)
    runner = ScanRunner(pipeline, config.input, warnings.warn, block_when_full=rate is None, worker=config.worker)
    try:
        if database is not None:
            pipeline.load_database(database, localisation_only=localisation_only)
        start = time.perf_counter()
        try:
            unreadable, corrupt = _feed(runner, info, record, rate, progress, start), None
        except BagCorruptError as exc:  # keep what was read before the damage: the result says why it ended
            unreadable, corrupt = exc.unreadable, str(exc)
        runner.wait_idle()
        pipeline.flush()
        pipeline.wait_idle(None)
        wall = time.perf_counter() - start
        candidates = pipeline.candidates()
        submaps = [(i, s, P, record.distances.get(i, math.nan)) for i, s, P in pipeline.submap_poses()]
        stats = {**pipeline.stats(), **runner.stats(), **{f"input.{k}": n for k, n in warnings.counts().items()}}
        result = ReplayResult(
            candidates, submaps, stats, scans=len(record.stamps), wall_s=wall, pose_topics=info.pose_topics
        )
        result.corrupt = corrupt
        result.unreadable = unreadable + sum(warnings.counts().get(k, 0) for k in ("bad_cloud", "empty_cloud"))
        if truth is not None:
            _evaluate(result, truth, record, config, gt_radius)
        if out is not None:
            _write_outputs(Path(out), result, pipeline, info, config, plot)
        return result
    finally:
        runner.close()
        pipeline.close()


def _feed(
    runner: ScanRunner, info: BagInfo, record: _Recorder, rate: float | None, progress: bool, start: float
) -> int:
    """Hand every cloud of the bag to the runner (paced by `rate`); returns how many could not be decoded.

    A BagCorruptError (storage damaged part-way) passes through, carrying that count as `unreadable`.
    """
    unreadable = 0
    first: float | None = None
    messages = iter_messages(info.bag, info.topic)
    if progress:
        messages = tqdm(messages, total=info.count, desc="replay", unit="scan")
    try:
        for _, msg in messages:
            if msg is None:
                unreadable += 1
                continue
            try:
                stamp, _frame = cloud_header(msg)
            except Rejected:  # the runner counts it below
                stamp = math.nan
            if math.isfinite(stamp):
                record.stamps.append(stamp)
            if rate is not None and math.isfinite(stamp):
                first = stamp if first is None else first
                delay = (stamp - first) / rate - (time.perf_counter() - start)
                if delay > 0:
                    time.sleep(delay)
            runner.submit(lambda msg=msg: cloud_header(msg), lambda msg=msg: message_to_scan(msg))
    except BagCorruptError as exc:
        exc.unreadable = unreadable
        raise
    return unreadable


def _evaluate(
    result: ReplayResult, truth: GroundTruth, record: _Recorder, config: PipelineConfig, gt_radius: float
) -> None:
    truth.scan_stamps = np.asarray(record.stamps)
    # Ground truth where the odometry's poses hold (a deskewed sweep's last point), unless it is matched to the
    # scans by order (KITTI pose files).
    submaps = result.submaps
    timed = submaps if truth.by_order else [(i, record.pose_stamps.get(i, s), P, d) for i, s, P, d in submaps]
    result.evaluation = evaluate_closures(result.candidates, timed, truth, config, gt_radius)
    stamps = np.array([s[1] for s in timed])
    result.truth = (stamps, truth.at(stamps))
    result.ate = pose_graph_ate(result.candidates, submaps, result.truth[1])
    result.lio_sam = lio_sam_summary(result.candidates, truth.scan_stamps, truth.at(truth.scan_stamps))


def _write_trajectories(out: Path, result: ReplayResult) -> list[Path]:
    """odometry.tum, and with ground truth optimised.tum and ground_truth.tum: the submap key poses, one stamp
    each (where the key pose holds), so `evo_ape tum ground_truth.tum optimised.tum -a` pairs them exactly."""
    if not result.submaps:
        return []
    poses = np.stack([s[2] for s in result.submaps])
    stamps = result.truth[0] if result.truth is not None else np.array([s[1] for s in result.submaps])
    files = [write_tum(out / "odometry.tum", stamps, poses)]
    if result.truth is not None:
        files.append(write_tum(out / "ground_truth.tum", stamps, result.truth[1]))
        optimised = (result.ate or {}).get("optimised")
        if optimised is not None:
            files.append(write_tum(out / "optimised.tum", stamps, optimised))
    return files


def _write_outputs(
    out: Path,
    result: ReplayResult,
    pipeline: ThreadedPipeline,
    info: BagInfo,
    config: PipelineConfig,
    plot: bool,
) -> None:
    result.files += write_closures(out, result.candidates, result.evaluation)
    result.files.append(pipeline.save_database(out / "database"))
    summary = {
        "bag": str(info.bag),
        "topic": info.topic,
        "scans": result.scans,
        "unreadable": result.unreadable,
        "corrupt": result.corrupt,
        "wall_s": result.wall_s,
        "model_trained": pipeline.trained,
        "stats": result.stats,
        "evaluation": {k: v for k, v in (result.evaluation or {}).items() if k != "gt_positions"},
        "ate": {k: v for k, v in (result.ate or {}).items() if k != "optimised"},
        "lio_sam": result.lio_sam,
        "config": config.to_dict(),
    }
    result.files += _write_trajectories(out, result)
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=1, default=str))
    result.files.append(out / "summary.json")
    if plot and result.submaps:
        title = f"{info.bag.name}: {len(result.candidates)} closures"
        if result.evaluation:
            ev = result.evaluation
            title += f", precision {ev['precision']:.2f}, recall {ev['recall']:.2f}"
        optimised = (result.ate or {}).get("optimised")
        png = plot_replay(
            out / "trajectory.png", result.submaps, result.candidates, result.evaluation, optimised, title
        )
        result.files.append(png)
