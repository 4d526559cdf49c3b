"""Export of the spherical encoder: TorchScript script / trace and torch.export, reloaded in a fresh process."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import pytest
import torch

from spherevlad_ros.sphere import inference_blocks, official_conv_blocks


def _encoder(bandwidth: int = 8) -> torch.nn.Sequential:
    torch.manual_seed(0)
    enc = torch.nn.Sequential(*official_conv_blocks(bandwidth))
    with torch.no_grad():
        for m in enc.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 2.0)
            elif hasattr(m, "bias") and m.bias is not None:
                m.bias.uniform_(-0.5, 0.5)
    return enc.eval()


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Scripted, traced and exported (dynamic batch) encoders plus reference inputs / outputs, saved to disk."""
    out = tmp_path_factory.mktemp("sphere_export")
    enc = _encoder()
    x, x5 = torch.randn(3, 1, 16, 16), torch.randn(5, 1, 16, 16)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated upstream, still supported
        torch.jit.script(enc).save(str(out / "script.pt"))
        torch.jit.trace(enc, x).save(str(out / "trace.pt"))
        io = {"x": x, "ref": enc(x), "x5": x5, "ref5": enc(x5), "ref5_head": enc[:2](x5)}
    # One S2 and one SO(3) block keep the (slow) export short.
    program = torch.export.export(enc[:2], (x,), dynamic_shapes=({0: torch.export.Dim("batch", min=1, max=4096)},))
    torch.export.save(program, out / "program.pt2")
    torch.save(io, out / "io.pt")
    return out


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_script_and_trace_match_eager() -> None:
    enc = _encoder()
    x = torch.randn(2, 1, 16, 16)
    with torch.no_grad():
        ref = enc(x)
        assert torch.equal(torch.jit.script(enc)(x), ref)
        # a trace records the autograd branch of S2Convolution (one GEMM for the batch instead of one per
        # panorama): the same sums in another blocking, equal to float rounding (bit-equal on some CPUs only)
        torch.testing.assert_close(torch.jit.trace(enc, x)(x), ref, rtol=1e-6, atol=1e-6)
        # The inference form (BatchNorm folded, kernel spectra cached) scripts too.
        fast = torch.jit.script(torch.nn.Sequential(*inference_blocks(enc)))
        assert torch.allclose(fast(x), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.filterwarnings("ignore:No complete tensor found:UserWarning")
def test_reload_in_fresh_process(artifacts: Path) -> None:
    # A new interpreter that never imports spherevlad_ros: the files alone carry the model.
    code = f"""
        import sys, torch
        d = {str(artifacts)!r}
        io = torch.load(d + "/io.pt")
        close = lambda a, b: torch.allclose(a, b, rtol=1e-5, atol=1e-6)
        with torch.no_grad():
            for name in ("script.pt", "trace.pt"):
                m = torch.jit.load(d + "/" + name)
                assert close(m(io["x"]), io["ref"]), name
                assert close(m(io["x5"]), io["ref5"]), name + " at another batch size"
            program = torch.export.load(d + "/program.pt2")
            assert close(program.module()(io["x5"]), io["ref5_head"]), "torch.export"
        assert "spherevlad_ros" not in sys.modules
        """
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]


def test_state_dict_has_only_official_keys() -> None:
    keys = set(_encoder(16).state_dict())
    official = {"kernel", "bias", "weight", "running_mean", "running_var", "num_batches_tracked"}
    assert {k.split(".")[-1] for k in keys} <= official
    assert "0.0.kernel" in keys and "3.0.bias" in keys
