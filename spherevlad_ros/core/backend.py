"""Descriptor back ends by name: the shipped SphereVLAD(++) models or Scan Context."""

from __future__ import annotations

import logging
import os
import stat
import tempfile
from pathlib import Path

from spherevlad_ros.core.config import DescriptorConfig
from spherevlad_ros.core.files import file_kind
from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.descriptors.histogram import HistogramDescriptor
from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor
from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
from spherevlad_ros.errors import ConfigError, ModelFileError
from spherevlad_ros.model.model_file import (
    LoadedModel,
    default_model_path,
    export_untrained_model,
    load_model,
    resolve_device,
)

UNTRAINED_NOTE = "the model is UNTRAINED (no shipped model file): its loop closures say nothing about SphereVLAD++"
"""The one line every tool prints or logs when it runs an untrained model."""

UNTRAINED_WARNING = (
    "!!! NO SHIPPED MODEL FILE at {path}: using an UNTRAINED (randomly initialised) {name} network. "
    "Loop closures will be poor; train or install spherevlad_ros/models/{name}.pt !!!"
)


def make_descriptor(config: DescriptorConfig, logger: logging.Logger | None = None) -> tuple[Descriptor, bool]:
    """The descriptor named by `config.backend`; returns (descriptor, trained).

    For SphereVLAD(++) without `model_path` the shipped file is used; when it is not installed an untrained
    model is exported to a temporary file (reproducible, seed 0) and a loud warning is logged, so the
    pipeline still runs end to end. An explicit `model_path` that cannot be loaded raises ModelFileError.
    """
    log = logger or logging.getLogger(__name__)
    if config.backend == "scancontext":
        return ScanContextDescriptor(), True
    if config.backend == "histogram":
        return HistogramDescriptor(), True
    try:
        resolve_device(config.device)
    except ValueError as exc:
        raise ConfigError(f"descriptor.device = {config.device!r}: {exc}") from exc
    if config.model_path:
        return SphereVladDescriptor(_load_named_model(config)), True
    path = default_model_path(config.backend)
    if path.is_file():
        return SphereVladDescriptor(load_model(path, device=config.device)), True
    log.warning(UNTRAINED_WARNING.format(path=path, name=config.backend))
    cache = Path(tempfile.gettempdir()) / f"spherevlad_ros-untrained-{config.backend}.pt"
    try:
        model = load_model(cache, device=config.device)
    except ModelFileError:  # absent, or written by another version: export it afresh
        export_untrained_model(cache, name=config.backend, seed=0)
        model = load_model(cache, device=config.device)
    return SphereVladDescriptor(model), False


def _load_named_model(config: DescriptorConfig) -> LoadedModel:
    """The model file named by descriptor.model_path, which must be a regular file of the descriptor.backend's
    network; ModelFileError naming the parameter and what the path is otherwise."""
    path = Path(config.model_path).expanduser()
    where = f"descriptor.model_path = {config.model_path!r}"
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise ModelFileError(f"{where}: does not exist") from None
    except OSError as exc:
        raise ModelFileError(f"{where}: cannot be read: {exc.strerror}") from exc
    if not stat.S_ISREG(mode):
        kind = file_kind(mode)
        raise ModelFileError(f"{where}: is {kind}, not a model file")
    try:
        return load_model(path, device=config.device, expected_name=config.backend)
    except ModelFileError as exc:
        raise ModelFileError(f"{where} (descriptor.backend = {config.backend!r}): {exc}") from exc
