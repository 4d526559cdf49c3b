"""Configuration of the place-recognition pipeline: nested dataclasses with dict / dotted-key round trips.

Every field is declared with `param(default, description, low, high, choices)`: this is the one place where a
parameter's default, meaning and allowed values are written. The node's parameter declarations, the
documented `config/place_node.yaml`, the table in docs/node.md and `spherevlad replay --help-params` are
generated from it (spherevlad_ros/node/params.py).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from spherevlad_ros.core.schema import ParamSpec, check_fields, field_specs, param
from spherevlad_ros.core.submaps import SubmapConfig
from spherevlad_ros.errors import ConfigError

BACKENDS = ("spherevlad++", "spherevlad", "scancontext", "histogram")
CONSISTENCY_MODES = ("pairwise", "off")


@dataclass
class InputConfig:
    """What reaches the pipeline: the input guard (stamps, frames, size) and the intake queue before odometry."""

    reliable: bool = param(
        False,
        "Subscribe to `points` with reliable QoS (bag playback, `ros2 bag play`); false = sensor-data QoS "
        "(best effort), what LiDAR drivers publish. Node only.",
    )
    qos_depth: int = param(
        10,
        "History depth of the `points` subscription: DDS keeps the newest N clouds while the node is busy (KISS-ICP "
        "holds Python's GIL during a registration); older ones are lost and counted as stamp gaps. Node only.",
        1,
        1000,
    )
    queue_size: int = param(
        4,
        "Clouds converted and waiting for odometry; when full the oldest waiting cloud is dropped and counted "
        "(`intake_dropped` in /diagnostics), unless the replay runs as fast as possible (then it waits). Bounds "
        "memory under overload.",
        1,
        1000,
    )
    max_points: int = param(
        1_000_000,
        "Clouds with more points are decimated (every k-th point) to at most this many, with a counted warning.",
        1000,
        100_000_000,
    )
    frame_id_change: str = param(
        "drop",
        "What to do when a cloud's frame_id differs from the first one seen: 'drop' the cloud (counted warning) "
        "or 'accept' it (counted warning). ~/reset forgets the frame.",
        choices=("drop", "accept"),
    )
    gap_factor: float = param(
        1.8,
        "An interval between consecutive cloud stamps longer than this many median intervals counts as a stamp "
        "gap (messages lost before the node); gaps and the estimated number of missing clouds go to /diagnostics.",
        1.1,
        100.0,
    )
    reset_on_time_jump: float = param(
        0.0,
        "When a cloud's stamp is at least this many seconds before the previous cloud's (a restarted bag, a clock "
        "set back), reset as ~/reset does (odometry, submaps, database, waiting clouds) and use the cloud, counted "
        "as `time_jump_resets` in /diagnostics; 0 = drop such clouds (`stamp_backwards`) until ~/reset. A single "
        "stamp far ahead of the stream never triggers it.",
        0.0,
        1e9,
    )


@dataclass
class OdometryConfig:
    """KISS-ICP settings plus the guard's limits."""

    max_range: float = param(
        100.0, "Points farther than this (m) from the sensor are ignored by KISS-ICP.", 1.0, 1000.0
    )
    min_range: float = param(0.0, "Points closer than this (m) are ignored (the robot itself).", 0.0, 100.0)
    voxel_size: float = param(0.0, "KISS-ICP map voxel size (m); 0 = auto (max_range / 100).", 0.0, 10.0)
    deskew: bool = param(
        True,
        "Motion-compensate clouds that have usable per-point times (constant, non-finite or out-of-order times "
        "turn it off for that frame with a counted warning).",
    )
    min_points: int = param(100, "Frames with fewer valid points in range are skipped (counted).", 1, 10_000_000)
    max_time_span: float = param(
        1.0,
        "Per-point times spread over more seconds than this are implausible: deskew off for that frame.",
        0.001,
        60.0,
    )
    max_threads: int = param(0, "KISS-ICP registration threads; 0 = automatic.", 0, 256)
    max_points: int = param(
        60000,
        "Clouds with more points are thinned by a uniform stride before odometry and submaps; 0 = never. "
        "Deskewing and voxelising cost grows with the raw point count while KISS-ICP registers ~1-2k voxel points "
        "either way: a 120k-point sweep thinned to 60k costs half as much with the same drift (bench/pipeline.py).",
        0,
        100_000_000,
    )

    @property
    def voxel_size_or_auto(self) -> float:
        return float(self.voxel_size) if self.voxel_size > 0 else float(self.max_range) / 100.0


