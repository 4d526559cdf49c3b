"""Spatial self-attention of SphereVLAD++ (SAGAN style, as the official `Spatial_Attn`).

F' = F + gamma * V softmax(Q^T K)^T with 1x1 convolutions Q, K, V; no 1/sqrt(d) scaling; gamma starts at 0
so an untrained block is the identity.
"""

from __future__ import annotations

import torch
from torch import nn


def attention_channels(in_dim: int) -> int:
    """Query/key width the official code picks: in_dim/2 for 16, 2*in_dim for 64, else in_dim/8."""
    if in_dim == 16:
        return in_dim // 2
    if in_dim == 64:
        return in_dim * 2
    return max(in_dim // 8, 1)


class SpatialAttention(nn.Module):
    """Self-attention over the H*W positions of [B, C, H, W] features; parameters as the official layer."""

    def __init__(self, in_dim: int = 16):
        super().__init__()
        qk = attention_channels(in_dim)
        self.query_conv = nn.Conv2d(in_dim, qk, kernel_size=1)
        self.key_conv = nn.Conv2d(in_dim, qk, kernel_size=1)
        self.value_conv = nn.Conv2d(in_dim, in_dim, kernel_size=1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def attention_map(self, x: torch.Tensor) -> torch.Tensor:
        """Attention weights [B, N, N] (row i: how position i attends to every position j)."""
        b, _, h, w = x.shape
        query = self.query_conv(x).view(b, -1, h * w).permute(0, 2, 1)
        key = self.key_conv(x).view(b, -1, h * w)
        return torch.softmax(torch.bmm(query, key), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] -> [B, C, H, W] (the official layer also returns the map; use `attention_map` for it).

        Computed one sample at a time, so each N x N map stays in the CPU's cache between its passes.
        """
        if not torch.is_grad_enabled():
            return self._infer(x)
        b, c, h, w = x.shape
        query = self.query_conv(x).view(b, -1, h * w).permute(0, 2, 1)
        key = self.key_conv(x).view(b, -1, h * w)
        value = self.value_conv(x).view(b, -1, h * w)
        # unbind / stack: the backward of indexing x[i] is a zero tensor of x's full size per sample
        qs, ks, vs = query.unbind(0), key.unbind(0), value.unbind(0)
        outs: list[torch.Tensor] = []
        for i in range(b):
            outs.append(torch.mm(vs[i], torch.softmax(torch.mm(qs[i], ks[i]), dim=-1).t()))
        return self.gamma * torch.stack(outs).view(b, c, h, w) + x

    def _infer(self, x: torch.Tensor) -> torch.Tensor:
        """The forward without autograd, the same softmax in fewer passes over the N x N maps.

        The three 1x1 convolutions are one matmul, which also emits a row of ones after V. The transposed maps
        S^T = K^T Q are formed for a block of queries of all samples at once, exponentiated in place, and V's
        product (its extra row: the column sums) is divided by the sums afterwards, so a block is written once
        and read once while it is in the CPU's cache. The query is scaled by log2(e) so the map is raised with
        exp2, which is cheaper than exp on CPU (2^(S log2 e) = e^S). exp2 is applied without the column maximum
        when |S| log2(e) <= max ||q|| max ||k|| stays below 86 for every sample (no float32 overflow or
        underflow to zero): the same weights, one pass fewer.
        """
        b, c, h, w = x.shape
        n = h * w
        qk = self.query_conv.weight.size(0)
        log2_e = 1.4426950408889634
        weight = self.query_conv.weight.flatten(1) * log2_e
        ones_row = torch.zeros_like(weight[:1])
        weight = torch.cat([weight, self.key_conv.weight.flatten(1), self.value_conv.weight.flatten(1), ones_row], 0)
        bq, bk, bv = self.query_conv.bias, self.key_conv.bias, self.value_conv.bias
        assert bq is not None and bk is not None and bv is not None  # the layer's convolutions have biases
        bias = torch.cat([bq * log2_e, bk, bv, torch.ones_like(self.gamma)])
        qkv = torch.matmul(weight, x.reshape(b, c, n)).add_(bias.view(1, -1, 1))  # [B, (q, k, v, 1), N]
        squares = qkv[:, : 2 * qk].square()
        bound = (squares[:, :qk].sum(1).amax(1) * squares[:, qk:].sum(1).amax(1)).sqrt()
        shift = not bool((bound < 86.0).all())
        query, key_t, value = qkv[:, :qk], qkv[:, qk : 2 * qk].transpose(1, 2), qkv[:, 2 * qk :]
        out = x.new_empty(b, c, n)
        # 128 queries a block: a block of maps is 256 kB per sample; buffers reused, as fresh ones cost page faults
        block = min(n, 128)
        scores = x.new_empty(b, n, block)
        product = x.new_empty(b, c + 1, block)
        for j in range(0, n, block):
            k = min(block, n - j)
            s = scores[:, :, :k]
            torch.bmm(key_t, query[:, :, j : j + k], out=s)
            if shift:
                s.sub_(s.amax(1, keepdim=True))
            p = product[:, :, :k]
            torch.bmm(value, s.exp2_(), out=p)  # [B, C + 1, k]: V exp(S^T), then the column sums
            torch.div(p[:, :c], p[:, c:], out=out[:, :, j : j + k])
        return out.view(b, c, h, w).mul_(self.gamma).add_(x)
