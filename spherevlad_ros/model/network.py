"""SphereVLAD / SphereVLAD++ networks with the official module layout, so official state_dicts load unchanged.

Encoder: four blocks (spherical convolution, BatchNorm3d, ReLU): S2 b -> b/2 (8 features), SO(3) b/2 -> b/4
(8), b/4 -> b/8 (16), b/8 -> b/8 (16), with the official kernel grids. The SO(3) output [B, 16, b/4, b/4, b/4]
is reshaped to [B, 16, b/4, b/4 * b/4] (for b = 32: [B, 16, 8, 64], gamma kept as positions, not integrated,
as the official code does), L2-normalised over channels, passed through self-attention (SphereVLAD++ only)
and aggregated by NetVLAD (32 clusters x 16) into a 512-D unit vector.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from spherevlad_ros.model.attention import SpatialAttention
from spherevlad_ros.model.netvlad import NetVLAD

MODEL_NAMES = ("spherevlad++", "spherevlad")
FEATURE_DIM = 16
NUM_CLUSTERS = 32


def _block(conv: nn.Module, features: int, batch_norm: bool) -> nn.Sequential:
    return nn.Sequential(conv, nn.BatchNorm3d(features) if batch_norm else nn.Identity(), nn.ReLU())


class SphereVLADNet(nn.Module):
    """Panoramas [B, 1, 2b, 2b] -> descriptors [B, 512]; submodules conv1..conv4, attention (optional), vlad."""

    def __init__(self, bandwidth: int = 32, *, batch_norm: bool = True, attention: bool = True):
        super().__init__()
        from spherevlad_ros.sphere import (
            S2Convolution,
            SO3Convolution,
            s2_near_identity_grid,
            so3_near_identity_grid,
        )

        if bandwidth < 8 or bandwidth % 8:
            raise ValueError(f"bandwidth must be a multiple of 8 (at least 8), got {bandwidth}")
        self.bandwidth = bandwidth
        self.use_attention = attention
        self.descriptor_dim = NUM_CLUSTERS * FEATURE_DIM
        b = bandwidth
        grid_s2 = s2_near_identity_grid(n_alpha=6, max_beta=math.pi / 16, n_beta=1)
        grid_so3_1 = so3_near_identity_grid(
            n_alpha=6, max_beta=math.pi / 16, n_beta=1, max_gamma=2 * math.pi, n_gamma=6
        )
        grid_so3_2 = so3_near_identity_grid(n_alpha=6, max_beta=math.pi / 8, n_beta=1, max_gamma=2 * math.pi, n_gamma=6)
        grid_so3_3 = so3_near_identity_grid(n_alpha=6, max_beta=math.pi / 4, n_beta=1, max_gamma=2 * math.pi, n_gamma=6)
        self.conv1 = _block(S2Convolution(1, 8, b, b // 2, grid_s2), 8, batch_norm)
        self.conv2 = _block(SO3Convolution(8, 8, b // 2, b // 4, grid_so3_1), 8, batch_norm)
        self.conv3 = _block(SO3Convolution(8, FEATURE_DIM, b // 4, b // 8, grid_so3_2), FEATURE_DIM, batch_norm)
        self.conv4 = _block(
            SO3Convolution(FEATURE_DIM, FEATURE_DIM, b // 8, b // 8, grid_so3_3), FEATURE_DIM, batch_norm
        )
        self.attention = SpatialAttention(FEATURE_DIM) if attention else nn.Identity()
        self.vlad = NetVLAD(num_clusters=NUM_CLUSTERS, dim=FEATURE_DIM)

    def local_features(self, x: torch.Tensor) -> torch.Tensor:
        """Features NetVLAD aggregates: [B, 16, 2b/8, (2b/8)^2], unit length over channels, after attention."""
        x = self.conv4(self.conv3(self.conv2(self.conv1(x))))
        x = x.reshape(x.size(0), x.size(1), x.size(2), x.size(3) * x.size(4))
        x = F.normalize(x, p=2.0, dim=1)
        return self.attention(x)

    def soft_assignments(self, x: torch.Tensor) -> torch.Tensor:
        """NetVLAD soft assignment of every local feature of panoramas x: [B, 32, N]."""
        return self.vlad.soft_assignments(self.local_features(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Panoramas [B, 1, 2b, 2b] -> unit descriptors [B, 512]."""
        return self.vlad(self.local_features(x))


def build_model(
    name: str = "spherevlad++", bandwidth: int = 32, *, batch_norm: bool = True, attention: bool | None = None
) -> SphereVLADNet:
    """The named network ("spherevlad++" with attention, "spherevlad" without), freshly initialised.

    `attention` overrides the name's default; `batch_norm=False` replaces BatchNorm3d by identity (its
    state_dict then lacks the conv*.1 entries).
    """
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model {name!r}; choose one of {MODEL_NAMES}")
    if attention is None:
        attention = name == "spherevlad++"
    return SphereVLADNet(bandwidth, batch_norm=batch_norm, attention=attention)


def from_official_state_dict(state: dict, name: str | None = None, bandwidth: int = 32) -> SphereVLADNet:
    """Network (eval mode) holding official SphereVLAD(++) weights.

    Accepts a bare state_dict or a checkpoint dict with a "state_dict"/"model" entry, with or without the
    "module." prefix of DataParallel; `name` defaults to "spherevlad++" when attention weights are present.
    """
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(state.get(key), dict):
            state = state[key]
            break
    state = {k.removeprefix("module."): v for k, v in state.items()}
    if name is None:
        name = "spherevlad++" if any(k.startswith("attention.") for k in state) else "spherevlad"
    net = build_model(name, bandwidth, batch_norm=any(k.startswith("conv1.1.") for k in state))
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"not an official {name} state_dict at bandwidth {bandwidth}: {exc}") from exc
    return net.eval()
