"""Offline replay of a bag through the pipeline: loop closures to CSV/JSON, and with ground truth their
precision/recall, the ATE of odometry before/after a pose graph with the closures, and a trajectory plot.

Bags are read with rosbags' AnyReader: rosbag2 (MCAP or sqlite3) and ROS 1 bags alike.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.errors import DatasetError, PointCloudError
from spherevlad_ros.pipeline.config import PipelineConfig
from spherevlad_ros.pipeline.pipeline import LoopCandidate, PlaceRecognitionPipeline, Scan
from spherevlad_ros.submaps import gravity_aligned, yaw_of

LOG = logging.getLogger("spherevlad_ros.replay")


@dataclass
class BagScans:
    """Clouds of one topic of a bag, in bag order, plus what could not be read."""

    bag: Path
    topic: str
    count: int = 0
    unreadable: int = 0
    odometry_topics: list[str] = field(default_factory=list)


def _open_reader(bag: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as exc:  # rosbags raises many unrelated types for unreadable bags
        raise DatasetError(f"cannot open bag {bag}: {exc}") from exc
    return reader


def bag_info(bag: str | Path, topic: str) -> BagScans:
    """Check the bag has `topic`; count its messages; list nav_msgs/Odometry topics (ground-truth candidates)."""
    info = BagScans(Path(bag), topic)
    if not info.bag.exists():
        raise DatasetError(f"bag {info.bag} does not exist")
    reader = _open_reader(info.bag)
    try:
        topics = {c.topic: c for c in reader.connections}
        if topic not in topics:
            raise DatasetError(f"bag {info.bag} has no topic {topic!r}; topics: {sorted(topics)}")
        info.count = sum(c.msgcount for c in reader.connections if c.topic == topic)
        info.odometry_topics = sorted(c.topic for c in reader.connections if c.msgtype.endswith("Odometry"))
    finally:
        reader.close()
    return info


def iter_scans(info: BagScans) -> Iterator[Scan]:
    """Scans of the topic; unreadable clouds are counted in `info.unreadable` and skipped with a warning."""
    from spherevlad_ros.pointcloud import read_cloud

    reader = _open_reader(info.bag)
    try:
        conns = [c for c in reader.connections if c.topic == info.topic]
        for conn, _, raw in reader.messages(connections=conns):
            try:
                cloud = read_cloud(reader.deserialize(raw, conn.msgtype))
            except (PointCloudError, ValueError, TypeError, KeyError) as exc:
                info.unreadable += 1
                LOG.warning("unreadable cloud skipped (%s)", exc)
                continue
            yield Scan(float(cloud.stamp), cloud.xyz, cloud.times, cloud.frame_id)
    finally:
        reader.close()


def read_odometry_topic(bag: Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, T_world_child poses) of a nav_msgs/Odometry topic, sorted, repeated stamps dropped."""
    from spherevlad_ros.datasets import trajectory_from_tq
    from spherevlad_ros.pointcloud import stamp_to_sec

    reader = _open_reader(bag)
    stamps, t, q = [], [], []
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise DatasetError(f"bag {bag} has no topic {topic!r}")
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            pose = msg.pose.pose
            stamps.append(stamp_to_sec(msg.header.stamp))
            t.append([pose.position.x, pose.position.y, pose.position.z])
            q.append([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    finally:
        reader.close()
    if not stamps:
        raise DatasetError(f"odometry topic {topic} of {bag} is empty")
    return trajectory_from_tq(stamps, t, q)


class GroundTruth:
    """Ground-truth LiDAR poses: a TUM file or odometry topic (interpolated at stamps) or a KITTI file (by order)."""

    def __init__(self, stamps: np.ndarray | None, poses: np.ndarray, by_order: bool = False) -> None:
        self.stamps, self.poses, self.by_order = stamps, poses, by_order
        self.scan_stamps: np.ndarray | None = None

    @classmethod
    def from_spec(cls, spec: str, bag: Path) -> GroundTruth:
        from spherevlad_ros.datasets import detect_pose_format, read_kitti_poses, read_tum_poses

        path = Path(spec)
        if not path.is_file():
            try:
                return cls(*read_odometry_topic(bag, spec))
            except DatasetError as exc:
                raise DatasetError(
                    f"ground truth {spec!r} is neither a pose file nor an odometry topic ({exc})"
                ) from exc
        if detect_pose_format(path) == "kitti":
            return cls(None, read_kitti_poses(path), by_order=True)
        return cls(*read_tum_poses(path))

    def at(self, stamps: np.ndarray) -> np.ndarray:
        """Poses (n, 4, 4) at scan stamps; NaN where not covered."""
        from spherevlad_ros.datasets import interpolate_poses

        stamps = np.asarray(stamps, np.float64)
        if self.by_order:
            if self.scan_stamps is None or len(self.scan_stamps) != len(self.poses):
                raise DatasetError(
                    f"KITTI-format ground truth has {len(self.poses)} poses for "
                    f"{0 if self.scan_stamps is None else len(self.scan_stamps)} clouds (pairs by order)"
                )
            return interpolate_poses(self.scan_stamps, self.poses, stamps, tolerance=1e-6)
        return interpolate_poses(self.stamps, self.poses, stamps)


CONSTRAINT_TOLERANCE = (1.0, 5.0)
"""A loop constraint is right when its relative pose is within 1 m and 5 deg of the ground truth's."""


def constraint_error(T_match_query: np.ndarray, gt_match: np.ndarray, gt_query: np.ndarray) -> tuple[float, float]:
    """Translation (m) and yaw (deg) error of a closure's relative pose against the ground-truth submap frames.

    A closure between places further apart than the evaluation radius can still be a right constraint (the
    submaps overlap over 50 m); this says whether the pose graph gets a true edge.
    """
    if not (np.all(np.isfinite(gt_match)) and np.all(np.isfinite(gt_query))):
        return float("nan"), float("nan")
    truth = np.linalg.inv(gravity_aligned(gt_match)) @ gravity_aligned(gt_query)
    error = np.linalg.inv(truth) @ np.asarray(T_match_query, dtype=np.float64)
    return float(np.linalg.norm(error[:3, 3])), abs(math.degrees(yaw_of(error)))


def evaluate_closures(
    candidates: list[LoopCandidate],
    submaps: list[tuple[int, float, np.ndarray, float]],
    truth: GroundTruth,
    config: PipelineConfig,
    radius: float = 8.0,
) -> dict[str, Any]:
    """Precision and recall of the loop closures against ground truth.

    A closure is correct when the ground-truth key poses of its two submaps are within `radius` metres
    (horizontal). A query submap is a positive when some earlier submap, outside the pipeline's recent
    exclusion, lies within `radius`; recall = positives with a correct closure / positives.
    """
    ids = np.array([s[0] for s in submaps], dtype=np.int64)
    stamps = np.array([s[1] for s in submaps], dtype=np.float64)
    travelled = np.array([s[3] for s in submaps], dtype=np.float64)
    gt = truth.at(stamps)
    pos = gt[:, :2, 3]
    row = {int(i): k for k, i in enumerate(ids)}
    m = config.matching
    positives = np.zeros(len(ids), bool)
    for j in range(len(ids)):
        eligible = (stamps <= stamps[j] - m.exclude_recent_s) & (travelled <= travelled[j] - m.exclude_recent_m)
        if eligible.any() and np.all(np.isfinite(pos[j])):
            d = np.linalg.norm(pos[eligible] - pos[j], axis=1)
            positives[j] = bool(np.nanmin(d) <= radius) if np.isfinite(d).any() else False
    tp = fp = other = 0
    found = np.zeros(len(ids), bool)
    per_candidate = []
    for c in candidates:
        if c.query_id not in row or c.match_id not in row:
            other += 1  # e.g. a match in a loaded database of another session: no ground truth for it
            per_candidate.append(None)
            continue
        qi, mi = row[c.query_id], row[c.match_id]
        d = float(np.linalg.norm(pos[qi] - pos[mi]))
        ok = bool(np.isfinite(d) and d <= radius)
        t_err, yaw_err = constraint_error(c.relative_pose, gt[mi], gt[qi])
        per_candidate.append(
            {
                "query_id": c.query_id,
                "match_id": c.match_id,
                "gt_distance": d,
                "correct": ok,
                "translation_error_m": t_err,
                "yaw_error_deg": yaw_err,
                "constraint_ok": bool(t_err <= CONSTRAINT_TOLERANCE[0] and yaw_err <= CONSTRAINT_TOLERANCE[1]),
            }
        )
        tp += ok
        fp += not ok
        found[qi] |= ok
    n_pos = int(positives.sum())
    judged = [p for p in per_candidate if p is not None]
    return {
        "constraints_ok": sum(p["constraint_ok"] for p in judged),
        "constraint_tolerance": {"translation_m": CONSTRAINT_TOLERANCE[0], "yaw_deg": CONSTRAINT_TOLERANCE[1]},
        "radius_m": radius,
        "closures": len(candidates),
        "true_positives": tp,
        "false_positives": fp,
        "unevaluated": other,
        "precision": tp / (tp + fp) if tp + fp else float("nan"),
        "positives": n_pos,
        "recall": float((found & positives).sum() / n_pos) if n_pos else float("nan"),
        "per_candidate": per_candidate,
        "gt_positions": pos,
    }


def pose_graph_ate(
    candidates: list[LoopCandidate], submaps: list[tuple[int, float, np.ndarray, float]], truth_poses: np.ndarray
) -> dict[str, Any]:
    """ATE of the submap key poses from odometry alone and after the GTSAM pose graph with the closures: robust
    (GNC, `ate_after_m`), without a robust kernel (`ate_after_plain_m`) and with a Huber kernel."""
    from spherevlad_ros.pipeline.pose_graph import LoopConstraint, absolute_trajectory_error, optimise_pose_graph

    poses = np.stack([s[2] for s in submaps]) if submaps else np.zeros((0, 4, 4))
    row = {int(s[0]): k for k, s in enumerate(submaps)}
    loops = [
        LoopConstraint(row[c.match_id], row[c.query_id], c.relative_pose, c.covariance)
        for c in candidates
        if c.match_id in row and c.query_id in row
    ]
    before = absolute_trajectory_error(poses, truth_poses)
    try:
        optimised = optimise_pose_graph(poses, loops) if loops else poses
        # The same graph with today's alternatives: no robust kernel, and a Huber kernel.
        plain = optimise_pose_graph(poses, loops, robust=False) if loops else poses
        huber = optimise_pose_graph(poses, loops, kernel="huber") if loops else poses
    except ImportError:
        return {"ate_before_m": before, "ate_after_m": float("nan"), "loops": len(loops), "note": "gtsam missing"}
    return {
        "ate_before_m": before,
        "ate_after_m": absolute_trajectory_error(optimised, truth_poses),
        "ate_after_plain_m": absolute_trajectory_error(plain, truth_poses),
        "ate_after_huber_m": absolute_trajectory_error(huber, truth_poses),
        "kernel": "gnc",
        "loops": len(loops),
        "optimised": optimised,
    }


def plot_replay(
    path: Path,
    submaps: list[tuple[int, float, np.ndarray, float]],
    candidates: list[LoopCandidate],
    evaluation: dict[str, Any] | None,
    optimised: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """PNG of the trajectory (ground truth when known, else odometry) with the closures drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from spherevlad_ros.pipeline.pose_graph import align_points

    odo = np.array([s[2][:3, 3] for s in submaps]).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(8, 8))
    if evaluation is not None and len(odo) >= 3 and np.isfinite(evaluation["gt_positions"]).all():
        gt = np.c_[evaluation["gt_positions"], np.zeros(len(odo))]
        ax.plot(gt[:, 0], gt[:, 1], "k-", lw=1.0, label="ground truth")
        xy = align_points(odo, gt)[:, :2]
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=0.8, alpha=0.8, label="KISS-ICP odometry")
        if optimised is not None and len(optimised) == len(odo):
            o = align_points(optimised[:, :3, 3], gt)
            ax.plot(o[:, 0], o[:, 1], "-", color="tab:orange", lw=0.8, label="pose graph")
        base = gt[:, :2]
    else:
        ax.plot(odo[:, 0], odo[:, 1], "-", color="tab:blue", lw=1.0, label="KISS-ICP odometry")
        base = odo[:, :2]
    row = {int(s[0]): k for k, s in enumerate(submaps)}
    marks = (evaluation or {}).get("per_candidate") or [None] * len(candidates)
    labelled = set()
    for c, mark in zip(candidates, marks, strict=False):
        if c.query_id not in row or c.match_id not in row:
            continue
        a, b = base[row[c.query_id]], base[row[c.match_id]]
        if mark is None:
            kind = "closure"
        elif mark["correct"]:
            kind = "correct closure"
        elif mark.get("constraint_ok"):
            kind = "places further apart, right relative pose"
        else:
            kind = "wrong closure"
        color = {"wrong closure": "tab:red", "places further apart, right relative pose": "tab:olive"}.get(
            kind, "tab:green"
        )
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color=color, lw=2.0, label=None if kind in labelled else kind)
        ax.plot(a[0], a[1], "o", color=color, ms=3)
        labelled.add(kind)
    ax.set_aspect("equal", adjustable="datalim")  # a square plot even for a long, straight drive
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "loop closures")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _rpy(T: np.ndarray) -> tuple[float, float, float]:
    from scipy.spatial.transform import Rotation

    r, p, y = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    return float(r), float(p), float(y)


def write_closures(out: Path, candidates: list[LoopCandidate], evaluation: dict[str, Any] | None) -> list[Path]:
    """closures.csv (one row per closure) and closures.json (full records) under `out`."""
    out.mkdir(parents=True, exist_ok=True)
    marks = (evaluation or {}).get("per_candidate") or [None] * len(candidates)
    header = ["query_id", "match_id", "query_stamp", "match_stamp", "descriptor_distance", "fitness", "rmse"]
    header += ["x", "y", "z", "roll", "pitch", "yaw", "gt_distance", "correct", "translation_error_m", "yaw_error_deg"]
    with open(out / "closures.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for c, mark in zip(candidates, marks, strict=False):
            T = c.relative_pose
            w.writerow(
                [c.query_id, c.match_id, f"{c.query_stamp:.9f}", f"{c.match_stamp:.9f}"]
                + [f"{c.descriptor_distance:.6f}", f"{c.fitness:.4f}", f"{c.rmse:.4f}"]
                + [f"{v:.4f}" for v in (*T[:3, 3], *_rpy(T))]
                + (
                    ["", "", "", ""]
                    if mark is None
                    else [
                        f"{mark['gt_distance']:.3f}",
                        int(mark["correct"]),
                        f"{mark['translation_error_m']:.3f}",
                        f"{mark['yaw_error_deg']:.2f}",
                    ]
                )
            )
    records = []
    for c, mark in zip(candidates, marks, strict=False):
        rec = c.to_dict()
        if mark is not None:
            rec.update({k: mark[k] for k in ("gt_distance", "correct", "translation_error_m", "yaw_error_deg")})
            rec["constraint_ok"] = mark["constraint_ok"]
        records.append(rec)
    (out / "closures.json").write_text(json.dumps(_finite(records), indent=1))
    return [out / "closures.csv", out / "closures.json"]


def _finite(value: Any) -> Any:
    """JSON has no NaN/Inf: map them to None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, np.generic):
        return _finite(value.item())
    return value


@dataclass
class ReplayResult:
    candidates: list[LoopCandidate]
    submaps: list[tuple[int, float, np.ndarray, float]]
    stats: dict[str, Any]
    evaluation: dict[str, Any] | None = None
    ate: dict[str, Any] | None = None
    files: list[Path] = field(default_factory=list)
    scans: int = 0
    unreadable: int = 0
    wall_s: float = 0.0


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
    gt_radius: float = 8.0,
    plot: bool = True,
    logger: logging.Logger | None = None,
) -> ReplayResult:
    """Run the pipeline over a bag; see the module docstring.

    `rate`: None = as fast as possible (the encoding queue blocks instead of dropping), else a real-time
    factor (1.0 = real time; the queue drops like the live node). `poses`: a TUM/KITTI pose file or a
    nav_msgs/Odometry topic of the bag. `database`: a prior database to load first.
    """
    config = config or PipelineConfig()
    config.worker.block_when_full = rate is None
    log = logger or LOG
    info = bag_info(bag, topic)
    truth = GroundTruth.from_spec(poses, info.bag) if poses else None
    distances: dict[int, float] = {}
    pose_stamps: dict[int, float] = {}

    def remember(submap: Any) -> None:
        distances[int(submap.id)] = float(submap.distance)
        if getattr(submap, "pose_stamp", None) is not None:
            pose_stamps[int(submap.id)] = float(submap.pose_stamp)

    pipeline = PlaceRecognitionPipeline(config, descriptor=descriptor, on_submap=remember, logger=log)
    if not pipeline.trained:
        log.warning("THE MODEL IS UNTRAINED: closures from this replay say nothing about SphereVLAD++ quality")
    try:
        if database is not None:
            pipeline.load_database(database, localisation_only=localisation_only)
        start = time.perf_counter()
        stamps: list[float] = []
        first: float | None = None
        scans = iter_scans(info)
        if progress:
            from tqdm import tqdm

            scans = tqdm(scans, total=info.count, desc="replay", unit="scan")
        for scan in scans:
            stamps.append(scan.stamp)
            if rate is not None:
                first = scan.stamp if first is None else first
                delay = (scan.stamp - first) / rate - (time.perf_counter() - start)
                if delay > 0:
                    time.sleep(delay)
            pipeline.process_scan(scan)
        pipeline.flush()
        pipeline.wait_idle(None)
        wall = time.perf_counter() - start
        candidates = pipeline.candidates()
        submaps = [(i, s, P, distances.get(i, math.nan)) for i, s, P in pipeline.submap_poses()]
        result = ReplayResult(candidates, submaps, pipeline.stats(), scans=len(stamps), wall_s=wall)
        result.unreadable = info.unreadable
        if truth is not None:
            truth.scan_stamps = np.asarray(stamps)
            # Ground truth where the odometry's poses hold (a deskewed sweep's last point), unless it is
            # matched to the scans by order (KITTI pose files).
            timed = submaps if truth.by_order else [(i, pose_stamps.get(i, s), P, d) for i, s, P, d in submaps]
            result.evaluation = evaluate_closures(candidates, timed, truth, config, gt_radius)
            gt = truth.at(np.array([s[1] for s in timed]))
            result.ate = pose_graph_ate(candidates, submaps, gt)
        if out is not None:
            out = Path(out)
            result.files += write_closures(out, candidates, result.evaluation)
            result.files.append(pipeline.save_database(out / "database"))
            summary = {
                "bag": str(info.bag),
                "topic": topic,
                "scans": len(stamps),
                "unreadable": info.unreadable,
                "wall_s": wall,
                "model_trained": pipeline.trained,
                "stats": result.stats,
                "evaluation": {k: v for k, v in (result.evaluation or {}).items() if k not in ("gt_positions",)},
                "ate": {k: v for k, v in (result.ate or {}).items() if k != "optimised"},
                "config": config.to_dict(),
            }
            (out / "summary.json").write_text(json.dumps(_finite(summary), indent=1, default=str))
            result.files.append(out / "summary.json")
            if plot and submaps:
                optimised = (result.ate or {}).get("optimised")
                title = f"{info.bag.name}: {len(candidates)} closures"
                if result.evaluation:
                    ev = result.evaluation
                    title += f", precision {ev['precision']:.2f}, recall {ev['recall']:.2f}"
                png = plot_replay(out / "trajectory.png", submaps, candidates, result.evaluation, optimised, title)
                result.files.append(png)
        return result
    finally:
        pipeline.close()
