"""Pipeline pieces: config, bad input, the bounded queue, verification, yaw from panoramas, the pose graph."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_pipeline_support import loop_drive

from spherevlad_ros.core.config import PipelineConfig, VerificationConfig
from spherevlad_ros.core.database import DatabaseEntry, DescriptorDatabase
from spherevlad_ros.core.geometry import yaw_matrix
from spherevlad_ros.core.pipeline import PlaceRecognitionPipeline
from spherevlad_ros.core.runner import ScanRunner
from spherevlad_ros.core.types import Scan
from spherevlad_ros.core.verification import bev_translation, panorama_yaws, prepare_cloud, verify
from spherevlad_ros.core.worker import ThreadedPipeline
from spherevlad_ros.descriptors.base import L2Distances, default_panorama
from spherevlad_ros.errors import ConfigError
from spherevlad_ros.evaluation.pose_graph import LoopConstraint, absolute_trajectory_error, optimise_pose_graph


class TinyDescriptor(L2Distances):
    """A fast stand-in descriptor (a height histogram), optionally slow, for queue and input tests."""

    name = "tiny"
    dim = 8
    identity = "tiny-v1"
    device = "cpu"

    def __init__(self, delay: float = 0.0) -> None:
        self.delay = delay
        self.calls = 0
        self.threads: set[str] = set()

    def compute(self, points):
        self.calls += 1
        self.threads.add(threading.current_thread().name)
        time.sleep(self.delay)
        h, _ = np.histogram(np.asarray(points)[:, 2], bins=8, range=(-2, 10))
        v = h.astype(np.float32) + 1.0
        return v / np.linalg.norm(v)

    def compute_batch(self, clouds):
        return np.stack([self.compute(c) for c in clouds])

    def panorama(self, points):
        return default_panorama(points)


@pytest.fixture(scope="module")
def frames():
    return loop_drive(laps=0.35, step=1.5, density=0.08)


def test_config_from_a_node_params_file_keeps_the_pipeline_sections(tmp_path):
    from pathlib import Path

    hdl64 = PipelineConfig.from_file(Path(__file__).parent.parent / "config" / "hdl64.yaml")
    assert (hdl64.odometry.max_range, hdl64.odometry.voxel_size, hdl64.submap.max_scans) == (80.0, 1.5, 12)
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    input: {queue_size: 3}\n    matching: {top_k: 7}\n")
    assert PipelineConfig.from_file(params, {"matching.max_distance": "0.5"}).matching.top_k == 7
    (tmp_path / "bad.yaml").write_text("matching: {top_kk: 1}\n")
    with pytest.raises(ValueError, match="top_kk"):
        PipelineConfig.from_file(tmp_path / "bad.yaml")


def test_config_from_nested_and_flat_dicts():
    cfg = PipelineConfig.from_dict(
        {"submap.spacing": "5", "odometry": {"deskew": "false", "voxel_size": "auto"}, "worker.queue_size": 2.0}
    )
    assert cfg.submap.spacing == 5.0 and cfg.odometry.deskew is False and cfg.odometry.voxel_size == 0.0
    assert cfg.worker.queue_size == 2 and isinstance(cfg.worker.queue_size, int)
    back = PipelineConfig.from_dict(cfg.to_dict())
    assert back.to_flat() == cfg.to_flat()
    assert PipelineConfig.from_dict(cfg.to_flat()).to_dict() == cfg.to_dict()
    for bad in ({"nope.x": 1}, {"submap.nope": 1}, {"submap": 3}, {"submap.spacing": -1}, {"worker.queue_size": 1.5}):
        with pytest.raises(ValueError):
            PipelineConfig.from_dict(bad)
    with pytest.raises(ValueError, match=r"odometry\.deskew"):
        PipelineConfig.from_dict({"odometry.deskew": "maybe"})
    with pytest.raises(ValueError, match="backend"):
        PipelineConfig.from_dict({"descriptor.backend": "resnet"})


def test_process_scan_never_raises_and_counts_warnings(frames):
    pipeline = PlaceRecognitionPipeline(PipelineConfig(), descriptor=TinyDescriptor())
    good = frames[0].points
    bad = [
        Scan(1.0, None),
        Scan(1.1, "points"),
        Scan(1.2, np.zeros((10, 2))),
        Scan(1.3, np.arange(30.0)),
        Scan(1.4, np.zeros((0, 3))),
        Scan(1.5, np.full((1000, 3), np.nan)),
        Scan(1.6, np.full((1000, 3), np.inf)),
        Scan(1.7, good * 1e9),
        Scan(float("nan"), good),
        Scan("soon", good),
        Scan(None, good),
    ]
    for scan in bad:
        result = pipeline.process_scan(scan)
        assert not result.accepted and result.warning, scan.stamp
    assert pipeline.process_scan(Scan(2.0, good, np.zeros(len(good)))).warning == "times_constant"
    accepted = pipeline.process_scan(Scan(2.1, frames[1].points, np.full(len(frames[1].points), np.nan)))
    assert accepted.accepted and accepted.warning == "times_nonfinite"
    stats = pipeline.stats()
    assert stats["frames_in"] == len(bad) + 2
    assert stats["frames_dropped"] == len(bad)
    assert stats["warnings.bad_stamp"] == 3 and stats["warnings.too_few_points"] >= 3
    assert stats["warnings_total"] == len(bad) + 2


def fast_config(**extra) -> PipelineConfig:
    """Every scan completes a submap at once (window 0), so the worker is the bottleneck."""
    return PipelineConfig.from_dict(
        {"submap.spacing": 1.0, "submap.window": 0.0, "odometry.deskew": False, "odometry.max_threads": 1, **extra}
    )


def test_full_queue_drops_the_oldest_and_counts_it(frames):
    slow = TinyDescriptor(delay=0.3)
    pipeline = ThreadedPipeline(PlaceRecognitionPipeline(fast_config(**{"worker.queue_size": 1}), descriptor=slow))
    for f in frames[:12]:
        pipeline.process_scan(Scan(f.stamp, f.points))
        assert pipeline.stats()["queue_depth"] <= 1
    assert pipeline.wait_idle(30)
    stats = pipeline.stats()
    assert stats["submaps_dropped"] > 0 and stats["warnings.submap_queue_full"] == stats["submaps_dropped"]
    assert stats["database_size"] + stats["submaps_dropped"] == stats["submaps"]
    assert slow.threads == {"spherevlad-worker"}  # encoding never runs in the calling thread
    pipeline.close()


def test_a_backlog_skips_the_one_sided_cuts_before_dropping(frames):
    slow = TinyDescriptor(delay=0.2)
    pipeline = ThreadedPipeline(PlaceRecognitionPipeline(fast_config(**{"worker.queue_size": 4}), descriptor=slow))
    for f in frames[:12]:
        pipeline.process_scan(Scan(f.stamp, f.points))
    assert pipeline.wait_idle(30)
    stats = pipeline.stats()
    assert stats["warnings.one_sided_skipped"] > 0  # popped with half of the queue waiting
    # the first to go: with a quarter of the queue (one submap) waiting
    assert stats["warnings.shifted_skipped"] >= stats["warnings.one_sided_skipped"]
    assert stats["database_size"] + stats["submaps_dropped"] == stats["submaps"]
    pipeline.close()


def test_blocking_queue_drops_nothing(frames):
    slow = TinyDescriptor(delay=0.1)
    config = fast_config(**{"worker.queue_size": 1, "worker.block_when_full": True})
    with ThreadedPipeline(PlaceRecognitionPipeline(config, descriptor=slow)) as pipeline:
        for f in frames[:8]:
            pipeline.process_scan(Scan(f.stamp, f.points))
        assert pipeline.wait_idle(30)
        stats = pipeline.stats()
        assert stats["submaps_dropped"] == 0 and stats["database_size"] == stats["submaps"] == 8
        assert "warnings.one_sided_skipped" not in stats  # offline: every submap searched with its cuts
        assert "warnings.shifted_skipped" not in stats  # and its shifted centres


def test_callback_errors_do_not_stop_the_pipeline(frames):
    def boom(_):
        raise RuntimeError("callback bug")

    pipeline = ThreadedPipeline(PlaceRecognitionPipeline(fast_config(), descriptor=TinyDescriptor(), on_submap=boom))
    with pipeline:
        for f in frames[:4]:
            assert pipeline.process_scan(Scan(f.stamp, f.points)).accepted
        assert pipeline.wait_idle(30) and pipeline.stats()["database_size"] == 4


def test_verification_recovers_a_known_transform_and_rejects_another_place(frames):
    a = prepare_cloud(frames[0].points)
    T = yaw_matrix(0.7)
    T[:3, 3] = [1.2, -0.8, 0.05]
    # The query frame sees the same points: p_query = inv(T) p_match.
    Ti = np.linalg.inv(T)
    q = (a @ Ti[:3, :3].T + Ti[:3, 3]).astype(np.float32)
    result = verify(q, a, [0.7 + 0.05, -2.0], VerificationConfig())
    assert result.accepted and result.fitness > 0.95
    np.testing.assert_allclose(result.relative_pose, T, atol=0.05)
    assert result.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(result.covariance) > 0)
    other = loop_drive(laps=0.05, step=1.5, density=0.08, seed=7)[0].points
    rejected = verify(prepare_cloud(other), a, [0.0, np.pi / 2, np.pi], VerificationConfig(yaw_candidates=3))
    assert not rejected.accepted and rejected.reason


def test_verification_finds_a_loop_offset_metres_along_the_street(frames):
    """ICP alone slides along a street; the bird's-eye correlation starts it within a cell of the answer."""
    a = prepare_cloud(frames[0].points)
    T = yaw_matrix(-0.3)
    T[:3, 3] = [6.5, -3.0, 0.1]
    Ti = np.linalg.inv(T)
    q = (a @ Ti[:3, :3].T + Ti[:3, 3]).astype(np.float32)
    shift, score = bev_translation(q, a, -0.3)
    np.testing.assert_allclose(shift, T[:2, 3], atol=0.75)
    assert score > 0.5
    result = verify(q, a, [-0.3], VerificationConfig())
    assert result.accepted, result.reason
    np.testing.assert_allclose(result.relative_pose, T, atol=0.1)


