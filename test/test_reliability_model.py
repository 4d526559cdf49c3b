"""A corrupt, truncated, foreign or missing model file stops place_node at start-up with one clear error line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
torch = pytest.importorskip("torch")

from test_node_support import ros_harness  # noqa: E402

from spherevlad_ros.errors import ModelFileError  # noqa: E402

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parent.parent


def _bad_model_files(tmp: Path) -> dict[str, Path]:
    """Files that must be refused: random bytes, a truncated archive, TorchScript that is not ours, nothing."""
    files = {}
    files["random_bytes"] = tmp / "random.pt"
    files["random_bytes"].write_bytes(os.urandom(4096))
    foreign = torch.jit.script(torch.nn.Linear(3, 2))
    files["foreign_torchscript"] = tmp / "foreign.pt"
    torch.jit.save(foreign, str(files["foreign_torchscript"]))
    data = files["foreign_torchscript"].read_bytes()
    files["truncated"] = tmp / "truncated.pt"
    files["truncated"].write_bytes(data[: len(data) // 2])
    files["missing"] = tmp / "does_not_exist.pt"
    return files


@pytest.mark.parametrize("case", ["random_bytes", "foreign_torchscript", "truncated", "missing"])
def test_bad_model_file_is_a_clear_error_in_process(tmp_path, case):
    path = _bad_model_files(tmp_path)[case]
    with pytest.raises(ModelFileError) as exc:
        with ros_harness({"descriptor.backend": "spherevlad++", "descriptor.model_path": str(path)}):
            pass
    assert str(path) in str(exc.value)


def test_bad_model_file_stops_the_process_with_exit_code_2_and_no_traceback(tmp_path):
    path = _bad_model_files(tmp_path)["truncated"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "spherevlad_ros.node.place_node",
            "--ros-args",
            "-p",
            f"descriptor.model_path:={path}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert out.returncode == 2, out.stderr
    assert "cannot start: ModelFileError" in out.stderr and str(path) in out.stderr
    assert "Traceback" not in out.stderr + out.stdout
