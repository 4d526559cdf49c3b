"""Loop closures a map can trust (issue 18): degeneracy and slide tests in verification, pairwise consistency,
and a robust pose graph, on scenes that look like the failure: long straight streets of repeated facades."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from spherevlad_ros.core.config import ConsistencyConfig, PipelineConfig, VerificationConfig
from spherevlad_ros.core.consistency import ConsistencyFilter, loop_error
from spherevlad_ros.core.degeneracy import horizontal_sigma
from spherevlad_ros.core.geometry import yaw_matrix
from spherevlad_ros.core.verification import prepare_cloud, verify
from spherevlad_ros.evaluation.pose_graph import LoopConstraint, absolute_trajectory_error, optimise_pose_graph

PERIOD = 4.0
"""Metres between the pilasters of the repeated facade; 80 m is 20 periods, so the two places look alike."""


def _box(rng: np.random.Generator, lo, hi, density: float) -> np.ndarray:
    """Points on the six faces of an axis-aligned box, `density` per square metre."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    faces = []
    for axis in range(3):
        a, b = (k for k in range(3) if k != axis)
        n = max(int(size[a] * size[b] * density), 4)
        for side in (lo[axis], hi[axis]):
            p = lo + rng.random((n, 3)) * size
            p[:, axis] = side
            faces.append(p)
    return np.concatenate(faces)


def street_submap(
    centre: float,
    seed: int,
    *,
    pilasters: bool = True,
    clutter: float = 1.0,
    radius: float = 50.0,
    lateral: float = 0.0,
) -> np.ndarray:
    """A submap centred `centre` metres along a straight street (x axis) and `lateral` metres across it, in its
    own frame: ground, continuous facades 9 m either side with a pilaster every PERIOD metres, and parked cars,
    poles and trees whose places are fixed along the street (the same on every visit). `seed` draws the sampling
    noise of this visit."""
    rng = np.random.default_rng(seed)
    x0, x1 = centre - radius, centre + radius
    density = 6.0
    ground = rng.random((int(2 * radius * 20 * density / 2), 3)) * [2 * radius, 20.0, 0.0] + [x0, -10.0, 0.0]
    parts = [ground]
    for side in (-1.0, 1.0):
        facade = rng.random((int(2 * radius * 12 * density / 2), 3)) * [2 * radius, 0.0, 12.0]
        parts.append(facade + np.array([x0, side * 9.0, 0.0]))
        if pilasters:
            for k in np.arange(np.floor(x0 / PERIOD), np.ceil(x1 / PERIOD) + 1):
                y = side * 9.0 - side * 0.3
                parts.append(
                    _box(
                        rng,
                        [k * PERIOD - 0.4, min(y, side * 9.0), 0],
                        [k * PERIOD + 0.4, max(y, side * 9.0), 12],
                        density,
                    )
                )
    places = np.random.default_rng(7)  # the street's furniture: one draw for every visit
    for x in np.arange(-500.0, 500.0, 1.0):
        r = places.random(6)
        if not x0 <= x <= x1:
            continue
        if r[0] < 0.35 * clutter:
            y = 6.5 if r[1] < 0.5 else -6.5
            parts.append(_box(rng, [x, y - 0.9, 0], [x + 4.2, y + 0.9, 1.5], density))
        if r[2] < 0.08 * clutter:
            y = 7.8 if r[3] < 0.5 else -7.8
            parts.append(_box(rng, [x - 0.1, y - 0.1, 0], [x + 0.1, y + 0.1, 6], density * 4))
        if r[4] < 0.08 * clutter:
            y = 7.5 if r[5] < 0.5 else -7.5
            crown = np.random.default_rng(int(x) + 1000).normal(0, 1.2, (300, 3)) + np.array([x, y, 5.0])
            parts += [crown, _box(rng, [x - 0.15, y - 0.15, 0], [x + 0.15, y + 0.15, 4], density * 4)]
    pts = np.concatenate(parts)
    pts = pts[np.abs(pts[:, 0] - centre) <= radius] - [centre, lateral, 0.0]
    return prepare_cloud(pts + rng.normal(0, 0.03, pts.shape), VerificationConfig())


def _passes_todays_gate(result, cfg: VerificationConfig) -> bool:
    return result.fitness >= cfg.min_fitness and result.rmse <= cfg.max_icp_rmse


def test_verification_rejects_a_look_alike_80_m_along_a_repetitive_street():
    """The mechanism of the issue: fitness about 0.8-0.9, ICP stuck near a zero offset along the street, 80 m
    from the truth. Fitness and rmse alone accept it (the code before issue 18 did)."""
    cfg = VerificationConfig()
    result = verify(street_submap(0.0, 1), street_submap(80.0, 2), [0.0], cfg)
    assert 0.75 <= result.fitness <= 0.93 and _passes_todays_gate(result, cfg)
    assert abs(result.relative_pose[0, 3] - (-80.0)) > 70.0  # slid along the axis, nowhere near the truth
    assert not result.accepted, result
    assert result.reason.startswith(("ambiguous", "degenerate"))


