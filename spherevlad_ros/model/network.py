"""SphereVLAD / SphereVLAD++ networks with the official module layout, so official state_dicts load unchanged.

Encoder: four blocks (spherical convolution, BatchNorm3d, ReLU): S2 b -> b/2 (8 features), SO(3) b/2 -> b/4
(8), b/4 -> b/8 (16), b/8 -> b/8 (16), with the official kernel grids. The SO(3) output [B, 16, b/4, b/4, b/4]
is reshaped to [B, 16, b/4, b/4 * b/4] (for b = 32: [B, 16, 8, 64], gamma kept as positions, not integrated,
as the official code does), L2-normalised over channels, passed through self-attention (SphereVLAD++ only)
and aggregated by NetVLAD (32 clusters x 16) into a 512-D unit vector.

Variants (same modules, same state_dict, so official checkpoints load into both):

- ``"official"``: exactly the official network (s2cnn's outputs within 1e-4); invariant to yaw only in steps of
  45 degrees, because the last SO(3) grids have 8 azimuth samples.
- ``"invariant"``: NetVLAD pools the local features of the 8 copies of the panorama rolled by 0..7 columns (one
  45-degree step), so the descriptor is the same for every column roll of the input. A roll of the input rolls
  a layer's output once it spans a whole output sample (equivariance), so conv1 runs on 2 copies, conv2 on 4 and
  only conv3/conv4 on all 8; the others are rolls. Batch statistics are those of the 8 copies (rolled copies
  hold the same values), so training matches a batch of the 8 rolled panoramas.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from spherevlad_ros.model.attention import SpatialAttention
from spherevlad_ros.model.netvlad import NetVLAD, l2_normalize

MODEL_NAMES = ("spherevlad++", "spherevlad")
VARIANTS = ("invariant", "official")
FEATURE_DIM = 16
NUM_CLUSTERS = 32


class FoldedBatchNorm3d(nn.BatchNorm3d):
    """A BatchNorm3d whose eval-mode map lives in the preceding convolution (`SphereVLADNet.for_inference`):
    the identity, holding the same parameters and statistics so state_dicts stay the same."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


def _block(conv: nn.Module, features: int, batch_norm: bool) -> nn.Sequential:
    from spherevlad_ros.sphere import ConvBlock

    # In place: the block's output is the largest tensor of the network and nothing keeps its input.
    return ConvBlock(conv, nn.BatchNorm3d(features) if batch_norm else nn.Identity(), nn.ReLU(inplace=True))


class SphereVLADNet(nn.Module):
    """Panoramas [B, 1, 2b, 2b] -> descriptors [B, 512]; submodules conv1..conv4, attention (optional), vlad."""

    def __init__(
        self, bandwidth: int = 32, *, batch_norm: bool = True, attention: bool = True, variant: str = "official"
    ):
        super().__init__()
        from spherevlad_ros.sphere import (
            S2Convolution,
            SO3Convolution,
            s2_near_identity_grid,
            so3_near_identity_grid,
        )

        if bandwidth < 8 or bandwidth % 8:
            raise ValueError(f"bandwidth must be a multiple of 8 (at least 8), got {bandwidth}")
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose one of {VARIANTS}")
        self.bandwidth = bandwidth
        self.use_attention = attention
        self.variant = variant
        self.invariant = variant == "invariant"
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

    def for_inference(self) -> SphereVLADNet:
        """An eval-mode copy for deployment: kernel spectra cached, each BatchNorm folded into its convolution,
        ReLUs in place. Same state_dict and outputs; training it again is not supported (train() raises)."""
        from spherevlad_ros.sphere.blocks import batch_norm_affine  # lazily: loading a model file needs no layer code

        net = copy.deepcopy(self).eval()
        for block in (net.conv1, net.conv2, net.conv3, net.conv4):
            conv, norm = block[0], block[1]
            if isinstance(norm, nn.BatchNorm3d) and norm.running_var is not None and norm.running_mean is not None:
                conv.freeze(*batch_norm_affine(norm))
                folded = FoldedBatchNorm3d(norm.num_features, norm.eps, norm.momentum, norm.affine)
                folded.load_state_dict(norm.state_dict())
                block[1] = folded.eval()
            else:
                conv.freeze()
            block[2] = nn.ReLU(inplace=True)
        net.deployed = True
        return net

    def train(self, mode: bool = True) -> SphereVLADNet:
        if mode and getattr(self, "deployed", False):
            raise RuntimeError("a for_inference() copy cannot be trained: train the original network")
        return super().train(mode)

    def encode_grid(self, x: torch.Tensor) -> torch.Tensor:
        """Encoder output [B', 16, 2b/8, 2b/8, 2b/8]: B' = B, or 8 B rolled copies (copy-major) if invariant."""
        if not self.invariant:
            return self.conv4(self.conv3(self.conv2(self.conv1(x))))
        # copy s is the network applied to the panorama rolled by s columns; alpha is dim 3 of every SO(3) grid;
        # conv2 and conv3 make their rolled copies in the alpha synthesis (with_roll): one analysis for both
        y = self.conv1(torch.cat([x, torch.roll(x, 1, dims=3)], 0))  # copies 0, 1
        y = self.conv2[2](self.conv2[1](self.conv2[0](y, True)))  # copies 0..3 (2 = roll of 0, 3 = roll of 1)
        y = self.conv3[2](self.conv3[1](self.conv3[0](y, True)))  # copies 0..7
        return self.conv4(y)

    def local_features(self, x: torch.Tensor) -> torch.Tensor:
        """Features NetVLAD aggregates: [B, 16, 2b/8, P], unit length over channels, after attention.

        P = (2b/8)^2 positions, or 8 (2b/8)^2 for the invariant variant (the rolled copies side by side).
        """
        n = x.size(0)
        y = self.encode_grid(x)
        y = y.reshape(y.size(0), y.size(1), y.size(2), y.size(3) * y.size(4))
        y = self.attention(l2_normalize(y, 1))
        if self.invariant:
            k, c, h, w = y.size(0) // n, y.size(1), y.size(2), y.size(3)
            y = y.reshape(k, n, c, h, w).permute(1, 2, 3, 0, 4).reshape(n, c, h, k * w)
        return y

    def soft_assignments(self, x: torch.Tensor) -> torch.Tensor:
        """NetVLAD soft assignment of every local feature of panoramas x: [B, 32, N]."""
        return self.vlad.soft_assignments(self.local_features(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Panoramas [B, 1, 2b, 2b] -> unit descriptors [B, 512]."""
        return self.vlad(self.local_features(x))


def build_model(
    name: str = "spherevlad++",
    bandwidth: int = 32,
    *,
    batch_norm: bool = True,
    attention: bool | None = None,
    variant: str = "official",
) -> SphereVLADNet:
    """The named network ("spherevlad++" with attention, "spherevlad" without), freshly initialised.

    `attention` overrides the name's default; `batch_norm=False` replaces BatchNorm3d by identity (its
    state_dict then lacks the conv*.1 entries); `variant` is "official" or "invariant" (module docstring).
    """
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model {name!r}; choose one of {MODEL_NAMES}")
    if attention is None:
        attention = name == "spherevlad++"
    return SphereVLADNet(bandwidth, batch_norm=batch_norm, attention=attention, variant=variant)


def from_official_state_dict(
    state: dict, name: str | None = None, bandwidth: int = 32, variant: str = "official"
) -> SphereVLADNet:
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
    net = build_model(name, bandwidth, batch_norm=any(k.startswith("conv1.1.") for k in state), variant=variant)
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"not an official {name} state_dict at bandwidth {bandwidth}: {exc}") from exc
    return net.eval()
