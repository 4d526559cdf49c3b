"""Configuration of the place-recognition pipeline: nested dataclasses with dict / dotted-key round trips."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spherevlad_ros.submaps import SubmapConfig

BACKENDS = ("spherevlad++", "spherevlad", "scancontext", "histogram")
CONSISTENCY_MODES = ("pairwise", "off")


@dataclass
class OdometryConfig:
    """KISS-ICP settings plus the guard's limits."""

    max_range: float = 100.0
    min_range: float = 0.0
    voxel_size: float | None = None
    """KISS-ICP map voxel size in metres; None = max_range / 100 (KISS-ICP's own default)."""
    deskew: bool = True
    """Motion-compensate with per-point times when the cloud has usable ones."""
    min_points: int = 100
    """Frames with fewer valid points in range are skipped (counted warning)."""
    max_time_span: float = 1.0
    """Per-point times spreading over more seconds than this are implausible: deskew off for that frame."""
    max_threads: int = 0
    """KISS-ICP registration threads, 0 = automatic."""
    max_points: int = 60000
    """Clouds with more points are thinned by a uniform stride before registration; 0 = never.

    Deskewing and voxelising cost grows with the raw point count while KISS-ICP registers ~1-2k voxel points
    either way: a 120k-point HDL-64 sweep thinned to 60k costs half as much with the same drift (bench/pipeline.py).
    """

    @property
    def voxel_size_or_auto(self) -> float:
        return float(self.voxel_size) if self.voxel_size else float(self.max_range) / 100.0


@dataclass
class MatchingConfig:
    """Database search: top-k, acceptance threshold, exclusion of the recent past."""

    top_k: int = 5
    max_distance: float = 0.9
    """Accept a match only when its descriptor distance is at most this (L2 for SphereVLAD, cosine for Scan Context)."""
    exclude_recent_s: float = 10.0
    """Submaps younger than this many seconds (before the query) are not searched."""
    exclude_recent_m: float = 40.0
    """Submaps less than this many metres of travelled distance before the query are not searched."""
    localisation_only: bool = False
    """Match against the loaded database without adding new submaps to it."""
    index: str = "exact"
    """"exact" (numpy) or "faiss" (flat L2 index, same results, faster for large maps)."""


@dataclass
class VerificationConfig:
    """Geometric verification: initial yaw from the descriptor, then point-to-point ICP between the submaps."""

    enabled: bool = True
    max_icp_rmse: float = 0.7
    """Accept when the RMSE (metres) of the inlier correspondences is at most this..."""
    min_fitness: float = 0.75
    """...and at least this fraction of the query submap's points have a correspondence."""
    icp_max_iter: int = 20
    max_correspondence: float = 1.0
    """Largest point-to-point distance (metres) counted as a correspondence at the final iteration."""
    voxel_size: float = 0.8
    """Submaps are downsampled to this voxel size (metres) before ICP and when stored for verification."""
    yaw_candidates: int = 2
    """How many best yaw hypotheses from the descriptor are tried."""
    max_candidates: int = 3
    """At most this many of the top-k database hits are verified (closest first; the first accepted wins)."""
    max_points: int = 2500
    """The query submap is randomly subsampled to at most this many points for ICP (bounds the latency)."""
    ground_clearance: float = 0.5
    """Fitness counts only query points this far (metres) above the estimated ground."""
    min_overlap: float = 0.3
    """Candidates whose best bird's-eye overlay covers less than this fraction of occupied cells are rejected
    before ICP (a cheap test: accepted loops overlap 0.47-0.70, rejected ones 0.08-0.20 in bench/pipeline.py)."""
    max_offset: float = 8.0
    """Reject a closure whose relative pose puts the two submap centres more than this many metres apart
    (horizontally): such submaps overlap less, and on the simulated repetitive streets ICP left closures 9-16 m
    apart off by 1.5-2.5 m (bench/closures.py). The replay's default evaluation radius. 0 = off."""
    min_constraint: float = 0.01
    """Reject when the weakest horizontal direction of the point-to-plane ICP normal matrix holds less than this
    fraction of the matched structure points' normal energy (a corridor's axis: translation along it is unobservable;
    see spherevlad_ros/pipeline/degeneracy.py); below 0.04 the covariance is widened along it. 0 = off."""
    max_ambiguity: float = 1.0
    """Reject when the query points facing that weakest direction fit, slid 2-12 m along it, at least this
    fraction as well as at ICP's alignment (repeated facades: ICP stopped one period off); from 0.9 up to this the
    closure is published with its covariance widened along the axis. 0 = off."""


@dataclass
class ConsistencyConfig:
    """Closures are published only once other closures nearby agree with them and with odometry (PCM-style)."""

    mode: str = "pairwise"
    """"pairwise": a closure waits for `min_support` consistent closures among those of the neighbouring query
    submaps; "off": every verified closure is published at once."""
    min_support: int = 1
    """How many other consistent closures a closure needs before it is published."""
    window: int = 6
    """Closures of query submaps at most this many submap ids apart support each other; a closure still
    unsupported when the query is this many submaps further on is dropped (counted)."""
    max_translation: float = 1.0
    """Two closures agree when the loop they close with odometry is within this many metres..."""
    max_rotation: float = 3.0
    """...and this many degrees..."""
    drift: float = 0.02
    """...plus this fraction of the odometry distance inside that loop (metres per metre)."""
    odometry_slack: float = 3.0
    """A closure of this session is dropped at once when the correction it asks of odometry (the distance between
    where odometry puts the query and where the closure does) exceeds this many metres..."""
    odometry_drift: float = 0.05
    """...plus this fraction of the distance travelled between the two submaps (KISS-ICP drifts 1-2 % on streets,
    up to 5 % on the simulated bare corridors); a look-alike one street block away asks for tens of metres.
    Negative = no odometry check."""


