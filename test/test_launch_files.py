"""The launch file, RViz config, package.xml and the apt-ROS requirements file, checked without `launch` (not
installable from PyPI here): the launch file parses, sets only declared parameters, names only installed files."""

from __future__ import annotations

import ast
import importlib.metadata
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml

from spherevlad_ros.node import params

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / "launch" / "place_node.launch.py"


def _installed() -> set[str]:
    """Repository paths setup.py installs to share/ (its data_files globs, evaluated here)."""
    tree = ast.parse((REPO / "setup.py").read_text())
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "glob":
            found |= {str(p.relative_to(REPO)) for p in REPO.glob(node.args[0].value)}
        if isinstance(node, ast.List):
            found |= {e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)}
    return found


def test_launch_file_parses_sets_declared_parameters_and_names_installed_files():
    tree = ast.parse(LAUNCH.read_text())
    declared = {s.name for s in params.all_params()} | set(params.ROS_PARAMETERS)
    keys = {
        k.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Dict)
        for k in node.keys
        if isinstance(k, ast.Constant)
    }
    assert keys and keys <= declared, keys - declared
    installed = _installed()
    joins = [
        [a.value for a in n.args[0].elts if isinstance(a, ast.Constant)]
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "PathJoinSubstitution"
    ]
    named = {"/".join(parts) for parts in joins if parts and "." in parts[-1]}
    named = {n if "/" in n else f"config/{n}" for n in named}  # CONFIG = share/spherevlad_ros/config
    assert {"config/place_node.yaml", "config/lio_sam.yaml", "rviz/place_node.rviz"} <= named
    assert named <= installed, named - installed
    defaults = {
        n.args[0].value: kw.value.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "DeclareLaunchArgument"
        for kw in n.keywords
        if kw.arg == "default_value"
    }
    assert {"topic", "profile", "use_sim_time", "namespace", "database_path"} <= set(defaults)
    assert f"config/{defaults['profile']}.yaml" in installed
    assert str(LAUNCH.relative_to(REPO)) in installed


def test_rviz_config_shows_the_node_outputs_in_its_frame():
    rviz = yaml.safe_load((REPO / "rviz" / "place_node.rviz").read_text())
    topics = {d["Topic"]["Value"] for d in rviz["Visualization Manager"]["Displays"] if "Topic" in d}
    assert {"/points", "/place_node/odometry", "/place_node/submap_poses", "/place_node/loop_markers"} <= topics
    frame = next(s for s in params.all_params() if s.name == "frames.odom").default
    assert rviz["Visualization Manager"]["Global Options"]["Fixed Frame"] == frame


def test_package_xml_declares_python_dependencies_with_rosdep_keys():
    deps = {e.text for e in ET.parse(REPO / "package.xml").getroot() if e.tag.endswith("depend")}
    for key in ("python3-numpy", "python3-scipy", "python3-matplotlib", "python3-yaml", "python3-psutil"):
        assert key in deps, key


def _pins(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def test_apt_ros_requirements_are_the_lock_without_ros_wheels():
    lock = _pins(REPO / "requirements.lock")
    assert _pins(REPO / "requirements-system-ros.txt") == [p for p in lock if not p.startswith("ros-jazzy-")]


def test_kiss_icp_is_pinned_to_the_version_the_guard_drives():
    setup = (REPO / "setup.py").read_text()
    pinned = re.search(r'"kiss-icp==([\d.]+)"', setup).group(1)
    assert f"kiss-icp=={pinned}" in _pins(REPO / "requirements.lock")
    assert importlib.metadata.version("kiss-icp") == pinned