def test_verification_accepts_a_true_revisit_on_the_same_street():
    cfg = VerificationConfig()
    result = verify(street_submap(2.0, 3), street_submap(0.0, 4), [0.0], cfg)
    assert result.accepted, result.reason
    assert abs(result.relative_pose[0, 3] - 2.0) < 0.6 and abs(result.relative_pose[1, 3]) < 0.3
    assert result.constraint >= cfg.min_constraint and result.ambiguity < cfg.max_ambiguity


def test_a_revisit_12_m_along_the_street_is_beyond_the_offset_gate():
    cfg = VerificationConfig()
    result = verify(street_submap(12.0, 3), street_submap(0.0, 4), [0.0], cfg)
    assert abs(result.relative_pose[0, 3] - 12.0) < 1.0 and _passes_todays_gate(result, cfg)
    assert not result.accepted and "apart" in result.reason


def test_a_closure_is_not_snapped_to_the_voxel_grid():
    """Both clouds are 0.8 m voxel centroids in their own frames, 1.3 m apart along the street: point-to-point ICP
    alone stops about 0.2 m off, toward 1.6 m (two voxels), where the grids line up. The point-to-plane refinement
    lands within centimetres."""
    cfg = VerificationConfig()
    for lateral in (0.25, 0.6):
        result = verify(street_submap(1.3, 3, lateral=lateral), street_submap(0.0, 4), [0.0], cfg)
        assert result.accepted, result.reason
        error = result.relative_pose[:3, 3] - [1.3, lateral, 0.0]
        assert np.all(np.abs(error) < 0.08), error


def test_the_covariance_does_not_claim_more_than_the_voxels_allow():
    """Thousands of matched points would give a point-to-plane covariance of about a centimetre; voxel centroids
    of two differently placed grids locate a surface only to within a voxel, whatever their number. Every
    translation axis keeps at least voxel / sqrt(12), every rotation that over the lever arm; more points do not
    shrink it, and the pose error stays inside it."""
    query, match = street_submap(1.3, 3, lateral=0.35), street_submap(0.0, 4)
    floor = VerificationConfig().voxel_size / np.sqrt(12.0)
    for max_points in (1000, 10000):
        result = verify(query, match, [0.0], VerificationConfig(max_points=max_points))
        sigma = np.sqrt(np.diag(result.covariance))
        assert result.accepted and np.all(sigma[:3] >= floor) and np.all(sigma[:3] < 2.0 * floor), sigma
        assert np.all(sigma[3:] > 0.002), sigma  # radians: the lever arm is tens of metres, not hundreds
        error = result.relative_pose[:3, 3] - [1.3, 0.35, 0.0]
        assert np.all(np.abs(error) < 2.0 * sigma[:3]), (error, sigma)


def test_a_bare_corridor_is_degenerate_and_its_covariance_says_along_which_axis():
    """Plain facades and ground: translation along the street is unobservable. Measured with the gates off,
    the covariance is far larger along the street (x) than across it (y); with the gates on it is rejected."""
    query, match = (
        street_submap(1.0, 5, pilasters=False, clutter=0.0),
        street_submap(0.0, 6, pilasters=False, clutter=0.0),
    )
    measuring = VerificationConfig(min_constraint=0.0, max_ambiguity=0.0)
    result = verify(query, match, [0.0], measuring)
    assert result.accepted and result.constraint < 0.01
    cov = result.covariance
    assert cov[0, 0] > 100.0 * cov[1, 1]
    assert horizontal_sigma(cov) == pytest.approx(np.sqrt(cov[0, 0]), rel=0.05)
    gated = verify(query, match, [0.0], VerificationConfig())
    assert not gated.accepted and gated.reason.startswith("degenerate")


# ---------------------------------------------------------------- consistency


def _pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    T = yaw_matrix(yaw)
    T[:2, 3] = [x, y]
    return T


def _closure(query: int, match: int, along: float = 0.0, spacing: float = 3.0, error: float = 0.0):
    """A closure on a straight street driven twice: first-pass submap k at x = spacing * k, second-pass submap
    q at x = spacing * (q - 100) + along, in an odometry frame offset from the first pass's (drift). `error`
    slides the closure's relative pose along the street."""
    world_query, world_match = _pose(spacing * (query - 100) + along), _pose(spacing * match)
    return SimpleNamespace(
        query_id=query,
        match_id=match,
        match_session="",
        relative_pose=np.linalg.inv(world_match) @ world_query @ _pose(error),
        query_pose=_pose(1.5, 0.5, 0.02) @ world_query,
        match_pose=world_match,
        latency_ms=0.0,
    )


