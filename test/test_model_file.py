"""TorchScript model files: round trip in a fresh process, metadata checks, clear errors on bad files."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from spherevlad_ros.errors import ModelFileError, PointCloudError
from spherevlad_ros.model import (
    ProjectionConfig,
    build_model,
    default_model_path,
    export_model,
    export_untrained_model,
    load_model,
    rescript_model,
    resolve_device,
)
from spherevlad_ros.model.model_file import METADATA_FILE

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
BANDWIDTH = 16  # small and fast; the file format does not depend on it


def cloud(seed: int, n: int = 4000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-40.0, 40.0, size=(n, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "spherevlad++.pt"
    export_untrained_model(path, "spherevlad++", seed=3, bandwidth=BANDWIDTH)
    return path


@pytest.fixture(scope="module")
def loaded(model_path):
    return load_model(model_path, device="cpu")


def resave(src: Path, dst: Path, metadata: str | None) -> Path:
    """Copy a model file, replacing (or dropping, when None) its metadata."""
    module = torch.jit.load(str(src))
    extra = {} if metadata is None else {METADATA_FILE: metadata}
    torch.jit.save(module, str(dst), _extra_files=extra)
    return dst


def test_metadata_contents(loaded, model_path):
    md = loaded.metadata
    assert md["name"] == "spherevlad++" and md["bandwidth"] == BANDWIDTH and md["radius"] == 50.0
    assert md["normalisation"] == "official" and md["descriptor_dim"] == 512
    assert md["training"]["seed"] == 3 and "command" in md["training"] and "data" in md["training"]
    assert md["version"] and len(md["weights_sha256"]) == 64
    assert loaded.sha256 == md["weights_sha256"] and loaded.name == "spherevlad++" and loaded.dim == 512
    with zipfile.ZipFile(model_path) as archive:
        assert any(name.endswith(f"extra/{METADATA_FILE}") for name in archive.namelist())


def test_export_matches_eager_model_and_is_reproducible(tmp_path, loaded):
    torch.manual_seed(3)
    net = build_model("spherevlad++", BANDWIDTH).eval()
    config = ProjectionConfig(bandwidth=BANDWIDTH)
    from spherevlad_ros.model.projection import project_numpy

    clouds = [cloud(0), cloud(1)]
    panoramas = torch.from_numpy(np.stack([project_numpy(c, config) for c in clouds])).unsqueeze(1)
    with torch.no_grad():
        eager = net(panoramas).numpy()
    # the file's network has its BatchNorm folded into the convolutions: equal to float rounding of the unit vector
    np.testing.assert_allclose(loaded.encode_batch(clouds), eager, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(loaded.encode_points(clouds[0]), eager[0], rtol=1e-5, atol=1e-5)
    again = export_untrained_model(tmp_path / "again.pt", "spherevlad++", seed=3, bandwidth=BANDWIDTH)
    assert again["weights_sha256"] == loaded.sha256
    other = export_untrained_model(tmp_path / "other.pt", "spherevlad++", seed=4, bandwidth=BANDWIDTH)
    assert other["weights_sha256"] != loaded.sha256


def test_rescript_keeps_weights_record_and_descriptors(tmp_path, model_path, loaded):
    out = tmp_path / "rescripted.pt"
    meta = rescript_model(model_path, out)
    again = load_model(out, device="cpu")
    assert meta["weights_sha256"] == loaded.metadata["weights_sha256"] == again.metadata["weights_sha256"]
    assert again.metadata["training"] == loaded.metadata["training"]
    for key in ("name", "variant", "bandwidth", "radius", "voxel", "subcolumns", "canonical_yaw"):
        assert again.metadata[key] == loaded.metadata[key], key
    for seed in range(3):
        assert np.allclose(again.encode_points(cloud(seed)), loaded.encode_points(cloud(seed)), atol=1e-5)


def test_encode_api(loaded):
    points = cloud(5)
    d = loaded.encode_points(points)
    assert d.dtype == np.float32 and d.shape == (512,) and abs(np.linalg.norm(d) - 1.0) < 1e-5
    batch = loaded.encode_batch([points, cloud(6), points])
    assert batch.shape == (3, 512) and batch.dtype == np.float32
    np.testing.assert_allclose(batch[0], d, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batch[2], d, rtol=1e-5, atol=1e-6)
    assert loaded.encode_batch([]).shape == (0, 512)
    panorama = loaded.project(points)
    assert panorama.shape == (2 * BANDWIDTH, 2 * BANDWIDTH)
    out = loaded.encode_panoramas(torch.from_numpy(panorama)[None, None])
    np.testing.assert_allclose(out.numpy()[0], d, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError):
        loaded.encode_panoramas(torch.zeros(1, 1, 64, 64))
    with pytest.raises(PointCloudError):
        loaded.encode_points(np.zeros((10, 2), np.float32))


def test_empty_and_out_of_range_clouds_have_the_all_minus_one_descriptor(loaded):
    empty = loaded.encode_points(np.zeros((0, 3), np.float32))
    far = loaded.encode_points(np.full((10, 3), 100.0, np.float32))
    size = 2 * BANDWIDTH
    minus_one = loaded.encode_panoramas(-torch.ones(1, 1, size, size)).numpy()[0]
    np.testing.assert_array_equal(empty, far)
    np.testing.assert_allclose(empty, minus_one, rtol=1e-6, atol=1e-7)
    assert np.isfinite(empty).all() and abs(np.linalg.norm(empty) - 1.0) < 1e-5


def test_round_trip_in_fresh_process(model_path, loaded, tmp_path):
    points = cloud(7)
    np.save(tmp_path / "points.npy", points)
    script = (
        "import sys, numpy as np\n"
        "from spherevlad_ros.model import load_model\n"
        "m = load_model(sys.argv[1], device='cpu', threads=1)\n"
        "assert 'spherevlad_ros.sphere' not in sys.modules, 'loading must not need the layer code'\n"
        "from threadpoolctl import threadpool_info\n"
        "blas = [p['num_threads'] for p in threadpool_info() if p['user_api'] == 'blas']\n"
        "assert blas and set(blas) == {1}, f'numpy BLAS must run on one thread next to torch: {blas}'\n"
        "np.save(sys.argv[3], m.encode_points(np.load(sys.argv[2])))\n"
        "print(m.sha256)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script, str(model_path), str(tmp_path / "points.npy"), str(tmp_path / "out.npy")],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == loaded.sha256
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), loaded.encode_points(points))


def test_missing_and_corrupt_files(tmp_path, model_path):
    with pytest.raises(ModelFileError, match="does not exist"):
        load_model(tmp_path / "absent.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model at all" * 100)
    with pytest.raises(ModelFileError, match="not a readable TorchScript"):
        load_model(junk, device="cpu")
    truncated = tmp_path / "truncated.pt"
    data = model_path.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError):
        load_model(truncated, device="cpu")


def test_missing_or_invalid_metadata(tmp_path, model_path):
    with pytest.raises(ModelFileError, match=r"no metadata\.json"):
        load_model(resave(model_path, tmp_path / "bare.pt", None), device="cpu")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_model(resave(model_path, tmp_path / "badjson.pt", "{oops"), device="cpu")
    metadata = _metadata(model_path)
    del metadata["weights_sha256"]
    with pytest.raises(ModelFileError, match="lacks 'weights_sha256'"):
        load_model(resave(model_path, tmp_path / "nosha.pt", json.dumps(metadata)), device="cpu")


def _metadata(path: Path) -> dict:
    extra = {METADATA_FILE: ""}
    torch.jit.load(str(path), _extra_files=extra)
    return json.loads(extra[METADATA_FILE])


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("weights_sha256", "0" * 64, "weights do not match"),
        ("bandwidth", 32, "bandwidth"),
        ("radius", 80.0, "radius"),
        ("normalisation", "none", "normalisation"),
        ("name", "pointnetvlad", "unknown model name"),
        ("format", "other/9", "unsupported model file format"),
        ("descriptor_dim", 256, "returns shape"),
        ("signal", "height", "signal"),
        ("height_offset", 1.0, "height_offset"),
    ],
)
def test_metadata_mismatch_is_detected(tmp_path, model_path, key, value, message):
    metadata = _metadata(model_path)
    metadata[key] = value
    with pytest.raises(ModelFileError, match=message):
        load_model(resave(model_path, tmp_path / "tampered.pt", json.dumps(metadata)), device="cpu")


def test_altered_weights_are_detected(tmp_path, model_path):
    module = torch.jit.load(str(model_path))
    with torch.no_grad():
        module.net.vlad.centroids.add_(0.01)
    path = tmp_path / "altered.pt"
    torch.jit.save(module, str(path), _extra_files={METADATA_FILE: json.dumps(_metadata(model_path))})
    with pytest.raises(ModelFileError, match="weights do not match"):
        load_model(path, device="cpu")


def test_expected_name_and_sha(model_path, loaded):
    with pytest.raises(ModelFileError, match="expected 'spherevlad'"):
        load_model(model_path, device="cpu", expected_name="spherevlad")
    with pytest.raises(ModelFileError, match="expected"):
        load_model(model_path, device="cpu", expected_sha256="f" * 64)
    assert load_model(model_path, device="cpu", expected_sha256=loaded.sha256).sha256 == loaded.sha256


def test_devices():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError):
        resolve_device("tpu")
    with pytest.raises(ValueError):
        resolve_device("gpu-please")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda:0")
    else:
        with pytest.raises(ValueError, match="device"):
            resolve_device(f"cuda:{torch.cuda.device_count()}")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_model_matches_cpu(model_path, loaded):
    gpu = load_model(model_path, device="cuda")
    assert gpu.device.type == "cuda"
    points = cloud(8, 20000)
    np.testing.assert_allclose(gpu.encode_points(points), loaded.encode_points(points), atol=2e-3)


def test_export_validation(tmp_path):
    net = build_model("spherevlad", BANDWIDTH)
    with pytest.raises(ValueError, match="bandwidth"):
        export_model(net, tmp_path / "x.pt", name="spherevlad", projection=ProjectionConfig(bandwidth=32))
    with pytest.raises(ValueError, match="unknown model name"):
        export_model(net, tmp_path / "x.pt", name="other")
    with pytest.raises(ValueError, match="does not match the network"):
        export_model(net, tmp_path / "x.pt", name="spherevlad++")
    with pytest.raises(ValueError, match="JSON"):
        export_model(net, tmp_path / "x.pt", name="spherevlad", training={"when": object()})
    assert not (tmp_path / "x.pt").exists()
    md = export_model(net, tmp_path / "plain.pt", name="spherevlad", training={"data": "d", "command": "c"})
    assert md["attention"] is False and md["batch_norm"] is True


def test_default_model_path():
    assert default_model_path() == REPO / "spherevlad_ros" / "models" / "spherevlad++.pt"
    assert default_model_path("spherevlad").name == "spherevlad.pt"
    with pytest.raises(ValueError):
        default_model_path("other")
