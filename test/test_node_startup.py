"""place_node start-up: unknown parameter overrides are refused with the closest declared name."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from spherevlad_ros.node import params

REPO = Path(__file__).resolve().parent.parent


def _run(*args: str) -> subprocess.CompletedProcess:
    script = Path(sys.executable).with_name("place_node")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "spherevlad_ros.node.place_node"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([*command, *args], capture_output=True, text=True, timeout=120, env=env)


def test_unknown_overrides_name_the_closest_declared_parameter():
    declared = [s.name for s in params.all_params()]
    line = params.unknown_overrides(["matching.topk", "matching.top_k", "qos_overrides./points.x"], declared)
    assert line is not None and "'matching.topk' (did you mean 'matching.top_k'?)" in line
    assert "qos_overrides" not in line and "\n" not in line
    assert params.unknown_overrides(["use_sim_time", *declared], declared) is None


@pytest.mark.ros
def test_node_refuses_a_misspelled_parameter_with_exit_2():
    pytest.importorskip("rclpy")
    out = _run("--ros-args", "-p", "matching.topk:=3", "-p", "frames.bse:=base_link")
    assert out.returncode == 2, out.stderr[-2000:]
    errors = [line for line in out.stderr.splitlines() if "cannot start" in line]
    assert len(errors) == 1 and "Traceback" not in out.stderr
    assert "'matching.top_k'" in errors[0] and "'frames.base'" in errors[0]


def test_list_parameters_into_a_closed_pipe_is_quiet():
    script = Path(sys.executable).with_name("place_node")
    command = f"{script if script.exists() else sys.executable + ' -m spherevlad_ros.node.place_node'}"
    out = subprocess.run(
        f"{command} --list-parameters | head -n 2", shell=True, capture_output=True, text=True, timeout=120
    )
    assert len(out.stdout.splitlines()) == 2
    assert "BrokenPipeError" not in out.stderr and "Traceback" not in out.stderr