def test_verification_degenerate_inputs():
    assert not verify(np.zeros((5, 3)), np.zeros((5, 3)), [0.0]).accepted
    flat = np.c_[np.random.default_rng(0).uniform(-20, 20, (3000, 2)), np.zeros(3000)].astype(np.float32)
    assert "structure" in verify(flat, flat, [0.0]).reason


def test_panorama_yaw_from_the_spherevlad_projection(frames):
    from spherevlad_ros.model.projection import project_numpy

    pts = frames[0].points
    for yaw in (0.4, -1.9, 3.0):
        q = (pts @ yaw_matrix(-yaw)[:3, :3].T).astype(np.float32)  # T_match_query = Rz(yaw)
        best = panorama_yaws(project_numpy(q), project_numpy(pts), 1)[0]
        assert abs(np.angle(np.exp(1j * (best - yaw)))) < 2 * np.pi / 64 + 1e-6


def test_pose_graph_removes_drift_with_a_loop():
    pytest.importorskip("gtsam")
    n = 40
    truth = []
    for i in range(n + 1):
        theta = 2 * np.pi * i / n
        T = yaw_matrix(theta + np.pi / 2)
        T[:3, 3] = [20 * np.cos(theta), 20 * np.sin(theta), 0]
        truth.append(T)
    drifted = [truth[0]]
    for i in range(1, n + 1):  # odometry with a heading bias of 0.01 rad a step
        drifted.append(drifted[-1] @ np.linalg.inv(truth[i - 1]) @ truth[i] @ yaw_matrix(0.01))
    loop = LoopConstraint(0, n, np.linalg.inv(truth[0]) @ truth[n], np.eye(6) * 1e-4)
    optimised = optimise_pose_graph(drifted, [loop])
    before = absolute_trajectory_error(np.array(drifted), np.array(truth))
    after = absolute_trajectory_error(optimised, np.array(truth))
    assert after < 0.3 * before, (before, after)


