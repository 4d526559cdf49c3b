"""The verification ICP against small_gicp and kiss-icp's registration, on a replay's closures.

Reads a `spherevlad replay --out DIR` (or `spherevlad demo --out DIR`) folder: its closures.json, database
(the verification clouds) and ground_truth.tum / odometry.tum (the submap key poses). For every published
closure (a true place) and for one wrong pair per closure (the same query against a submap more than 30 m away
on the ground truth), runs the shipped `verify()` with each ICP plugged in, so every gate after ICP (fitness,
rmse, offset, degeneracy, slide test) judges each one the same way. Prints per ICP: the median and p90 time of
the ICP call and of the whole verification per closure, the median / p90 / max translation and rotation error
of the accepted true closures against the ground truth, and accepted / rejected counts for both kinds of pair.

    .venv/bin/python bench/verification_icp.py DIR [--limit 0]

ICP time counts the target's preparation (normals, covariances, k-d tree or voxel map) once per candidate, as
verify() does. Every ICP runs on one thread, each pair with every ICP in turn (load changes hit all alike).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import small_gicp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from spherevlad_ros.core import verification
from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.database_store import read_database
from spherevlad_ros.core.geometry import align_rigid, gravity_aligned
from spherevlad_ros.io.poses import read_tum_poses

IcpFn = Callable[..., tuple[np.ndarray, float, float, np.ndarray]]


def point_to_point_icp(source, target_tree, target, initial, max_iter, max_correspondence, cache=None):
    """The verification ICP before small_gicp: point-to-point over a cKDTree, shrinking correspondence radius."""
    T = initial.copy()
    radii = np.geomspace(max_correspondence * 4.0, max_correspondence, num=max(2, max_iter // 3))
    for it in range(max_iter):
        radius = float(radii[min(it, len(radii) - 1)])
        moved = source @ T[:3, :3].T + T[:3, 3]
        dist, idx = target_tree.query(moved, distance_upper_bound=radius, workers=1)
        inliers = np.isfinite(dist)
        if inliers.sum() < 10:
            break
        step = align_rigid(moved[inliers], target[idx[inliers]])
        T = step @ T
        if it >= len(radii) and np.linalg.norm(step[:3, 3]) < 1e-3 and abs(step[0, 1]) < 1e-4:
            break
    return (T, *verification.alignment_fit(source, target_tree, T, max_correspondence))


def small_gicp_icp(kind: str, coarse: float) -> IcpFn:
    """small_gicp.align (kind: 'GICP', 'VGICP') with a coarse pass at `coarse` x the radius first."""

    def prepare(points: np.ndarray) -> tuple:
        cloud = small_gicp.PointCloud(np.asarray(points, dtype=np.float64))  # voxelised already: no downsampling
        kd = small_gicp.KdTree(cloud, num_threads=1)
        small_gicp.estimate_normals_covariances(cloud, kd, num_neighbors=10, num_threads=1)
        return cloud, kd

    def run(source, tree, target, initial, max_iter, max_corr, cache=None):
        cache = {} if cache is None else cache  # one per verify(): the target is prepared once per candidate
        if kind not in cache:
            tgt, tgt_tree = prepare(target)
            if kind == "VGICP":
                tgt_tree = small_gicp.GaussianVoxelMap(max_corr)
                tgt_tree.insert(tgt)
            cache[kind] = (tgt, tgt_tree)
        tgt, tgt_tree = cache[kind]
        src, _ = prepare(source)
        T = np.asarray(initial, dtype=np.float64)
        for radius in (max_corr * coarse, max_corr) if coarse > 1 else (max_corr,):
            if kind == "VGICP":
                result = small_gicp.align(tgt_tree, src, T, num_threads=1, max_iterations=max_iter)
            else:
                result = small_gicp.align(
                    tgt,
                    src,
                    tgt_tree,
                    T,
                    registration_type=kind,
                    max_correspondence_distance=radius,
                    num_threads=1,
                    max_iterations=max_iter,
                )
            T = np.asarray(result.T_target_source, dtype=np.float64)
        return (T, *verification.alignment_fit(source, tree, T, max_corr))

    return run


def kiss_icp_icp(coarse: float) -> IcpFn:
    """kiss-icp's point-to-point registration against a voxel hash map of the target (its odometry's ICP)."""
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration

    def run(source, tree, target, initial, max_iter, max_corr, cache=None):
        cache = {} if cache is None else cache
        if "kiss" not in cache:
            cache["kiss"] = VoxelHashMap(voxel_size=max_corr, max_distance=1e6, max_points_per_voxel=20)
            cache["kiss"].add_points(np.asarray(target, dtype=np.float64))
        voxel_map = cache["kiss"]
        registration = Registration(max_num_iterations=max_iter, convergence_criterion=1e-4, max_num_threads=1)
        T = registration.align_points_to_map(
            np.asarray(source, dtype=np.float64),
            voxel_map,
            np.asarray(initial, dtype=np.float64),
            max_correspondance_distance=max_corr * coarse,
            kernel=max_corr / 3.0,
        )
        T = np.asarray(T, dtype=np.float64)
        return (T, *verification.alignment_fit(source, tree, T, max_corr))

    return run


def errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (deg) of T against the true relative pose."""
    e = np.linalg.inv(truth) @ T
    angle = math.degrees(math.acos(np.clip((np.trace(e[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(e[:3, 3])), angle


def load(run: Path) -> tuple[list[dict], dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Closures, verification clouds by submap id, ground-truth key poses by submap id."""
    closures = json.loads((run / "closures.json").read_text())
    entries = read_database(run / "database").entries
    clouds = {int(e.id): np.asarray(e.cloud, dtype=np.float64) for e in entries}
    odo_stamps, _ = read_tum_poses(run / "odometry.tum")
    gt_stamps, gt_poses = read_tum_poses(run / "ground_truth.tum")
    if len(odo_stamps) != len(entries):
        raise SystemExit(f"{run}: odometry.tum has {len(odo_stamps)} rows for {len(entries)} submaps")
    by_stamp = {round(float(s), 6): P for s, P in zip(gt_stamps, gt_poses, strict=True)}
    truth = {}
    for stamp, e in zip(odo_stamps, entries, strict=True):
        P = by_stamp.get(round(float(stamp), 6))
        if P is not None:
            truth[int(e.id)] = gravity_aligned(P)
    return closures, clouds, truth


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a spherevlad replay/demo --out folder")
    parser.add_argument("--limit", type=int, default=0, help="at most this many closures (0 = all)")
    args = parser.parse_args()
    closures, clouds, truth = load(args.run)
    if args.limit:
        closures = closures[: args.limit]
    ids = np.array(sorted(truth))
    pairs = []  # (kind, query, match, yaws)
    for c in closures:
        q, m = int(c["query_id"]), int(c["match_id"])
        if q in truth and m in truth:
            pairs.append(("true", q, m, [c["yaw"]]))
            d = np.array([np.linalg.norm(truth[i][:2, 3] - truth[q][:2, 3]) for i in ids])
            far = ids[(d > 30.0) & (ids < q)]
            if len(far):
                pairs.append(("wrong", q, int(far[np.argmin(np.abs(far - m))]), [c["yaw"], c["yaw"] + math.pi]))
    config = PipelineConfig().verification
    methods: dict[str, IcpFn] = {
        "point-to-point, cKDTree (before)": point_to_point_icp,
        "small_gicp PLANE_ICP (shipped)": verification.icp,
        "small_gicp GICP": small_gicp_icp("GICP", 2.0),
        "small_gicp VGICP": small_gicp_icp("VGICP", 2.0),
        "kiss-icp registration": kiss_icp_icp(2.0),
    }
    print(
        f"{args.run}: {sum(p[0] == 'true' for p in pairs)} closures with ground truth, "
        f"{sum(p[0] == 'wrong' for p in pairs)} wrong pairs (>30 m apart); one thread each; ms on this machine now"
    )
    print(
        "| ICP | ICP ms median / p90 | verify ms median / p90 | true accepted | translation error m median / p90 / max"
        " | rotation error deg median / p90 / max | wrong accepted | wrong reaching ICP |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    original = verification.icp
    installed = methods
    icp_ms: dict[str, list[float]] = {name: [] for name in installed}
    verify_ms: dict[str, list[float]] = {name: [] for name in installed}
    t_err: dict[str, list[float]] = {name: [] for name in installed}
    r_err: dict[str, list[float]] = {name: [] for name in installed}
    accepted = {name: {"true": 0, "wrong": 0} for name in installed}
    reached = dict.fromkeys(installed, 0)
    try:
        for kind, q, m, yaws in pairs:  # every ICP on a pair in turn, so changes of the machine's load hit all
            for name, fn in installed.items():

                def timed(*a, fn=fn, times=icp_ms[name], **k):
                    t0 = time.perf_counter()
                    out = fn(*a, **k)
                    times.append((time.perf_counter() - t0) * 1e3)
                    return out

                verification.icp = timed
                before = len(icp_ms[name])
                t0 = time.perf_counter()
                result = verification.verify(clouds[q], clouds[m], yaws, config)
                accepted[name][kind] += result.accepted
                if kind == "wrong":
                    reached[name] += len(icp_ms[name]) > before
                    continue
                verify_ms[name].append((time.perf_counter() - t0) * 1e3)
                if result.accepted:
                    te, re = errors(result.relative_pose, np.linalg.inv(truth[m]) @ truth[q])
                    t_err[name].append(te)
                    r_err[name].append(re)
    finally:
        verification.icp = original
    n_true = sum(p[0] == "true" for p in pairs)
    n_wrong = len(pairs) - n_true

    def stats(v: list[float], fmt: str) -> str:
        if not v:
            return "-"
        return " / ".join(format(x, fmt) for x in (np.median(v), np.percentile(v, 90), np.max(v)))

    for name in methods:
        print(
            f"| {name} | {np.median(icp_ms[name]):.0f} / {np.percentile(icp_ms[name], 90):.0f} | "
            f"{np.median(verify_ms[name]):.0f} / {np.percentile(verify_ms[name], 90):.0f} | "
            f"{accepted[name]['true']} / {n_true} | {stats(t_err[name], '.3f')} | {stats(r_err[name], '.2f')} | "
            f"{accepted[name]['wrong']} / {n_wrong} | {reached[name]} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
