"""S2 / SO(3) Fourier transforms: round trips of band-limited signals, grids and quadrature."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spherevlad_ros.sphere import (
    quadrature_weights,
    s2_fft,
    s2_ifft,
    s2_near_identity_grid,
    so3_fft,
    so3_ifft,
    so3_integrate,
    so3_near_identity_grid,
    soft_betas,
)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def _random_s2_spectrum(n_l: int, dtype: torch.dtype, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(3, n_l, 2 * n_l - 1, 2, generator=g, dtype=dtype)
    m = torch.arange(-(n_l - 1), n_l).abs()
    keep = (m[None, :] <= torch.arange(n_l)[:, None]).to(dtype)
    return torch.view_as_complex(c) * keep


def _random_so3_spectrum(n_l: int, dtype: torch.dtype, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    c = torch.view_as_complex(
        torch.randn(1 if n_l > 16 else 2, n_l, 2 * n_l - 1, 2 * n_l - 1, 2, generator=g, dtype=dtype)
    )
    k = torch.arange(-(n_l - 1), n_l).abs()
    lmax = torch.maximum(k[:, None], k[None, :])
    return c * (lmax[None] <= torch.arange(n_l)[:, None, None]).to(dtype)


@pytest.mark.parametrize("b", [4, 8, 16, 32])
@pytest.mark.parametrize(("dtype", "tol"), [(torch.float64, 1e-10), (torch.float32, 1e-4)])
def test_s2_round_trip(b: int, dtype: torch.dtype, tol: float) -> None:
    x = s2_ifft(_random_s2_spectrum(b, dtype, b)).real  # real band-limited signal [3, 2b, 2b]
    assert x.shape == (3, 2 * b, 2 * b) and x.dtype == dtype
    c = s2_fft(x)
    assert _rel(s2_ifft(c).real, x) < tol
    assert _rel(s2_fft(s2_ifft(c).real), c) < tol


@pytest.mark.parametrize("b", [4, 8, 16, 32])
@pytest.mark.parametrize(("dtype", "tol"), [(torch.float64, 1e-10), (torch.float32, 1e-4)])
def test_so3_round_trip(b: int, dtype: torch.dtype, tol: float) -> None:
    x = so3_ifft(_random_so3_spectrum(b, dtype, b)).real  # [batch, 2b, 2b, 2b]
    c = so3_fft(x)
    assert _rel(so3_ifft(c).real, x) < tol
    assert _rel(so3_fft(so3_ifft(c).real), c) < tol


def test_complex_round_trip_and_band_limits() -> None:
    c = _random_so3_spectrum(6, torch.float64, 1)
    assert _rel(so3_fft(so3_ifft(c)), c) < 1e-11  # complex signals too
    up = so3_ifft(c, b_out=9)  # synthesis on a finer grid, analysis back at the original band limit
    assert up.shape[-1] == 18 and _rel(so3_fft(up, b_out=6), c) < 1e-11
    s = _random_s2_spectrum(5, torch.float64, 2)
    assert _rel(s2_fft(s2_ifft(s, b_out=8), b_out=5), s) < 1e-11
    low = s2_fft(s2_ifft(s), b_out=3)  # truncation keeps the low degrees exactly
    assert _rel(low, s[..., :3, 2:7]) < 1e-11


def test_bad_shapes_are_rejected() -> None:
    with pytest.raises(ValueError, match="2b, 2b"):
        s2_fft(torch.zeros(3, 8, 6))
    with pytest.raises(ValueError, match="exceeds"):
        so3_fft(torch.zeros(8, 8, 8), b_out=5)
    with pytest.raises(ValueError, match="2L-1"):
        so3_ifft(torch.zeros(3, 5, 4, dtype=torch.complex128))


def test_quadrature_integrates_band_limited_signals() -> None:
    b = 8
    w = quadrature_weights(b)
    assert w.shape == (2 * b,) and np.all(w > 0)
    assert float(w.sum()) * (2 * b) ** 2 == pytest.approx(1.0)  # normalised Haar measure
    beta = torch.tensor(soft_betas(b))
    x = (1 + torch.cos(beta) ** 2)[:, None, None].expand(2 * b, 2 * b, 2 * b)  # mean of 1 + cos^2 is 4/3
    assert float(so3_integrate(x)) == pytest.approx(4.0 / 3.0, rel=1e-12)
    c = _random_so3_spectrum(b, torch.float64, 3)
    torch.testing.assert_close(so3_integrate(so3_ifft(c).real), c[:, 0, b - 1, b - 1].real, atol=1e-12, rtol=0)


def test_kernel_grids_match_s2cnn() -> None:
    g2 = s2_near_identity_grid(max_beta=np.pi / 16, n_alpha=6, n_beta=1)
    assert len(g2) == 6 and g2[1] == pytest.approx((np.pi / 16, np.pi / 3))
    g3 = so3_near_identity_grid(max_beta=np.pi / 8, max_gamma=2 * np.pi, n_alpha=6, n_beta=1, n_gamma=6)
    assert len(g3) == 36
    # gamma = pre_gamma - alpha with pre_gamma = linspace(-2 pi, 2 pi, 6): the end points duplicate a rotation.
    assert g3[0] == pytest.approx((np.pi / 8, 0.0, -2 * np.pi))
    assert g3[5] == pytest.approx((np.pi / 8, 0.0, 2 * np.pi))
    assert g3[7] == pytest.approx((np.pi / 8, np.pi / 3, -1.2 * np.pi - np.pi / 3))
    assert len(so3_near_identity_grid()) == 8 * 3 * 8
