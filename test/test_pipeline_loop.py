"""The pipeline over a loop drive: closures, database services (save, reset, load, localisation), back ends."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from test_pipeline_support import loop_drive

from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.pipeline import PlaceRecognitionPipeline
from spherevlad_ros.core.types import Scan
from spherevlad_ros.core.worker import ThreadedPipeline
from spherevlad_ros.errors import DatabaseError

SETTINGS = {
    "descriptor.backend": "scancontext",
    "odometry.deskew": False,
    "odometry.max_threads": 1,
    "matching.exclude_recent_s": 5.0,
    "worker.block_when_full": True,
}


@pytest.fixture(scope="module")
def frames():
    return loop_drive(laps=1.1, step=2.0, density=0.08)


def threaded(config, **kwargs):
    return ThreadedPipeline(PlaceRecognitionPipeline(config, **kwargs))


def run(pipeline, frames, t0=0.0):
    for f in frames:
        pipeline.process_scan(Scan(t0 + f.stamp, f.points))
    pipeline.flush()
    assert pipeline.wait_idle(120)


@pytest.fixture(scope="module")
def session(frames):
    seen, threads = [], set()

    def on_candidate(c):
        seen.append(c)
        threads.add(threading.current_thread().name)

    pipeline = threaded(PipelineConfig.from_dict(SETTINGS), on_candidate=on_candidate)
    run(pipeline, frames)
    yield pipeline, seen, threads
    pipeline.close()


def test_loop_is_closed_with_consistent_relative_poses(session):
    pipeline, seen, threads = session
    candidates = pipeline.candidates()
    assert len(candidates) >= 3 and [c.query_id for c in seen] == [c.query_id for c in candidates]
    assert threads == {"spherevlad-worker"}
    poses = {i: P for i, _, P in pipeline.submap_poses()}
    for c in candidates:
        assert c.query_stamp >= c.match_stamp + 5.0 - 1e-6 and c.verified and c.fitness >= 0.75
        expected = np.linalg.inv(poses[c.match_id]) @ poses[c.query_id]  # odometry is near perfect here
        np.testing.assert_allclose(c.relative_pose[:3, 3], expected[:3, 3], atol=0.3)
        np.testing.assert_allclose(c.query_pose, poses[c.query_id])
        assert c.covariance.shape == (6, 6) and c.latency_ms >= 0
    stats = pipeline.stats()
    assert stats["database_size"] == stats["submaps"] and stats["candidates"] == len(candidates)
    assert stats["backend"] == "scancontext"


def test_the_synchronous_pipeline_closes_the_same_loops(session, frames):
    """Both stages in the calling thread give the submaps and closures that the worker thread gives."""
    threaded_run, _, _ = session
    pipeline = PlaceRecognitionPipeline(PipelineConfig.from_dict(SETTINGS))
    for f in frames:
        pipeline.process_scan(Scan(f.stamp, f.points))
    pipeline.flush()
    assert [i for i, _, _ in pipeline.submap_poses()] == [i for i, _, _ in threaded_run.submap_poses()]
    pairs = [(c.query_id, c.match_id) for c in pipeline.candidates()]
    assert pairs and pairs == [(c.query_id, c.match_id) for c in threaded_run.candidates()]


def test_save_reset_load_and_localise(session, frames, tmp_path):
    pipeline, _, _ = session
    size = len(pipeline.pipeline.db)
    pipeline.save_database(tmp_path / "map")
    other = threaded(PipelineConfig.from_dict(SETTINGS))
    try:
        other.process_scan(Scan(1.0, frames[0].points))
        other.reset()
        assert other.stats()["frames_in"] == 0 and len(other.pipeline.db) == 0
        assert other.load_database(tmp_path / "map", localisation_only=True) == size
        run(other, frames[:20], t0=1000.0)
        cands = other.candidates()
        assert len(cands) >= 3  # the places of the first session are recognised from the start
        assert all(c.match_id < size <= c.query_id for c in cands)  # query ids continue after the loaded ones
        assert all(c.match_session == pipeline.pipeline.session for c in cands)
        assert len(other.pipeline.db) == size  # localisation only: nothing added
    finally:
        other.close()
    # Mapping mode on a loaded database keeps adding, with ids after the loaded ones.
    again = threaded(PipelineConfig.from_dict(SETTINGS))
    try:
        again.load_database(tmp_path / "map")
        run(again, frames[:10], t0=2000.0)
        assert len(again.pipeline.db) > size and again.pipeline.db.ids[size] == size
    finally:
        again.close()


def test_database_of_another_descriptor_is_refused(session, tmp_path):
    pipeline, _, _ = session
    pipeline.save_database(tmp_path / "map")
    config = PipelineConfig.from_dict({**SETTINGS, "descriptor.backend": "spherevlad++"})
    with threaded(config) as other:
        with pytest.raises(DatabaseError, match=r"another model|512-D|1200-D"):
            other.load_database(tmp_path / "map")
        assert len(other.pipeline.db) == 0  # nothing was mixed in


def test_spherevlad_backend_runs_end_to_end(frames):
    """The default back end (shipped model, or the untrained stand-in it says it uses) encodes every submap."""
    config = PipelineConfig.from_dict({**SETTINGS, "descriptor.backend": "spherevlad++"})
    with threaded(config) as pipeline:
        run(pipeline, frames[:25])
        stats = pipeline.stats()
        assert stats["backend"] == "spherevlad++" and stats["database_size"] == stats["submaps"] > 0
        # the shipped file appends the ring key and the ring spectrum (512 + 64 + 16 x 8 values); the untrained
        # stand-in has neither
        assert pipeline.pipeline.db.dim == (704 if pipeline.pipeline.trained else 512)
        norms = np.linalg.norm(pipeline.pipeline.db.descriptors, axis=1)
        np.testing.assert_allclose(norms, 1.0, atol=1e-4)