@dataclass
class WorkerConfig:
    queue_size: int = 4
    """Submaps waiting for encoding; when full the oldest waiting one is dropped (counted)..."""
    block_when_full: bool = False
    """...unless this is set (offline replay): then `process_scan` waits for room instead of dropping."""
    switch_interval: float = 0.0005
    """Python thread switch interval (s) the pipeline sets for the process; 0 leaves it alone.

    The scan thread and the worker share one interpreter. KISS-ICP's Python steps wait for the GIL, and at
    Python's default 5 ms a busy worker added tens of milliseconds to every scan (bench/pipeline.py).
    """


@dataclass
class DescriptorConfig:
    backend: str = "spherevlad++"
    model_path: str = ""
    """TorchScript model file; "" = the shipped default for the back end."""
    device: str = "auto"


@dataclass
class PipelineConfig:
    """Everything the pipeline, the node and the replay need."""

    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    submap: SubmapConfig = field(default_factory=SubmapConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    worker: WorkerConfig = field(default_factory=WorkerConfig)
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested plain dict (yaml/json friendly)."""
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def to_flat(self) -> dict[str, Any]:
        """Flat dotted keys, e.g. {"submap.spacing": 3.0}."""
        return {f"{sec}.{key}": value for sec, values in self.to_dict().items() for key, value in values.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> PipelineConfig:
        """Build from a nested dict, flat dotted keys, or a mix; unknown keys raise ValueError naming them."""
        config = cls()
        for key, value in _flatten(data or {}).items():
            section, _, name = key.partition(".")
            target = getattr(config, section, None) if section in _SECTIONS else None
            if target is None or not name or name not in {f.name for f in dataclasses.fields(target)}:
                raise ValueError(f"unknown pipeline parameter {key!r}")
            setattr(target, name, _coerce(getattr(target, name), value, key))
        config.validate()
        return config

    @classmethod
    def from_file(cls, path: str | Path, overrides: dict[str, Any] | None = None) -> PipelineConfig:
        """Read YAML or JSON (nested or dotted keys), also a ROS 2 params file of the node.

        A params file (`<node>: ros__parameters: ...`, e.g. config/hdl64.yaml) is unwrapped and its node-only
        sections (input, frames, database, ...) are ignored, so the offline tools run with a sensor profile.
        """
        path = Path(path)
        text = path.read_text()
        if path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of parameters, got {type(data).__name__}")
        params = [v["ros__parameters"] for v in data.values() if isinstance(v, dict) and "ros__parameters" in v]
        if params:
            data = {}
            for block in params:
                data.update({k: v for k, v in _flatten(block).items() if k.partition(".")[0] in _SECTIONS})
        return cls.from_dict({**_flatten(data), **(overrides or {})})

    def validate(self) -> None:
        """Raise ValueError naming the first parameter that is out of range."""
        checks = [
            (self.odometry.max_range > self.odometry.min_range >= 0, "odometry.max_range must exceed min_range >= 0"),
            (self.odometry.voxel_size is None or self.odometry.voxel_size > 0, "odometry.voxel_size must be > 0"),
            (self.odometry.min_points >= 1, "odometry.min_points must be >= 1"),
            (self.odometry.max_points >= 0, "odometry.max_points must be >= 0 (0 = no thinning)"),
            (self.submap.spacing > 0, "submap.spacing must be > 0"),
            (self.matching.top_k >= 1, "matching.top_k must be >= 1"),
            (self.matching.max_distance > 0, "matching.max_distance must be > 0"),
            (self.matching.index in ("exact", "faiss"), "matching.index must be 'exact' or 'faiss'"),
            (self.worker.queue_size >= 1, "worker.queue_size must be >= 1"),
            (0.0 <= self.worker.switch_interval <= 0.1, "worker.switch_interval must be in [0, 0.1] s"),
            (self.verification.icp_max_iter >= 1, "verification.icp_max_iter must be >= 1"),
            (self.verification.max_candidates >= 1, "verification.max_candidates must be >= 1"),
            (0.0 <= self.verification.min_fitness <= 1.0, "verification.min_fitness must be in [0, 1]"),
            (self.descriptor.backend in BACKENDS, f"descriptor.backend must be one of {BACKENDS}"),
            (self.consistency.mode in CONSISTENCY_MODES, f"consistency.mode must be one of {CONSISTENCY_MODES}"),
            (self.consistency.min_support >= 1, "consistency.min_support must be >= 1"),
            (self.consistency.window >= 1, "consistency.window must be >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)


_SECTIONS = ("odometry", "submap", "matching", "verification", "consistency", "worker", "descriptor")


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def _coerce(current: Any, value: Any, key: str) -> Any:
    """Convert `value` to the type of the default `current` (bool/int/float/str), so yaml/ROS values fit."""
    try:
        if isinstance(current, bool):
            if isinstance(value, str):
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                return value.lower() in ("true", "1")
            return bool(value)
        if isinstance(current, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(current, float) or current is None:
            if value is None or (isinstance(value, str) and value.lower() in ("", "none", "auto")):
                return None if current is None else float(current)
            number = float(value)
            return None if current is None and number <= 0 else number
        if isinstance(current, str):
            return str(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"pipeline parameter {key!r}: cannot use {value!r}") from exc
    return value
