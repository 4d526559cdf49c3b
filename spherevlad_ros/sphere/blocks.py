"""The official SphereVLAD / SphereVLAD++ spherical encoder: four conv + BatchNorm3d + ReLU blocks.

Same structure, grids and parameter names as the official code (conv1..conv4, each nn.Sequential(conv, bn, relu)),
so an official state_dict's `convK.*` entries load into `official_conv_blocks()[K - 1]` after stripping `convK.`.
"""

from __future__ import annotations

import numpy as np
from torch import nn

from .convolution import S2Convolution, SO3Convolution
from .grids import check_bandwidth, s2_near_identity_grid, so3_near_identity_grid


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
        parts.append(nn.ReLU())
        blocks.append(nn.Sequential(*parts))
    return nn.ModuleList(blocks)


__all__ = ["official_block_specs", "official_conv_blocks"]
