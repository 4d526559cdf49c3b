"""The node's parameter table: every parameter with its default, description and range, in one place.

Pipeline parameters are the dotted keys of `PipelineConfig.to_flat()` (defaults come from the pipeline so the two
cannot drift); node-only parameters (topics' QoS, intake, frames, database, diagnostics) are listed here. The
table drives the ROS declarations (`ParameterDescriptor` with description and range), the start-up log, the
documented `config/place_node.yaml` (a test checks they agree) and `docs/node.md`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from spherevlad_ros.pipeline.config import BACKENDS, CONSISTENCY_MODES, PipelineConfig


@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter: name, default, what it does and its allowed values."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    pipeline: bool = False
    """True: passed to PipelineConfig.from_dict under the same dotted key."""

    @property
    def type_name(self) -> str:
        return type(self.default).__name__

    @property
    def constraints(self) -> str:
        """Human-readable allowed values (ParameterDescriptor.additional_constraints)."""
        if self.choices:
            return "one of: " + ", ".join(repr(c) for c in self.choices)
        if self.low is not None and self.high is not None:
            return f"range {_num(self.low)} .. {_num(self.high)}"
        return ""


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e12 else f"{x:g}"


# Node-only parameters.
NODE_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "input.reliable",
        False,
        "Subscribe to `points` with reliable QoS (bag playback, `ros2 bag play`); false = sensor-data QoS "
        "(best effort), what LiDAR drivers publish.",
    ),
    ParamSpec(
        "input.qos_depth",
        10,
        "History depth of the `points` subscription: DDS keeps the newest N clouds while the node is busy (KISS-ICP "
        "holds Python's GIL during a registration); older ones are lost and counted as stamp gaps.",
        1,
        1000,
    ),
    ParamSpec(
        "input.queue_size",
        4,
        "Clouds converted and waiting for odometry inside the node; when full the oldest waiting cloud is dropped "
        "and counted (`intake_dropped` in /diagnostics). Bounds memory under overload.",
        1,
        1000,
    ),
    ParamSpec(
        "input.max_points",
        1_000_000,
        "Clouds with more points are decimated (every k-th point) to at most this many, with a counted warning.",
        1000,
        100_000_000,
    ),
    ParamSpec(
        "input.frame_id_change",
        "drop",
        "What to do when a cloud's frame_id differs from the first one seen: 'drop' the cloud (counted warning) "
        "or 'accept' it (counted warning). ~/reset forgets the frame.",
        choices=("drop", "accept"),
    ),
    ParamSpec(
        "input.gap_factor",
        1.8,
        "An interval between consecutive cloud stamps longer than this many median intervals counts as a stamp "
        "gap (messages lost before the node); gaps and the estimated number of missing clouds go to /diagnostics.",
        1.1,
        100.0,
    ),
    ParamSpec("frames.odom", "odom", "Frame id of ~/odometry, ~/submap_poses and ~/loop_markers (the KISS-ICP world)."),
    ParamSpec("frames.base", "", "Child frame id of ~/odometry; '' = the cloud's frame_id."),
    ParamSpec(
        "frames.submap_prefix",
        "submap_",
        "Prefix of the submap frame names in ~/loop_constraint (header.frame_id = prefix + match id, "
        "child_frame_id = prefix + query id).",
    ),
    ParamSpec(
        "database.path",
        "",
        "Directory used by ~/save_database, ~/load_database, load_on_start and autosave; '' = "
        "$ROS_HOME/spherevlad_database ($ROS_HOME defaults to ~/.ros).",
    ),
    ParamSpec(
        "database.load_on_start",
        False,
        "Load database.path at start-up when it exists (with matching.localisation_only: localisation mode).",
    ),
    ParamSpec("database.autosave", False, "Save the database to database.path on shutdown (Ctrl-C, SIGTERM)."),
    ParamSpec("diagnostics.period", 1.0, "Seconds between /diagnostics messages.", 0.05, 3600.0),
    ParamSpec(
        "warnings.period",
        5.0,
        "Each kind of bad-input warning is logged at most once per this many seconds (all are counted).",
        0.0,
        3600.0,
    ),
    ParamSpec("markers.max_loops", 1000, "Most recent loop closures drawn in ~/loop_markers.", 0, 1_000_000),
)

# Descriptions and ranges of the pipeline's dotted keys; defaults are read from PipelineConfig().
_PIPELINE_DOCS: dict[str, tuple[str, float | None, float | None, tuple[str, ...] | None]] = {
    "odometry.max_range": ("Points farther than this (m) from the sensor are ignored by KISS-ICP.", 1.0, 1000.0, None),
    "odometry.min_range": ("Points closer than this (m) are ignored (the robot itself).", 0.0, 100.0, None),
    "odometry.voxel_size": ("KISS-ICP map voxel size (m); 0 = auto (max_range / 100).", 0.0, 10.0, None),
    "odometry.deskew": (
        "Motion-compensate clouds that have usable per-point times (constant, non-finite or out-of-order times "
        "turn it off for that frame with a counted warning).",
        None,
        None,
        None,
    ),
    "odometry.min_points": ("Frames with fewer valid points in range are skipped (counted).", 1.0, 1e7, None),
    "odometry.max_time_span": (
        "Per-point times spread over more seconds than this are implausible: deskew off for that frame.",
        0.001,
        60.0,
        None,
    ),
    "odometry.max_threads": ("KISS-ICP registration threads; 0 = automatic.", 0.0, 256.0, None),
    "verification.min_overlap": (
        "Reject a candidate before ICP when its best bird's-eye overlay covers less than this fraction of "
        "occupied 0.5 m cells (0 = always run ICP).",
        0.0,
        1.0,
        None,
    ),
    "odometry.max_points": (
        "Clouds with more points are thinned by a uniform stride before odometry and submaps; 0 = never "
        "(halves the cost of a 120k-point sweep, same drift).",
        0.0,
        1e8,
        None,
    ),
    "submap.spacing": ("A new submap every this many metres of travelled distance.", 0.1, 1000.0, None),
    "submap.window": (
        "Metres of trajectory around the key pose whose scans are accumulated (+- window/2).",
        0.0,
        1000.0,
        None,
    ),
    "submap.radius": ("Submap points farther than this (m) from the key pose are dropped.", 1.0, 1000.0, None),
    "submap.voxel_size": ("Voxel edge (m) of the submap's final downsampling; 0 disables it.", 0.0, 10.0, None),
    "submap.max_scans": ("Most scans accumulated into one submap.", 1.0, 100000.0, None),
    "matching.top_k": ("Database neighbours considered per query submap.", 1.0, 1000.0, None),
    "matching.max_distance": (
        "Accept a match only when its descriptor distance is at most this.",
        0.0,
        1e6,
        None,
    ),
    "matching.exclude_recent_s": ("Submaps younger than this (s) before the query are not searched.", 0.0, 1e7, None),
    "matching.exclude_recent_m": (
        "Submaps less than this many metres of travel before the query are not searched.",
        0.0,
        1e7,
        None,
    ),
    "matching.localisation_only": (
        "Match against the loaded database without adding to it (localisation mode).",
        None,
        None,
        None,
    ),
    "matching.index": ("Database search: 'exact' (numpy) or 'faiss' (flat index).", None, None, ("exact", "faiss")),
    "verification.enabled": ("Verify candidates geometrically (descriptor yaw, then ICP).", None, None, None),
    "verification.max_icp_rmse": ("Accept when the ICP inlier RMSE (m) is at most this...", 0.0, 100.0, None),
    "verification.min_fitness": ("...and this fraction of query points have a correspondence.", 0.0, 1.0, None),
    "verification.icp_max_iter": ("ICP iterations.", 1.0, 10000.0, None),
    "verification.max_correspondence": (
        "Largest point distance (m) counted as a correspondence at the final ICP iteration.",
        0.01,
        100.0,
        None,
    ),
    "verification.voxel_size": ("Submaps are downsampled to this voxel size (m) before ICP.", 0.01, 10.0, None),
    "verification.max_candidates": (
        "At most this many of the top-k database hits are verified (closest first; the first accepted wins).",
        1.0,
        1000.0,
        None,
    ),
    "verification.max_points": (
        "The query submap is randomly subsampled to at most this many points for ICP (bounds the latency).",
        10.0,
        1e7,
        None,
    ),
    "verification.ground_clearance": (
        "Fitness counts only query points this far (m) above the estimated ground.",
        0.0,
        100.0,
        None,
    ),
    "verification.yaw_candidates": ("How many best yaw hypotheses from the descriptor are tried.", 1.0, 360.0, None),
    "verification.max_offset": (
        "Reject a closure whose relative pose puts the submap centres more than this many metres apart "
        "(horizontally): they overlap less and ICP slides (the replay's default evaluation radius); 0 = off.",
        0.0,
        1000.0,
        None,
    ),
    "verification.min_constraint": (
        "Reject a closure whose ICP is degenerate: the weakest horizontal direction of the point-to-plane normal "
        "matrix holds less than this fraction of the matched points' normal energy (a bare corridor's axis). "
        "Below 0.04 the published covariance is widened to 10 m along that axis; 0 = never reject.",
        0.0,
        0.5,
        None,
    ),
    "verification.max_ambiguity": (
        "Reject a closure when the query points facing that weakest direction fit, slid 2-12 m along it, at least "
        "this fraction as well as at ICP's alignment (repeated facades: ICP stopped a period off); from 0.9 the "
        "covariance is widened along the axis by the offset. 0 = off.",
        0.0,
        100.0,
        None,
    ),
    "consistency.mode": (
        "'pairwise': a closure is published once `min_support` closures of neighbouring query submaps agree with "
        "it and odometry, and it fits the odometry's drift budget; 'off': every verified closure is published "
        "at once.",
        None,
        None,
        CONSISTENCY_MODES,
    ),
    "consistency.min_support": (
        "Agreeing closures a closure needs before it is published.",
        1.0,
        100.0,
        None,
    ),
    "consistency.window": (
        "Closures of query submaps at most this many ids apart support each other; a closure still unsupported "
        "this many submaps later is dropped (counted as `consistency_rejected`). The latency cost: a closure "
        "waits for its neighbour's.",
        1.0,
        1000.0,
        None,
    ),
    "consistency.max_translation": (
        "Two closures agree when the loop they close with odometry is within this many metres...",
        0.0,
        100.0,
        None,
    ),
    "consistency.max_rotation": ("...and this many degrees...", 0.0, 180.0, None),
    "consistency.drift": (
        "...plus this fraction of the odometry distance inside that loop (m per m).",
        0.0,
        1.0,
        None,
    ),
    "consistency.odometry_slack": (
        "A closure of this session is dropped (counted as `odometry_implausible`) when the correction it asks of "
        "odometry exceeds this many metres...",
        0.0,
        10000.0,
        None,
    ),
    "consistency.odometry_drift": (
        "...plus this fraction of the distance travelled between its two submaps (a look-alike one block away "
        "asks for tens of metres); negative = no odometry check (matches of a loaded database never have one).",
        -1.0,
        1.0,
        None,
    ),
    "worker.queue_size": (
        "Submaps waiting for encoding; when full the oldest is dropped (counted in /diagnostics).",
        1.0,
        1000.0,
        None,
    ),
    "worker.switch_interval": (
        "Python thread switch interval (s) set for the process, so the worker thread cannot hold up odometry "
        "for long (Python's default is 0.005); 0 = leave it.",
        0.0,
        0.1,
        None,
    ),
    "worker.block_when_full": (
        "When the encoding queue is full, make odometry wait for room instead of dropping the oldest submap "
        "(offline replay; in the node the intake queue then drops clouds instead).",
        None,
        None,
        None,
    ),
    "descriptor.backend": ("Descriptor back end.", None, None, BACKENDS),
    "descriptor.model_path": (
        "TorchScript model file; '' = the shipped default for the back end. Model files execute code: load only "
        "files from trusted sources.",
        None,
        None,
        None,
    ),
    "descriptor.device": ("Torch device: 'auto', 'cpu', 'cuda' or 'cuda:N'.", None, None, None),
}


def _ros_default(value: Any, key: str) -> Any:
    """ROS parameters cannot be None: 'auto' floats become 0.0 (the pipeline reads <= 0 as auto)."""
    if value is None:
        return 0.0
    if isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"pipeline parameter {key!r} has a default of unsupported type {type(value).__name__}")


def pipeline_params(config: PipelineConfig | None = None) -> tuple[ParamSpec, ...]:
    """ParamSpecs of every pipeline key, defaults from `config` (PipelineConfig() when None)."""
    specs = []
    for key, value in (config or PipelineConfig()).to_flat().items():
        description, low, high, choices = _PIPELINE_DOCS.get(
            key, (f"Pipeline parameter {key} (see spherevlad_ros/pipeline/config.py).", None, None, None)
        )
        default = _ros_default(value, key)
        if isinstance(default, bool) or isinstance(default, str):
            low = high = None
        specs.append(ParamSpec(key, default, description, low, high, choices, pipeline=True))
    return tuple(specs)


def all_params() -> tuple[ParamSpec, ...]:
    """Every parameter the node declares: pipeline keys first, then node-only ones."""
    return pipeline_params() + NODE_PARAMS


def undocumented_pipeline_keys() -> list[str]:
    """Pipeline keys without a description here (a test keeps this empty)."""
    return sorted(set(PipelineConfig().to_flat()) - set(_PIPELINE_DOCS))


def check_value(spec: ParamSpec, value: Any) -> str | None:
    """Why `value` is not allowed for `spec`, or None. (ROS checks ranges itself; choices are checked here.)"""
    if spec.choices and value not in spec.choices:
        return f"parameter {spec.name!r} = {value!r} is not {spec.constraints}"
    return None


def yaml_scalar(value: Any) -> str:
    """A value as ROS 2 params-file YAML keeps its type: floats always with a decimal point, strings quoted."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        text = repr(value)
        if "e" in text or "E" in text:
            text = f"{value:.12f}".rstrip("0")
        return text + "0" if text.endswith(".") else text if "." in text else text + ".0"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def render_yaml(specs: tuple[ParamSpec, ...] | None = None) -> str:
    """The documented params file (config/place_node.yaml is this output; a test keeps them equal)."""
    specs = specs or all_params()
    lines = [
        "# place_node parameters: every parameter the node declares, its default and what it does.",
        "# Generated by `python -m spherevlad_ros.node.params --write` (a test checks it is current).",
        "# Use: place_node --ros-args --params-file config/place_node.yaml [--params-file config/hdl64.yaml]",
        "# All parameters are read at start-up (read-only afterwards). '/**' matches the node under any name or",
        "# namespace. Ranges are enforced by ROS when the node starts; a value outside them stops it with an error.",
        "/**:",
        "  ros__parameters:",
    ]
    section = None
    for spec in specs:
        head, _, leaf = spec.name.partition(".")
        if head != section:
            section = head
            lines.append(f"    {head}:")
        text = spec.description + (f" [{spec.constraints}]" if spec.constraints else "")
        lines.extend(f"      # {chunk}" for chunk in _wrap(text, 110))
        lines.append(f"      {leaf}: {yaml_scalar(spec.default)}")
    return "\n".join(lines) + "\n"


