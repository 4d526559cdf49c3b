"""The invariant SphereVLAD(++) variant: exact invariance to every column roll, official weights, model files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spherevlad_ros.model import build_model, export_model, load_model
from spherevlad_ros.model.projection import ProjectionConfig, project_numpy

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")


def _trained_like(name: str, variant: str, bandwidth: int = 16) -> torch.nn.Module:
    """A network with random weights, attention switched on and non-trivial BatchNorm statistics."""
    torch.manual_seed(0)
    net = build_model(name, bandwidth, variant=variant)
    with torch.no_grad():
        net.train()(torch.rand(4, 1, 2 * bandwidth, 2 * bandwidth) * 2 - 1)
        if net.use_attention:
            net.attention.gamma.fill_(0.7)
    return net.eval()


@pytest.mark.parametrize("name", ["spherevlad++", "spherevlad"])
def test_every_column_roll_gives_the_same_descriptor(name: str) -> None:
    # in float64 the construction's exactness shows apart from float32 rounding, which depends on the weights (the
    # shipped float32 files: test_shipped_model_is_the_invariant_variant_and_exactly_roll_invariant)
    net = _trained_like(name, "invariant").double()
    x = torch.rand(2, 1, 32, 32, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        base = net(x)
        for k in range(32):
            moved = net(torch.roll(x, k, dims=3))
            assert float(((moved - base).norm(dim=1) / base.norm(dim=1)).max()) < 1e-12, k


def test_official_variant_is_not_roll_invariant_but_shares_the_weights() -> None:
    inv = _trained_like("spherevlad++", "invariant")
    off = build_model("spherevlad++", 16, variant="official")
    off.load_state_dict(inv.state_dict())
    assert list(off.state_dict()) == list(inv.state_dict())
    x = torch.rand(1, 1, 32, 32) * 2 - 1
    with torch.no_grad():
        off.eval()
        assert float((off(torch.roll(x, 1, dims=3)) - off(x)).norm()) > 1e-3
        assert torch.allclose(off(torch.roll(x, 8, dims=3)), off(x), atol=1e-5)  # one step of the last grid


def test_invariant_equals_pooling_over_the_rolled_copies() -> None:
    """The shared computation is the official network on the 8 rolled panoramas, pooled by NetVLAD."""
    inv = _trained_like("spherevlad++", "invariant")
    off = build_model("spherevlad++", 16, variant="official")
    off.load_state_dict(inv.state_dict())
    off.eval()
    x = torch.rand(1, 1, 32, 32) * 2 - 1
    with torch.no_grad():
        copies = torch.cat([torch.roll(x, s, dims=3) for s in range(8)])
        feats = off.local_features(copies)  # [8, 16, 4, 16]
        pooled = feats.permute(1, 2, 0, 3).reshape(1, 16, 4, -1)
        assert torch.allclose(inv(x), off.vlad(pooled), atol=1e-5)


def test_training_batch_statistics_match_the_rolled_batch() -> None:
    torch.manual_seed(1)
    inv = build_model("spherevlad", 16, variant="invariant").train()
    off = build_model("spherevlad", 16, variant="official").train()
    off.load_state_dict(inv.state_dict())
    x = torch.rand(2, 1, 32, 32) * 2 - 1
    inv(x)
    off(torch.cat([torch.roll(x, s, dims=3) for s in range(8)]))
    for (k, a), b in zip(inv.state_dict().items(), off.state_dict().values(), strict=True):
        if "running" in k:
            assert torch.allclose(a, b, atol=1e-5), k


def test_model_file_keeps_variant_and_voxel(tmp_path) -> None:
    net = _trained_like("spherevlad++", "invariant")
    projection = ProjectionConfig(bandwidth=16, voxel=0.4)
    export_model(net, tmp_path / "inv.pt", name="spherevlad++", projection=projection)
    loaded = load_model(tmp_path / "inv.pt", device="cpu")
    assert loaded.metadata["variant"] == "invariant" and loaded.variant == "invariant"
    assert loaded.projection.voxel == pytest.approx(0.4)
    rng = np.random.default_rng(0)
    points = rng.uniform(-30, 30, (5000, 3)).astype(np.float32)
    expected = project_numpy(points, projection)
    np.testing.assert_array_equal(loaded.project(points), expected)
    with torch.no_grad():
        direct = net(torch.from_numpy(expected)[None, None])[0].numpy()
    np.testing.assert_allclose(loaded.encode_points(points), direct, atol=1e-5)
    plain = tmp_path / "plain.pt"
    export_model(net, plain, name="spherevlad++", projection=ProjectionConfig(bandwidth=16))
    assert load_model(plain, device="cpu").identity != loaded.identity


@pytest.mark.parametrize("variant", ["official", "invariant"])
def test_for_inference_folds_batch_norm_without_changing_outputs_or_weights(variant: str) -> None:
    net = _trained_like("spherevlad++", variant)
    fast = net.for_inference()
    x = torch.rand(3, 1, 32, 32) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(fast(x), net(x), atol=1e-5, rtol=1e-5)
    assert list(fast.state_dict()) == list(net.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(fast.state_dict().values(), net.state_dict().values(), strict=True))
    with pytest.raises(RuntimeError, match="cannot be trained"):
        fast.train()


def _cloud_with_a_cluster(seed: int) -> np.ndarray:
    """8000 points: uniform clutter within 40 m and a dense cluster off the origin."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-40, 40, (6000, 3)), rng.normal([8, 3, 1], 2, (2000, 3))]).astype(np.float32)


