"""SphereVLAD(++) networks: official state_dict layout and the official reference descriptors."""

from __future__ import annotations

import pytest
import torch

from spherevlad_ros.model import build_model, export_model, load_model
from spherevlad_ros.model.network import SphereVLADNet, from_official_state_dict

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
OFFICIAL = [("spherevlad", "spherevlad"), ("spherevlad2", "spherevlad++")]


def relative_error(out: torch.Tensor, expected: torch.Tensor) -> float:
    return float(((out - expected).norm(dim=1) / expected.norm(dim=1)).max())


def test_structure_and_output():
    net = build_model("spherevlad++", 16).eval()
    for name in ("conv1", "conv2", "conv3", "conv4"):
        block = getattr(net, name)
        assert isinstance(block[1], torch.nn.BatchNorm3d) and isinstance(block[2], torch.nn.ReLU)
    assert net.attention.gamma.item() == 0.0
    with torch.no_grad():
        out = net(torch.rand(3, 1, 32, 32) * 2 - 1)
    assert out.shape == (3, 512)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(3))
    assert net.soft_assignments(torch.zeros(2, 1, 32, 32)).shape == (2, 32, 4**3)


def test_variants():
    plain = build_model("spherevlad", 16)
    assert isinstance(plain.attention, torch.nn.Identity) and not plain.use_attention
    assert not any(k.startswith("attention.") for k in plain.state_dict())
    assert build_model("spherevlad", 16, attention=True).use_attention
    no_bn = build_model("spherevlad++", 16, batch_norm=False)
    assert not any(k.startswith("conv1.1.") for k in no_bn.state_dict())
    assert isinstance(no_bn, SphereVLADNet)
    with pytest.raises(ValueError, match="unknown model"):
        build_model("netvlad")
    with pytest.raises(ValueError, match="multiple of 8"):
        build_model("spherevlad++", 12)


@pytest.mark.parametrize(("official", "name"), OFFICIAL)
def test_state_dict_keys_and_shapes_equal_official(golden_path, official, name):
    state = torch.load(golden_path, weights_only=True)[official]["state_dict"]
    ours = build_model(name).state_dict()
    assert list(ours) == list(state)
    assert {k: tuple(v.shape) for k, v in ours.items()} == {k: tuple(v.shape) for k, v in state.items()}


@pytest.mark.parametrize(("official", "name"), OFFICIAL)
def test_reproduces_official_descriptors(golden_path, tmp_path, official, name):
    golden = torch.load(golden_path, weights_only=True)
    reference = golden[official]
    net = build_model(name).eval()
    net.load_state_dict(reference["state_dict"])
    with torch.no_grad():
        out = net(golden["input"])
    assert relative_error(out, reference["descriptor"]) < 1e-4
    export_model(net, tmp_path / "official.pt", name=name, training={"data": "official reference weights"})
    loaded = load_model(tmp_path / "official.pt", device="cpu")
    assert relative_error(loaded.encode_panoramas(golden["input"]), reference["descriptor"]) < 1e-4


def test_from_official_checkpoint_formats(golden_path):
    golden = torch.load(golden_path, weights_only=True)
    state = golden["spherevlad2"]["state_dict"]
    wrapped = {"state_dict": {f"module.{k}": v for k, v in state.items()}, "epoch": 3}
    net = from_official_state_dict(wrapped)
    assert net.use_attention and not net.training
    plain = from_official_state_dict(golden["spherevlad"]["state_dict"])
    assert not plain.use_attention
    with torch.no_grad():
        out = plain(golden["input"])
    assert relative_error(out, golden["spherevlad"]["descriptor"]) < 1e-4
    with pytest.raises(ValueError, match="not an official"):
        from_official_state_dict(state, name="spherevlad")