def test_loop_error_is_zero_for_two_true_closures_and_metres_for_a_slid_one():
    a, b = _closure(100, 0), _closure(101, 1)
    t, r, _ = loop_error(a.relative_pose, a.query_pose, a.match_pose, b.relative_pose, b.query_pose, b.match_pose)
    assert t < 1e-6 and r < 1e-6
    c = _closure(101, 1, error=4.0)
    t, _, _ = loop_error(a.relative_pose, a.query_pose, a.match_pose, c.relative_pose, c.query_pose, c.match_pose)
    assert t == pytest.approx(4.0, abs=1e-6)


def test_consistency_publishes_a_closure_once_a_neighbour_agrees_and_drops_a_lonely_one():
    clock = iter(np.arange(0.0, 100.0, 0.5))
    f = ConsistencyFilter(ConsistencyConfig(window=3), clock=lambda: float(next(clock)))
    assert f.submit(_closure(100, 0), 100) == []  # waits for support
    published = f.submit(_closure(101, 1), 101)
    assert [c.query_id for c in published] == [100, 101]
    assert published[0].latency_ms == pytest.approx(500.0)  # waited one submap (0.5 s on this clock)
    assert [c.query_id for c in f.submit(_closure(102, 2), 102)] == [102]  # supported at once
    # A closure slid 4 m along the street (repeated facades) finds no agreeing neighbour and is dropped.
    assert f.submit(_closure(110, 10, error=4.0), 110) == []
    for q in range(111, 114):
        assert f.submit(None, q) == []
    assert f.rejected == 1 and f.waiting == 0


def test_a_look_alike_a_block_away_asks_odometry_for_too_large_a_correction():
    """Consistent aliasing (every query of a pass matches the building 96 m on) passes the pairwise check; the
    odometry check drops it: 96 m of correction after 300 m of travel is far beyond a few percent of drift."""
    f = ConsistencyFilter(ConsistencyConfig(window=3))
    aliased = [_closure(100 + k, k, along=96.0, error=-96.0) for k in range(3)]
    for c in aliased:
        c.travelled = 300.0
    assert f.agree(aliased[0], aliased[1])
    assert all(f.submit(c, c.query_id) == [] for c in aliased) and f.implausible == 3
    true = [_closure(110 + k, 10 + k) for k in range(2)]
    for c in true:
        c.travelled = 300.0
    assert f.submit(true[0], 110) == [] and f.submit(true[1], 111) == true
    other_session = _closure(120, 20, along=96.0, error=-96.0)  # no common frame with odometry: no odometry check
    assert f.plausible(other_session)


def test_consistency_off_publishes_every_closure_at_once():
    f = ConsistencyFilter(ConsistencyConfig(mode="off"))
    closure = _closure(100, 0, error=4.0)
    assert f.submit(closure, 100) == [closure] and f.submit(None, 101) == []


def test_the_gates_are_the_defaults_and_can_be_turned_off():
    cfg = PipelineConfig()
    assert cfg.consistency.mode == "pairwise" and cfg.verification.min_constraint > 0
    assert cfg.verification.max_ambiguity > 0
    off = PipelineConfig.from_dict({"consistency.mode": "off", "verification.max_ambiguity": 0})
    assert off.consistency.mode == "off"
    with pytest.raises(ValueError, match=r"consistency\.mode"):
        PipelineConfig.from_dict({"consistency.mode": "sometimes"})


# ---------------------------------------------------------------- pose graph