@dataclass
class MatchingConfig:
    """Database search: top-k, acceptance threshold, exclusion of the recent past."""

    top_k: int = param(5, "Database neighbours considered per query submap.", 1, 1000)
    max_distance: float = param(
        0.9,
        "Accept a match only when its descriptor distance is at most this (L2 for SphereVLAD, cosine for Scan "
        "Context).",
        0.0,
        1e6,
    )
    exclude_recent_s: float = param(10.0, "Submaps younger than this (s) before the query are not searched.", 0.0, 1e7)
    exclude_recent_m: float = param(
        40.0, "Submaps less than this many metres of travel before the query are not searched.", 0.0, 1e7
    )
    localisation_only: bool = param(
        False, "Match against the loaded database without adding new submaps to it (localisation mode)."
    )
    one_sided_queries: bool = param(
        True,
        "Also describe each submap by its cuts from the scans ahead of and behind its key pose only (three "
        "descriptors per submap, all stored): an entry's distance is the smallest over the nine pairs of views. "
        "A drive's first and last submaps are one-sided, and a learned descriptor of the full submap misses them.",
    )
    shifted_queries_m: float = param(
        2.0,
        "Also describe each new submap from centres this far (m) ahead of, behind, left and right of its key pose "
        "(four more descriptors, searched but not stored): a revisit in another lane or between two database key "
        "poses is then seen from a centre closer to the entry's. 0 disables.",
        0.0,
        100.0,
    )
    shifted_rings: int = param(
        1,
        "Rings of shifted centres: ring k lies k * shifted_queries_m from the key pose (four more descriptors a "
        "ring). A second ring finds revisits 4-5 m from an entry's key pose, which the first leaves 3 m away.",
        1,
        5,
    )
    index: str = param(
        "exact",
        "Database search: 'exact' (numpy) or 'faiss' (flat L2 index, same results, faster for large maps).",
        choices=("exact", "faiss"),
    )


@dataclass
class VerificationConfig:
    """Geometric verification: initial yaw from the descriptor, then point-to-point ICP between the submaps."""

    enabled: bool = param(True, "Verify candidates geometrically (descriptor yaw, then ICP).")
    max_icp_rmse: float = param(0.7, "Accept when the ICP inlier RMSE (m) is at most this...", 0.0, 100.0)
    min_fitness: float = param(
        0.75, "...and at least this fraction of the query submap's points have a correspondence.", 0.0, 1.0
    )
    icp_max_iter: int = param(
        20,
        "Most iterations of each of the two ICP passes (small_gicp point-to-plane, at 2x then 1x "
        "verification.max_correspondence).",
        1,
        10000,
    )
    max_correspondence: float = param(
        1.0,
        "Largest point distance (m) counted as a correspondence in ICP's final pass, in fitness and rmse.",
        0.01,
        100.0,
    )
    voxel_size: float = param(
        0.8, "Submaps are downsampled to this voxel size (m) before ICP and when stored for verification.", 0.01, 10.0
    )
    yaw_candidates: int = param(2, "How many best yaw hypotheses from the descriptor are tried.", 1, 360)
    max_candidates: int = param(
        3,
        "At most this many of the top-k database hits are verified (closest first; the first accepted wins).",
        1,
        1000,
    )
    max_points: int = param(
        2500,
        "The query submap is randomly subsampled to at most this many points for ICP (bounds the latency).",
        10,
        10_000_000,
    )
    ground_clearance: float = param(
        0.5, "Fitness counts only query points this far (m) above the estimated ground.", 0.0, 100.0
    )
    min_overlap: float = param(
        0.3,
        "Reject a candidate before ICP when its best bird's-eye overlay covers less than this fraction of "
        "occupied 0.5 m cells (0 = always run ICP; accepted loops overlap 0.47-0.70, rejected ones 0.08-0.20 in "
        "bench/pipeline.py).",
        0.0,
        1.0,
    )
    max_offset: float = param(
        8.0,
        "Reject a closure whose relative pose puts the submap centres more than this many metres apart "
        "(horizontally): such submaps overlap less, and on the simulated repetitive streets ICP left closures "
        "9-16 m apart off by 1.5-2.5 m (bench/closures.py); the replay's default evaluation radius. 0 = off.",
        0.0,
        1000.0,
    )
    min_constraint: float = param(
        0.01,
        "Reject a closure whose ICP is degenerate: the weakest horizontal direction of the point-to-plane normal "
        "matrix holds less than this fraction of the matched points' normal energy (a bare corridor's axis, "
        "spherevlad_ros/core/degeneracy.py). Below 0.04 the published covariance is widened to 10 m along that "
        "axis; 0 = never reject.",
        0.0,
        0.5,
    )
    max_ambiguity: float = param(
        1.0,
        "Reject a closure when the query points facing that weakest direction fit, slid 2-12 m along it, at least "
        "this fraction as well as at ICP's alignment (repeated facades: ICP stopped a period off); from 0.9 the "
        "covariance is widened along the axis by the offset. 0 = off.",
        0.0,
        100.0,
    )