def test_runner_applies_the_guard_rules_of_the_node(frames):
    """Frame changes are dropped by default (accepted and counted with 'accept'); repeated and backward stamps
    are dropped; a cloud over input.max_points is decimated."""
    for policy, used in (("drop", 4), ("accept", 4)):
        warned: list[str] = []
        config = fast_config(**{"input.frame_id_change": policy, "input.max_points": 1000})
        with ThreadedPipeline(PlaceRecognitionPipeline(config, descriptor=TinyDescriptor())) as pipeline:
            warn = lambda kind, _msg, w=warned: w.append(kind)  # noqa: E731
            runner = ScanRunner(pipeline, config.input, warn, block_when_full=True)
            scans = [
                Scan(1.0, frames[0].points, frame_id="lidar"),
                Scan(1.1, frames[1].points, frame_id="velodyne"),
                Scan(1.1, frames[2].points, frame_id="lidar"),
                Scan(1.05, frames[2].points, frame_id="lidar"),
                Scan(1.2, frames[2].points, frame_id="lidar"),
                Scan(1.3, np.repeat(frames[3].points, 3, axis=0), frame_id="lidar"),
            ]
            for scan in scans:
                runner.submit(lambda scan=scan: (scan.stamp, scan.frame_id), lambda scan=scan: (scan, []))
            assert runner.wait_idle(60.0)
            runner.close()
            assert runner.scans_processed == used
            assert warned.count("frame_id_changed") == 1 and "cloud_decimated" in warned
            expected = {"stamp_repeated", "stamp_backwards"} if policy == "accept" else {"stamp_backwards"}
            assert expected <= set(warned)


