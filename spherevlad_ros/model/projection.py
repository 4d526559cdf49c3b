"""Spherical range projection of a submap onto the 2b x 2b S2 grid of the first spherical convolution.

Rows are the grid's beta (colatitude) samples, row 0 at the zenith, the field of view [-90, 90] degrees of
elevation spread over 2b rows; columns are its alpha samples with the official SphereVLAD azimuth formula
``col = floor(0.5 * (-atan2(y, x) / pi + 1) * 2b)``. Each pixel holds the range of the NEAREST point that falls
in it (an explicit scatter-min, so the result never depends on point order). Points beyond ``radius``, at the
origin or with non-finite coordinates are dropped. Row index: ``floor(colatitude / pi * 2b)``, the official
``floor((1 - (asin(z / r) + pi / 2) / pi) * 2b)``. On the 60 kitti_mini scans the float32 evaluation here puts
2 of 245760 pixels on the other side of a border than the literal official formula (and reproduces the official
reference panorama of KITTI 00/000000 exactly).

Normalisations:

- ``"official"`` (default, what the official weights were trained on): empty pixels hold 0, the image is
  min-max normalised to [0, 1] over all pixels (so with any empty pixel the minimum is 0 and a pixel holds
  range / max range), then mapped by (x - 0.5) / 0.5, so empty pixels become -1 and the farthest pixel +1.
- ``"none"``: raw range in metres, 0 for empty pixels (for inspection).

Input density: with ``voxel`` > 0 every point is first moved to the centre of its voxel (a cubic grid of that
size, aligned with the submap frame). Points in one voxel then project to one pixel at one range, so a raw
accumulated cloud and the same cloud voxelised finer than ``voxel`` give nearly the same panorama, whatever the
submapper did. 0 (the official setting) leaves the points as they are.

Azimuth anti-aliasing: with ``subcolumns`` = s > 1 each pixel holds the mean over its s equal azimuth slices of
the nearest range in each non-empty slice. A turn by a fraction of a column then moves a pixel's value by at most
that fraction of a slice's worth, where the nearest-point pixel would jump; 1 (the official setting) is the
nearest point of the whole pixel.

Yaw canonicalisation: with ``canonical_yaw`` the cloud is first turned about z by the phase of its 2b-th azimuthal
harmonic, ``arg(sum_i r_i^2 exp(i 2b phi_i)) / 2b``. That angle turns with the cloud modulo one column (2 pi / 2b),
so after the turn a cloud turned by any yaw differs from the unturned one by a whole number of columns, which the
invariant network's column-roll invariance absorbs: together, the descriptor is the same at every yaw, not only at
multiples of a column. Weights r^2: the azimuth of far points moves least under a translation of the sensor (by t /
r) and under voxel or beam sampling; under a translation the phase is no better than a random turn within a column,
which is what the plain projection gets at every yaw.

``canonical_harmonic`` h (0: 2b) turns by the h-th harmonic's phase instead, defined modulo 2 pi / h: with h
dividing b/4 (8 at b = 32) the official network, whose last grids hold b/4 azimuth samples, is then exactly
invariant at every yaw by itself (4x cheaper than the invariant variant), but the low harmonic's phase is only as
stable as the scene's coarse layout.

Signal: ``"range"`` (default, the official one) is the spherical range image above. ``"height"`` is a polar
bird's-eye view put on the same grid, the Scan Context bins on the sphere: row ``floor(rho / radius * 2b)`` of the
horizontal range rho (row 0 at the sensor, the north pole), the same columns, and each pixel the HIGHEST point of its
cell, as height above ``height_offset`` metres below the sensor clipped to [0, ``height_span``]. A maximum does not
depend on how many points a cell holds, so voxel size and raw accumulation change it little, and a yaw is still a
column roll. Its ``"official"`` normalisation is fixed, not min-max: height / span mapped to [-1, 1], empty -1.

Defined degenerate results: an empty cloud, or one with no point inside the radius, gives an image of all -1
(``"official"``) or all 0 (``"none"``); if every pixel holds the same range (max == min) the official image is
all -1 too, instead of the NaN the official code would produce.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import torch

from spherevlad_ros.errors import PointCloudError

# torch flags index_reduce_ (the per-pixel maximum / minimum below, also inside model files) as a beta API, once per
# process; the pinned torch is what the tests run
warnings.filterwarnings("ignore", message=r"index_reduce\(\) is in beta", category=UserWarning)

NORMALISATIONS = ("official", "none")
SIGNALS = ("range", "height")


@dataclass
class ProjectionConfig:
    """How points become a panorama: grid bandwidth (image is 2b x 2b), cut radius (m), normalisation, voxel (m)."""

    bandwidth: int = 32
    radius: float = 50.0
    normalisation: str = "official"
    voxel: float = 0.0
    subcolumns: int = 1
    canonical_yaw: bool = False
    canonical_harmonic: int = 0
    signal: str = "range"
    height_offset: float = 2.0
    """Height signal: metres below the sensor where a pixel is 0 (Scan Context's lidar height)."""
    height_span: float = 8.0
    """Height signal: metres of height above that a pixel spans before it is clipped."""

    def __post_init__(self) -> None:
        if int(self.bandwidth) != self.bandwidth or self.bandwidth < 1:
            raise ValueError(f"bandwidth must be a positive integer, got {self.bandwidth!r}")
        self.bandwidth = int(self.bandwidth)
        self.radius = float(self.radius)
        if not math.isfinite(self.radius) or self.radius <= 0.0:
            raise ValueError(f"radius must be a positive finite number of metres, got {self.radius!r}")
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"normalisation must be one of {NORMALISATIONS}, got {self.normalisation!r}")
        self.voxel = float(self.voxel)
        if not math.isfinite(self.voxel) or self.voxel < 0.0:
            raise ValueError(f"voxel must be a finite number of metres >= 0, got {self.voxel!r}")
        if isinstance(self.subcolumns, bool) or int(self.subcolumns) != self.subcolumns or self.subcolumns < 1:
            raise ValueError(f"subcolumns must be a positive integer, got {self.subcolumns!r}")
        self.subcolumns = int(self.subcolumns)
        if not isinstance(self.canonical_yaw, bool):
            raise ValueError(f"canonical_yaw must be true or false, got {self.canonical_yaw!r}")
        harmonic = self.canonical_harmonic
        if (
            isinstance(harmonic, bool)
            or int(harmonic) != harmonic
            or harmonic < 0
            or (harmonic and 2 * self.bandwidth % harmonic)
        ):
            raise ValueError(f"canonical_harmonic must be 0 (2b) or a divisor of 2b, got {harmonic!r}")
        self.canonical_harmonic = int(harmonic)
        if self.signal not in SIGNALS:
            raise ValueError(f"signal must be one of {SIGNALS}, got {self.signal!r}")
        self.height_offset = float(self.height_offset)
        self.height_span = float(self.height_span)
        if not math.isfinite(self.height_offset):
            raise ValueError(f"height_offset must be a finite number of metres, got {self.height_offset!r}")
        if not math.isfinite(self.height_span) or self.height_span <= 0.0:
            raise ValueError(f"height_span must be a positive finite number of metres, got {self.height_span!r}")

    def to_dict(self) -> dict:
        """Plain dict (for model file metadata)."""
        return asdict(self)


