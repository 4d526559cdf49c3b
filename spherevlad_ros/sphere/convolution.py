"""S2 and SO(3) convolutions (spherical correlations) with s2cnn's semantics, as a short chain of real GEMMs.

Each layer is: a partial DFT over the azimuthal angles (only |m|, |p| < b_out are needed, so small matmuls beat a
full FFT), a batched matmul with Wigner-d over beta (forward transform), the product with the kernel's spectrum, a
batched matmul back to beta and an inverse DFT over (alpha, gamma), also written as two GEMMs: torch's small
batched FFTs are dominated by planning and strided passes at these sizes. Everything constant (Wigner-d with
quadrature weights, DFT matrices, the kernel grid's spectra with the scaling) is computed once in float64 numpy and
kept in non-persistent buffers, so the state_dict holds only `kernel` and `bias` exactly as s2cnn's; the forward is
autograd-, TorchScript- and torch.export-friendly, on any device, in float32 or float64 (casting a module to float64
rebuilds the buffers from the float64 constants).

S2 layers never form the kernel's spectrum: the kernel lives on rings of constant beta, and a grid point's azimuth
alpha_g is a shift of the output's gamma. So the signal is synthesised once per (input channel, ring) and the kernel
weights, with their gamma shifts, are folded into the last GEMM (exactly the same sum, in another order).

Small SO(3) layers (bandwidth <= 4 on a side, `DENSE_MAX_BANDWIDTH`) replace that side's chain of transforms by
one GEMM with a matrix read off the chain itself (applied to every basis signal in float64), restricted to the
coefficients a degree can hold (|m|, |p| <= l): the same sums, in one larger GEMM without transposes.

Packing: only degrees l < L = b_out are used. The alpha frequency m (and the contracted p of SO(3) inputs) runs over
2L slots in FFT order 0..L-1, -L..-1 whose Nyquist slot -L has zero coefficients; the output's gamma frequency n is
kept for n = 0..L only (the output is real, so n < 0 are the conjugates). Inputs are real, so their spectra are
computed for m >= 0: SO(3) layers mirror them to m < 0, S2 layers fold the mirror into their synthesis constants.
Complex constants are stored as real tensors with a trailing (re, im) axis, because nn.Module.to(dtype) would drop
the imaginary part of complex buffers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import lru_cache

import numpy as np
import torch
from torch import nn

from .fourier import so3_kernel_matrix, wigner_block
from .grids import check_bandwidth, quadrature_weights
from .wigner import wigner_d_dense

Constants = dict[str, np.ndarray]


def _fft_slots(n_l: int) -> np.ndarray:
    """Frequencies of the 2L FFT-order slots 0..L-1, -L..-1 (slot L, frequency -L, is the unused Nyquist slot)."""
    return np.concatenate([np.arange(n_l), np.arange(-n_l, 0)])


def _to_slots(dense: np.ndarray, n_l: int, axis: int, half: bool) -> np.ndarray:
    """Re-index one frequency axis from dense -(L-1)..L-1 to FFT slots: 2L slots, or L + 1 slots 0..L if half."""
    dense = np.moveaxis(dense, axis, -1)
    freqs = np.arange(n_l + 1) if half else _fft_slots(n_l)
    out = np.zeros((*dense.shape[:-1], freqs.size), dtype=dense.dtype)
    valid = np.abs(freqs) < n_l
    out[..., valid] = dense[..., freqs[valid] + n_l - 1]
    return np.moveaxis(out, -1, axis)


def _complex(a: np.ndarray) -> np.ndarray:
    """Complex array as a real array with a trailing (re, im) axis, the layout torch.view_as_complex reads."""
    return np.stack([np.real(a), np.imag(a)], -1)


def _synthesis_matrix(b_out: int, n_l: int) -> np.ndarray:
    """(2l + 1) d^l_{mn}(beta_j) as [(m slot, n = 0..L), beta, l] for the inverse transform."""
    d = wigner_block(b_out, n_l) * (2 * np.arange(n_l) + 1)[None, :, None, None]  # [j, l, m, n]
    d = _to_slots(_to_slots(d, n_l, 2, half=False), n_l, 3, half=True)
    return d.transpose(2, 3, 0, 1).reshape(2 * n_l * (n_l + 1), 2 * b_out, n_l)


def _gamma_weights(n_l: int) -> np.ndarray:
    """c_n of a real signal's one-sided gamma sum: 1 for n = 0, 2 for 0 < n < L, 0 for the unused n = L."""
    c = np.full(n_l + 1, 2.0)
    c[0], c[n_l] = 1.0, 0.0
    return c


def _inverse_gamma(b_out: int, n_l: int) -> np.ndarray:
    """h_m(gamma) = sum_n c_n f_mn e^{i n gamma} as a real matrix [(n, re/im), (re/im, gamma)]."""
    ang = np.arange(2 * b_out) * (np.pi / b_out)
    cn = _gamma_weights(n_l)[:, None] * np.ones_like(ang)[None, :]
    cos, sin = cn * np.cos(np.outer(np.arange(n_l + 1), ang)), cn * np.sin(np.outer(np.arange(n_l + 1), ang))
    out = np.zeros((n_l + 1, 2, 2, 2 * b_out))
    out[:, 0, 0], out[:, 1, 0], out[:, 0, 1], out[:, 1, 1] = cos, -sin, sin, cos
    return out.reshape(2 * (n_l + 1), 4 * b_out)


