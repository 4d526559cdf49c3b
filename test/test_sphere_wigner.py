"""Wigner-d matrices: orthogonality to l = 63, closed forms for l <= 2, symmetries, spherical harmonics."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.special as sp

from spherevlad_ros.sphere.grids import quadrature_weights, soft_betas
from spherevlad_ros.sphere.wigner import iter_wigner_d, wigner_d_dense, wigner_D_matrix, wigner_d_matrix

L_MAX = 63


@pytest.fixture(scope="module")
def soft64() -> dict[int, np.ndarray]:
    """d^l on the b = 64 SOFT beta grid for every l <= 63 (exact quadrature for products up to degree 127)."""
    return {l: d.copy() for l, d in iter_wigner_d(L_MAX, soft_betas(64))}


def test_every_degree_is_orthogonal_matrix(soft64: dict[int, np.ndarray]) -> None:
    worst = 0.0
    for l, d_all in soft64.items():
        d = d_all[::9]  # 15 betas across (0, pi) including both ends of the grid
        gram = np.einsum("kmn,kpn->kmp", d, d)
        worst = max(worst, float(np.abs(gram - np.eye(2 * l + 1)).max()))
    assert worst < 1e-11


def test_degrees_are_orthogonal_under_soft_quadrature(soft64: dict[int, np.ndarray]) -> None:
    # sum_j W_j d^l_mn(b_j) d^l'_mn(b_j) = 2/(2l+1) delta_ll' with the unnormalised SOFT weights W = 2 (2b)^2 w.
    w = quadrature_weights(64) * 2 * (2 * 64) ** 2
    worst = 0.0
    for l in range(L_MAX + 1):
        for lp in {l, max(l - 1, 0), max(l - 2, 0), L_MAX // 2, 0}:
            k = min(l, lp)
            a = soft64[l][:, l - k : l + k + 1, l - k : l + k + 1]
            b = soft64[lp][:, lp - k : lp + k + 1, lp - k : lp + k + 1]
            gram = np.einsum("j,jmn,jmn->mn", w, a, b)
            worst = max(worst, float(np.abs(gram - (2.0 / (2 * l + 1)) * (l == lp)).max()))
    assert worst < 1e-12


@pytest.mark.parametrize("beta", [0.0, 0.3, 1.2, np.pi / 2, 2.9, np.pi])
def test_closed_forms_up_to_degree_two(beta: float) -> None:
    c, s = np.cos(beta), np.sin(beta)
    assert wigner_d_matrix(0, beta)[0, 0] == pytest.approx(1.0)
    d1 = wigner_d_matrix(1, beta)  # index [l + m, l + n]
    expect1 = {
        (1, 1): (1 + c) / 2,
        (1, 0): -s / np.sqrt(2),
        (1, -1): (1 - c) / 2,
        (0, 0): c,
        (0, 1): s / np.sqrt(2),
        (-1, 1): (1 - c) / 2,
    }
    for (m, n), v in expect1.items():
        assert d1[1 + m, 1 + n] == pytest.approx(v, abs=1e-14)
    d2 = wigner_d_matrix(2, beta)
    expect2 = {
        (2, 2): ((1 + c) / 2) ** 2,
        (2, 1): -(1 + c) * s / 2,
        (2, 0): np.sqrt(3 / 8) * s**2,
        (2, -1): -(1 - c) * s / 2,
        (2, -2): ((1 - c) / 2) ** 2,
        (1, 1): (1 + c) * (2 * c - 1) / 2,
        (1, 0): -np.sqrt(3 / 8) * np.sin(2 * beta),
        (1, -1): (1 - c) * (2 * c + 1) / 2,
        (0, 0): (3 * c**2 - 1) / 2,
    }
    for (m, n), v in expect2.items():
        assert d2[2 + m, 2 + n] == pytest.approx(v, abs=1e-14)


@pytest.mark.parametrize("l", [1, 5, 20, 63])
def test_symmetry_relations(l: int) -> None:
    beta = 0.9
    d = wigner_d_matrix(l, beta)
    k = np.arange(-l, l + 1)
    sign_mn = (-1.0) ** ((k[:, None] - k[None, :]) % 2)
    np.testing.assert_allclose(d, sign_mn * d.T, atol=1e-13)  # d_mn = (-1)^(m-n) d_nm
    np.testing.assert_allclose(d, d[::-1, ::-1].T, atol=1e-13)  # d_mn = d_{-n,-m}
    np.testing.assert_allclose(wigner_d_matrix(l, -beta), d.T, atol=1e-13)  # d(-b) = d(b)^T
    sign_lm = (-1.0) ** ((l + k) % 2)[:, None]
    np.testing.assert_allclose(wigner_d_matrix(l, np.pi - beta), sign_lm * d[:, ::-1], atol=1e-13)


@pytest.mark.parametrize("l", [3, 30, 63])
def test_matches_spherical_harmonics(l: int) -> None:
    # d^l_{m0}(beta) = sqrt(4 pi / (2l+1)) conj(Y_l^m(beta, 0)), with scipy's Condon-Shortley Y.
    beta = 1.3
    y = np.array([sp.sph_harm_y(l, m, beta, 0.0) for m in range(-l, l + 1)])
    np.testing.assert_allclose(
        wigner_d_matrix(l, beta)[:, l], np.sqrt(4 * np.pi / (2 * l + 1)) * np.conj(y), atol=1e-13
    )


def test_dense_packing_and_full_D() -> None:
    betas = np.array([0.2, 1.0])
    dense = wigner_d_dense(4, betas)
    assert dense.shape == (2, 4, 7, 7)
    np.testing.assert_allclose(dense[1, 2, 1:6, 1:6], wigner_d_matrix(2, 1.0))
    assert np.all(dense[:, 1, 0, :] == 0) and np.all(dense[:, 0, :3, :] == 0)
    big_d = wigner_D_matrix(2, 0.4, 1.0, -0.7)
    k = np.arange(-2, 3)
    np.testing.assert_allclose(big_d, np.exp(1j * k * 0.4)[:, None] * wigner_d_matrix(2, 1.0) * np.exp(-1j * k * 0.7))
    np.testing.assert_allclose(big_d @ big_d.conj().T, np.eye(5), atol=1e-14)  # unitary
