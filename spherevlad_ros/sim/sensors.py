"""Spinning LiDAR models with the beam layouts of real sensors (VLP-16, HDL-64E as on KITTI, OS1-64, OS1-128).

A sensor is a table of beam elevations, a number of firings per revolution, range limits, a noise model and a
mounting height. `SensorModel.ray_table()` gives the unit ray of every (beam, column) firing and its time in the
sweep; the renderer casts all of them in one call.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class SensorModel:
    """One spinning LiDAR: beam layout, timing, range limits and noise."""

    name: str
    elevations_deg: tuple[float, ...]
    """Elevation of each beam above the horizontal plane, degrees, top beam first."""
    columns: int
    """Firings per revolution and beam (horizontal resolution = 360 / columns)."""
    rate_hz: float = 10.0
    min_range: float = 0.5
    max_range: float = 100.0
    range_noise: float = 0.02
    """Standard deviation of the Gaussian range error, metres."""
    dropout: float = 0.01
    """Probability that a return is lost regardless of the surface."""
    detection_range: float = 60.0
    """Range at which a dark (reflectivity 0.1) surface seen head-on is detected half the time."""
    mount_height: float = 1.8
    """Height of the optical centre above the ground under the vehicle, metres."""
    clockwise: bool = True
    """Velodyne and Ouster sensors spin clockwise seen from above (azimuth decreases with time)."""
    start_azimuth_deg: float = 180.0
    """Azimuth of the first firing of a sweep (KITTI sweeps start and end behind the car)."""
    beam_jitter_deg: float = 0.0
    """Fixed per-beam elevation calibration error, standard deviation (drawn once from the sensor name)."""
    ego_boxes: tuple[tuple[float, float, float, float, float], ...] = ()
    """The carrying vehicle, as boxes (x_min, x_max, y_min, y_max, z_top) in the sensor frame below the sensor:
    rays that hit them return nothing (KITTI's car hides the lowest beams ahead and behind)."""
    azimuth_jitter_deg: float = 0.0
    """Fixed per-beam azimuth calibration error, standard deviation (drawn once from the sensor name)."""
    range_offset_sd: float = 0.0
    """Fixed per-beam range calibration offset, standard deviation, metres."""
    mixed_pixel_prob: float = 0.0
    """Probability that a return at a depth edge (> 0.3 m jump from the previous column) lands between the two
    surfaces (the beam footprint straddles the edge)."""
    spurious_rate: float = 0.0
    """Share of rays that return from a rain drop or dust just past the minimum range (0-4 m further)."""
    intensity_noise: float = 0.0
    """Relative (log-normal) intensity noise, on top of the additive 0.02."""
    range_cutoff: float = 1000.0
    """Range beyond which returns fade out quickly, whatever the surface (the receiver's practical limit)."""
    near_range: float = 0.0
    """Range below which returns fade out quickly (half are lost at it): the emitter and the receiver look along
    parallel axes a few centimetres apart, so a near spot falls off the receiver's field of view. 0: none."""

    @property
    def beams(self) -> int:
        """Number of beams (rings)."""
        return len(self.elevations_deg)

    @property
    def period(self) -> float:
        """Duration of one sweep, seconds."""
        return 1.0 / self.rate_hz

    @property
    def vertical_fov_deg(self) -> tuple[float, float]:
        """(lowest, highest) beam elevation, degrees."""
        return float(min(self.elevations_deg)), float(max(self.elevations_deg))

    def ego_mask(self, dirs: np.ndarray) -> np.ndarray:
        """True for unit rays (N, 3) in the sensor frame that hit the carrying vehicle."""
        hit = np.zeros(len(dirs), dtype=bool)
        for x0, x1, y0, y1, z_top in self.ego_boxes:
            down = dirs[:, 2] < -1e-6
            t = np.where(down, z_top / np.where(down, dirs[:, 2], -1.0), np.inf)
            x, y = dirs[:, 0] * t, dirs[:, 1] * t
            hit |= down & (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        return hit

    def without_ego(self) -> SensorModel:
        """The same sensor with nothing of the carrying vehicle in view."""
        return replace(self, ego_boxes=())

    def ray_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cached `compute_ray_table()` (read-only arrays)."""
        return _ray_table(self)

    def compute_ray_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit ray directions (B*C, 3) float64 in the sensor frame, ring index (B*C,) and sweep time (B*C,) seconds.

        Rays are ordered column by column (firing order); within a column every beam fires at the same time.
        """
        elev = np.deg2rad(np.asarray(self.elevations_deg, dtype=np.float64))
        # Fixed calibration errors per beam, the same for every scan of this sensor.
        cal = np.random.default_rng(int.from_bytes(self.name.encode(), "little") % (2**32))
        elev = elev + np.deg2rad(cal.normal(0.0, 1.0, elev.shape) * self.beam_jitter_deg)
        az_off = np.deg2rad(cal.normal(0.0, 1.0, elev.shape) * self.azimuth_jitter_deg)
        col = np.arange(self.columns, dtype=np.float64)
        step = 2.0 * np.pi / self.columns
        sign = -1.0 if self.clockwise else 1.0
        azim = np.deg2rad(self.start_azimuth_deg) + sign * step * col
        az, el = np.meshgrid(azim, elev, indexing="ij")  # (C, B)
        az = az + az_off[None, :]
        dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
        ring = np.tile(np.arange(self.beams, dtype=np.int32), self.columns)
        times = np.repeat(col * (self.period / self.columns), self.beams)
        return dirs, ring, times


@lru_cache(maxsize=16)
def _ray_table(sensor: SensorModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    arrays = sensor.compute_ray_table()
    for a in arrays:
        a.setflags(write=False)
    return arrays


def beam_range_offsets(sensor: SensorModel) -> np.ndarray:
    """(B,) fixed per-beam range calibration offsets, metres (drawn once from the sensor name)."""
    rng = np.random.default_rng([int.from_bytes(sensor.name.encode(), "little") % (2**32), 7])
    return rng.normal(0.0, 1.0, sensor.beams) * sensor.range_offset_sd


def _uniform(top: float, bottom: float, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.linspace(top, bottom, n))


# HDL-64E S2 as mounted on the KITTI car: an upper block of 32 lasers from +2.0 to -8.33 deg (about 1/3 deg apart)
# and a lower block of 32 from -8.83 to -24.8 deg (about 1/2 deg apart); 10 Hz, about 0.17 deg horizontally.
_HDL64_ELEV = _uniform(2.0, -8.33, 32) + _uniform(-8.83, -24.8, 32)

SENSORS: dict[str, SensorModel] = {
    "vlp16": SensorModel(
        name="vlp16",
        elevations_deg=_uniform(15.0, -15.0, 16),
        columns=1800,
        min_range=0.5,
        max_range=100.0,
        range_noise=0.015,
        dropout=0.01,
        detection_range=50.0,
        mount_height=1.8,
        beam_jitter_deg=0.02,
        azimuth_jitter_deg=0.02,
        range_offset_sd=0.015,
        mixed_pixel_prob=0.5,
        spurious_rate=2e-4,
        intensity_noise=0.15,
    ),
    "hdl64": SensorModel(
        name="hdl64",
        elevations_deg=_HDL64_ELEV,
        columns=2083,
        min_range=2.5,
        max_range=120.0,
        range_noise=0.02,
        dropout=0.01,
        detection_range=65.0,
        mount_height=1.76,
        beam_jitter_deg=0.03,
        azimuth_jitter_deg=0.03,
        range_offset_sd=0.02,
        mixed_pixel_prob=0.5,
        spurious_rate=2e-4,
        intensity_noise=0.2,
        range_cutoff=85.0,
        # KITTI's HDL-64 returns almost nothing inside 4 m (0.7 % of points): near returns fade (bench/sim_realism.py)
        near_range=2.7,
        # KITTI's car as the real scans show it (measured on ../shared/data/kitti_mini): returns below -20 deg
        # missing behind, below -22 deg ahead, the lowest beams missing to the front right.
        ego_boxes=((-1.37, 1.24, -0.6, 0.6, -0.5), (-0.5, 0.9, -1.05, -0.6, -0.5)),
    ),
    "os1_64": SensorModel(
        name="os1_64",
        elevations_deg=_uniform(22.5, -22.5, 64),
        columns=1024,
        min_range=0.3,
        max_range=120.0,
        range_noise=0.03,
        dropout=0.01,
        detection_range=45.0,
        mount_height=1.8,
        start_azimuth_deg=180.0,
        beam_jitter_deg=0.01,
        azimuth_jitter_deg=0.01,
        range_offset_sd=0.01,
        mixed_pixel_prob=0.4,
        spurious_rate=2e-4,
        intensity_noise=0.15,
    ),
    "os1_128": SensorModel(
        name="os1_128",
        elevations_deg=_uniform(22.5, -22.5, 128),
        columns=1024,
        min_range=0.3,
        max_range=120.0,
        range_noise=0.03,
        dropout=0.01,
        detection_range=45.0,
        mount_height=1.8,
        beam_jitter_deg=0.01,
        azimuth_jitter_deg=0.01,
        range_offset_sd=0.01,
        mixed_pixel_prob=0.4,
        spurious_rate=2e-4,
        intensity_noise=0.15,
    ),
}


def get_sensor(sensor: str | SensorModel) -> SensorModel:
    """The sensor model of that name ("vlp16", "hdl64", "os1_64", "os1_128"), or the model itself."""
    if isinstance(sensor, SensorModel):
        return sensor
    key = str(sensor).lower().replace("-", "_")
    if key not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}: choose one of {', '.join(SENSORS)}")
    return SENSORS[key]