def test_an_idle_runner_answers_wait_idle_within_its_timeout(frames):
    """The processing thread waits for clouds without holding the lock `wait_idle` needs, so a caller (the replay's
    end) is never starved of it: each call returns within about its timeout."""
    config = fast_config()
    with ThreadedPipeline(PlaceRecognitionPipeline(config, descriptor=TinyDescriptor())) as pipeline:
        runner = ScanRunner(pipeline, config.input, lambda *_: None, block_when_full=True)
        for i, frame in enumerate(frames[:6]):
            runner.submit(
                lambda i=i: (1.0 + 0.1 * i, "lidar"), lambda f=frame, i=i: (Scan(1.0 + 0.1 * i, f.points), [])
            )
            start = time.monotonic()
            assert runner.wait_idle(5.0), f"scan {i}"
            # the contract: it returns within about its timeout (a starved caller waited tens of seconds)
            assert time.monotonic() - start < 20.0, f"scan {i}: wait_idle(5.0) took {time.monotonic() - start:.0f} s"
        runner.close()
        assert runner.scans_processed == 6


def test_runner_resets_on_a_backwards_time_jump_when_asked(frames):
    """input.reset_on_time_jump: a bag restarted (stamps 10 s back) resets the session and its clouds are used,
    counted; a small step back is still dropped, and the clouds behind a single far-ahead stamp are the guard's
    outlier case, never a reset. Off (0), the restarted bag's clouds are dropped until ~/reset."""
    stamps = [100.0, 100.1, 100.2, 100.3, 100.4, 100.5, 2.0e9, 100.6, 100.7, 100.8, 100.75, 90.0, 90.1, 90.2]
    for threshold, resets in ((5.0, 1), (0.0, 0)):
        warned: list[str] = []
        resets_seen: list[int] = []
        config = fast_config(**{"input.reset_on_time_jump": threshold})
        with ThreadedPipeline(PlaceRecognitionPipeline(config, descriptor=TinyDescriptor())) as pipeline:
            warn = lambda kind, _msg, w=warned: w.append(kind)  # noqa: E731
            runner = ScanRunner(
                pipeline, config.input, warn, block_when_full=True, on_reset=lambda r=resets_seen: r.append(1)
            )
            for k, stamp in enumerate(stamps):
                scan = Scan(stamp, frames[k % len(frames)].points, frame_id="lidar")
                runner.submit(lambda scan=scan: (scan.stamp, scan.frame_id), lambda scan=scan: (scan, []))
            assert runner.wait_idle(60.0)
            runner.close()
            stats = runner.stats()
            assert stats["time_jump_resets"] == resets == len(resets_seen) == warned.count("time_jump_reset")
            assert stats["stamp_outliers"] == 1  # 2e9 was recovered from, not reset on
            # 100.6 and 100.7 (behind the outlier) and 100.75 (0.05 s back) are dropped either way; the restarted
            # bag's three clouds only without the option
            assert warned.count("stamp_backwards") == (3 if resets else 6)
            assert runner.guard.stamps.last_stamp == (90.2 if resets else 100.8)


