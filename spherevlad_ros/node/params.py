"""The node's parameter table, generated from the one description of each parameter.

Pipeline parameters (the dotted keys of `PipelineConfig`) carry their default, description and range on the
config fields (spherevlad_ros/core/config.py, `param(...)`); node-only parameters (frames, database,
diagnostics) are declared here, once. The table drives the ROS declarations (`ParameterDescriptor` with
description and range), the start-up log, the documented `config/place_node.yaml`, `docs/node.md` and
`spherevlad replay --help-params` (tests check the generated files are current).
"""

from __future__ import annotations

import difflib
import sys
import textwrap
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.schema import ParamSpec

# Node-only parameters.
NODE_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "frames.odom",
        "odom_lidar",
        "Frame id of ~/odometry, ~/submap_poses and ~/loop_markers: the base's start pose (REP 105), named apart "
        "from the robot's own 'odom' as kiss-icp does.",
    ),
    ParamSpec(
        "frames.base",
        "",
        "Child frame id of ~/odometry; '' = the cloud's frame_id (then frames.base_from_sensor must be zero).",
    ),
    ParamSpec(
        "frames.base_from_sensor",
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        "The sensor's static pose in frames.base: [x, y, z, roll, pitch, yaw] (m, rad; what a static_transform_"
        "publisher of base -> sensor holds). ~/odometry then carries the base's pose, and ~/submap_poses and "
        "~/loop_markers are in the base's odometry frame.",
    ),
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
    ParamSpec(
        "lio_loop.min_interval",
        0.0,
        "Least seconds between two messages on lio_loop/loop_closure_detection; later pairs wait, in order. "
        "LIO-SAM takes one pair a second and keeps five (config/lio_sam.yaml sets 1.0); 0 = publish at once.",
        0.0,
        60.0,
    ),
    ParamSpec("markers.max_loops", 1000, "Most recent loop closures drawn in ~/loop_markers.", 0, 1_000_000),
)


def pipeline_params(config: PipelineConfig | None = None) -> tuple[ParamSpec, ...]:
    """ParamSpecs of every pipeline key, defaults from `config` (PipelineConfig() when None)."""
    return tuple((config or PipelineConfig()).specs())


def all_params() -> tuple[ParamSpec, ...]:
    """Every parameter the node declares: pipeline keys first, then node-only ones."""
    return pipeline_params() + NODE_PARAMS


ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")
"""Parameters rclpy declares on every node."""


def unknown_overrides(overrides: Iterable[str], declared: Iterable[str]) -> str | None:
    """One line naming the overrides (params files, `-p`) that match no declared parameter, with the closest
    declared name each; None when all are known. `qos_overrides.*` belong to rclpy's QoS overrides."""
    known = set(declared) | set(ROS_PARAMETERS)
    unknown = sorted(n for n in overrides if n not in known and not n.startswith("qos_overrides."))
    if not unknown:
        return None
    parts = []
    for name in unknown:
        close = difflib.get_close_matches(name, sorted(known), n=1, cutoff=0.6)
        parts.append(f"{name!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    return f"unknown parameter{'s' * (len(unknown) > 1)} {', '.join(parts)}; place_node --list-parameters lists them"


def yaml_scalar(value: Any) -> str:
    """A value as ROS 2 params-file YAML keeps its type: floats always with a decimal point, strings quoted."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(yaml_scalar(v) for v in value) + "]"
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
    if "--write" in sys.argv:
        write_generated(Path(__file__).resolve().parents[2])
    else:
        print(render_markdown() if "--markdown" in sys.argv else render_yaml(), end="")
