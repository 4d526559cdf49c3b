"""NetVLAD and self-attention: official initialisation and arithmetic (golden head from conv4 outputs)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from spherevlad_ros.model.attention import SpatialAttention, attention_channels
from spherevlad_ros.model.netvlad import NetVLAD


def official_vlad(layer: NetVLAD, x: torch.Tensor) -> torch.Tensor:
    """The official NetVLAD forward, written out with its broadcast residuals."""
    x = F.normalize(x, p=2, dim=1)
    n, c = x.shape[:2]
    soft_assign = F.softmax(layer.conv(x).view(n, layer.num_clusters, -1), dim=1)
    x_flatten = x.view(n, c, -1)
    residual = x_flatten.expand(layer.num_clusters, -1, -1, -1).permute(1, 0, 2, 3) - layer.centroids.expand(
        x_flatten.size(-1), -1, -1
    ).permute(1, 2, 0).unsqueeze(0)
    residual *= soft_assign.unsqueeze(2)
    vlad = F.normalize(residual.sum(dim=-1), p=2, dim=2).view(n, -1)
    return F.normalize(vlad, p=2, dim=1)


def test_netvlad_initialisation_and_parameters():
    torch.manual_seed(0)
    layer = NetVLAD(32, 16)
    assert set(layer.state_dict()) == {"centroids", "conv.weight", "conv.bias"}
    c = layer.centroids.detach()
    assert c.shape == (32, 16) and 0.0 <= c.min() and c.max() <= 1.0
    torch.testing.assert_close(layer.conv.weight.detach()[:, :, 0, 0], 200.0 * c)
    torch.testing.assert_close(layer.conv.bias.detach(), -100.0 * c.norm(dim=1))


def test_netvlad_matches_official_arithmetic_and_is_unit_length():
    torch.manual_seed(1)
    layer = NetVLAD(32, 16)
    with torch.no_grad():
        layer.conv.weight.normal_()
        layer.conv.bias.normal_()
        x = torch.randn(3, 16, 8, 64)
        out = layer(x)
        torch.testing.assert_close(out, official_vlad(layer, x), rtol=1e-5, atol=1e-6)
    assert out.shape == (3, 512)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(3))
    sa = layer.soft_assignments(x)
    assert sa.shape == (3, 32, 512)
    torch.testing.assert_close(sa.sum(dim=1), torch.ones(3, 512))


def test_attention_shapes_and_zero_gamma_is_identity():
    assert attention_channels(16) == 8 and attention_channels(64) == 128 and attention_channels(256) == 32
    layer = SpatialAttention(16)
    assert layer.query_conv.out_channels == 8 and layer.key_conv.out_channels == 8
    assert layer.value_conv.out_channels == 16 and layer.gamma.item() == 0.0
    x = torch.randn(2, 16, 8, 64)
    torch.testing.assert_close(layer(x), x)
    with torch.no_grad():
        layer.gamma.fill_(0.5)
    attention = layer.attention_map(x)
    assert attention.shape == (2, 512, 512)
    torch.testing.assert_close(attention.sum(-1), torch.ones(2, 512))
    # F' = F + gamma V A^T, no 1/sqrt(d) scaling
    q = layer.query_conv(x).flatten(2)
    k = layer.key_conv(x).flatten(2)
    v = layer.value_conv(x).flatten(2)
    expected = x + 0.5 * (v @ torch.softmax(q.transpose(1, 2) @ k, dim=-1).transpose(1, 2)).view_as(x)
    torch.testing.assert_close(layer(x), expected)


@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_attention_inference_path_equals_autograd_path(scale):
    # scale 3: scores up to 79, beyond the bound, so the inference path subtracts the column maxima as softmax does
    torch.manual_seed(3)
    layer = SpatialAttention(16)
    with torch.no_grad():
        layer.gamma.fill_(0.7)
    x = scale * torch.randn(3, 16, 8, 64)
    expected = layer(x)
    with torch.no_grad():
        got = layer(x)
        scripted = torch.jit.script(layer)(x)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5 * scale**2)
    torch.testing.assert_close(scripted, got)


@pytest.mark.parametrize("name", ["spherevlad", "spherevlad2"])
def test_head_reproduces_official_descriptors_from_conv4_outputs(golden_path, name):
    reference = torch.load(golden_path, weights_only=True)[name]
    state = reference["state_dict"]
    vlad = NetVLAD(32, 16)
    vlad.load_state_dict({k.removeprefix("vlad."): v for k, v in state.items() if k.startswith("vlad.")})
    x = reference["encoder_outputs"][3]
    x = F.normalize(x.reshape(x.size(0), 16, 8, 64), p=2, dim=1)
    with torch.no_grad():
        if name == "spherevlad2":
            attention = SpatialAttention(16)
            attention.load_state_dict(
                {k.removeprefix("attention."): v for k, v in state.items() if k.startswith("attention.")}
            )
            x = attention(x)
        out = vlad(x)
    expected = reference["descriptor"]
    assert ((out - expected).norm(dim=1) / expected.norm(dim=1)).max() < 1e-5
