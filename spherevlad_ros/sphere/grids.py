"""SOFT / Driscoll-Healy sampling grids, quadrature weights and s2cnn's kernel grids.

Layouts follow s2cnn: signals on S2 are [..., beta, alpha], on SO(3) [..., beta, alpha, gamma], with
beta_j = pi (2j + 1) / (4b) and alpha_k = gamma_k = 2 pi k / (2b) for j, k < 2b. Kernel grids are tuples of
(beta, alpha) or (beta, alpha, gamma) tuples, exactly as s2cnn builds them, so official weights keep their meaning.
"""

from __future__ import annotations

import warnings

import numpy as np

S2Grid = tuple[tuple[float, float], ...]
SO3Grid = tuple[tuple[float, float, float], ...]


def soft_betas(b: int) -> np.ndarray:
    """Polar angles beta_j = pi (2j + 1) / (4b), j < 2b (float64)."""
    return (np.arange(2 * b) + 0.5) / (2 * b) * np.pi


def soft_alphas(b: int) -> np.ndarray:
    """Azimuths alpha_k = 2 pi k / (2b), k < 2b (float64); the same values serve as gamma."""
    return np.arange(2 * b) * (2 * np.pi / (2 * b))


def quadrature_weights(b: int) -> np.ndarray:
    """SOFT quadrature weights over beta (Kostelec & Rockmore eq. 2.15), divided by 2 (2b)^2 as lie_learn does.

    With this normalisation sum_{j,k,k'} w_j f(beta_j, alpha_k, gamma_k') integrates f over SO(3) with the
    normalised Haar measure, exactly for band-limited f of bandwidth b.
    """
    j = np.arange(2 * b)[:, None]
    k = np.arange(b)[None, :]
    inner = np.sum(np.sin((2 * j + 1) * (2 * k + 1) * np.pi / (4 * b)) / (2 * k + 1), axis=1)
    w = (2.0 / b) * np.sin(np.pi * (2 * np.arange(2 * b) + 1) / (4 * b)) * inner
    return w / (2.0 * (2 * b) ** 2)


def s2_near_identity_grid(max_beta: float = np.pi / 8, n_alpha: int = 8, n_beta: int = 3) -> S2Grid:
    """Rings of points around the north pole, n_alpha * n_beta points of (beta, alpha) (s2cnn's kernel grid)."""
    beta = np.arange(1, n_beta + 1, dtype=np.float64) * max_beta / n_beta
    alpha = np.linspace(0, 2 * np.pi, num=n_alpha, endpoint=False)
    bb, aa = np.meshgrid(beta, alpha, indexing="ij")
    return tuple((float(x), float(y)) for x, y in zip(bb.ravel(), aa.ravel(), strict=True))


def s2_equatorial_grid(max_beta: float = 0.0, n_alpha: int = 32, n_beta: int = 1) -> S2Grid:
    """Rings of points around the equator, n_alpha * n_beta points of (beta, alpha)."""
    beta = np.linspace(np.pi / 2 - max_beta, np.pi / 2 + max_beta, num=n_beta, endpoint=True)
    alpha = np.linspace(0, 2 * np.pi, num=n_alpha, endpoint=False)
    bb, aa = np.meshgrid(beta, alpha, indexing="ij")
    return tuple((float(x), float(y)) for x, y in zip(bb.ravel(), aa.ravel(), strict=True))


def s2_soft_grid(b: int) -> S2Grid:
    """Every point of the bandwidth-b SOFT grid on S2 as (beta, alpha)."""
    bb, aa = np.meshgrid(soft_betas(b), soft_alphas(b), indexing="ij")
    return tuple((float(x), float(y)) for x, y in zip(bb.ravel(), aa.ravel(), strict=True))


def so3_near_identity_grid(
    max_beta: float = np.pi / 8,
    max_gamma: float = 2 * np.pi,
    n_alpha: int = 8,
    n_beta: int = 3,
    n_gamma: int | None = None,
) -> SO3Grid:
    """Rings of rotations around the identity as (beta, alpha, gamma), s2cnn's construction.

    gamma = pre_gamma - alpha with pre_gamma spanning [-max_gamma, max_gamma] end points included, so with the
    default max_gamma = 2 pi the first and last gamma of each ring are the same rotation; that duplicate is kept
    on purpose because official kernels were trained on it.
    """
    if n_gamma is None:
        n_gamma = n_alpha
    beta = np.arange(1, n_beta + 1, dtype=np.float64) * max_beta / n_beta
    alpha = np.linspace(0, 2 * np.pi, num=n_alpha, endpoint=False)
    pre_gamma = np.linspace(-max_gamma, max_gamma, num=n_gamma, endpoint=True)
    bb, aa, pc = np.meshgrid(beta, alpha, pre_gamma, indexing="ij")
    cc = pc - aa
    grid = tuple((float(x), float(y), float(z)) for x, y, z in zip(bb.ravel(), aa.ravel(), cc.ravel(), strict=True))
    if sum(1 for g in grid if g[0] == 0) > 1:
        warnings.warn("Gimbal lock: beta takes the value 0 in the grid", stacklevel=2)
    return grid


def so3_equatorial_grid(
    max_beta: float = 0.0, max_gamma: float = np.pi / 8, n_alpha: int = 32, n_beta: int = 1, n_gamma: int = 2
) -> SO3Grid:
    """Rings of rotations around the equator as (beta, alpha, gamma)."""
    beta = np.linspace(np.pi / 2 - max_beta, np.pi / 2 + max_beta, num=n_beta, endpoint=True)
    alpha = np.linspace(0, 2 * np.pi, num=n_alpha, endpoint=False)
    gamma = np.linspace(-max_gamma, max_gamma, num=n_gamma, endpoint=True)
    bb, aa, cc = np.meshgrid(beta, alpha, gamma, indexing="ij")
    return tuple((float(x), float(y), float(z)) for x, y, z in zip(bb.ravel(), aa.ravel(), cc.ravel(), strict=True))


def so3_soft_grid(b: int) -> SO3Grid:
    """Every point of the bandwidth-b SOFT grid on SO(3) as (beta, alpha, gamma)."""
    bb, aa, cc = np.meshgrid(soft_betas(b), soft_alphas(b), soft_alphas(b), indexing="ij")
    return tuple((float(x), float(y), float(z)) for x, y, z in zip(bb.ravel(), aa.ravel(), cc.ravel(), strict=True))


def check_bandwidth(b: int, name: str = "bandwidth") -> int:
    """Return b as int or raise ValueError when it is not a positive integer."""
    if isinstance(b, bool) or not isinstance(b, int | np.integer) or int(b) < 1:
        raise ValueError(f"{name} must be a positive integer, got {b!r}")
    return int(b)


__all__ = [
    "S2Grid",
    "SO3Grid",
    "check_bandwidth",
    "quadrature_weights",
    "s2_equatorial_grid",
    "s2_near_identity_grid",
    "s2_soft_grid",
    "so3_equatorial_grid",
    "so3_near_identity_grid",
    "so3_soft_grid",
    "soft_alphas",
    "soft_betas",
]