@pytest.mark.parametrize("signal", ["range", "height"])
def test_panorama_yaw_from_a_canonical_yaw_model_is_the_submaps_own(frames, tmp_path, signal):
    from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
    from spherevlad_ros.model import build_model, export_model
    from spherevlad_ros.model.projection import ProjectionConfig

    # the model turns every cloud to a canonical yaw modulo 45 deg (8th harmonic); the yaw hypotheses must still be
    # the submaps' relative yaw
    projection = ProjectionConfig(subcolumns=4, canonical_yaw=True, canonical_harmonic=8, signal=signal)
    path = tmp_path / "canonical.pt"
    export_model(build_model("spherevlad", variant="invariant"), path, name="spherevlad", projection=projection)
    descriptor = SphereVladDescriptor(path, device="cpu")
    pts = frames[0].points
    for yaw in (0.4, -1.9, 3.0):
        q = (pts @ yaw_matrix(-yaw)[:3, :3].T).astype(np.float32)  # T_match_query = Rz(yaw)
        best = panorama_yaws(descriptor.panorama(q), descriptor.panorama(pts), 1)[0]
        assert abs(np.angle(np.exp(1j * (best - yaw)))) < 2 * np.pi / 64 + 1e-6


def test_find_matches_with_several_views_keeps_each_entrys_closest_view():
    from test_database import filled, unit_rows

    from spherevlad_ros.core.config import MatchingConfig
    from spherevlad_ros.core.matching import find_matches
    from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor

    db = filled(40)
    config = MatchingConfig(top_k=4, max_distance=10.0, exclude_recent_s=0.0, exclude_recent_m=0.0)
    views = np.stack([db.descriptors[7] * 0.9 + unit_rows(1, seed=5)[0] * 0.1, db.descriptors[21], unit_rows(1)[0]])
    both = find_matches(db, TinyDescriptor(), views, 1e9, 1e9, config)
    distances = {m.id: min(np.linalg.norm(db.descriptors[m.row] - v) for v in views) for m in both}
    assert {m.row for m in both[:2]} == {0, 21} and both[1].distance < 1e-3 and both[2].row == 7
    assert [m.distance for m in both] == pytest.approx(sorted(distances.values()), abs=1e-3)
    assert len(both) == 4 and len({m.id for m in both}) == 4
    one = find_matches(db, TinyDescriptor(), views[1], 1e9, 1e9, config)
    assert one == find_matches(db, TinyDescriptor(), views[1:2], 1e9, 1e9, config)
    sc = ScanContextDescriptor()
    clouds = [np.random.default_rng(i).normal(0, 10, (500, 3)).astype(np.float32) for i in range(3)]
    sc_db = DescriptorDatabase(sc.dim, "sc")
    for i, c in enumerate(sc.compute_batch(clouds)):
        sc_db.add(c, DatabaseEntry(stamp=float(i), pose=np.eye(4), frame="", session="s", distance=float(i)))
    hits = find_matches(sc_db, sc, sc.compute_batch(clouds[1:]), 1e9, 1e9, MatchingConfig(max_distance=1.0))
    assert {h.row for h in hits if h.distance < 1e-6} == {1, 2} and all(h.yaw is not None for h in hits)
    entry = DatabaseEntry(stamp=3.0, pose=np.eye(4), frame="", session="s", distance=3.0)
    entry.views = sc.compute_batch(clouds[2:3])  # an entry whose one-sided cut is cloud 2
    sc_db.add(sc.compute(clouds[0] * 2.0), entry)
    hits = find_matches(sc_db, sc, sc.compute(clouds[2]), 1e9, 1e9, MatchingConfig(max_distance=1.0))
    assert {h.row for h in hits if h.distance < 1e-6} == {2, 3}