def _inverse_alpha_real(b_out: int, n_l: int, shift: float = 0.0) -> np.ndarray:
    """Re sum_m h_m e^{i m (alpha - shift)} as a real matrix [alpha, (m slot, re/im)]."""
    ang = np.arange(2 * b_out) * (np.pi / b_out) - shift
    m = _fft_slots(n_l)
    out = np.stack([np.cos(np.outer(ang, m)), -np.sin(np.outer(ang, m))], -1)
    out[:, n_l] = 0.0  # the Nyquist slot holds no coefficient
    return out.reshape(2 * b_out, 4 * n_l)


def _inverse_alpha_complex(b_out: int, n_l: int) -> np.ndarray:
    """sum_m g_m e^{i m alpha} (complex out) as a real matrix [(alpha, re/im), (m slot, re/im)]."""
    ang = np.arange(2 * b_out) * (np.pi / b_out)
    m = _fft_slots(n_l)
    cos, sin = np.cos(np.outer(ang, m)), np.sin(np.outer(ang, m))
    cos[:, n_l], sin[:, n_l] = 0.0, 0.0
    out = np.zeros((2 * b_out, 2, 2 * n_l, 2))
    out[:, 0, :, 0], out[:, 0, :, 1], out[:, 1, :, 0], out[:, 1, :, 1] = cos, -sin, sin, cos
    return out.reshape(4 * b_out, 4 * n_l)