def _assert_unit_batched_and_roll_invariant(model, points: np.ndarray, d: np.ndarray) -> None:
    """d (the model's descriptor of points) is a unit vector, equals the batched one and survives column rolls."""
    assert abs(float(np.linalg.norm(d)) - 1.0) < 1e-5
    np.testing.assert_allclose(model.encode_batch([points, points[::2]])[0], d, atol=1e-5)
    pano = torch.from_numpy(model.project(points))[None, None]
    for k in (1, 5, 31):
        moved = model.encode_panoramas(torch.roll(pano, k, dims=3))
        assert float((moved - model.encode_panoramas(pano)).norm()) < 1e-5, k


@pytest.mark.parametrize("name", ["spherevlad++", "spherevlad"])
def test_shipped_model_is_the_invariant_variant_and_exactly_roll_invariant(name: str) -> None:
    from spherevlad_ros.model import default_model_path

    loaded = load_model(default_model_path(name), device="cpu")
    assert loaded.variant == "invariant" and loaded.projection.subcolumns == 4
    points = _cloud_with_a_cluster(1)
    pano = torch.from_numpy(loaded.project(points))[None, None]
    base = loaded.encode_panoramas(pano)
    for k in (1, 3, 8, 21, 63):
        moved = loaded.encode_panoramas(torch.roll(pano, k, dims=3))
        assert float((moved - base).norm() / base.norm()) < 1e-5, k


def test_canonical_yaw_makes_the_model_file_invariant_at_every_yaw(tmp_path) -> None:
    from spherevlad_ros.core.geometry import yaw_matrix

    net = _trained_like("spherevlad++", "invariant")
    rng = np.random.default_rng(3)
    cloud = np.concatenate([rng.uniform(-30, 30, (4000, 3)), rng.normal([12, -5, 2], 1.5, (800, 3))]).astype(np.float32)
    moved = {}
    for canonical in (False, True):
        path = tmp_path / f"c{int(canonical)}.pt"
        export_model(net, path, name="spherevlad++", projection=ProjectionConfig(16, 50.0, canonical_yaw=canonical))
        model = load_model(path, device="cpu")
        assert model.projection.canonical_yaw is canonical
        base = model.encode_points(cloud)
        worst = 0.0
        for yaw in (0.7, 3.1, 17.0, 44.9, 123.4, 271.8):
            turned = (cloud.astype(np.float64) @ yaw_matrix(np.deg2rad(yaw))[:3, :3].T).astype(np.float32)
            worst = max(worst, float(np.linalg.norm(model.encode_points(turned) - base) / np.linalg.norm(base)))
        moved[canonical] = worst
    assert moved[True] < 1e-5 < 1e-2 < moved[False]


def test_canonical_yaw_projection_ignores_bad_points() -> None:
    rng = np.random.default_rng(4)
    cloud = rng.uniform(-20, 20, (3000, 3)).astype(np.float32)
    bad = np.array([[np.nan, 1, 1], [np.inf, 0, 0], [0, 0, 0], [500, 0, 0]], np.float32)
    with_bad = project_numpy(np.concatenate([cloud, bad]), ProjectionConfig(16, 50.0, canonical_yaw=True))
    assert np.array_equal(with_bad, project_numpy(cloud, ProjectionConfig(16, 50.0, canonical_yaw=True)))
    assert np.isfinite(with_bad).all()
    with pytest.raises(ValueError, match="canonical_yaw"):
        ProjectionConfig(canonical_yaw=1)