def test_one_sided_queries_encode_the_cuts_and_store_them_as_the_entrys_views():
    from spherevlad_ros.core.submaps import SubmapBuilder, SubmapConfig

    builder = SubmapBuilder(SubmapConfig(spacing=4.0, window=8.0, voxel_size=0.0), deferred=True)
    rng = np.random.default_rng(0)
    pending = []
    for k in range(14):
        pose = np.eye(4)
        pose[0, 3] = float(k)
        pending += builder.add(rng.normal(0, 3, (200, 3)).astype(np.float32), pose, float(k))
    middle = pending[1]
    for enabled, calls in ((True, 3), (False, 1)):
        desc = TinyDescriptor()
        config = PipelineConfig.from_dict({"matching.one_sided_queries": enabled, "matching.shifted_queries_m": 0.0})
        pipeline = PlaceRecognitionPipeline(config, descriptor=desc)
        pipeline.add_submap(middle)
        assert desc.calls == calls and len(pipeline.db) == 1
        np.testing.assert_array_equal(pipeline.db.descriptors[0], desc.compute(middle.build().points))
        views = pipeline.db.entries[0].views
        if enabled:  # the cuts are stored as the entry's views
            cuts = [desc.compute(middle.side(side).build().points) for side in ("ahead", "behind")]
            np.testing.assert_array_equal(views, np.stack(cuts))
        else:
            assert views is None
    desc = TinyDescriptor()
    config = PipelineConfig.from_dict({"matching.shifted_queries_m": 0.0})
    PlaceRecognitionPipeline(config, descriptor=desc).add_submap(pending[0])  # the drive's start
    assert desc.calls == 2  # the full submap and its one-sided cut behind (the key scan only); ahead is all of it


class PlanarDescriptor(TinyDescriptor):
    """Mean x and y of a cloud (translation-sensitive, unlike the histogram): shows which centre a view has."""

    def compute(self, points):
        self.calls += 1
        mean = np.asarray(points, np.float64)[:, :2].mean(0)
        return np.array([*mean, 0, 0, 0, 0, 0, 1.0], np.float32)


