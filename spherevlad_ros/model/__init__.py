"""SphereVLAD(++) model: spherical projection, self-attention, NetVLAD, networks and TorchScript model files.

Importing this package does not import the spherical CNN layers until a network is built.
"""

from spherevlad_ros.model.model_file import (
    LoadedModel,
    default_model_path,
    export_model,
    export_untrained_model,
    load_model,
    rescript_model,
    resolve_device,
)
from spherevlad_ros.model.network import MODEL_NAMES, SphereVLADNet, build_model, from_official_state_dict
from spherevlad_ros.model.projection import ProjectionConfig, project_numpy, project_points

__all__ = [
    "MODEL_NAMES",
    "LoadedModel",
    "ProjectionConfig",
    "SphereVLADNet",
    "build_model",
    "default_model_path",
    "export_model",
    "export_untrained_model",
    "from_official_state_dict",
    "load_model",
    "project_numpy",
    "project_points",
    "rescript_model",
    "resolve_device",
]
