"""Equality with s2cnn: the official SphereVLAD(++) conv blocks reproduce the reference outputs in ../shared."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from spherevlad_ros.sphere import official_conv_blocks

pytestmark = pytest.mark.shared


def _blocks(state_dict: dict[str, torch.Tensor]) -> torch.nn.ModuleList:
    blocks = official_conv_blocks(32)
    for i, block in enumerate(blocks):
        prefix = f"conv{i + 1}."
        block.load_state_dict({k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)})
    return blocks.eval()


@pytest.mark.parametrize("net", ["spherevlad", "spherevlad2"])
def test_conv_blocks_reproduce_official_outputs(golden_path: Path, net: str) -> None:
    golden = torch.load(golden_path, weights_only=True)
    ref = golden[net]["encoder_outputs"]
    blocks = _blocks(golden[net]["state_dict"])
    x = golden["input"]
    assert x.dtype == torch.float32
    with torch.no_grad():
        chained = x
        for i, block in enumerate(blocks):
            # Block by block from the reference input of that block, and chained from the network input.
            single = block(x if i == 0 else ref[i - 1])
            chained = block(chained)
            assert single.shape == ref[i].shape
            assert float((single - ref[i]).norm() / ref[i].norm()) < 1e-4
            assert float((chained - ref[i]).norm() / ref[i].norm()) < 1e-4
            assert float((single - ref[i]).abs().max() / ref[i].abs().max()) < 1e-4