def _shifted_search(monkeypatch, entry_offset: tuple[float, float], settings: dict):
    """Yields, per settings dict, (descriptor calls, pipeline, views searched, matches) of one submap added to a
    pipeline holding one entry whose key pose lies `entry_offset` (x, y) from the submap's."""
    from spherevlad_ros.core import pipeline as pipeline_module
    from spherevlad_ros.core.matching import find_matches
    from spherevlad_ros.core.submaps import SubmapBuilder, SubmapConfig

    cloud = np.random.default_rng(1).normal(0, 3, (300, 4)).astype(np.float32)
    builder = SubmapBuilder(SubmapConfig(spacing=4.0, window=8.0, voxel_size=0.0), deferred=True)
    pending = []
    for k in range(14):
        pose = np.eye(4)
        pose[0, 3] = float(k)
        pending += builder.add(cloud[:, :3], pose, float(k))
    submap = pending[1]
    points = submap.build().points
    searched = []

    def recording(db, descriptor, query, *args):
        searched.append((np.asarray(query), find_matches(db, descriptor, query, *args)))
        return searched[-1][1]

    monkeypatch.setattr(pipeline_module, "find_matches", recording)
    for extra in settings:
        desc = PlanarDescriptor()
        config = PipelineConfig.from_dict(
            {"matching.one_sided_queries": False, "matching.max_distance": 1e-3, "matching.exclude_recent_s": 0.0,
             "matching.exclude_recent_m": 0.0, "verification.enabled": False, **extra}
        )  # fmt: skip
        pipeline = PlaceRecognitionPipeline(config, descriptor=desc)
        entry = DatabaseEntry(stamp=-100.0, pose=np.eye(4), frame="", session="s", distance=-100.0)
        pipeline.db.add(desc.compute(points - np.array([*entry_offset, 0.0], np.float32)), entry)
        desc.calls = 0
        pipeline.add_submap(submap)
        yield desc.calls, pipeline, *searched[-1]


def test_a_second_ring_of_shifted_centres_finds_an_entry_twice_as_far(monkeypatch):
    from spherevlad_ros.core.matching import shifted_views

    cloud = np.random.default_rng(1).normal(0, 3, (300, 4)).astype(np.float32)
    views = shifted_views(cloud, 2.0, rings=2)
    assert len(views) == 8
    np.testing.assert_allclose([v[:, :2].mean(0) - cloud[:, :2].mean(0) for v in views],
                               [[-2, 0], [2, 0], [0, -2], [0, 2], [-4, 0], [4, 0], [0, -4], [0, 4]],
                               atol=1e-5)  # fmt: skip
    with pytest.raises(ConfigError):
        PipelineConfig.from_dict({"matching.shifted_rings": 0})
    # an entry 4 m to the left of the new submap's key pose: only the second ring's left centre sees it
    runs = _shifted_search(monkeypatch, (0.0, 4.0), [{"matching.shifted_rings": rings} for rings in (1, 2)])
    for (calls, _, _, matches), expected_calls, found in zip(runs, (5, 9), ([], [0]), strict=True):
        assert calls == expected_calls
        assert [m.row for m in matches] == found


def test_shifted_queries_are_searched_from_four_centres_and_not_stored(monkeypatch):
    from spherevlad_ros.core.matching import shifted_views

    cloud = np.random.default_rng(1).normal(0, 3, (300, 4)).astype(np.float32)
    views = shifted_views(cloud, 2.0)
    assert len(views) == 4 and shifted_views(cloud, 0.0) == []
    np.testing.assert_allclose([v[:, :2].mean(0) - cloud[:, :2].mean(0) for v in views],
                               [[-2, 0], [2, 0], [0, -2], [0, 2]], atol=1e-5)  # fmt: skip
    assert all(np.array_equal(v[:, 2:], cloud[:, 2:]) for v in views)

    # an entry whose key pose lies 2 m to the left of the new submap's: only the left centre sees it as it is
    shifts = (2.0, 0.0)
    runs = _shifted_search(monkeypatch, (0.0, 2.0), [{"matching.shifted_queries_m": shift} for shift in shifts])
    for (calls, pipeline, views, matches), shift, expected_calls in zip(runs, shifts, (5, 1), strict=True):
        assert calls == expected_calls and len(pipeline.db) == 2
        assert pipeline.db.entries[1].views is None  # the shifted views are searched, never stored
        assert len(views) == calls
        assert [m.row for m in matches] == ([0] if shift else [])