def test_a_low_canonical_harmonic_makes_the_official_variant_invariant_at_every_yaw(tmp_path) -> None:
    from spherevlad_ros.core.geometry import yaw_matrix

    net = _trained_like("spherevlad++", "official")
    rng = np.random.default_rng(5)
    cloud = np.concatenate([rng.uniform(-30, 30, (4000, 3)), rng.normal([12, -5, 2], 1.5, (800, 3))]).astype(np.float32)
    path = tmp_path / "h4.pt"
    # the official grids' last layers hold b/4 azimuth samples (4 at b = 16): a harmonic of 4 (period 90 deg)
    export_model(
        net, path, name="spherevlad++", projection=ProjectionConfig(16, 50.0, canonical_yaw=True, canonical_harmonic=4)
    )
    model = load_model(path, device="cpu")
    assert model.projection.canonical_harmonic == 4
    base = model.encode_points(cloud)
    for yaw in (0.7, 17.0, 44.9, 123.4, 271.8):
        turned = (cloud.astype(np.float64) @ yaw_matrix(np.deg2rad(yaw))[:3, :3].T).astype(np.float32)
        assert float(np.linalg.norm(model.encode_points(turned) - base) / np.linalg.norm(base)) < 1e-5, yaw
    for bad in (3, -1, True, 2.5):
        with pytest.raises(ValueError, match="canonical_harmonic"):
            ProjectionConfig(16, canonical_harmonic=bad)


def test_a_height_signal_model_file_states_its_input_and_is_invariant_at_every_yaw(tmp_path) -> None:
    from spherevlad_ros.core.geometry import yaw_matrix

    net = _trained_like("spherevlad++", "invariant")
    rng = np.random.default_rng(6)
    cloud = np.concatenate([rng.uniform(-30, 30, (4000, 3)), rng.normal([12, -5, 2], 1.5, (800, 3))]).astype(np.float32)
    projection = ProjectionConfig(16, 50.0, subcolumns=4, canonical_yaw=True, signal="height", height_offset=1.5)
    export_model(net, tmp_path / "height.pt", name="spherevlad++", projection=projection)
    export_model(net, tmp_path / "range.pt", name="spherevlad++", projection=ProjectionConfig(16, 50.0))
    model = load_model(tmp_path / "height.pt", device="cpu")
    assert model.metadata["signal"] == "height" and model.metadata["height_offset"] == 1.5
    assert model.projection == projection
    assert model.identity != load_model(tmp_path / "range.pt", device="cpu").identity
    base = model.encode_points(cloud)
    panorama = project_numpy(cloud, projection)
    exact = 0
    for yaw in (0.7, 1.0, 3.0, 10.0, 33.0, 44.9, 90.0, 123.0, 200.0, 271.0):
        turned = (cloud.astype(np.float64) @ yaw_matrix(np.deg2rad(yaw))[:3, :3].T).astype(np.float32)
        change = float(np.linalg.norm(model.encode_points(turned) - base) / np.linalg.norm(base))
        # the canonical turn is exact up to float rounding of the phase, which can move a point that lies within
        # about 1e-6 rad of a cell border across it (which turns do depends on the CPU's rounding): where the
        # turned panorama is an exact column roll of the base one, the descriptor must be the same
        rolled = project_numpy(turned, projection)
        if any(np.array_equal(np.roll(panorama, s, 1), rolled) for s in range(panorama.shape[1])):
            exact += 1
            assert change < 1e-5, yaw
        else:
            assert change < 2e-2, yaw
    assert exact >= 5


def test_ring_key_is_appended_at_its_weight_and_keeps_roll_invariance(tmp_path) -> None:
    net = _trained_like("spherevlad++", "invariant")
    projection = ProjectionConfig(bandwidth=16, subcolumns=2, signal="height")
    export_model(net, tmp_path / "plain.pt", name="spherevlad++", projection=projection)
    export_model(net, tmp_path / "ring.pt", name="spherevlad++", projection=projection, ring_key_weight=0.5)
    plain, ring = load_model(tmp_path / "plain.pt", device="cpu"), load_model(tmp_path / "ring.pt", device="cpu")
    assert ring.dim == 512 + 32 and ring.metadata["ring_key_weight"] == 0.5 and ring.ring_key_weight == 0.5
    assert plain.dim == 512 and plain.ring_key_weight == 0.0 and ring.identity != plain.identity
    assert ring.sha256 == plain.sha256
    points = _cloud_with_a_cluster(2)
    d, base = ring.encode_points(points), plain.encode_points(points)
    scale = 1.0 / np.sqrt(1.25)
    np.testing.assert_allclose(d[:512], base * scale, atol=1e-6)
    key = ring.project(points).mean(1)
    np.testing.assert_allclose(d[512:], 0.5 * scale * key / np.linalg.norm(key), atol=1e-6)
    _assert_unit_batched_and_roll_invariant(ring, points, d)