def render_markdown(specs: tuple[ParamSpec, ...] | None = None) -> str:
    """The parameter table of docs/node.md (between its BEGIN/END PARAMETERS markers; a test keeps it current)."""
    rows = ["| parameter | type | default | allowed | description |", "| --- | --- | --- | --- | --- |"]
    for spec in specs or all_params():
        allowed = spec.constraints.replace("one of: ", "").replace("range ", "") or "any"
        text = spec.description.replace("|", "\\|")
        rows.append(f"| `{spec.name}` | {spec.type_name} | `{yaml_scalar(spec.default)}` | {allowed} | {text} |")
    return "\n".join(rows) + "\n"


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width) or [""]


PARAMS_BEGIN = "<!-- BEGIN PARAMETERS (generated: python -m spherevlad_ros.node.params --write) -->\n"
PARAMS_END = "<!-- END PARAMETERS -->"


def write_generated(repo: Path) -> None:
    """Regenerate config/place_node.yaml and the parameter table of docs/node.md from this table."""
    (repo / "config" / "place_node.yaml").write_text(render_yaml())
    doc = repo / "docs" / "node.md"
    text = doc.read_text()
    i, j = text.index(PARAMS_BEGIN) + len(PARAMS_BEGIN), text.index(PARAMS_END)
    doc.write_text(text[:i] + render_markdown() + text[j:])


if __name__ == "__main__":
    import sys

    if "--write" in sys.argv:
        write_generated(Path(__file__).resolve().parents[2])
    else:
        print(render_markdown() if "--markdown" in sys.argv else render_yaml(), end="")
