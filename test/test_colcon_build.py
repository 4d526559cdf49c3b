"""colcon builds the package into a fresh workspace, and the executable `ros2 run` starts answers --help.

No ROS underlay is needed: colcon-ros (PyPI) builds ament_python packages on its own, and the generated
install/setup.bash only sets AMENT_PREFIX_PATH / PYTHONPATH / PATH for this workspace. The installed scripts'
shebang is the interpreter colcon ran setup.py with, so colcon must run from this venv (PATH=.venv/bin:...).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
# Not package source: environments, build outputs, caches and run outputs (top level), bytecode (anywhere).
TOP_LEVEL_SKIP = {".venv", ".git", "build", "install", "log", "out", "runs", "cache", ".hypothesis"}
TOP_LEVEL_SKIP |= {".pytest_cache", ".ruff_cache"}


def ignore(directory: str, names: list[str]) -> set[str]:
    skip = {n for n in names if n == "__pycache__" or n.endswith(".egg-info")}
    return skip | (TOP_LEVEL_SKIP & set(names) if Path(directory) == REPO else set())


def run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float = 300) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False)
    assert result.returncode == 0, f"{' '.join(cmd)} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}"
    return result


def test_colcon_build_and_place_node_help(tmp_path) -> None:
    colcon = BIN / "colcon"
    if not colcon.exists():
        pytest.fail(f"{colcon} is missing: `make test` installs colcon-common-extensions and colcon-ros into the venv")
    workspace = tmp_path / "ws"
    shutil.copytree(REPO, workspace / "src" / "spherevlad_ros", ignore=ignore, symlinks=True)
    env = {
        "HOME": str(tmp_path),
        "COLCON_HOME": str(tmp_path / "colcon_home"),  # no user defaults / mixins
        "PATH": f"{BIN}{os.pathsep}/usr/bin{os.pathsep}/bin",
        "LANG": "C.UTF-8",
    }
    run([str(colcon), "build", "--base-paths", "src", "--event-handlers", "console_cohesion-"], workspace, env)
    install = workspace / "install" / "spherevlad_ros"
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "spherevlad_ros").is_file()
    assert (install / "share" / "spherevlad_ros" / "package.xml").is_file()
    # A clean shell: only what install/setup.bash provides.
    clean = {"HOME": str(tmp_path), "PATH": "/usr/bin:/bin", "LANG": "C.UTF-8"}
    script = (
        "source install/setup.bash && install/spherevlad_ros/lib/spherevlad_ros/place_node --help"
        " && python3_of_node=$(head -1 install/spherevlad_ros/lib/spherevlad_ros/place_node | cut -c3-)"
        ' && "$python3_of_node" -c "import spherevlad_ros; print(spherevlad_ros.__file__)"'
    )
    result = run(["bash", "-c", script], workspace, clean, timeout=120)
    assert "usage: place_node" in result.stdout
    assert result.stdout.strip().splitlines()[-1].startswith(str(install)), "package not imported from the workspace"
