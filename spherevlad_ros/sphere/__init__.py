"""Spherical CNN core in pure PyTorch: SOFT grids, Wigner-d, S2 / SO(3) Fourier transforms and convolutions.

Same mathematics, parameters and conventions as s2cnn (Cohen et al., Spherical CNNs, 2018), without its CUDA or
per-degree Python loops, and exportable with TorchScript and torch.export.
"""

from .blocks import ConvBlock, fold_batch_norm, inference_blocks, official_block_specs, official_conv_blocks
from .convolution import S2Convolution, SO3Convolution, so3_integrate
from .fourier import s2_fft, s2_ifft, so3_fft, so3_ifft
from .grids import (
    quadrature_weights,
    s2_equatorial_grid,
    s2_near_identity_grid,
    s2_soft_grid,
    so3_equatorial_grid,
    so3_near_identity_grid,
    so3_soft_grid,
    soft_alphas,
    soft_betas,
)
from .wigner import wigner_D_matrix, wigner_d_matrix

__all__ = [
    "ConvBlock",
    "S2Convolution",
    "SO3Convolution",
    "fold_batch_norm",
    "inference_blocks",
    "official_block_specs",
    "official_conv_blocks",
    "quadrature_weights",
    "s2_equatorial_grid",
    "s2_fft",
    "s2_ifft",
    "s2_near_identity_grid",
    "s2_soft_grid",
    "so3_equatorial_grid",
    "so3_fft",
    "so3_ifft",
    "so3_integrate",
    "so3_near_identity_grid",
    "so3_soft_grid",
    "soft_alphas",
    "soft_betas",
    "wigner_D_matrix",
    "wigner_d_matrix",
]
