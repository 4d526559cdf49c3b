"""Wigner-d matrices d^l_{mn}(beta) in float64 numpy by the three-term recursion in l.

Convention: the standard one (Wikipedia, Sakurai): d^l_{mn}(beta) = <l m| exp(-i beta J_y) |l n>, so that
d^1_{10}(beta) = -sin(beta) / sqrt(2). s2cnn (through lie_learn, complex / quantum / centered / cs basis) uses
these d inside D^l_{mn}(alpha, beta, gamma) = exp(+i m alpha) d^l_{mn}(beta) exp(+i n gamma).

Why a recursion: the explicit factorial sum cancels catastrophically past l ~ 20; the recursion in l
(Kostelec & Rockmore, "FFTs on the rotation group", eq. 2.7) started from the closed form at
l = max(|m|, |n|) stays accurate (orthogonality to ~1e-13) well past l = 63.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np


def _log_factorial(k: np.ndarray) -> np.ndarray:
    return np.array([math.lgamma(float(v) + 1.0) for v in np.ravel(k)]).reshape(np.shape(k))


def _seed(j: int, m: np.ndarray, n: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Closed form of d^j_{mn}(beta) on the border max(|m|, |n|) = j; m, n broadcast against beta[:, None]."""
    c = np.cos(beta / 2.0)[:, None]
    s = np.sin(beta / 2.0)[:, None]
    out = np.zeros((beta.size, m.size))
    # Four border cases, each a single term of the factorial sum; where two apply they agree.
    cases = (
        (m == j, n, (j + n), (j - n), (-1.0) ** ((j - n) % 2)),
        (m == -j, n, (j - n), (j + n), np.ones(m.size)),
        (n == j, m, (j + m), (j - m), np.ones(m.size)),
        (n == -j, m, (j - m), (j + m), (-1.0) ** ((j + m) % 2)),
    )
    done = np.zeros(m.size, dtype=bool)
    for mask, k, pc, ps, sign in cases:
        sel = mask & ~done
        if not sel.any():
            continue
        kk = k[sel]
        log_binom = 0.5 * (math.lgamma(2 * j + 1) - _log_factorial(j + kk) - _log_factorial(j - kk))
        sign_sel = sign[sel] if np.ndim(sign) else sign
        out[:, sel] = sign_sel * np.exp(log_binom) * c ** pc[sel] * s ** ps[sel]
        done |= sel
    return out


def iter_wigner_d(l_max: int, beta: np.ndarray | float) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (l, d) for l = 0..l_max with d[k, l + m, l + n] = d^l_{mn}(beta[k]), float64.

    Memory stays at three degrees at a time, so l_max = 63 on a 128-point grid is cheap.
    """
    beta = np.atleast_1d(np.asarray(beta, dtype=np.float64))
    cos_b = np.cos(beta)[:, None, None]
    prev = np.zeros((beta.size, 0, 0))
    cur = np.ones((beta.size, 1, 1))
    yield 0, cur
    for l in range(l_max):
        # d^{l+1} from d^l and d^{l-1} on the interior |m|, |n| <= l, closed form on the border.
        size = 2 * l + 3
        idx = np.arange(-(l + 1), l + 2)
        m = np.repeat(idx, size)
        n = np.tile(idx, size)
        nxt = np.empty((beta.size, size, size))
        border = (np.abs(m) == l + 1) | (np.abs(n) == l + 1)
        nxt.reshape(beta.size, -1)[:, border] = _seed(l + 1, m[border], n[border], beta)
        mi = idx[1:-1][:, None].astype(np.float64)
        ni = idx[1:-1][None, :].astype(np.float64)
        a = (l + 1) * (2 * l + 1) / np.sqrt(((l + 1) ** 2 - mi**2) * ((l + 1) ** 2 - ni**2))
        if l == 0:
            interior = a * cos_b * cur
        else:
            prev_pad = np.zeros_like(cur)
            prev_pad[:, 1:-1, 1:-1] = prev
            c_prev = a * np.sqrt((l**2 - mi**2).clip(0) * (l**2 - ni**2).clip(0)) / (l * (2 * l + 1))
            interior = a * (cos_b - mi * ni / (l * (l + 1))) * cur - c_prev * prev_pad
        nxt[:, 1:-1, 1:-1] = interior
        prev, cur = cur, nxt
        yield l + 1, cur


def wigner_d_matrix(l: int, beta: float | np.ndarray) -> np.ndarray:
    """d^l(beta) as [2l+1, 2l+1] (scalar beta) or [len(beta), 2l+1, 2l+1], index [l + m, l + n]."""
    scalar = np.ndim(beta) == 0
    out = np.empty(0)
    for _, out in iter_wigner_d(l, beta):  # noqa: B007 - the last degree is the one asked for
        pass
    return out[0] if scalar else out


def wigner_d_dense(n_l: int, beta: np.ndarray) -> np.ndarray:
    """All degrees l < n_l packed densely: out[k, l, m + n_l - 1, n + n_l - 1] = d^l_{mn}(beta[k]).

    Entries with |m| > l or |n| > l are zero.
    """
    beta = np.atleast_1d(np.asarray(beta, dtype=np.float64))
    size = 2 * n_l - 1
    out = np.zeros((beta.size, n_l, size, size))
    for l, d in iter_wigner_d(n_l - 1, beta):
        o = n_l - 1 - l
        out[:, l, o : o + 2 * l + 1, o : o + 2 * l + 1] = d
    return out


def wigner_D_matrix(l: int, alpha: float, beta: float, gamma: float) -> np.ndarray:
    """s2cnn's complex D^l_{mn}(alpha, beta, gamma) = exp(i m alpha) d^l_{mn}(beta) exp(i n gamma), [2l+1, 2l+1]."""
    k = np.arange(-l, l + 1)
    return np.exp(1j * k * alpha)[:, None] * wigner_d_matrix(l, beta) * np.exp(1j * k * gamma)[None, :]


__all__ = ["iter_wigner_d", "wigner_D_matrix", "wigner_d_dense", "wigner_d_matrix"]
