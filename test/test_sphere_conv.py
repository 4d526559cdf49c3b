"""S2 / SO(3) convolutions: agreement with the reference transforms, equivariance, gradients, parameters."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from spherevlad_ros.sphere import (
    S2Convolution,
    SO3Convolution,
    fold_batch_norm,
    inference_blocks,
    official_conv_blocks,
    s2_fft,
    s2_near_identity_grid,
    so3_fft,
    so3_ifft,
    so3_integrate,
    so3_near_identity_grid,
    soft_alphas,
    soft_betas,
)
from spherevlad_ros.sphere.fourier import s2_kernel_matrix, s2_spectral_conv, so3_kernel_matrix, so3_spectral_conv


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def _reference_s2(conv: S2Convolution, x: torch.Tensor) -> torch.Tensor:
    """The s2cnn pipeline written with the readable dense transforms: rft of the kernel, s2_mm, so3 ifft."""
    k = torch.as_tensor(s2_kernel_matrix(conv.b_out, conv.grid, conv.scaling))
    khat = torch.einsum("iog,gln->ioln", conv.kernel.detach().to(k.dtype), k)
    z = s2_spectral_conv(s2_fft(x, conv.b_out), khat)
    return so3_ifft(z).real + conv.bias.detach()


def _reference_so3(conv: SO3Convolution, x: torch.Tensor) -> torch.Tensor:
    k = torch.as_tensor(so3_kernel_matrix(conv.b_out, conv.grid, conv.scaling))
    khat = torch.einsum("iog,glnp->iolnp", conv.kernel.detach().to(k.dtype), k)
    z = so3_spectral_conv(so3_fft(x, conv.b_out), khat)
    return so3_ifft(z).real + conv.bias.detach()


def _with_bias(conv: torch.nn.Module, seed: int) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        conv.bias.copy_(torch.randn(conv.bias.shape, generator=g))
    return conv


@pytest.mark.parametrize(("fi", "fo", "b_in", "b_out"), [(2, 3, 6, 4), (1, 2, 5, 5), (3, 1, 8, 2), (1, 8, 32, 16)])
def test_s2_convolution_equals_reference_pipeline(fi: int, fo: int, b_in: int, b_out: int) -> None:
    torch.manual_seed(0)
    conv = _with_bias(S2Convolution(fi, fo, b_in, b_out, s2_near_identity_grid()), 1).double()
    x = torch.randn(2, fi, 2 * b_in, 2 * b_in, dtype=torch.float64)
    with torch.no_grad():
        y = conv(x)
    assert y.shape == (2, fo, 2 * b_out, 2 * b_out, 2 * b_out)
    assert _rel(y, _reference_s2(conv, x)) < 1e-11


@pytest.mark.parametrize(("fi", "fo", "b_in", "b_out"), [(2, 3, 5, 3), (3, 2, 4, 4), (1, 1, 6, 1), (8, 8, 16, 8)])
def test_so3_convolution_equals_reference_pipeline(fi: int, fo: int, b_in: int, b_out: int) -> None:
    torch.manual_seed(0)
    conv = _with_bias(SO3Convolution(fi, fo, b_in, b_out, so3_near_identity_grid(n_alpha=4, n_beta=2)), 2).double()
    x = torch.randn(2, fi, 2 * b_in, 2 * b_in, 2 * b_in, dtype=torch.float64)
    with torch.no_grad():
        y = conv(x)
    assert y.shape == (2, fo, 2 * b_out, 2 * b_out, 2 * b_out)
    assert _rel(y, _reference_so3(conv, x)) < 1e-11


def test_parameters_match_s2cnn() -> None:
    grid = s2_near_identity_grid()
    conv = S2Convolution(3, 5, 16, 8, grid)
    assert list(conv.state_dict()) == ["kernel", "bias"]  # constants are non-persistent buffers
    assert conv.kernel.shape == (3, 5, len(grid)) and conv.bias.shape == (1, 5, 1, 1, 1)
    assert float(conv.kernel.detach().abs().max()) <= 1.0 and not conv.bias.detach().any()
    assert conv.scaling == pytest.approx(1 / math.sqrt(len(grid) * 3 * 8**4 / 16**2))
    conv3 = SO3Convolution(4, 2, 8, 6, so3_near_identity_grid())
    assert list(conv3.state_dict()) == ["kernel", "bias"]
    assert conv3.scaling == pytest.approx(1 / math.sqrt(192 * 4 * 6**3 / 8**3))


def test_float32_matches_float64_and_dtype_moves_buffers() -> None:
    torch.manual_seed(0)
    conv = _with_bias(SO3Convolution(2, 2, 6, 4, so3_near_identity_grid()), 3)
    x = torch.randn(1, 2, 12, 12, 12)
    with torch.no_grad():
        y32 = conv(x)
        y64 = conv.double()(x.double())
    assert y32.dtype == torch.float32 and y64.dtype == torch.float64
    assert all(b.dtype == (torch.float64 if b.is_floating_point() else torch.long) for b in conv.buffers())
    assert _rel(y32.double(), y64) < 1e-5


@pytest.mark.parametrize("shift", [2, 5])
def test_exact_equivariance_for_pole_rotations(shift: int) -> None:
    # Rotating the input about the pole by `shift` output-grid steps (2 * shift input steps) shifts the output.
    torch.manual_seed(0)
    s2 = _with_bias(S2Convolution(2, 3, 8, 4, s2_near_identity_grid()), 4).double()
    so3 = _with_bias(SO3Convolution(3, 2, 4, 4, so3_near_identity_grid()), 5).double()
    x = torch.randn(1, 2, 16, 16, dtype=torch.float64)
    with torch.no_grad():
        y = s2(x)
        y_rot = s2(torch.roll(x, 2 * shift, dims=-1))
        assert _rel(y_rot, torch.roll(y, shift, dims=-2)) < 1e-12
        h = so3(y)
        assert _rel(so3(torch.roll(y, shift, dims=-2)), torch.roll(h, shift, dims=-2)) < 1e-12


def _bumps(b: int, rot: Rotation) -> torch.Tensor:
    """Smooth, nearly band-limited signal on the SOFT grid: a sum of von Mises bumps, rotated by `rot`."""
    rng = np.random.default_rng(0)
    u = rng.normal(size=(5, 3))
    u = (u / np.linalg.norm(u, axis=1, keepdims=True)) @ rot.as_matrix().T
    be, al = np.meshgrid(soft_betas(b), soft_alphas(b), indexing="ij")
    pts = np.stack([np.sin(be) * np.cos(al), np.sin(be) * np.sin(al), np.cos(be)], -1)
    return torch.tensor(np.exp(3.0 * (pts @ u.T)) @ rng.normal(size=5))[None, None]


def test_approximate_equivariance_for_arbitrary_rotations() -> None:
    # For out = conv(f), rotating f by R rotates out on the left: its SO(3) spectrum mixes only over m, so the
    # power summed over m is invariant per (l, n). Input bumps are not exactly band-limited: measured error ~5e-9.
    torch.manual_seed(0)
    rot = Rotation.from_euler("ZYZ", [0.7, 1.1, -0.4])
    s2 = _with_bias(S2Convolution(1, 3, 16, 8, s2_near_identity_grid()), 6).double()
    so3 = _with_bias(SO3Convolution(3, 2, 8, 6, so3_near_identity_grid()), 7).double()
    f0, f1 = _bumps(16, Rotation.identity()), _bumps(16, rot)
    with torch.no_grad():
        o0, o1 = s2(f0), s2(f1)
        p0, p1 = (so3_fft(o0).abs() ** 2).sum(-2), (so3_fft(o1).abs() ** 2).sum(-2)
        assert _rel(p1, p0) < 1e-6
        # Summing over n instead is not invariant: the check above is not vacuous.
        assert _rel((so3_fft(o1).abs() ** 2).sum(-1), (so3_fft(o0).abs() ** 2).sum(-1)) > 1e-2
        # Invariant features after two layers with ReLU: equal up to sampling error (measured ~1e-3).
        i0 = so3_integrate(torch.relu(so3(torch.relu(o0))))
        i1 = so3_integrate(torch.relu(so3(torch.relu(o1))))
    assert _rel(i1, i0) < 1e-2


def test_gradcheck_float64() -> None:
    torch.manual_seed(0)
    s2 = S2Convolution(2, 2, 3, 2, s2_near_identity_grid(n_alpha=3, n_beta=1)).double()
    so3 = SO3Convolution(2, 1, 2, 2, so3_near_identity_grid(n_alpha=2, n_beta=1, n_gamma=2)).double()
    x = torch.randn(1, 2, 6, 6, dtype=torch.float64, requires_grad=True)

    def run(x: torch.Tensor, k1: torch.Tensor, b1: torch.Tensor, k2: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
        h = torch.func.functional_call(s2, {"kernel": k1, "bias": b1}, (x,))
        return torch.func.functional_call(so3, {"kernel": k2, "bias": b2}, (h,))

    params = [p.detach().clone().requires_grad_(True) for p in (s2.kernel, s2.bias, so3.kernel, so3.bias)]
    for p in params[1::2]:
        p.data.normal_()
    assert torch.autograd.gradcheck(run, (x, *params), eps=1e-6, atol=1e-8, rtol=1e-6, fast_mode=True)


def test_training_step_updates_parameters() -> None:
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        S2Convolution(1, 4, 8, 4, s2_near_identity_grid()),
        torch.nn.ReLU(),
        SO3Convolution(4, 2, 4, 2, so3_near_identity_grid()),
    )
    x = torch.randn(3, 1, 16, 16)
    loss = net(x).square().mean()
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0 for p in net.parameters())


def test_bad_arguments_are_rejected() -> None:
    with pytest.raises(ValueError, match="b_out"):
        S2Convolution(1, 1, 4, 8, s2_near_identity_grid())
    with pytest.raises(ValueError, match="beta, alpha"):
        S2Convolution(1, 1, 4, 2, so3_near_identity_grid())
    with pytest.raises(ValueError, match="triples"):
        SO3Convolution(1, 1, 4, 2, s2_near_identity_grid())
    with pytest.raises(ValueError, match="positive integer"):
        SO3Convolution(1, 1, 0, 2, so3_near_identity_grid())
    conv = S2Convolution(2, 1, 4, 2, s2_near_identity_grid())
    with pytest.raises(ValueError, match=r"\[B, 2, 8, 8\]"):
        conv(torch.zeros(1, 1, 8, 8))
    with pytest.raises(ValueError, match="SO3Convolution expects"):
        SO3Convolution(1, 1, 4, 2, so3_near_identity_grid())(torch.zeros(1, 1, 8, 8, 6))


def test_inference_blocks_fold_batch_norm_and_cache_spectra() -> None:
    torch.manual_seed(0)
    blocks = official_conv_blocks(8).double()
    with torch.no_grad():
        for m in blocks.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
            elif isinstance(m, S2Convolution | SO3Convolution):
                m.bias.uniform_(-0.5, 0.5)
    blocks.eval()
    fast = inference_blocks(blocks)
    assert all(not any(isinstance(m, torch.nn.BatchNorm3d) for m in b) and b[0].frozen for b in fast)
    x = torch.randn(2, 1, 16, 16, dtype=torch.float64)
    with torch.no_grad():
        ref, out = x, x
        for b, f in zip(blocks, fast, strict=True):
            ref, out = b(ref), f(out)
    assert _rel(out, ref) < 1e-10
    conv = fast[1][0]
    assert list(conv.state_dict()) == ["kernel", "bias"]
    conv.train()
    assert not conv.frozen  # training never uses a stale spectrum
    conv.eval().freeze().load_state_dict(blocks[1][0].state_dict())
    assert not conv.frozen
    with pytest.raises(ValueError, match="features"):
        fold_batch_norm(blocks[0][0], torch.nn.BatchNorm3d(3))


@pytest.mark.parametrize(("momentum", "affine"), [(0.1, True), (None, False)])
def test_s2_block_training_batch_norm_from_the_gemm_factor_equals_batch_norm(
    momentum: float | None, affine: bool
) -> None:
    torch.manual_seed(0)
    block = official_conv_blocks(8)[0].double().train()
    block[1] = torch.nn.BatchNorm3d(8, momentum=momentum, affine=affine).double()
    with torch.no_grad():
        block[0].bias.uniform_(-0.5, 0.5)
        if affine:
            block[1].weight.uniform_(0.5, 1.5)
            block[1].bias.uniform_(-0.3, 0.3)
    assert block._fused()
    reference = torch.nn.Sequential(*[copy.deepcopy(m) for m in block])  # conv, BatchNorm3d, ReLU one by one
    for step in range(2):
        x = torch.randn(3, 1, 16, 16, dtype=torch.float64, requires_grad=True)
        x_ref = x.detach().clone().requires_grad_()
        out, ref = block(x), reference(x_ref)
        assert _rel(out, ref) < 1e-12
        weights = torch.randn_like(ref)
        (out * weights).sum().backward()
        (ref * weights).sum().backward()
        assert _rel(x.grad, x_ref.grad) < 1e-12
        for (name, p), q in zip(block.named_parameters(), reference.parameters(), strict=True):
            scale = max(float(q.grad.abs().max()), 1.0)  # the conv bias's true gradient is 0 (BatchNorm removes it)
            assert float((p.grad - q.grad).abs().max()) < 1e-10 * scale, (name, step)
        for name in ("running_mean", "running_var", "num_batches_tracked"):
            assert torch.allclose(getattr(block[1], name), getattr(reference[1], name), rtol=1e-12, atol=1e-14), name
    with torch.no_grad():  # without autograd too (a descriptor cache's refresh), as one GEMM per panorama
        x = torch.randn(3, 1, 16, 16, dtype=torch.float64)
        assert _rel(block(x), reference(x)) < 1e-12
        assert torch.allclose(block[1].running_var, reference[1].running_var, rtol=1e-12, atol=1e-14)
        block.eval()  # evaluation takes the plain path
        reference.eval()
        assert not block._fused()
        x = torch.randn(2, 1, 16, 16, dtype=torch.float64)
        assert _rel(block(x), reference(x)) < 1e-12


def test_so3_convolution_with_roll_equals_the_rolled_input() -> None:
    torch.manual_seed(0)
    conv = _with_bias(SO3Convolution(3, 2, 6, 4, so3_near_identity_grid()), 2)
    x = torch.randn(2, 3, 12, 12, 12)
    with torch.no_grad():
        both = conv(x, True)
        expected = torch.cat([conv(x), conv(torch.roll(x, 1, dims=3))])
    assert both.shape == (4, 2, 8, 8, 8)
    assert _rel(both, expected) < 1e-5


def test_layer_constants_hold_no_denormal_floats() -> None:
    """Wigner-d values near the poles underflow to denormals, which CPUs multiply 10-100x slower."""
    from spherevlad_ros.model import build_model

    net = build_model("spherevlad++", variant="invariant").eval().for_inference()
    smallest_normal = torch.finfo(torch.float32).tiny
    for name, buf in net.named_buffers():
        if buf.is_floating_point():
            assert not ((buf != 0) & (buf.abs() < smallest_normal)).any(), name
