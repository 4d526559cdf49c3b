"""Loop closures against ground truth: precision/recall, constraint errors, ATE before/after a pose graph,
and the closures written as CSV/JSON."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.geometry import gravity_aligned, roll_pitch_yaw, yaw_of
from spherevlad_ros.core.jsonsafe import json_safe
from spherevlad_ros.core.types import LoopCandidate
from spherevlad_ros.errors import DatasetError
from spherevlad_ros.evaluation.pose_graph import LoopConstraint, optimise_pose_graph
from spherevlad_ros.evaluation.trajectory import ate
from spherevlad_ros.io.bags import read_pose_topic
from spherevlad_ros.io.poses import detect_pose_format, interpolate_poses, read_kitti_poses, read_tum_poses

GT_RADIUS = 8.0
"""Metres within which a closure's two key poses count as the same place (replay and the CLI default)."""

SubmapRow = tuple[int, float, np.ndarray, float]
"""(id, stamp, T_world_submap, travelled distance) of one submap."""


class GroundTruth:
    """Ground-truth LiDAR poses: a TUM file or odometry topic (interpolated at stamps) or a KITTI file (by order)."""

    def __init__(self, stamps: np.ndarray | None, poses: np.ndarray, by_order: bool = False) -> None:
        self.stamps, self.poses, self.by_order = stamps, poses, by_order
        self.scan_stamps: np.ndarray | None = None

    @classmethod
    def from_spec(cls, spec: str, bag: Path) -> GroundTruth:
        """A TUM/KITTI pose file, else a pose topic (Odometry, PoseStamped, ...) of `bag`."""
        path = Path(spec)
        if not path.is_file():
            try:
                return cls(*read_pose_topic(bag, spec))
            except DatasetError as exc:
                raise DatasetError(
                    f"ground truth {spec!r} is neither a pose file nor an odometry topic ({exc})"
                ) from exc
        if detect_pose_format(path) == "kitti":
            return cls(None, read_kitti_poses(path), by_order=True)
        return cls(*read_tum_poses(path))

    def at(self, stamps: np.ndarray) -> np.ndarray:
        """Poses (n, 4, 4) at scan stamps; NaN where not covered."""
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
    submaps: list[SubmapRow],
    truth: GroundTruth,
    config: PipelineConfig,
    radius: float = GT_RADIUS,
) -> dict[str, Any]:
    """Precision and recall of the loop closures against ground truth.

    A closure is correct when the ground-truth key poses of its two submaps are within `radius` metres
    (horizontal). A query submap is a positive when some earlier submap, outside the pipeline's recent
    exclusion, lies within `radius`; recall = positives with a correct closure / positives. A closure without
    ground truth for both submaps (another session's match, a submap past the last ground-truth pose) is counted
    in `unevaluated`, not as false.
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
        if not np.isfinite(d):
            other += 1  # the ground truth does not cover one of the two submaps (e.g. past its last pose)
            per_candidate.append(None)
            continue
        ok = bool(d <= radius)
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
        "missed": [int(ids[k]) for k in np.flatnonzero(positives & ~found)],
        "gt_positions": pos,
    }


def pose_graph_ate(
    candidates: list[LoopCandidate], submaps: list[SubmapRow], truth_poses: np.ndarray
) -> dict[str, Any]:
    """ATE of the submap key poses from odometry alone and after the GTSAM pose graph with the closures: robust
    (GNC, `ate_after_m`), without a robust kernel (`ate_after_plain_m`) and with a Huber kernel."""
    poses = np.stack([s[2] for s in submaps]) if submaps else np.zeros((0, 4, 4))
    row = {int(s[0]): k for k, s in enumerate(submaps)}
    loops = [
        LoopConstraint(row[c.match_id], row[c.query_id], c.relative_pose, c.covariance)
        for c in candidates
        if c.match_id in row and c.query_id in row
    ]
    before = ate(poses, truth_poses)
    try:
        optimised = optimise_pose_graph(poses, loops) if loops else poses
        # The same graph with today's alternatives: no robust kernel, and a Huber kernel.
        plain = optimise_pose_graph(poses, loops, robust=False) if loops else poses
        huber = optimise_pose_graph(poses, loops, kernel="huber") if loops else poses
    except ImportError:
        return {"ate_before_m": before, "ate_after_m": float("nan"), "loops": len(loops), "note": "gtsam missing"}
    return {
        "ate_before_m": before,
        "ate_after_m": ate(optimised, truth_poses),
        "ate_after_plain_m": ate(plain, truth_poses),
        "ate_after_huber_m": ate(huber, truth_poses),
        "kernel": "gnc",
        "loops": len(loops),
        "optimised": optimised,
    }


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
                + [f"{v:.4f}" for v in (*T[:3, 3], *roll_pitch_yaw(T))]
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
    (out / "closures.json").write_text(json.dumps(json_safe(records), indent=1))
    return [out / "closures.csv", out / "closures.json"]
