"""Descriptor back ends by name: the shipped SphereVLAD(++) models or Scan Context."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

from spherevlad_ros.core.config import DescriptorConfig
from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.descriptors.histogram import HistogramDescriptor
from spherevlad_ros.descriptors.scancontext import ScanContextDescriptor
from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
from spherevlad_ros.errors import ModelFileError
from spherevlad_ros.model.model_file import default_model_path, export_untrained_model, load_model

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
    if config.model_path:
        return SphereVladDescriptor(load_model(config.model_path, device=config.device)), True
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
