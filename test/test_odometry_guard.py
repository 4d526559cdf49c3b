"""GuardedOdometry: inputs that abort raw KISS-ICP 1.3.0 are caught; tracking still works.

Every case that could abort runs in a subprocess, so an abort fails the test instead of killing pytest.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from spherevlad_ros.core.config import OdometryConfig
from spherevlad_ros.core.odometry import GuardedOdometry

REPO = Path(__file__).resolve().parent.parent


def run_child(code: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    env = {"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=timeout, env=env
    )


def synthetic_world(seed: int = 0) -> np.ndarray:
    """A ground plane and random boxes (walls), as world points (M, 3)."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-60, 90, (20000, 2)), np.zeros(20000)]
    boxes = []
    for _ in range(40):
        c = rng.uniform([-50, -40], [80, 40])
        size = rng.uniform(2, 10, 2)
        h = rng.uniform(2, 12)
        n = 800
        u = rng.uniform(-0.5, 0.5, (n, 2)) * size
        side = rng.integers(0, 4, n)
        u[side == 0, 0] = -size[0] / 2
        u[side == 1, 0] = size[0] / 2
        u[side == 2, 1] = -size[1] / 2
        u[side == 3, 1] = size[1] / 2
        boxes.append(np.c_[c + u, rng.uniform(0, h, n)])
    return np.concatenate([ground, *boxes])


def scan_at(world: np.ndarray, x: float) -> np.ndarray:
    """Points within 50 m of a sensor 1.7 m above (x, 0), in the sensor frame."""
    local = world - np.array([x, 0.0, 1.7])
    return local[np.linalg.norm(local, axis=1) < 50.0].astype(np.float32)


def test_raw_kiss_icp_aborts_on_constant_times():
    """Documents the upstream bug the guard exists for (skips once kiss-icp fixes it)."""
    proc = run_child(
        """
        import numpy as np
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
        pts = np.random.default_rng(0).uniform(-30, 30, (5000, 3))
        KissICP(load_config(None)).register_frame(pts, np.zeros(len(pts)))
        """
    )
    if proc.returncode == 0:
        pytest.skip("this kiss-icp no longer aborts on constant per-point times")
    assert proc.returncode in (-6, 134), proc.stderr
    # (Sophus prints "SO3::exp failed! omega: -nan" to a buffered stream, lost on abort when piped.)


# Inputs found by probing raw KISS-ICP in subprocesses (constant / non-finite times abort, one point aborts,
# a short times array raises from C++), plus degenerate geometry.
CASES = {
    "zeros": ("good", "np.zeros(n)"),
    "constant": ("good", "np.full(n, 0.05)"),
    "nan_times": ("good", "np.full(n, np.nan)"),
    "one_nan_time": ("good", "np.r_[np.linspace(0, 0.1, n - 1), np.nan]"),
    "inf_time": ("good", "np.r_[np.zeros(n - 1), np.inf]"),
    "short_times": ("good", "np.linspace(0, 0.1, 10)"),
    "long_times": ("good", "np.linspace(0, 0.1, n + 5)"),
    "huge_span": ("good", "np.linspace(0, 1e300, n)"),
    "shuffled": ("good", "rng.permutation(np.linspace(0, 0.1, n))"),
    "reversed": ("good", "np.linspace(0.1, 0, n)"),
    "one_point": ("np.ones((1, 3))", "np.zeros(1)"),
    "two_points": ("np.array([[1.0, 0, 0], [2, 0, 0]])", "np.array([0.0, 0.1])"),
    "empty": ("np.zeros((0, 3))", "np.zeros(0)"),
    "all_nan": ("np.full((5000, 3), np.nan)", "np.linspace(0, 0.1, 5000)"),
    "some_inf": ("np.where(rng.random((5000, 3)) < 0.1, np.inf, good)", "np.linspace(0, 0.1, 5000)"),
    "huge_coords": ("good * 1e30", "np.linspace(0, 0.1, n)"),
    "beyond_range": ("good * 1000", "np.linspace(0, 0.1, n)"),
    "same_point": ("np.ones((5000, 3))", "np.linspace(0, 0.1, 5000)"),
    "line": ("np.c_[np.linspace(1, 50, 5000), np.zeros(5000), np.zeros(5000)]", "np.linspace(0, 0.1, 5000)"),
    "float16": ("good.astype(np.float16)", "np.linspace(0, 0.1, n)"),
    "int_points": ("good.astype(np.int32)", "np.zeros(n, dtype=np.int64)"),
    "times_2d": ("good", "np.zeros((n, 1))"),
    "times_strings": ("good", "np.array(['a'] * n)"),
    "points_1d": ("good.ravel()", "None"),
    "points_strings": ("np.array([['a', 'b', 'c']])", "None"),
}


