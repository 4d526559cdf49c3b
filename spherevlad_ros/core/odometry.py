"""KISS-ICP odometry that never lets bad input reach the native code in a form that aborts the process.

KISS-ICP 1.3.0 (C++/Sophus) calls abort() ("SO3::exp failed! omega: -nan") when deskewing is on and the
per-point times of a frame are all equal (its time normalisation divides 0 by 0) or not finite, and a
single-point frame is the same case. A times array shorter than the cloud raises from C++. Every input is
therefore checked here first; a frame that cannot be deskewed safely is registered without deskewing, and
a frame that cannot be registered at all is skipped. Each case is a counted warning, never a crash.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP
from kiss_icp.preprocess import Preprocessor

from spherevlad_ros.core.config import OdometryConfig

# Coordinates beyond this (metres) are garbage, not geometry; they would also overflow voxel keys.
_MAX_ABS_COORD = 1.0e4
# A spread of per-point times below this (seconds) is treated as "all equal".
_MIN_TIME_SPAN = 1.0e-7


@dataclass
class OdometryResult:
    """Outcome of one frame: the pose (None when the frame was skipped), the warning kind, the points used."""

    pose: np.ndarray | None
    warning: str | None
    points: np.ndarray
    """The filtered (and deskewed when possible) points of the frame, sensor frame, float32 (N, 3)."""
    time_offset: float = 0.0
    """Seconds after the cloud's stamp that the pose refers to: KISS-ICP deskews to the sweep's last point."""


class GuardedOdometry:
    """KISS-ICP (its Python API) with every path into the native code guarded.

    `register(points, times)` returns `(pose, warning)`: the 4x4 `T_world_sensor` of the frame (None when the
    frame had to be skipped) and a warning kind (None when the frame was clean). Warnings are counted in
    `.warnings`.
    """

    def __init__(self, config: OdometryConfig | None = None) -> None:
        self.config = config or OdometryConfig()
        self.warnings: Counter[str] = Counter()
        self.frames = 0
        self.reset()

    def reset(self) -> None:
        """Forget the local map and the trajectory."""
        cfg = self.config
        kiss = KISSConfig()
        kiss.data.max_range = float(cfg.max_range)
        kiss.data.min_range = float(cfg.min_range)
        kiss.data.deskew = bool(cfg.deskew)
        kiss.mapping.voxel_size = float(cfg.voxel_size) if cfg.voxel_size else float(cfg.max_range) / 100.0
        kiss.registration.max_num_threads = int(cfg.max_threads)
        self._kiss = KissICP(kiss)
        # The same preprocessing without motion compensation, for frames whose times are unusable.
        self._plain = Preprocessor(kiss.data.max_range, kiss.data.min_range, False, kiss.registration.max_num_threads)
        self.frames = 0

    @property
    def pose(self) -> np.ndarray:
        """Last estimated pose `T_world_sensor`."""
        return self._kiss.last_pose.copy()

    def _times_problem(self, times: np.ndarray | None, n: int) -> str | None:
        """Why these per-point times cannot be used for deskewing (None when they can)."""
        if times is None:
            return None
        if times.shape != (n,):
            return "times_length_mismatch"
        if not np.all(np.isfinite(times)):
            return "times_nonfinite"
        span = float(times.max() - times.min()) if n else 0.0
        if span < _MIN_TIME_SPAN:
            return "times_constant"
        if span > self.config.max_time_span:
            return "times_out_of_range"
        return None

    def register(self, points: np.ndarray, times: np.ndarray | None = None) -> tuple[np.ndarray | None, str | None]:
        """Register one frame; see the class docstring."""
        result = self.register_full(points, times)
        return result.pose, result.warning

    def register_full(self, points: np.ndarray, times: np.ndarray | None = None) -> OdometryResult:
        """Register one frame and also return the points used (deskewed when it was safe to)."""
        warning: str | None = None
        empty = np.zeros((0, 3), np.float32)
        try:
            pts = np.asarray(points)
        except Exception:  # an object numpy cannot even view is bad input like any other
            return self._skip("points_invalid", empty)
        if pts.ndim != 2 or pts.shape[1] < 3 or not np.issubdtype(pts.dtype, np.number):
            return self._skip("points_invalid", empty)
        n = len(pts)
        stride = -(-n // self.config.max_points) if self.config.max_points and n > self.config.max_points else 1
        pts = np.ascontiguousarray(pts[::stride, :3], dtype=np.float64)
        t = None
        if times is not None:
            try:
                t = np.asarray(times, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                t = None
                warning = "times_invalid"
            if t is not None and stride > 1 and t.shape == (n,):
                t = t[::stride]  # a mismatched length is left for _times_problem to report
        # One pass per column instead of (N, 3) reductions: NaN fails the comparison, so this also drops NaN/Inf.
        a = np.abs(pts)
        keep = np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2]) < _MAX_ABS_COORD
        if not keep.all():
            warning = warning or "points_nonfinite"
            if t is not None and t.shape == (len(pts),):
                t = t[keep]
            pts = np.ascontiguousarray(pts[keep])
        r2 = np.einsum("ij,ij->i", pts, pts)
        in_range = (r2 <= self.config.max_range**2) & (r2 >= self.config.min_range**2)
        if int(np.count_nonzero(in_range)) < self.config.min_points:
            return self._skip("too_few_points", pts.astype(np.float32))
        if not self._spans(pts[in_range], self.config.voxel_size_or_auto):
            return self._skip("degenerate_points", pts.astype(np.float32))

        deskew = self.config.deskew and t is not None
        if deskew:
            problem = self._times_problem(t, len(pts))
            if problem is not None:
                warning = warning or problem
                deskew = False
        return self._register_checked(pts, t if deskew else None, warning)

    @staticmethod
    def _spans(points: np.ndarray, extent: float) -> bool:
        """Whether the points spread over at least `extent` along x, y or z (a sample decides when it does)."""
        sample = points[:: max(1, len(points) // 2048)]
        return bool(np.ptp(sample, axis=0).max() >= extent or np.ptp(points, axis=0).max() >= extent)

    def _skip(self, kind: str, points: np.ndarray) -> OdometryResult:
        self.warnings[kind] += 1
        return OdometryResult(None, kind, points.reshape(-1, 3).astype(np.float32))

    def _register_checked(self, pts: np.ndarray, times: np.ndarray | None, warning: str | None) -> OdometryResult:
        """KissICP.register_frame, step by step, committing the new state only when every step is finite."""
        kiss = self._kiss
        try:
            if times is not None:
                frame = kiss.preprocessor.preprocess(pts, np.ascontiguousarray(times), kiss.last_delta)
            else:
                frame = self._plain.preprocess(pts, np.zeros(len(pts)), kiss.last_delta)
            if len(frame) < self.config.min_points:
                return self._skip("too_few_points", pts.astype(np.float32))
            source, frame_downsample = kiss.voxelize(frame)
            sigma = float(kiss.adaptive_threshold.get_threshold())
            initial_guess = kiss.last_pose @ kiss.last_delta
            if not (np.isfinite(sigma) and sigma > 0 and np.all(np.isfinite(initial_guess))):
                return self._skip("odometry_state_invalid", pts.astype(np.float32))
            new_pose = kiss.registration.align_points_to_map(
                points=source,
                voxel_map=kiss.local_map,
                initial_guess=initial_guess,
                max_correspondance_distance=3 * sigma,
                kernel=sigma,
            )
        except (IndexError, ValueError, RuntimeError, TypeError) as exc:  # pybind11 maps C++ exceptions here
            return self._skip(f"odometry_error_{type(exc).__name__}", pts.astype(np.float32))
        new_pose = np.asarray(new_pose, dtype=np.float64)
        if new_pose.shape != (4, 4) or not np.all(np.isfinite(new_pose)):
            return self._skip("registration_nonfinite", pts.astype(np.float32))
        model_deviation = np.linalg.inv(initial_guess) @ new_pose
        kiss.adaptive_threshold.update_model_deviation(model_deviation)
        kiss.local_map.update(frame_downsample, new_pose)
        kiss.last_delta = np.linalg.inv(kiss.last_pose) @ new_pose
        kiss.last_pose = new_pose
        self.frames += 1
        if warning:
            self.warnings[warning] += 1
        offset = float(times.max()) if times is not None and len(times) else 0.0
        return OdometryResult(new_pose.copy(), warning, np.asarray(frame, dtype=np.float32), offset)