def _kernel_rings(grid: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The distinct betas of an S2 kernel grid and the ring index of every grid point."""
    betas = np.array([g[0] for g in grid])
    rings, ring_of = np.unique(betas, return_inverse=True)
    return rings, ring_of


@lru_cache(maxsize=32)
def _s2_constants(b_in: int, b_out: int, grid: tuple, scaling: float) -> Constants:
    n_l = b_out
    b2 = 2 * b_out
    alpha = np.arange(2 * b_in) * (np.pi / b_in)
    # DFT over alpha for m = 0..L-1 with (re, im) interleaved columns.
    e_alpha = _complex(np.exp(-1j * np.outer(alpha, np.arange(n_l)))).reshape(2 * b_in, 2 * n_l)
    # Forward transform over beta: 2 b_in w_j d^l_{m0}(beta_j) as [m >= 0, l, beta].
    d = wigner_block(b_in, n_l)[:, :, n_l - 1 :, n_l - 1]
    w = (d * (quadrature_weights(b_in) * 2 * b_in)[:, None, None]).transpose(2, 1, 0)
    # Synthesis over beta per kernel ring r: scaling 2L (2l + 1) d^l_{mn}(beta_j) d^l_{n0}(beta_r),
    # as [m slot, (r, n = 0..L, beta), l] (s2cnn's kernel spectrum without the ring's alpha phases).
    rings, ring_of = _kernel_rings(grid)
    d_out = wigner_block(b_out, n_l)  # [j, l, m, n]
    d_ring = wigner_d_dense(n_l, rings)[:, :, :, n_l - 1]  # [r, l, n]
    syn = np.einsum("jlmn,rln->mrnjl", d_out, d_ring) * (scaling * 2 * n_l * (2 * np.arange(n_l) + 1))
    syn = _to_slots(_to_slots(syn, n_l, 0, half=False), n_l, 2, half=True)
    # Inverse DFT over gamma with each grid point's alpha as a shift: [g, r, (n, re/im), gamma], zero off its ring.
    ang = np.arange(b2) * (np.pi / b_out)
    n = np.arange(n_l + 1)
    phase = np.zeros((len(grid), len(rings), n_l + 1, 2, b2))
    for g, (ring, a) in enumerate(zip(ring_of, (p[1] for p in grid), strict=True)):
        arg = np.outer(n, ang + a)
        phase[g, ring, :, 0] = _gamma_weights(n_l)[:, None] * np.cos(arg)
        phase[g, ring, :, 1] = -_gamma_weights(n_l)[:, None] * np.sin(arg)
    # Beta synthesis of slot m and of slot -m side by side for every m >= 0, as [m, l, (+m / -m, ring, n, beta)]:
    # the real input's x^l_{-m} = (-1)^m conj(x^l_m) is applied after it, in the alpha synthesis's columns.
    syn = syn.reshape(2 * n_l, len(rings) * (n_l + 1) * b2, n_l).transpose(0, 2, 1)  # [slot, l, K']
    pos_neg = np.zeros((n_l, n_l, 2, syn.shape[2]))
    pos_neg[:, :, 0] = syn[:n_l]
    pos_neg[1:, :, 1] = syn[2 * n_l - np.arange(1, n_l)]  # slot of -m
    # Alpha synthesis [(alpha, re/im), (m >= 0, re/im of x_m, +m / -m)] with the mirror's signs folded in.
    a_full = _inverse_alpha_complex(b_out, n_l).reshape(4 * b_out, 2 * n_l, 2)  # [(alpha, ri'), slot, ri]
    a_syn = np.zeros((4 * b_out, n_l, 2, 2))
    a_syn[:, :, :, 0] = a_full[:, :n_l]
    m = np.arange(1, n_l)
    sign = (-1.0) ** m[:, None] * np.array([1.0, -1.0])[None, :]  # (-1)^m, and conj for the imaginary part
    a_syn[:, 1:, :, 1] = a_full[:, 2 * n_l - m] * sign[None]
    return {
        "e_alpha": e_alpha,
        "w_analysis": w.transpose(0, 2, 1),  # [m, beta, l]
        "d_ring": pos_neg.reshape(n_l, n_l, -1),
        "a_synthesis": a_syn.reshape(4 * b_out, 4 * n_l),
        "g_phase": phase.reshape(len(grid), -1),
    }


@lru_cache(maxsize=32)
def _so3_constants(b_in: int, b_out: int, grid: tuple, scaling: float) -> Constants:
    n_l = b_out
    b2 = 2 * b_in
    ang = np.arange(b2) * (np.pi / b_in)
    # DFT over alpha for m = 0..L-1 as rows (m, cos/sin); then over gamma for every p slot, combining
    # X = sum_gamma (Yc - i Ys) e^{-i p gamma} into (re, im) interleaved columns.
    m = np.arange(n_l)
    e_alpha = np.stack([np.cos(np.outer(m, ang)), np.sin(np.outer(m, ang))], 1).reshape(2 * n_l, b2)
    pg = np.exp(-1j * np.outer(ang, _fft_slots(n_l)))  # [gamma, p]
    pg[:, n_l] = 0.0
    e_gamma = np.stack([_complex(pg), _complex(-1j * pg)], 0).reshape(2 * b2, 4 * n_l)
    # Forward transform over beta: w_j d^l_{mp}(beta_j) as [(m >= 0, p slot), l, beta].
    d = wigner_block(b_in, n_l)[:, :, n_l - 1 :] * quadrature_weights(b_in)[:, None, None, None]
    w = _to_slots(d, n_l, 3, half=False).transpose(2, 3, 1, 0).reshape(n_l * 2 * n_l, n_l, b2)
    # (-1)^(m + p) for the m < 0 slots (from m = L-1 down to 1) and every p slot.
    mp_sign = (-1.0) ** (np.arange(1, n_l)[::-1, None] + _fft_slots(n_l)[None, :])
    # conj(kernel spectrum) = scaling * D^l_{np}(g) as [g, (l, p slot, n = 0..L, re/im)].
    k = so3_kernel_matrix(n_l, grid, scaling).transpose(0, 1, 3, 2)  # [g, l, p, n]
    k = _to_slots(_to_slots(k, n_l, 2, half=False), n_l, 3, half=True)
    constants = {
        "e_alpha": e_alpha,
        "e_gamma": e_gamma,
        "w_analysis": w,
        "mp_sign": mp_sign,
        "k_spectrum": _complex(k).reshape(len(grid), -1),
        "d_synthesis": _synthesis_matrix(b_out, n_l),
        "g_synthesis": _inverse_gamma(b_out, n_l),
        "a_synthesis": _inverse_alpha_real(b_out, n_l),
        # the input rolled by one alpha sample (torch.roll(x, 1, dims=3)) has the spectrum times e^{-i m pi / b_in},
        # and the output is the same signal read one input sample earlier: only the alpha synthesis differs
        "a_synthesis_roll": _inverse_alpha_real(b_out, n_l, np.pi / b_in),
    }
    constants.update(_so3_dense(b_in, b_out, constants, *_dense_sides(b_in, b_out)))
    return constants


DENSE_MAX_BANDWIDTH = 4
"""Layers whose input (output) grid has bandwidth up to this compute their analysis (synthesis) as one GEMM with
a matrix read off the separable transforms: fewer, larger GEMMs and no transposes between them. At b = 4 the
matrices hold (2b)^3 = 512 samples by at most 168 real coefficients; beyond it they grow as b^6."""


def _dense_sides(b_in: int, b_out: int) -> tuple[bool, bool]:
    return b_in <= DENSE_MAX_BANDWIDTH, b_out <= DENSE_MAX_BANDWIDTH


def _flush_tiny(value: np.ndarray) -> np.ndarray:
    """Entries below 1e-20 of the largest set to 0: they change no float32 result, but Wigner-d values near the
    poles reach float32's denormal range, and CPUs multiply denormals (and the denormals they produce downstream)
    10-100x slower than normal floats."""
    largest = float(np.max(np.abs(value))) if value.size else 0.0
    return np.where(np.abs(value) < 1e-20 * largest, 0.0, value)


def _as_buffer(value: np.ndarray, dtype: torch.dtype, device: torch.device | None = None) -> torch.Tensor:
    # A copy (never aliasing the cached constants), contiguous: numpy reshapes of transposes can be strided views,
    # and strided buffers make bmm copy every matrix.
    return torch.tensor(np.ascontiguousarray(_flush_tiny(value)), dtype=dtype, device=device).contiguous()


def _so3_synthesis(
    z: torch.Tensor,
    d_syn: torch.Tensor,
    g_syn: torch.Tensor,
    a_syn: torch.Tensor,
    n_l: int,
    batch: int,
    nf: int,
    a_roll: torch.Tensor | None = None,
) -> torch.Tensor:
    """Real signal [B, F, 2L, 2L, 2L] from the packed spectrum z [l, m*B, n*F] (m in 2L slots, n = 0..L); with the
    alpha synthesis of a rolled copy `a_roll`, [2B, ...]: the signal, then the rolled one."""
    b2 = d_syn.shape[1]
    zc = z.reshape(n_l, 2 * n_l, batch, n_l + 1, nf).permute(1, 3, 0, 2, 4).contiguous()  # [m, n, l, B, F]
    # Real batched matmul over (m, n) with (re, im) as columns: torch's complex bmm loops over the batch on CPU.
    f = torch.bmm(d_syn, torch.view_as_real(zc).reshape(-1, n_l, batch * nf * 2))  # [(m, n), beta, (B, F, re/im)]
    f = f.reshape(2 * n_l, n_l + 1, b2, batch, nf, 2).permute(3, 4, 2, 0, 1, 5).reshape(-1, 2 * (n_l + 1))
    h = torch.mm(f, g_syn).reshape(batch * nf * b2, 4 * n_l, b2)  # [(B, F, beta), (m, re/im), gamma]
    if a_roll is None:
        return torch.matmul(a_syn, h).reshape(batch, nf, b2, b2, b2)
    return torch.cat([torch.matmul(a_syn, h), torch.matmul(a_roll, h)]).reshape(2 * batch, nf, b2, b2, b2)


def _so3_analysis(
    x: torch.Tensor,
    e_alpha: torch.Tensor,
    e_gamma: torch.Tensor,
    w_analysis: torch.Tensor,
    mp_sign: torch.Tensor,
    n_l: int,
) -> torch.Tensor:
    """Spectrum [m slot, p slot, l, B, I] (complex, degrees l < n_l) of real signals x [B, I, 2b, 2b, 2b]."""
    nb, fi, b2 = x.shape[0], x.shape[1], x.shape[2]
    y = torch.matmul(e_alpha, x.reshape(nb * fi * b2, b2, b2))  # [(B, I, beta), (m, cos/sin), gamma]
    y = torch.mm(y.reshape(nb * fi * b2 * n_l, 2 * b2), e_gamma)  # [(B, I, beta, m), (p, re/im)]
    y = y.reshape(nb, fi, b2, n_l * 2 * n_l, 2).permute(3, 2, 0, 1, 4)  # [(m, p), beta, B, I, re/im]
    xh = torch.bmm(w_analysis, y.reshape(n_l * 2 * n_l, b2, nb * fi * 2))
    xh = torch.view_as_complex(xh.reshape(n_l, 2 * n_l, n_l, nb, fi, 2))  # [m >= 0, p, l, B, I]
    # m < 0 from the real input's symmetry x^l_{-m,p} = (-1)^(m+p) conj(x^l_{m,-p}); slot L stays zero.
    neg = torch.conj(xh[1:].flip(0).flip(1).roll(1, 1)) * mp_sign.reshape(n_l - 1, 2 * n_l, 1, 1, 1)
    return torch.cat([xh, torch.zeros_like(xh[:1]), neg], 0)


def _valid_slots(n_l: int, half_n: bool) -> np.ndarray:
    """Flat indices of the coefficients a degree can hold: (l, m slot, p slot) with |m|, |p| <= l, or with
    half_n (l, m slot, n = 0..L) with |m|, n <= l; Nyquist slots excluded."""
    freqs = _fft_slots(n_l)
    last = np.arange(n_l + 1) if half_n else freqs
    l, m, p = np.meshgrid(np.arange(n_l), freqs, last, indexing="ij")
    keep = (np.abs(m) <= l) & (np.abs(p) <= l)
    return np.flatnonzero(keep.ravel())


def _so3_dense(b_in: int, b_out: int, constants: Constants, dense_in: bool, dense_out: bool) -> Constants:
    """The analysis and the synthesis of a small layer as one matrix each, read off the separable transforms
    applied to every basis signal / coefficient in float64 (so both paths compute the same sums)."""
    n_l = b_out
    t = {k: torch.from_numpy(v) for k, v in constants.items()}
    # empty where unused: TorchScript compiles both branches of the forward, so every buffer must exist
    empty = np.zeros((0, 0))
    out: Constants = {"dense_analysis": empty, "dense_synthesis": empty}
    if dense_in:
        b2 = 2 * b_in
        basis = torch.eye(b2**3, dtype=torch.float64).reshape(-1, 1, b2, b2, b2)
        xh = _so3_analysis(basis, t["e_alpha"], t["e_gamma"], t["w_analysis"], t["mp_sign"], n_l)
        full = xh.permute(3, 4, 2, 0, 1).reshape(b2**3, -1)  # [sample, (l, m, p)]
        out["dense_analysis"] = torch.view_as_real(full[:, _valid_slots(n_l, False)]).reshape(b2**3, -1).numpy()
    if dense_out:
        valid = _valid_slots(n_l, True)
        z = torch.zeros(2 * len(valid), n_l * 2 * n_l * (n_l + 1), dtype=torch.complex128)
        z[2 * np.arange(len(valid)), valid] = 1.0
        z[2 * np.arange(len(valid)) + 1, valid] = 1j
        # as the product's layout [l, m*B, n*F] with the basis as B and F = 1
        z = z.reshape(-1, n_l, 2 * n_l, n_l + 1).permute(1, 2, 0, 3).reshape(n_l, -1, n_l + 1)
        syn = _so3_synthesis(z, t["d_synthesis"], t["g_synthesis"], t["a_synthesis"], n_l, 2 * len(valid), 1,
                             t["a_synthesis_roll"])  # fmt: skip
        # [(valid l, m, n, re/im), (signal | rolled signal)]: the rolled copy's columns after the signal's
        both = syn.reshape(2, 2 * len(valid), -1).permute(1, 0, 2).reshape(2 * len(valid), -1)
        out["dense_synthesis"] = both.numpy()
    return out


def _add_bias(z: torch.Tensor, bias: torch.Tensor, batch: int, nf: int) -> torch.Tensor:
    """Add bias [1, F, 1, 1, 1] to the signal through its (l, m, n) = (0, 0, 0) coefficient (d^0 = 1).

    z [l, m*B, n*F] is a fresh matmul output, so updating it in place is safe for autograd and saves a full pass
    over the much larger output.
    """
    b = bias.reshape(1, nf)
    z[0, :batch, :nf] += torch.complex(b, torch.zeros_like(b)).to(z.dtype)
    return z


def _unfreeze_after_load(module: nn.Module, _incompatible_keys: object) -> None:
    module.unfreeze()  # a cached kernel spectrum would be stale after new weights


class _SphericalConvolution(nn.Module):
    """Shared parameters, argument checks and float64-exact constant buffers of the two layers."""

    _grid_arity = 0
    _scaling_powers = (0.0, 0.0)
    """(power of b_out, power of b_in) in s2cnn's scaling 1 / sqrt(len(grid) * nfeature_in * b_out^p / b_in^q)."""

    def __init__(
        self, nfeature_in: int, nfeature_out: int, b_in: int, b_out: int, grid: Sequence[Sequence[float]]
    ) -> None:
        super().__init__()
        self.nfeature_in = check_bandwidth(nfeature_in, "nfeature_in")
        self.nfeature_out = check_bandwidth(nfeature_out, "nfeature_out")
        self.b_in = check_bandwidth(b_in, "b_in")
        self.b_out = check_bandwidth(b_out, "b_out")
        if self.b_out > self.b_in:
            raise ValueError(f"b_out={b_out} must not exceed b_in={b_in}")
        grid = tuple(tuple(float(v) for v in g) for g in grid)
        if not grid or any(len(g) != self._grid_arity for g in grid):
            names = "(beta, alpha) pairs" if self._grid_arity == 2 else "(beta, alpha, gamma) triples"
            raise ValueError(f"grid must be a non-empty sequence of {names}")
        self.grid = grid
        self.kernel = nn.Parameter(torch.empty(nfeature_in, nfeature_out, len(grid)).uniform_(-1, 1))
        self.bias = nn.Parameter(torch.zeros(1, nfeature_out, 1, 1, 1))
        p_out, p_in = self._scaling_powers
        self.scaling = 1.0 / math.sqrt(len(grid) * nfeature_in * (b_out**p_out) / (b_in**p_in))
        for name, value in self._constants().items():
            self.register_buffer(name, _as_buffer(value, torch.get_default_dtype()), persistent=False)
        self.frozen = False
        self.register_buffer("frozen_spectrum", torch.zeros(0, 0, 0, 2), persistent=False)
        # with freeze(scale, shift): the output's per-channel affine map folded into the cached spectrum and bias
        self.register_buffer("fold_scale", torch.ones(nfeature_out), persistent=False)
        self.register_buffer("fold_shift", torch.zeros(nfeature_out), persistent=False)
        self.register_buffer("frozen_bias", torch.zeros(1, nfeature_out, 1, 1, 1), persistent=False)
        self.register_load_state_dict_post_hook(_unfreeze_after_load)

    def _constants(self) -> Constants:
        raise NotImplementedError

    def kernel_spectrum(self) -> torch.Tensor:
        return self.spectrum_of(self.kernel)

    def spectrum_of(self, kernel: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def freeze(self, scale: torch.Tensor | None = None, shift: torch.Tensor | None = None) -> _SphericalConvolution:
        """Cache the kernel's spectrum for inference (saves a matmul per call at batch 1); undone by train().

        With `scale` and `shift` ([nfeature_out] each) the frozen layer computes scale * conv(x) + shift per output
        channel (an eval-mode BatchNorm folded in, see `SphereVLADNet.for_inference`); parameters stay as they are.
        """
        with torch.no_grad():
            if scale is not None:
                self.fold_scale = scale.detach().to(self.kernel).reshape(-1).clone()
            if shift is not None:
                self.fold_shift = shift.detach().to(self.kernel).reshape(-1).clone()
            spectrum = self.spectrum_of(self.kernel * self.fold_scale.reshape(1, -1, 1)).detach()
            self.frozen_spectrum = (torch.view_as_real(spectrum) if spectrum.is_complex() else spectrum).contiguous()
            self.frozen_bias = (self.bias * self.fold_scale.reshape(1, -1, 1, 1, 1)
                                + self.fold_shift.reshape(1, -1, 1, 1, 1)).contiguous()  # fmt: skip
        self.frozen = True
        return self

    def unfreeze(self) -> _SphericalConvolution:
        self.frozen = False
        self.frozen_spectrum = self.frozen_spectrum.new_zeros(0, 0, 0, 2)
        self.fold_scale = torch.ones_like(self.fold_scale)
        self.fold_shift = torch.zeros_like(self.fold_shift)
        return self

    def train(self, mode: bool = True) -> _SphericalConvolution:
        if mode:
            self.unfreeze()
        return super().train(mode)

    def _apply(self, fn: Callable[[torch.Tensor], torch.Tensor], recurse: bool = True) -> _SphericalConvolution:
        # Casting float32 buffers up to float64 would keep float32 accuracy: rebuild them from the constants.
        super()._apply(fn, recurse)
        for name, value in self._constants().items():
            buf = getattr(self, name)
            if buf.dtype == torch.float64:
                setattr(self, name, _as_buffer(value, torch.float64, buf.device))
        if getattr(self, "frozen", False):
            self.freeze()  # recompute from the converted kernel
        return self

    def extra_repr(self) -> str:
        return f"{self.nfeature_in}, {self.nfeature_out}, b_in={self.b_in}, b_out={self.b_out}, grid={len(self.grid)}"


class S2Convolution(_SphericalConvolution):
    """Spherical correlation of [B, nfeature_in, 2b_in, 2b_in] signals on S2 with kernels on `grid`.

    Returns [B, nfeature_out, 2b_out, 2b_out, 2b_out] on the SO(3) grid (beta, alpha, gamma), as s2cnn's
    S2Convolution, with the same parameters (`kernel` [in, out, len(grid)] ~ U(-1, 1), `bias` [1, out, 1, 1, 1])
    and scaling 1 / sqrt(len(grid) * nfeature_in * b_out^4 / b_in^2). `grid` holds (beta, alpha) pairs.
    """

    _grid_arity = 2
    _scaling_powers = (4.0, 2.0)

    def _constants(self) -> Constants:
        return _s2_constants(self.b_in, self.b_out, self.grid, self.scaling)

    def spectrum_of(self, kernel: torch.Tensor) -> torch.Tensor:
        """The last synthesis GEMM with `kernel` folded in: [(I, ring, n, re/im), (O, gamma)] real."""
        fi, fo, b2 = self.nfeature_in, self.nfeature_out, 2 * self.b_out
        phase = self.g_phase.reshape(len(self.grid), -1, b2)  # [g, (ring, n, re/im), gamma]
        return torch.einsum("iog,gkc->ikoc", kernel, phase).reshape(fi * phase.shape[1], fo * b2)

    def _synthesis_rows(self, x: torch.Tensor) -> torch.Tensor:
        """The signal's factor of the last GEMM: [B, (beta, alpha), (I, ring, n, re/im)]; the output is
        rows @ spectrum_of(kernel) + bias."""
        b2 = 2 * self.b_in
        if not torch.jit.is_tracing() and (
            x.dim() != 4 or x.shape[1] != self.nfeature_in or x.shape[2] != b2 or x.shape[3] != b2
        ):
            raise ValueError(f"S2Convolution expects [B, {self.nfeature_in}, {b2}, {b2}], got {list(x.shape)}")
        n_l = self.b_out
        bo2 = 2 * n_l
        nb = x.shape[0]
        fi = self.nfeature_in
        bi = nb * fi
        xf = torch.mm(x.reshape(bi * b2, b2), self.e_alpha)  # [(B, I, beta), (m, re/im)]
        xf = xf.reshape(bi, b2, n_l, 2).permute(2, 0, 3, 1).reshape(n_l, bi * 2, b2)  # [m, (B, I, re/im), beta]
        xh = torch.bmm(xf, self.w_analysis)  # [m >= 0, (B, I, re/im), l]
        # Beta synthesis of slots m and -m, then alpha (the mirror's signs are in a_synthesis), then gamma with
        # the kernel folded in.
        g = torch.bmm(xh, self.d_ring)  # [m, (B, I, re/im), (+m / -m, ring, n, beta)]
        kp = g.shape[2] // 2
        g = g.reshape(n_l, bi, 2, 2, kp).permute(1, 0, 2, 3, 4).reshape(bi, 4 * n_l, kp)
        a = torch.bmm(self.a_synthesis.expand(bi, 4 * n_l, 4 * n_l), g)  # [(B, I), (alpha, re/im), (ring, n, beta)]
        rings = kp // ((n_l + 1) * bo2)
        return a.reshape(nb, fi, bo2, 2, rings, n_l + 1, bo2).permute(0, 6, 2, 1, 4, 5, 3).reshape(nb, bo2 * bo2, -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.frozen_spectrum if self.frozen else self.kernel_spectrum()  # [(I, ring, n, re/im), (O, gamma)]
        return self._product(self._synthesis_rows(x), w, self.frozen_bias if self.frozen else self.bias)

    def _product(self, a: torch.Tensor, w: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """The last GEMM: a [B, (beta, alpha), K] @ w [K, (O, gamma)] + bias (O values) as the layer's output."""
        nb, k, fo, bo2 = a.shape[0], w.shape[0], self.nfeature_out, 2 * self.b_out
        if torch.is_grad_enabled() or torch.jit.is_tracing() or torch.compiler.is_compiling():
            # the bias rides in the GEMM as a row of w against a column of ones: no pass over the large output
            # to add it, nor one to sum its gradient
            ones = a.new_ones(nb * bo2 * bo2, 1)
            rows = torch.cat([a.reshape(nb * bo2 * bo2, k), ones], 1)
            w = torch.cat([w, bias.reshape(1, fo, 1).expand(1, fo, bo2).reshape(1, fo * bo2)], 0)
            out = torch.mm(rows, w).reshape(nb, bo2, bo2, fo, bo2).permute(0, 3, 1, 2, 4)
            return out.contiguous()
        # Eager without autograd: each panorama's GEMM writes its output in place, one output channel per batch entry
        # (a trace or export would fix the loop's length, so they take the branch above).
        w3 = w.reshape(k, fo, bo2).permute(1, 0, 2).contiguous()
        out = a.new_empty(nb, fo, bo2 * bo2, bo2)
        for i in range(nb):
            torch.bmm(a[i].expand(fo, bo2 * bo2, k), w3, out=out[i])
        return out.view(nb, fo, bo2, bo2, bo2).add_(bias.reshape(1, fo, 1, 1, 1))

    def forward_batch_norm(self, x: torch.Tensor, norm: nn.BatchNorm3d) -> torch.Tensor:
        """norm(self(x)) for a BatchNorm3d in training mode, with its batch statistics (and running statistics)
        computed from the GEMM's small factor instead of the output.

        The output is rows @ W + bias, linear in rows [R, K] (K = 34 at b = 32): per channel o its mean is
        mean(rows) . mean_gamma(W_o) + bias_o and its variance mean_gamma(W_og^T C W_og + (mean(rows) . W_og -
        mean_o)^2) with C the rows' centred covariance. So BatchNorm's scale and shift fold into W and the bias
        row, and neither the forward nor the backward pass reads the output an extra time: at batch 22 it is
        23 MB, and each pass over it costs about as much as the GEMM that writes it."""
        fo, bo2 = self.nfeature_out, 2 * self.b_out
        rows = self._synthesis_rows(x)
        nb, k = rows.shape[0], rows.shape[2]
        rows = rows.reshape(-1, k)
        w = self.kernel_spectrum()  # [K, (O, gamma)]
        mean_rows = rows.mean(0)
        centred = rows - mean_rows
        cov = torch.mm(centred.t(), centred) / rows.shape[0]
        lin = torch.mv(w.t(), mean_rows).view(fo, bo2)  # mean(rows) . W_og
        lin_mean = lin.mean(1)
        spread = (w * torch.mm(cov, w)).sum(0).view(fo, bo2)  # W_og^T C W_og
        var = (spread + (lin - lin_mean[:, None]).square()).mean(1)
        mean = lin_mean + self.bias.reshape(fo)
        if norm.track_running_stats and norm.running_mean is not None and norm.running_var is not None:
            with torch.no_grad():
                norm.num_batches_tracked.add_(1)
                factor = norm.momentum if norm.momentum is not None else 1.0 / float(norm.num_batches_tracked)
                count = rows.shape[0] * bo2
                norm.running_mean.mul_(1.0 - factor).add_(mean.detach(), alpha=factor)
                norm.running_var.mul_(1.0 - factor).add_(var.detach() * (count / max(count - 1, 1)), alpha=factor)
        scale = torch.rsqrt(var + norm.eps)
        shift = (self.bias.reshape(fo) - mean) * scale  # the bias cancels: its gradient is 0, as BatchNorm's
        if norm.affine:
            scale, shift = scale * norm.weight, shift * norm.weight + norm.bias
        w = (w.view(k, fo, bo2) * scale.view(1, fo, 1)).reshape(k, fo * bo2)
        return self._product(rows.view(nb, -1, k), w, shift)


class SO3Convolution(_SphericalConvolution):
    """Group correlation of [B, nfeature_in, 2b_in, 2b_in, 2b_in] signals on SO(3) with kernels on `grid`.

    Returns [B, nfeature_out, 2b_out, 2b_out, 2b_out], as s2cnn's SO3Convolution, with the same parameters and
    scaling 1 / sqrt(len(grid) * nfeature_in * b_out^3 / b_in^3). `grid` holds (beta, alpha, gamma) triples.
    """

    _grid_arity = 3
    _scaling_powers = (3.0, 3.0)

    def __init__(
        self, nfeature_in: int, nfeature_out: int, b_in: int, b_out: int, grid: Sequence[Sequence[float]]
    ) -> None:
        super().__init__(nfeature_in, nfeature_out, b_in, b_out, grid)
        self.dense_in, self.dense_out = _dense_sides(self.b_in, self.b_out)
        # where the dense matrices' coefficients sit in the packed spectra (integer buffers: dtype moves skip them)
        index = torch.from_numpy(_valid_slots(self.b_out, False)) if self.dense_in else torch.zeros(0, dtype=torch.long)
        self.register_buffer("dense_analysis_index", index, persistent=False)
        index = torch.from_numpy(_valid_slots(self.b_out, True)) if self.dense_out else torch.zeros(0, dtype=torch.long)
        self.register_buffer("dense_synthesis_index", index, persistent=False)

    def _constants(self) -> Constants:
        return _so3_constants(self.b_in, self.b_out, self.grid, self.scaling)

    def spectrum_of(self, kernel: torch.Tensor) -> torch.Tensor:
        """conj of s2cnn's spectrum of `kernel` (scaling included) as [l, p*I, n*O] complex, as the product needs."""
        fi, fo, n_l = self.nfeature_in, self.nfeature_out, self.b_out
        ys = torch.mm(kernel.reshape(fi * fo, -1), self.k_spectrum)
        ys = torch.view_as_complex(ys.reshape(fi, fo, n_l, 2 * n_l, n_l + 1, 2)).permute(2, 3, 0, 4, 1)
        return ys.reshape(n_l, 2 * n_l * fi, (n_l + 1) * fo)

    def forward(self, x: torch.Tensor, with_roll: bool = False) -> torch.Tensor:
        """[B, I, 2b, 2b, 2b] -> [B, O, 2b', 2b', 2b']; with_roll: [2B, ...], the outputs for x and then for x
        rolled by one alpha sample (torch.roll(x, 1, dims=3)), without forming the rolled input."""
        b2 = 2 * self.b_in
        if not torch.jit.is_tracing() and (
            x.dim() != 5 or x.shape[1] != self.nfeature_in or x.shape[2] != b2 or x.shape[3] != b2 or x.shape[4] != b2
        ):
            raise ValueError(f"SO3Convolution expects [B, {self.nfeature_in}, {b2}, {b2}, {b2}], got {list(x.shape)}")
        n_l = self.b_out
        nb = x.shape[0]
        fi, fo = self.nfeature_in, self.nfeature_out
        if self.dense_in:
            slots = n_l * 2 * n_l * 2 * n_l
            coeff = torch.mm(x.reshape(nb * fi, b2 * b2 * b2), self.dense_analysis)  # [(B, I), (valid l, m, p, re/im)]
            full = x.new_zeros(nb * fi, slots, 2).index_copy_(1, self.dense_analysis_index, coeff.view(nb * fi, -1, 2))
            xh = torch.view_as_complex(full).view(nb, fi, n_l, 2 * n_l, 2 * n_l).permute(2, 3, 0, 4, 1)
        else:
            xh = _so3_analysis(x, self.e_alpha, self.e_gamma, self.w_analysis, self.mp_sign, n_l).permute(2, 0, 3, 1, 4)
        xh = xh.reshape(n_l, 2 * n_l * nb, 2 * n_l * fi)  # [l, m*B, p*I]
        ys = torch.view_as_complex(self.frozen_spectrum) if self.frozen else self.kernel_spectrum()
        z = torch.bmm(xh, ys)  # [l, m*B, n*O], complex
        z = _add_bias(z, self.frozen_bias if self.frozen else self.bias, nb, fo)
        if not self.dense_out:
            a_roll = self.a_synthesis_roll if with_roll else None
            return _so3_synthesis(z, self.d_synthesis, self.g_synthesis, self.a_synthesis, n_l, nb, fo, a_roll)
        bo2 = 2 * n_l
        zr = torch.view_as_real(z).view(n_l, 2 * n_l, nb, n_l + 1, fo, 2).permute(2, 4, 0, 1, 3, 5)
        zr = zr.reshape(nb * fo, n_l * 2 * n_l * (n_l + 1), 2).index_select(1, self.dense_synthesis_index)
        zr = zr.reshape(nb * fo, -1)  # [(B, O), (valid l, m, n, re/im)]
        if not with_roll:
            return torch.mm(zr, self.dense_synthesis[:, : bo2 * bo2 * bo2]).view(nb, fo, bo2, bo2, bo2)
        out = torch.mm(zr, self.dense_synthesis)
        return out.view(nb, fo, 2, bo2 * bo2 * bo2).permute(2, 0, 1, 3).reshape(2 * nb, fo, bo2, bo2, bo2)


def so3_integrate(x: torch.Tensor) -> torch.Tensor:
    """Integral of x [..., 2b, 2b, 2b] over SO(3) with the normalised Haar measure (s2cnn's so3_integrate)."""
    if x.dim() < 3 or not (x.shape[-1] == x.shape[-2] == x.shape[-3]) or x.shape[-1] % 2:
        raise ValueError(f"so3_integrate expects [..., 2b, 2b, 2b], got {list(x.shape)}")
    w = torch.as_tensor(quadrature_weights(x.shape[-1] // 2), dtype=x.dtype, device=x.device)
    return torch.einsum("...jac,j->...", x, w)


__all__ = ["S2Convolution", "SO3Convolution", "so3_integrate"]
