"""descriptor.device / descriptor.model_path errors (issue 17, item 11): the parameter is named, the path is said
for what it is, and a model file of the other network is refused instead of run silently."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.importorskip("torch")

from spherevlad_ros.core.backend import make_descriptor
from spherevlad_ros.core.config import DescriptorConfig
from spherevlad_ros.errors import ConfigError, ModelFileError

MODELS = Path(__file__).resolve().parent.parent / "spherevlad_ros" / "models"


@pytest.mark.parametrize(
    "make, needle",
    [
        (lambda tmp: tmp, "is a directory"),
        (lambda tmp: Path("/dev/zero"), "is a character device"),
        (lambda tmp: (os.mkfifo(tmp / "fifo.pt"), tmp / "fifo.pt")[1], "is a FIFO"),
        (lambda tmp: tmp / "missing.pt", "does not exist"),
    ],
    ids=["directory", "dev_zero", "fifo", "missing"],
)
def test_model_path_that_is_not_a_file_says_what_it_is(tmp_path, make, needle):
    path = make(tmp_path)
    with pytest.raises(ModelFileError) as exc:
        make_descriptor(DescriptorConfig(backend="spherevlad++", model_path=str(path), device="cpu"))
    assert "descriptor.model_path" in str(exc.value) and needle in str(exc.value), exc.value


def test_bad_device_names_the_parameter():
    with pytest.raises(ConfigError) as exc:
        make_descriptor(DescriptorConfig(backend="spherevlad++", device="tpu:7"))
    assert "descriptor.device = 'tpu:7'" in str(exc.value)


def test_a_model_file_of_the_other_backend_is_refused():
    model = MODELS / "spherevlad.pt"
    if not model.is_file():
        pytest.skip(f"{model} is not installed")
    with pytest.raises(ModelFileError) as exc:
        make_descriptor(DescriptorConfig(backend="spherevlad++", model_path=str(model), device="cpu"))
    text = str(exc.value)
    assert "descriptor.backend = 'spherevlad++'" in text and "'spherevlad'" in text, text
