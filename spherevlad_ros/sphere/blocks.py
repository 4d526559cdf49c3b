"""The official SphereVLAD / SphereVLAD++ spherical encoder: four conv + BatchNorm3d + ReLU blocks.

Same structure, grids and parameter names as the official code (conv1..conv4, each nn.Sequential(conv, bn, relu)),
so an official state_dict's `convK.*` entries load into `official_conv_blocks()[K - 1]` after stripping `convK.`.
"""

import copy

import numpy as np
import torch
from torch import nn

from .convolution import S2Convolution, SO3Convolution
from .grids import check_bandwidth, s2_near_identity_grid, so3_near_identity_grid


class ConvBlock(nn.Sequential):
    """nn.Sequential(conv, BatchNorm3d or Identity, activation): the same modules, state_dict and outputs; an S2
    block in training mode computes its BatchNorm from the GEMM's small factor (`S2Convolution.forward_batch_norm`)
    instead of two more passes over its large output."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and self._fused():
            return self._train_forward(x)
        for module in self:
            x = module(x)
        return x

    @torch.jit.unused
    def _fused(self) -> bool:
        return (
            len(self) == 3
            and isinstance(self[0], S2Convolution)
            and type(self[1]) is nn.BatchNorm3d
            and self[1].training
            and not torch.jit.is_tracing()
        )

    @torch.jit.unused
    def _train_forward(self, x: torch.Tensor) -> torch.Tensor:
        return self[2](self[0].forward_batch_norm(x, self[1]))


def official_block_specs(bandwidth: int = 32) -> list[dict]:
    """Per block: kind ("s2" / "so3"), nfeature_in, nfeature_out, b_in, b_out and grid, as the official network."""
    b = check_bandwidth(bandwidth)
    if b % 8:
        raise ValueError(f"the official encoder needs a bandwidth divisible by 8, got {b}")
    grid_s2 = s2_near_identity_grid(n_alpha=6, max_beta=np.pi / 16, n_beta=1)

    def so3(q: int) -> tuple:
        return so3_near_identity_grid(n_alpha=6, max_beta=np.pi / q, n_beta=1, max_gamma=2 * np.pi, n_gamma=6)

    return [
        {"kind": "s2", "nfeature_in": 1, "nfeature_out": 8, "b_in": b, "b_out": b // 2, "grid": grid_s2},
        {"kind": "so3", "nfeature_in": 8, "nfeature_out": 8, "b_in": b // 2, "b_out": b // 4, "grid": so3(16)},
        {"kind": "so3", "nfeature_in": 8, "nfeature_out": 16, "b_in": b // 4, "b_out": b // 8, "grid": so3(8)},
        {"kind": "so3", "nfeature_in": 16, "nfeature_out": 16, "b_in": b // 8, "b_out": b // 8, "grid": so3(4)},
    ]


def official_conv_blocks(bandwidth: int = 32, batch_norm: bool = True) -> nn.ModuleList:
    """conv1..conv4 of SphereVLAD(++) as nn.Sequential(conv, BatchNorm3d, ReLU) (BatchNorm omitted if batch_norm=False).

    Input [B, 1, 2b, 2b]; output of the last block [B, 16, b/4, b/4, b/4].
    """
    blocks = []
    for s in official_block_specs(bandwidth):
        layer = S2Convolution if s["kind"] == "s2" else SO3Convolution
        conv = layer(s["nfeature_in"], s["nfeature_out"], s["b_in"], s["b_out"], s["grid"])
        parts: list[nn.Module] = [conv]
        if batch_norm:
            parts.append(nn.BatchNorm3d(s["nfeature_out"]))
        parts.append(nn.ReLU(inplace=True))  # the block's output is the largest tensor; nothing keeps its input
        blocks.append(ConvBlock(*parts))
    return nn.ModuleList(blocks)


def batch_norm_affine(bn: nn.BatchNorm3d) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale, shift) per channel with bn(x) == scale * x + shift in eval mode (needs running statistics)."""
    if not isinstance(bn, nn.BatchNorm3d) or bn.running_mean is None or bn.running_var is None:
        raise ValueError("folding needs a BatchNorm3d with running statistics")
    with torch.no_grad():
        scale = torch.rsqrt(bn.running_var + bn.eps)
        shift = -bn.running_mean * scale
        if bn.affine:
            scale, shift = scale * bn.weight, shift * bn.weight + bn.bias
    return scale, shift


def fold_batch_norm(conv: S2Convolution | SO3Convolution, bn: nn.BatchNorm3d) -> S2Convolution | SO3Convolution:
    """A copy of conv with an eval-mode BatchNorm3d folded in: bn(conv(x)) == fold_batch_norm(conv, bn)(x).

    Exact because the layers are linear in their kernel: BN's per-channel scale multiplies the kernel's output
    channel and its shift joins the bias. Saves a full pass over the output at inference.
    """
    scale, shift = batch_norm_affine(bn)
    if bn.num_features != conv.nfeature_out:
        raise ValueError(f"BatchNorm3d has {bn.num_features} features, the convolution {conv.nfeature_out}")
    folded = copy.deepcopy(conv).unfreeze()
    scale, shift = scale.to(conv.kernel.dtype), shift.to(conv.kernel.dtype)
    with torch.no_grad():
        folded.kernel.mul_(scale.reshape(1, -1, 1))
        folded.bias.copy_(conv.bias * scale.reshape(1, -1, 1, 1, 1) + shift.reshape(1, -1, 1, 1, 1))
    return folded


def inference_blocks(blocks: nn.ModuleList) -> nn.ModuleList:
    """Copies of (conv, [BatchNorm3d], activation...) blocks for inference: BN folded, kernel spectra cached.

    Same outputs as `blocks` in eval mode; meant for export (TorchScript / torch.export) of a trained encoder.
    Calling train() on the result re-enables the per-call kernel spectrum but the BN stays folded.
    """
    out = []
    for block in blocks:
        parts = list(block.children()) if isinstance(block, nn.Sequential) else [block]
        if not parts or not isinstance(parts[0], S2Convolution | SO3Convolution):
            raise ValueError("each block must start with an S2Convolution or SO3Convolution")
        conv, rest = parts[0], parts[1:]
        if rest and isinstance(rest[0], nn.BatchNorm3d):
            conv, rest = fold_batch_norm(conv, rest[0]), rest[1:]
        else:
            conv = copy.deepcopy(conv)
        out.append(nn.Sequential(conv.eval().freeze(), *[copy.deepcopy(m).eval() for m in rest]))
    return nn.ModuleList(out)


__all__ = [
    "ConvBlock",
    "batch_norm_affine",
    "fold_batch_norm",
    "inference_blocks",
    "official_block_specs",
    "official_conv_blocks",
]