def test_guard_survives_every_known_aborting_input():
    lines = []
    for name, (points, times) in CASES.items():
        lines.append(f"    ({name!r}, lambda: {points}, lambda: {times}),")
    code = (
        "import json, numpy as np\n"
        "from spherevlad_ros.core.odometry import GuardedOdometry\n"
        "rng = np.random.default_rng(0)\n"
        "good = rng.uniform(-30, 30, (5000, 3)); good[:, 2] *= 0.2; n = len(good)\n"
        "cases = [\n" + "\n".join(lines) + "\n]\n"
        "out = {}\n"
        "for name, pts, t in cases:\n"
        "    odo = GuardedOdometry()\n"
        "    res = [odo.register(pts(), t())[1] for _ in range(3)]\n"
        "    odo.register(good, np.linspace(0, 0.1, n))\n"
        "    out[name] = [res[0], bool(np.isfinite(odo.pose).all())]\n"
        "print(json.dumps(out))\n"
    )
    proc = run_child(code)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(out) == set(CASES)
    for name, (_warning, finite) in out.items():
        assert finite, name
    assert out["zeros"][0] == "times_constant"
    assert out["constant"][0] == "times_constant"
    assert out["nan_times"][0] == "times_nonfinite"
    assert out["short_times"][0] == "times_length_mismatch"
    assert out["huge_span"][0] == "times_out_of_range"
    assert out["one_point"][0] == "too_few_points"
    assert out["empty"][0] == "too_few_points"
    assert out["all_nan"][0] == "too_few_points"
    assert out["same_point"][0] == "degenerate_points"
    assert out["points_strings"][0] == "points_invalid"
    assert out["shuffled"][0] is None and out["reversed"][0] is None


def test_guard_fuzzed_in_subprocess():
    """Random hostile frames (hypothesis) through one GuardedOdometry; the child must exit cleanly."""
    code = """
        import numpy as np
        from hypothesis import HealthCheck, given, settings, strategies as st
        from hypothesis.extra.numpy import arrays
        from spherevlad_ros.core.odometry import GuardedOdometry
        odo = GuardedOdometry()
        floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
        count = [0]

        @settings(max_examples=150, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(
            n=st.integers(0, 400),
            scale=st.sampled_from([1e-9, 1.0, 30.0, 1e6, 1e300]),
            t_kind=st.sampled_from(["none", "const", "ramp", "random", "fill", "wronglen"]),
            fill=floats,
            seed=st.integers(0, 2**31),
            corrupt=st.floats(0, 1),
        )
        def frame(n, scale, t_kind, fill, seed, corrupt):
            rng = np.random.default_rng(seed)
            pts = rng.normal(size=(n, 3)) * scale
            pts[rng.random((n, 3)) < corrupt * 0.2] = fill
            times = {
                "none": None,
                "const": np.full(n, fill),
                "ramp": np.linspace(0, 0.1, n),
                "random": rng.normal(size=n) * scale,
                "fill": np.where(rng.random(n) < corrupt, fill, np.linspace(0, 0.1, n)),
                "wronglen": np.zeros(max(0, n - 1)),
            }[t_kind]
            odo.register(pts, times)
            assert np.all(np.isfinite(odo.pose))
            count[0] += 1

        frame()
        print("cases", count[0])
    """
    proc = run_child(code, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert int(proc.stdout.split()[-1]) >= 100


def test_guard_tracks_motion_and_constant_times_equal_no_deskew():
    world = synthetic_world()
    cfg = OdometryConfig(max_range=60.0, voxel_size=0.5)
    plain, guarded = GuardedOdometry(cfg), GuardedOdometry(cfg)
    for i in range(8):
        pts = scan_at(world, 0.8 * i)
        p1, w1 = plain.register(pts, None)
        p2, w2 = guarded.register(pts, np.zeros(len(pts)))
        assert w1 is None and w2 == "times_constant"
        np.testing.assert_allclose(p1, p2, atol=1e-9)
    assert abs(guarded.pose[0, 3] - 0.8 * 7) < 0.3
    assert abs(guarded.pose[1, 3]) < 0.3
    assert guarded.warnings["times_constant"] == 8


def test_guard_uses_good_times_for_deskew():
    world = synthetic_world(1)
    odo = GuardedOdometry(OdometryConfig(max_range=60.0, voxel_size=0.5))
    for i in range(4):
        pts = scan_at(world, 0.5 * i)
        result = odo.register_full(pts, np.linspace(0.0, 0.1, len(pts)))
        assert result.warning is None and result.pose is not None
        assert result.time_offset == pytest.approx(0.1)  # KISS-ICP deskews to the last point's time
    assert odo.register_full(scan_at(world, 2.5), None).time_offset == 0.0
    assert odo.frames == 5 and not odo.warnings


def test_dense_clouds_are_thinned_before_registration_with_their_times():
    world = synthetic_world(2)
    thin = GuardedOdometry(OdometryConfig(max_range=60.0, voxel_size=0.5, max_points=1000))
    full = GuardedOdometry(OdometryConfig(max_range=60.0, voxel_size=0.5, max_points=0))
    for i in range(6):
        pts = scan_at(world, 0.6 * i)
        assert len(pts) > 2500
        times = np.linspace(0.0, 0.1, len(pts))
        a, b = thin.register_full(pts, times), full.register_full(pts, times)
        assert a.warning is None and b.warning is None
        assert len(a.points) <= 1000 < len(b.points)
    np.testing.assert_allclose(thin.pose[:3, 3], full.pose[:3, 3], atol=0.2)
    # A times array of the wrong length is still reported as such, not hidden by the thinning.
    pts = scan_at(world, 4.0)
    assert thin.register_full(pts, np.zeros(len(pts) - 1)).warning == "times_length_mismatch"
