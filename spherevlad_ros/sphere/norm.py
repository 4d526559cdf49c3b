"""The encoder's conv + BatchNorm3d + ReLU block, with the training-mode BatchNorm and ReLU fused on CPU.

torch's CPU BatchNorm3d with batch statistics makes several strided passes per channel over [B, C, ...] tensors,
and the ReLU after it adds a pass each way. For the encoder's largest activation (22 x 8 x 32^3 floats, a training
tuple's conv1 output) the pair costs about 26 ms forward and backward, most of it outside arithmetic. The fused
function computes the same normalisation and gradients in a few contiguous, in-place passes (about half the time),
and updates the running statistics as BatchNorm3d does (momentum, unbiased variance, num_batches_tracked).
"""

import torch
from torch import nn

_CHUNKED_DOT = 1 << 16
"""Per-channel dot products of tensors with at least this many values per sample go one sample at a time, so each
product's temporary stays in cache."""


def _channel_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """sum over samples and positions of a * b for [B, C, S] tensors: [C]."""
    if a[0].numel() < _CHUNKED_DOT:
        return (a * b).sum((0, 2))
    out = torch.zeros(a.shape[1], dtype=a.dtype, device=a.device)
    for i in range(a.shape[0]):
        out += (a[i] * b[i]).sum(1)
    return out


class _BatchNormReLU(torch.autograd.Function):
    """relu(batch_norm(x)) with batch statistics; also returns the batch mean and (biased) variance."""

    @staticmethod
    def forward(ctx, x, weight, bias, eps: float):
        b, c = x.shape[0], x.shape[1]
        xv = x.reshape(b, c, -1)
        n = xv.shape[0] * xv.shape[2]
        mean = xv.sum((0, 2)) / n
        y = xv - mean.view(1, c, 1)
        var = _channel_dot(y, y) / n
        invstd = torch.rsqrt(var + eps)
        y.mul_((invstd * weight).view(1, c, 1)).add_(bias.view(1, c, 1)).relu_()
        ctx.save_for_backward(xv, y, mean, invstd, weight)
        ctx.mark_non_differentiable(mean, var)
        return y.view_as(x), mean, var

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad, _grad_mean, _grad_var):
        xv, y, mean, invstd, weight = ctx.saved_tensors
        b, c = xv.shape[0], xv.shape[1]
        n = xv.shape[0] * xv.shape[2]
        g = torch.ops.aten.threshold_backward(grad.reshape(b, c, -1), y, 0.0)  # the ReLU's mask
        sum_g = g.sum((0, 2))
        sum_g_xhat = invstd * (_channel_dot(g, xv) - mean * sum_g)
        scale = invstd * weight
        # dx = scale * (g - sum_g / n - xhat * sum_g_xhat / n), xhat = (x - mean) * invstd
        slope = scale * invstd * sum_g_xhat / n
        offset = slope * mean - scale * sum_g / n
        dx = g.mul_(scale.view(1, c, 1)).addcmul_(xv, slope.neg().view(1, c, 1)).add_(offset.view(1, c, 1))
        return dx.view(grad.shape), sum_g_xhat, sum_g, None


def batch_norm_relu(x: torch.Tensor, norm: nn.BatchNorm3d) -> torch.Tensor:
    """relu(norm(x)) for a BatchNorm3d in training mode with affine parameters and running statistics."""
    y, mean, var = _BatchNormReLU.apply(x, norm.weight, norm.bias, norm.eps)
    with torch.no_grad():
        assert norm.running_mean is not None and norm.running_var is not None and norm.num_batches_tracked is not None
        norm.num_batches_tracked.add_(1)
        momentum = norm.momentum if norm.momentum is not None else 1.0 / float(norm.num_batches_tracked)
        n = x.numel() // x.shape[1]
        norm.running_mean.mul_(1.0 - momentum).add_(mean, alpha=momentum)
        norm.running_var.mul_(1.0 - momentum).add_(var * (n / (n - 1)), alpha=momentum)
    return y


class ConvBlock(nn.Sequential):
    """(convolution, BatchNorm3d or Identity, ReLU) as nn.Sequential (same state_dict keys), whose `activate` applies
    the last two, fused in training on CPU."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.activate(self[0](x))

    def activate(self, y: torch.Tensor) -> torch.Tensor:
        """The block's normalisation and ReLU applied to a convolution output y."""
        if not torch.jit.is_scripting() and self._fusable(y):
            return self._fused(y)
        return self[2](self[1](y))

    @torch.jit.unused
    def _fusable(self, y: torch.Tensor) -> bool:
        norm = self[1]
        return (
            type(norm) is nn.BatchNorm3d
            and norm.training
            and norm.affine
            and norm.track_running_stats
            and type(self[2]) is nn.ReLU
            and y.device.type == "cpu"
            and y.dim() == 5
            and y.is_floating_point()
            and y.numel() > y.shape[1]
        )

    @torch.jit.unused
    def _fused(self, y: torch.Tensor) -> torch.Tensor:
        return batch_norm_relu(y, self[1])


__all__ = ["ConvBlock", "batch_norm_relu"]
