"""Generic S2 and SO(3) Fourier transforms on the SOFT grid, with s2cnn's normalisation.

Spectra are dense and zero padded: an S2 spectrum is [..., L, 2L-1] with entry [l, m + L - 1] = f^l_m, an SO(3)
spectrum is [..., L, 2L-1, 2L-1] with entry [l, m + L - 1, n + L - 1] = f^l_{mn} (zero where |m| or |n| > l).
Only degrees l < L are kept. Conventions (s2cnn's): D^l_{mn}(alpha, beta, gamma) = e^{i m alpha} d^l_{mn}(beta)
e^{i n gamma}; forward f^l_{mn} = sum_grid w_j f conj(D^l_{mn}) (S2: weights 2b w_j, n = 0); inverse
f = sum_l (2l + 1) sum_{mn} f^l_{mn} D^l_{mn}. The inverse of the forward transform is the identity on band-limited
signals.

These are the readable reference transforms (einsum over dense matrices, complex in and out). The convolution
layers use their own packed real-input path (rfft + batched matmuls) for speed; tests check both agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import torch

from .grids import check_bandwidth, quadrature_weights, soft_betas
from .wigner import wigner_d_dense


@lru_cache(maxsize=64)
def wigner_block(b: int, n_l: int) -> np.ndarray:
    """d^l_{mn}(beta_j) on the bandwidth-b beta grid for l < n_l: [2b, n_l, 2n_l-1, 2n_l-1] float64 (read only)."""
    out = wigner_d_dense(n_l, soft_betas(b))
    out.setflags(write=False)
    return out


def _fft_positions(n_l: int, size: int) -> np.ndarray:
    """FFT-order positions of the frequencies -(n_l-1)..(n_l-1) on a grid of `size` samples."""
    return np.arange(-(n_l - 1), n_l) % size


def _tensor(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    dtype = like.real.dtype if like.is_complex() else like.dtype
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=like.device)


def _band(b: int, b_out: int | None) -> int:
    b = check_bandwidth(b)
    return b if b_out is None else check_bandwidth(b_out, "b_out")


def s2_fft(x: torch.Tensor, b_out: int | None = None) -> torch.Tensor:
    """Spectrum [..., L, 2L-1] (L = b_out, default b) of a signal x [..., 2b, 2b] (beta, alpha) on S2."""
    if x.dim() < 2 or x.shape[-1] != x.shape[-2] or x.shape[-1] % 2:
        raise ValueError(f"S2 signal must be [..., 2b, 2b], got {tuple(x.shape)}")
    b = x.shape[-1] // 2
    n_l = _band(b, b_out)
    d = wigner_block(b, n_l)[:, :, :, n_l - 1]  # d^l_{m0}: [beta, l, m]
    w = _tensor(d * (quadrature_weights(b) * 2 * b)[:, None, None], x)
    xf = torch.fft.fft(x, dim=-1)[..., torch.as_tensor(_fft_positions(n_l, 2 * b), device=x.device)]
    return torch.einsum("...jm,jlm->...lm", xf, w.to(xf.dtype))


def s2_ifft(c: torch.Tensor, b_out: int | None = None) -> torch.Tensor:
    """Complex signal [..., 2b, 2b] (b = b_out, default L) from an S2 spectrum c [..., L, 2L-1]."""
    n_l = c.shape[-2]
    if c.dim() < 2 or c.shape[-1] != 2 * n_l - 1:
        raise ValueError(f"S2 spectrum must be [..., L, 2L-1], got {tuple(c.shape)}")
    b = _band(n_l, b_out)
    if b < n_l:
        raise ValueError(f"b_out={b} cannot hold degrees up to {n_l - 1}")
    d = wigner_block(b, n_l)[:, :, :, n_l - 1] * (2 * np.arange(n_l) + 1)[None, :, None]
    c = c if c.is_complex() else c.to(torch.complex128 if c.dtype == torch.float64 else torch.complex64)
    f = torch.einsum("...lm,jlm->...jm", c, _tensor(d, c).to(c.dtype))
    grid = f.new_zeros((*f.shape[:-1], 2 * b))
    grid[..., torch.as_tensor(_fft_positions(n_l, 2 * b), device=c.device)] = f
    return torch.fft.ifft(grid, dim=-1, norm="forward")


def so3_fft(x: torch.Tensor, b_out: int | None = None) -> torch.Tensor:
    """Spectrum [..., L, 2L-1, 2L-1] of a signal x [..., 2b, 2b, 2b] (beta, alpha, gamma) on SO(3)."""
    if x.dim() < 3 or not (x.shape[-1] == x.shape[-2] == x.shape[-3]) or x.shape[-1] % 2:
        raise ValueError(f"SO(3) signal must be [..., 2b, 2b, 2b], got {tuple(x.shape)}")
    b = x.shape[-1] // 2
    n_l = _band(b, b_out)
    if n_l > b:
        raise ValueError(f"b_out={n_l} exceeds the input bandwidth {b}")
    w = _tensor(wigner_block(b, n_l) * quadrature_weights(b)[:, None, None, None], x)
    pos = torch.as_tensor(_fft_positions(n_l, 2 * b), device=x.device)
    xf = torch.fft.fftn(x, dim=(-2, -1))[..., pos, :][..., pos]
    return torch.einsum("...jmn,jlmn->...lmn", xf, w.to(xf.dtype))


def so3_ifft(c: torch.Tensor, b_out: int | None = None) -> torch.Tensor:
    """Complex signal [..., 2b, 2b, 2b] (b = b_out, default L) from an SO(3) spectrum c [..., L, 2L-1, 2L-1]."""
    n_l = c.shape[-3] if c.dim() >= 3 else 0
    if c.dim() < 3 or c.shape[-1] != 2 * n_l - 1 or c.shape[-2] != 2 * n_l - 1:
        raise ValueError(f"SO(3) spectrum must be [..., L, 2L-1, 2L-1], got {tuple(c.shape)}")
    b = _band(n_l, b_out)
    if b < n_l:
        raise ValueError(f"b_out={b} cannot hold degrees up to {n_l - 1}")
    d = wigner_block(b, n_l) * (2 * np.arange(n_l) + 1)[None, :, None, None]
    c = c if c.is_complex() else c.to(torch.complex128 if c.dtype == torch.float64 else torch.complex64)
    f = torch.einsum("...lmn,jlmn->...jmn", c, _tensor(d, c).to(c.dtype))
    pos = torch.as_tensor(_fft_positions(n_l, 2 * b), device=c.device)
    grid = f.new_zeros((*f.shape[:-2], 2 * b, 2 * b))
    grid[..., pos[:, None], pos[None, :]] = f
    return torch.fft.ifftn(grid, dim=(-2, -1), norm="forward")


def s2_kernel_matrix(n_l: int, grid: Sequence[Sequence[float]], scale: float = 1.0) -> np.ndarray:
    """conj(s2cnn's s2_rft matrix): [len(grid), L, 2L-1] complex128, entry scale * 2L e^{i n alpha} d^l_{n0}(beta).

    s2cnn samples conj(D^l_{n0}(alpha, beta, 0)) times 2 b_out at the kernel's grid points; the convolution
    multiplies by the conjugate, so this returns the conjugate directly.
    """
    g = np.asarray(grid, dtype=np.float64).reshape(-1, 2)
    d = wigner_d_dense(n_l, g[:, 0])[:, :, :, n_l - 1]  # [g, l, n]
    n = np.arange(-(n_l - 1), n_l)
    return scale * 2 * n_l * np.exp(1j * n[None, None, :] * g[:, 1, None, None]) * d


def so3_kernel_matrix(n_l: int, grid: Sequence[Sequence[float]], scale: float = 1.0) -> np.ndarray:
    """conj(s2cnn's so3_rft matrix): [len(grid), L, 2L-1, 2L-1] complex128, entry scale * D^l_{np}(a, b, c).

    (a, b, c) = (alpha, beta, gamma) of each grid point; the convolution multiplies by this conjugate directly.
    """
    g = np.asarray(grid, dtype=np.float64).reshape(-1, 3)
    d = wigner_d_dense(n_l, g[:, 0])  # [g, l, n, p]
    k = np.arange(-(n_l - 1), n_l)
    ea = np.exp(1j * k[None, :] * g[:, 1, None])[:, None, :, None]
    ec = np.exp(1j * k[None, :] * g[:, 2, None])[:, None, None, :]
    return scale * ea * d * ec


def s2_spectral_conv(x_hat: torch.Tensor, k_hat_conj: torch.Tensor) -> torch.Tensor:
    """s2cnn's s2_mm: z^l_{mn}[b, o] = sum_i x^l_m[b, i] conj(y^l_n[i, o]); in [B,I,L,M], [I,O,L,N] -> [B,O,L,M,N]."""
    return torch.einsum("bilm,ioln->bolmn", x_hat, k_hat_conj)


def so3_spectral_conv(x_hat: torch.Tensor, k_hat_conj: torch.Tensor) -> torch.Tensor:
    """s2cnn's so3_mm: z^l_{mn} = sum_{i,p} x^l_{mp} conj(y^l_{np}); [B,I,L,M,P], [I,O,L,N,P] -> [B,O,L,M,N]."""
    return torch.einsum("bilmp,iolnp->bolmn", x_hat, k_hat_conj)


__all__ = [
    "s2_fft",
    "s2_ifft",
    "s2_kernel_matrix",
    "s2_spectral_conv",
    "so3_fft",
    "so3_ifft",
    "so3_kernel_matrix",
    "so3_spectral_conv",
    "wigner_block",
]