@dataclass
class ConsistencyConfig:
    """Closures are published only once other closures nearby agree with them and with odometry (PCM-style)."""

    mode: str = param(
        "pairwise",
        "'pairwise': a closure is published once `min_support` closures of neighbouring query submaps agree with "
        "it and odometry, and it fits the odometry's drift budget; 'off': every verified closure is published "
        "at once.",
        choices=CONSISTENCY_MODES,
    )
    min_support: int = param(1, "Agreeing closures a closure needs before it is published.", 1, 100)
    window: int = param(
        6,
        "Closures of query submaps at most this many ids apart support each other; a closure still unsupported "
        "this many submaps later is dropped (counted as `consistency_rejected`). The latency cost: a closure "
        "waits for its neighbour's.",
        1,
        1000,
    )
    max_translation: float = param(
        1.0, "Two closures agree when the loop they close with odometry is within this many metres...", 0.0, 100.0
    )
    max_rotation: float = param(3.0, "...and this many degrees...", 0.0, 180.0)
    drift: float = param(0.02, "...plus this fraction of the odometry distance inside that loop (m per m).", 0.0, 1.0)
    odometry_slack: float = param(
        3.0,
        "A closure of this session is dropped (counted as `odometry_implausible`) when the correction it asks of "
        "odometry (where odometry puts the query submap versus where the closure does) exceeds this many metres...",
        0.0,
        10000.0,
    )
    odometry_drift: float = param(
        0.05,
        "...plus this fraction of the distance travelled between its two submaps (KISS-ICP drifts 1-2 % on "
        "streets, up to 5 % on the simulated bare corridors; a look-alike one block away asks for tens of "
        "metres); negative = no odometry check (matches of a loaded database never have one).",
        -1.0,
        1.0,
    )


@dataclass
class WorkerConfig:
    """The encoding worker: its queue and the thread switch interval."""

    queue_size: int = param(
        4, "Submaps waiting for encoding; when full the oldest is dropped (counted in /diagnostics)...", 1, 1000
    )
    block_when_full: bool = param(
        False,
        "...unless this is set: then odometry waits for room instead of dropping the oldest submap (offline "
        "replay; in the node the intake queue then drops clouds instead).",
    )
    switch_interval: float = param(
        0.0005,
        "Python thread switch interval (s) set for the process by the runner, so the worker thread cannot hold up "
        "odometry for long (Python's default is 0.005: a busy worker added tens of milliseconds to every scan, "
        "bench/pipeline.py); 0 = leave it.",
        0.0,
        0.1,
    )


@dataclass
class DescriptorConfig:
    """Which descriptor back end encodes the submaps."""

    backend: str = param("spherevlad++", "Descriptor back end.", choices=BACKENDS)
    model_path: str = param(
        "",
        "TorchScript model file; '' = the shipped default for the back end. Model files execute code: load only "
        "files from trusted sources.",
    )
    device: str = param("auto", "Torch device: 'auto', 'cpu', 'cuda' or 'cuda:N'.")


@dataclass
class PipelineConfig:
    """Everything the pipeline, the node and the replay need."""

    input: InputConfig = field(default_factory=InputConfig)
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

    def specs(self) -> list[ParamSpec]:
        """Every parameter with its description and range, defaults from this config."""
        return [s for name in SECTIONS for s in field_specs(getattr(self, name), name, pipeline=True)]

    def copy(self) -> PipelineConfig:
        """An independent copy (callers that adjust a config for one run leave the caller's alone)."""
        return PipelineConfig.from_dict(self.to_flat())

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> PipelineConfig:
        """Build from a nested dict, flat dotted keys, or a mix; unknown keys raise ConfigError naming them."""
        config = cls()
        for key, value in _flatten(data or {}).items():
            section, _, name = key.partition(".")
            target = getattr(config, section, None) if section in SECTIONS else None
            if target is None or not name or name not in {f.name for f in dataclasses.fields(target)}:
                raise ConfigError(f"unknown pipeline parameter {key!r}")
            setattr(target, name, _coerce(getattr(target, name), value, key))
        config.validate()
        return config

    @classmethod
    def from_file(cls, path: str | Path, overrides: dict[str, Any] | None = None) -> PipelineConfig:
        """Read YAML or JSON (nested or dotted keys), also a ROS 2 params file of the node.

        A params file (`<node>: ros__parameters: ...`, e.g. config/hdl64.yaml) is unwrapped and its node-only
        sections (frames, database, ...) are ignored, so the offline tools run with a sensor profile.
        """
        path = Path(path)
        try:
            text = path.read_text()
            data = yaml.safe_load(text) if path.suffix in (".yaml", ".yml") else json.loads(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise ConfigError(f"{path}: malformed YAML{where}: {problem}") from exc
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read parameters: {exc}") from exc
        data = data or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of parameters, got {type(data).__name__}")
        params = [v["ros__parameters"] for v in data.values() if isinstance(v, dict) and "ros__parameters" in v]
        if params:
            data = {}
            for block in params:
                data.update({k: v for k, v in _flatten(block).items() if k.partition(".")[0] in SECTIONS})
        return cls.from_dict({**_flatten(data), **(overrides or {})})

    def validate(self) -> None:
        """Raise ConfigError naming the first parameter that is outside its declared range or choices."""
        for name in SECTIONS:
            check_fields(getattr(self, name), name)
        if not self.odometry.max_range > self.odometry.min_range:
            raise ConfigError("odometry.max_range must exceed odometry.min_range")


SECTIONS = tuple(f.name for f in dataclasses.fields(PipelineConfig))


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
        if isinstance(current, float):
            if value is None or (isinstance(value, str) and value.lower() in ("", "none", "auto")):
                return float(current)
            return float(value)
        if isinstance(current, str):
            return str(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"pipeline parameter {key!r}: cannot use {value!r}") from exc
    return value