def test_ring_key_weight_is_checked_and_kept_by_rescripting(tmp_path) -> None:
    from spherevlad_ros.model import rescript_model

    net = _trained_like("spherevlad", "invariant")
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="ring_key_weight"):
            export_model(net, tmp_path / "bad.pt", name="spherevlad", ring_key_weight=bad)
    export_model(net, tmp_path / "ring.pt", name="spherevlad", projection=ProjectionConfig(16), ring_key_weight=1.0)
    meta = rescript_model(tmp_path / "ring.pt", tmp_path / "again.pt")
    assert meta["ring_key_weight"] == 1.0 and meta["descriptor_dim"] == 512 + 32


def test_ring_spectrum_is_appended_and_keeps_roll_invariance(tmp_path) -> None:
    from spherevlad_ros.model.ring_key import RingSpectrum

    net = _trained_like("spherevlad++", "invariant")
    projection = ProjectionConfig(bandwidth=16, subcolumns=2, signal="height")
    export_model(net, tmp_path / "ring.pt", name="spherevlad++", projection=projection, ring_key_weight=1.0)
    spectrum = RingSpectrum(weight=0.5, rings=8, harmonics=4)
    export_model(net, tmp_path / "spec.pt", name="spherevlad++", projection=projection, ring_key_weight=1.0,
                 ring_spectrum=spectrum)  # fmt: skip
    ring, spec = load_model(tmp_path / "ring.pt", device="cpu"), load_model(tmp_path / "spec.pt", device="cpu")
    assert spec.dim == 512 + 32 + 8 * 4 and spec.ring_spectrum == spectrum and ring.ring_spectrum is None
    assert spec.metadata["ring_spectrum"] == {"weight": 0.5, "rings": 8, "harmonics": 4}
    assert spec.sha256 == ring.sha256 and spec.identity != ring.identity
    points = _cloud_with_a_cluster(3)
    d, base = spec.encode_points(points), ring.encode_points(points)
    scale = np.sqrt(2.0) / np.sqrt(2.25)  # [d, k] / sqrt(2) -> [d, k, 0.5 s] / sqrt(2.25)
    np.testing.assert_allclose(d[:544], base * scale, atol=1e-6)
    coarse = spec.project(points).reshape(8, 4, 32).mean(1)  # 8 coarse rings of 4 rows
    magnitudes = (np.abs(np.fft.rfft(coarse, axis=1))[:, 1:5] / 32).ravel()  # harmonics 1..4
    np.testing.assert_allclose(d[544:], 0.5 / np.sqrt(2.25) * magnitudes / np.linalg.norm(magnitudes), atol=1e-6)
    _assert_unit_batched_and_roll_invariant(spec, points, d)


def test_ring_spectrum_is_checked_and_kept_by_rescripting(tmp_path) -> None:
    import json

    from spherevlad_ros.errors import ModelFileError
    from spherevlad_ros.model import rescript_model
    from spherevlad_ros.model.model_file import METADATA_FILE
    from spherevlad_ros.model.ring_key import RingSpectrum

    for bad in ({"weight": 0.0}, {"weight": float("nan")}, {"rings": 0}, {"harmonics": 1.5}, {"weight": True}):
        with pytest.raises(ValueError, match="ring_spectrum"):
            RingSpectrum(**{"weight": 1.0, **bad})
    with pytest.raises(ValueError, match="ring_spectrum"):
        RingSpectrum.from_dict({"weight": 1.0, "bins": 3})
    net = _trained_like("spherevlad", "invariant")
    for bad in (RingSpectrum(rings=5), RingSpectrum(harmonics=17)):  # 32 rows; at most 16 harmonics at b = 16
        with pytest.raises(ValueError, match="ring_spectrum"):
            export_model(net, tmp_path / "bad.pt", name="spherevlad", projection=ProjectionConfig(16),
                         ring_spectrum=bad)  # fmt: skip
    export_model(net, tmp_path / "spec.pt", name="spherevlad", projection=ProjectionConfig(16),
                 ring_spectrum=RingSpectrum(1.0, 16, 8))  # fmt: skip
    meta = rescript_model(tmp_path / "spec.pt", tmp_path / "again.pt")
    assert meta["ring_spectrum"] == {"weight": 1.0, "rings": 16, "harmonics": 8}
    assert meta["descriptor_dim"] == 512 + 128 and meta["ring_key_weight"] == 0.0
    # a file whose metadata says rings that do not divide its panorama is refused with one clear error
    extra = {METADATA_FILE: ""}
    module = torch.jit.load(str(tmp_path / "spec.pt"), _extra_files=extra)
    broken = json.loads(extra[METADATA_FILE])
    broken["ring_spectrum"]["rings"] = 5
    torch.jit.save(module, str(tmp_path / "broken.pt"), _extra_files={METADATA_FILE: json.dumps(broken)})
    with pytest.raises(ModelFileError, match="ring_spectrum"):
        load_model(tmp_path / "broken.pt", device="cpu")