def _columns(points: torch.Tensor) -> torch.Tensor:
    """x, y, z as one fresh contiguous [3, N] tensor (strided column kernels are several times slower on CPU)."""
    if points.device.type == "cpu":
        # three column copies stacked: on CPU twice as fast as a transposing copy or an identity matmul
        return torch.stack(points[:, :3].unbind(1))
    return points[:, :3].t().clone(memory_format=torch.contiguous_format)


def _canonical_azimuth(azimuth: torch.Tensor, weight: torch.Tensor, harmonic: float) -> torch.Tensor:
    """`azimuth` turned in place by the phase of the weighted `harmonic`-th azimuthal harmonic, back in (-pi, pi];
    `weight` is overwritten."""
    # dropped points (0 * inf, NaN) weigh 0; a NaN azimuth only comes with a NaN weight
    weight = weight.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
    phase = torch.mul(azimuth, harmonic).nan_to_num_(nan=0.0)
    c = torch.cos(phase).mul_(weight).sum()
    s = phase.sin_().mul_(weight).sum()
    azimuth = azimuth.sub_(torch.atan2(s, c) / harmonic)
    wrap = torch.sub(azimuth, math.pi).div_(2.0 * math.pi).ceil_().mul_(2.0 * math.pi)
    return azimuth.sub_(wrap)


def _pixels(grid: torch.Tensor, size: int, subcolumns: int) -> torch.Tensor:
    """(size, size) image of the per-slice grid (inf = empty): the mean of each pixel's non-empty slices, 0 if none."""
    if subcolumns == 1:
        return torch.where(torch.isinf(grid), torch.zeros_like(grid), grid).view(size, size)
    slices = grid.view(size, size, subcolumns)
    filled = torch.isfinite(slices)
    total = torch.where(filled, slices, torch.zeros_like(slices)).sum(-1)
    count = filled.sum(-1).to(total.dtype)
    return total / torch.clamp(count, min=1.0)


