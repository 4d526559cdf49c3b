"""SphereVLAD(++) back end of the `Descriptor` interface, on a verified TorchScript model file."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from spherevlad_ros.descriptors.base import L2Distances
from spherevlad_ros.errors import ModelFileError
from spherevlad_ros.model.model_file import LoadedModel, default_model_path, load_model
from spherevlad_ros.model.projection import project_numpy


class SphereVladDescriptor(L2Distances):
    """512-D unit descriptors of submaps compared by L2 distance.

    identity: sha256 of the weights' sha256 and the projection settings (LoadedModel.identity), so databases
    built with the same weights but another radius or bandwidth are told apart.

    `model` is a LoadedModel, a model file path, or None for the shipped ``spherevlad++`` file.
    """

    def __init__(self, model: LoadedModel | str | Path | None = None, device: str = "auto"):
        if model is None:
            path = default_model_path("spherevlad++")
            if not path.is_file():
                raise ModelFileError(f"the default model file {path} is not installed; pass a model file path")
            model = path
        if not isinstance(model, LoadedModel):
            model = load_model(model, device=device)
        self.model = model
        self.name: str = model.name
        self.dim: int = model.dim
        self.identity: str = model.identity

    @property
    def device(self) -> str:
        """The model's torch device ("cpu", "cuda:0")."""
        return str(self.model.device)

    def __repr__(self) -> str:
        return f"SphereVladDescriptor({self.model!r})"

    def compute(self, points: np.ndarray) -> np.ndarray:
        """Descriptor float32 (512,) of one submap, points (N, 3) in its gravity-aligned frame."""
        return self.model.encode_points(points)

    def compute_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """Descriptors float32 (B, 512) of several submaps, encoded as one batch."""
        return self.model.encode_batch(clouds)

    def panorama(self, points: np.ndarray) -> np.ndarray:
        """The panorama float32 (2b, 2b) of a submap in its own frame: the model's projection without its
        canonical turn, which differs between two views of a place, so column shifts between panoramas are yaws."""
        return project_numpy(points, dataclasses.replace(self.model.projection, canonical_yaw=False))
