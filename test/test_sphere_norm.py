"""The fused training-mode BatchNorm3d + ReLU of the encoder blocks against torch's."""

import copy

import pytest
import torch
from torch import nn

from spherevlad_ros.sphere.norm import ConvBlock, batch_norm_relu

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")


def _pair(channels: int) -> tuple[nn.BatchNorm3d, nn.BatchNorm3d]:
    torch.manual_seed(0)
    norm = nn.BatchNorm3d(channels).train()
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.uniform_(-0.5, 0.5)
        norm.running_mean.uniform_(-1.0, 1.0)
    return norm, copy.deepcopy(norm)


@pytest.mark.parametrize(("shape", "momentum"), [((3, 4, 16, 16, 16), 0.1), ((2, 8, 48, 48, 48), None)])
def test_fused_batch_norm_relu_matches_torch_values_gradients_and_running_statistics(shape, momentum) -> None:
    norm, reference = _pair(shape[1])
    norm.momentum = reference.momentum = momentum
    x = (torch.randn(shape, dtype=torch.float64) * 2.0 + 0.7).requires_grad_()
    x_ref = x.detach().clone().requires_grad_()
    grad = torch.randn(shape, dtype=torch.float64)
    norm.double()
    reference.double()
    for _ in range(2):  # twice: the running statistics' second update, and num_batches_tracked
        y = batch_norm_relu(x, norm)
        y_ref = torch.relu(reference(x_ref))
        y.backward(grad)
        y_ref.backward(grad)
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(x.grad, x_ref.grad, rtol=1e-9, atol=1e-12)
    for name in ("weight", "bias"):
        torch.testing.assert_close(getattr(norm, name).grad, getattr(reference, name).grad, rtol=1e-9, atol=1e-12)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(norm, name), getattr(reference, name), rtol=1e-10, atol=1e-12)


def test_conv_block_fuses_only_in_training_and_keeps_sequential_keys() -> None:
    conv = nn.Conv3d(2, 4, 1)  # any module stands in for the spherical convolution
    block = ConvBlock(conv, nn.BatchNorm3d(4), nn.ReLU(inplace=True))
    plain = nn.Sequential(copy.deepcopy(conv), nn.BatchNorm3d(4), nn.ReLU(inplace=True))
    plain.load_state_dict(block.state_dict())
    assert list(block.state_dict()) == list(plain.state_dict())
    x = torch.randn(3, 2, 6, 6, 6)
    torch.testing.assert_close(block(x), plain(x), rtol=1e-5, atol=1e-6)  # training: fused against torch's
    assert block._fusable(torch.randn(3, 4, 6, 6, 6))
    block.eval()
    plain.eval()
    assert not block._fusable(torch.randn(3, 4, 6, 6, 6))
    torch.testing.assert_close(block(x), plain(x))
    scripted = torch.jit.script(block)  # the model files script eval-mode blocks
    torch.testing.assert_close(scripted(x), plain(x))