def test_closures_with_the_error_of_their_covariance_do_not_make_the_map_worse():
    """Right closures whose relative poses are 0.2 m off (the voxel-grid error, a draw per closure), on odometry
    whose noise is what the graph is told: with the covariance verification publishes (a voxel's quantisation on
    every axis) the graph improves on odometry, and more than with the same closures claimed at the 1 cm of the
    points alone (the graph then bends the odometry to fit each closure's error)."""
    pytest.importorskip("gtsam")
    from spherevlad_ros.core.degeneracy import alignment_covariance

    rng = np.random.default_rng(0)
    n = 60
    truth = [_pose(3.0 * i) for i in range(n // 2)] + [_pose(3.0 * (n - 1 - i), 1.5, np.pi) for i in range(n // 2)]
    odometry = [truth[0]]
    for i in range(1, n):  # the noise optimise_pose_graph is told below: 1.3 cm and 1.1 mrad a 3 m step
        step = np.linalg.inv(truth[i - 1]) @ truth[i] @ _pose(*rng.normal(0, 0.013, 2), rng.normal(0, 1.1e-3))
        odometry.append(odometry[-1] @ step)
    pairs = [(k, n - 1 - k) for k in range(5, n // 2 - 5)]
    biased = [np.linalg.inv(truth[m]) @ truth[q] @ _pose(*rng.normal(0, 0.2, 2)) for m, q in pairs]
    points = rng.normal(0, 20.0, (3000, 3))
    normals = rng.normal(0, 1.0, (3000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    honest = alignment_covariance(points, normals, rng.normal(0, 0.1, 3000), resolution=0.8)
    claimed = alignment_covariance(points, normals, rng.normal(0, 0.1, 3000), resolution=0.0)
    assert np.sqrt(claimed[1, 1]) < 0.02 < 0.2 < np.sqrt(honest[1, 1])
    before = absolute_trajectory_error(np.array(odometry), np.array(truth))

    def graph(cov: np.ndarray) -> float:
        loops = [LoopConstraint(m, q, T, cov) for (m, q), T in zip(pairs, biased, strict=True)]
        optimised = optimise_pose_graph(
            odometry, loops, odometry_sigma_t=0.001, odometry_sigma_r=3e-5, loop_min_sigma_t=0.0, loop_min_sigma_r=0.0
        )
        return absolute_trajectory_error(optimised, np.array(truth))

    assert graph(honest) < min(before, graph(claimed)), (graph(honest), before, graph(claimed))


def test_a_robust_pose_graph_is_not_bent_by_false_closures():
    pytest.importorskip("gtsam")
    n = 40
    truth = [_pose(0.0)]
    for i in range(1, n + 1):
        theta = 2 * np.pi * i / n
        truth.append(_pose(20 * np.cos(theta) - 20, 20 * np.sin(theta), theta + np.pi / 2))
    truth[0] = _pose(0.0, 0.0, np.pi / 2)
    drifted = [truth[0]]
    for i in range(1, n + 1):  # odometry with a heading bias of 0.01 rad a step
        drifted.append(drifted[-1] @ np.linalg.inv(truth[i - 1]) @ truth[i] @ yaw_matrix(0.01))
    good = [LoopConstraint(k, n - k, np.linalg.inv(truth[k]) @ truth[n - k], np.eye(6) * 1e-4) for k in range(3)]
    # Two confident closures between places across the loop (a look-alike), as tight as the true one.
    bad = [LoopConstraint(10, 30, np.eye(4), np.eye(6) * 1e-4), LoopConstraint(11, 31, np.eye(4), np.eye(6) * 1e-4)]
    odometry = absolute_trajectory_error(np.array(drifted), np.array(truth))
    robust = absolute_trajectory_error(optimise_pose_graph(drifted, good + bad), np.array(truth))
    plain = absolute_trajectory_error(optimise_pose_graph(drifted, good + bad, robust=False), np.array(truth))
    clean = absolute_trajectory_error(optimise_pose_graph(drifted, good), np.array(truth))
    assert clean < 0.3 * odometry
    assert plain > odometry  # taken at face value, the false closures bend the map
    assert robust < 0.3 * odometry, (odometry, robust, plain)
    with pytest.raises(ValueError, match="kernel"):
        optimise_pose_graph(drifted, good, kernel="tukey")


# ---------------------------------------------------------------- evaluation


def test_a_closure_without_ground_truth_is_unevaluated_not_false():
    """Ground truth that ends before the last submap's key pose (the drive's last sweep) has no place for it: a
    closure of that submap cannot be judged, so it counts in `unevaluated` and not against the precision."""
    from spherevlad_ros.evaluation.closures import GroundTruth, evaluate_closures

    stamps = np.arange(10.0)
    truth = GroundTruth(stamps, np.stack([_pose(3.0 * (k % 5)) for k in range(10)]))
    submaps = [(k, float(k), _pose(3.0 * (k % 5)), 3.0 * k) for k in range(10)] + [(10, 10.5, _pose(0.0), 30.0)]
    config = PipelineConfig.from_dict({"matching.exclude_recent_s": 2.0, "matching.exclude_recent_m": 5.0})
    closure = SimpleNamespace(query_id=7, match_id=2, relative_pose=np.eye(4))
    far = SimpleNamespace(query_id=9, match_id=1, relative_pose=np.eye(4))  # 9 m apart at a radius of 8 m
    past = SimpleNamespace(query_id=10, match_id=0, relative_pose=np.eye(4))
    ev = evaluate_closures([closure, far, past], submaps, truth, config, radius=8.0)
    assert (ev["true_positives"], ev["false_positives"], ev["unevaluated"]) == (1, 1, 1)
    assert ev["precision"] == 0.5 and ev["per_candidate"][2] is None