def project_tensor(
    points: torch.Tensor,
    bandwidth: int,
    radius: float,
    normalisation: str,
    voxel: float = 0.0,
    subcolumns: int = 1,
    canonical_yaw: bool = False,
    canonical_harmonic: int = 0,
    signal: str = "range",
    height_offset: float = 2.0,
    height_span: float = 8.0,
) -> torch.Tensor:
    """TorchScript-friendly core of `project_points`: (N, >=3) float tensor -> (2b, 2b) tensor, same device.

    Written with float arithmetic only (no boolean masks, `where` or compaction), because those kernels are
    10-30x slower than float ones on CPU; points to drop are routed to a spare pixel that is discarded. Each
    step works in place on a temporary where it can: every fresh N-point tensor costs a pass of page faults.
    """
    size = 2 * bandwidth
    if points.dim() != 2 or points.size(1) < 3:
        raise ValueError("points must be an (N, 3) tensor")
    if not points.is_floating_point():
        points = points.to(torch.float32)
    xyz = _columns(points)
    if voxel > 0.0:
        xyz = xyz.mul_(1.0 / voxel).floor_().add_(0.5).mul_(voxel)
    x = xyz[0].add_(0.0)  # -0.0 -> +0.0, so the quadrant term below treats x = 0 as non-negative
    y = xyz[1]
    z = xyz[2]
    flat = torch.mul(x, x).add_(torch.mul(y, y))
    sq = torch.mul(z, z).add_(flat)
    height = signal == "height"
    if not height:
        flat = sq
    # 1.0 for 0 < range <= radius, 0.0 beyond (inf too); NaN for NaN ranges (caught below)
    valid = torch.rsub(flat, radius * radius).relu_().sign_().mul_(torch.sign(flat))
    if height:
        valid = valid.add_(torch.mul(z, 0.0))  # NaN (dropped below) for a non-finite z as well
    # atan2(y, x) = atan(y / x) + pi * [x < 0] * sign(y); atan(0 / 0) -> 0 as atan2(0, 0) = 0
    signed_pi = torch.copysign(torch.full([1], math.pi, dtype=y.dtype, device=y.device), y)
    azimuth = torch.div(y, x).atan_().nan_to_num_(nan=0.0)
    azimuth = azimuth.add_(torch.sign(x).neg_().relu_().mul_(signed_pi))
    if canonical_yaw:
        azimuth = _canonical_azimuth(azimuth, valid * sq, float(canonical_harmonic if canonical_harmonic > 0 else size))
    # official: col = floor(0.5 * (-atan2(y, x) / pi + 1) * 2b), row = floor((1 - (asin(z / r) + pi/2) / pi) * 2b)
    cols = size * subcolumns
    col = azimuth.mul_(-0.5 * cols / math.pi).add_(0.5 * cols).floor_().clamp_(0.0, float(cols - 1))
    if height:
        row = torch.sqrt(flat).mul_(size / radius).floor_().clamp_(0.0, float(size - 1))
        value = z.add_(height_offset).clamp_(0.0, height_span)
        fill, reduce = -math.inf, "amax"
    else:
        value = torch.sqrt(sq)
        colatitude = torch.div(z, value).clamp_(-1.0, 1.0).acos_()
        row = colatitude.mul_(size / math.pi).floor_().clamp_(0.0, float(size - 1))
        fill, reduce = math.inf, "amin"
    # dropped points (and any NaN) go to the spare cell size * cols
    spare = float(size * cols)
    index = row.mul_(cols).add_(col).sub_(spare).mul_(valid).add_(spare).nan_to_num_(nan=spare).to(torch.int32)
    grid = torch.full([size * cols + 1], fill, dtype=value.dtype, device=value.device)
    # index_reduce_ is the same maximum / minimum per cell as scatter_reduce, about twice as fast on CPU
    grid = grid.index_reduce_(0, index, value, reduce, include_self=True)[: size * cols]
    image = _pixels(grid, size, subcolumns)
    if normalisation == "none":
        return image
    if height:
        return (image * (1.0 / height_span) - 0.5) / 0.5
    low = image.min()
    span = image.max() - low
    positive = span > 0.0
    scaled = (image - low) / torch.where(positive, span, torch.ones_like(span))
    image = torch.where(positive, scaled, torch.zeros_like(image))
    return (image - 0.5) / 0.5


def project_points(points: torch.Tensor, config: ProjectionConfig | None = None) -> torch.Tensor:
    """Panorama (2b, 2b) float32 of points (N, 3) in the submap frame, computed with torch on the points' device."""
    config = config or ProjectionConfig()
    if not isinstance(points, torch.Tensor):
        raise PointCloudError(f"points must be a torch.Tensor, got {type(points).__name__}")
    if points.dim() != 2 or points.size(1) < 3:
        raise PointCloudError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    # float32 like the model file's own projection, so training and deployment see identical panoramas
    return project_tensor(
        points.to(torch.float32),
        config.bandwidth,
        config.radius,
        config.normalisation,
        config.voxel,
        config.subcolumns,
        config.canonical_yaw,
        config.canonical_harmonic,
        config.signal,
        config.height_offset,
        config.height_span,
    )


def as_points_array(points: np.ndarray) -> np.ndarray:
    """Validate an (N, >=3) numeric array and return its xyz columns as float32 (extra columns are ignored)."""
    if not isinstance(points, np.ndarray):
        raise PointCloudError(f"points must be a numpy array, got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] < 3:
        raise PointCloudError(f"points must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.number) or np.issubdtype(points.dtype, np.complexfloating):
        raise PointCloudError(f"points must be real numbers, got dtype {points.dtype}")
    return np.ascontiguousarray(points[:, :3], dtype=np.float32)


def project_numpy(points: np.ndarray, config: ProjectionConfig | None = None) -> np.ndarray:
    """Convenience wrapper of `project_points` for numpy arrays: float32 (2b, 2b) panorama."""
    tensor = torch.from_numpy(as_points_array(points))
    return project_points(tensor, config).numpy()
