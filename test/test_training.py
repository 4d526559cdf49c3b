"""Training toolkit: tuple radii, the loss against a hand computation, sampler, augmentation, trainer and resume."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from spherevlad_ros.model.projection import ProjectionConfig, project_numpy
from spherevlad_ros.training.augment import AugmentConfig, Augmenter, roll_panorama, roll_yaw, transform_points
from spherevlad_ros.training.loss import (
    hardest_indices,
    lazy_quadruplet_loss,
    reduced_quadruplet_loss,
    split_tuple,
)
from spherevlad_ros.training.sampler import AnchorSampler
from spherevlad_ros.training.trainer import TrainConfig, Trainer, TupleDataset
from spherevlad_ros.training.tuples import TupleConfig, TupleMiner


def _two_loops(n: int = 60, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Positions of two drives (groups 0 and 1), each a 3 m spaced loop of radius 40 m, with jitter."""
    rng = np.random.default_rng(seed)
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    loop = np.stack([40 * np.cos(angle), 40 * np.sin(angle), np.zeros(n)], 1)
    pos = np.concatenate([loop, loop + rng.normal(0, 1.0, loop.shape) * [1, 1, 0]])
    return pos, np.repeat([0, 1], n)


# -- tuples ----------------------------------------------------------------------------------------------------------
def test_tuples_respect_radii_and_groups() -> None:
    pos, groups = _two_loops()
    miner = TupleMiner(pos, groups)
    rng = np.random.default_rng(1)
    anchors = miner.anchors()
    assert len(anchors) == len(pos)
    for a in anchors:
        t = miner.sample(int(a), rng)
        assert len(t.positives) == 2 and len(t.negatives) == 18 and len(t.indices()) == 22
        for p in t.positives:
            assert groups[p] == groups[a]
            assert np.linalg.norm(pos[p] - pos[a]) < 8.0
        for n in [*t.negatives, t.other]:
            assert groups[n] != groups[a] or np.linalg.norm(pos[n] - pos[a]) > 16.0
        assert t.anchor not in t.negatives and t.other not in t.negatives
        for n in t.negatives:  # the other negative is a negative of every negative too
            assert groups[n] != groups[t.other] or np.linalg.norm(pos[n] - pos[t.other]) > 16.0


def test_tuples_self_positive_padding_and_errors() -> None:
    pos = np.array([[0.0, 0, 0], [100, 0, 0], [200, 0, 0]] + [[300 + 20 * i, 0, 0] for i in range(20)])
    miner = TupleMiner(pos)
    t = miner.sample(0, np.random.default_rng(0))
    assert list(t.positives) == [0, 0]
    strict = TupleMiner(pos, config=TupleConfig(self_positives=False))
    assert 0 not in strict.anchors()
    with pytest.raises(ValueError):
        strict.sample(0, np.random.default_rng(0))
    with pytest.raises(ValueError):
        TupleMiner(np.array([[np.nan, 0, 0]]))
    with pytest.raises(ValueError):
        TupleMiner(pos, config=TupleConfig(positive_radius=20, negative_radius=10))


def test_sibling_views_draw_another_cut_of_the_same_key_pose() -> None:
    # two cuts of one drive at every key pose (indices k and 10 + k), and a second drive at the same coordinates
    line = np.array([[3.0 * k, 0, 0] for k in range(10)])
    pos = np.concatenate([line, line, line])
    groups = np.array([0] * 20 + [1] * 10)
    plain = TupleMiner(pos, groups)
    assert list(plain.siblings(3)) == [13] and list(plain.siblings(13)) == [3]
    assert len(plain.siblings(23)) == 0  # another drive is another place, whatever its coordinates
    rng = np.random.default_rng(0)
    assert all(plain.view_of(3, rng) == 3 for _ in range(20))  # sibling_views 0: the anchor itself
    always = TupleMiner(pos, groups, TupleConfig(sibling_views=1.0))
    assert all(always.view_of(3, rng) == 13 for _ in range(20))
    assert always.view_of(23, rng) == 23  # no sibling: the anchor
    half = TupleMiner(pos, groups, TupleConfig(sibling_views=0.5))
    drawn = [half.view_of(4, rng) for _ in range(200)]
    assert 60 < drawn.count(14) < 140 and set(drawn) == {4, 14}
    with pytest.raises(ValueError, match="sibling_views"):
        TupleMiner(pos, groups, TupleConfig(sibling_views=1.5))


def test_real_anchors_repeat_and_draw_real_negatives() -> None:
    # 100 simulated submaps of one drive, then 3 real places (groups 1..3) of 4 scans each
    pos = np.concatenate([[[20.0 * k, 0, 0] for k in range(100)], np.zeros((12, 3))])
    groups = np.array([0] * 100 + [1] * 4 + [2] * 4 + [3] * 4)
    real = groups > 0
    plain = TupleMiner(pos, groups, real=real)
    config = TupleConfig(real_anchor_repeat=5, real_negatives=6)
    mixed = TupleMiner(pos, groups, config, real=real)
    anchors = mixed.anchors()
    assert len(anchors) == len(plain.anchors()) + 4 * 12 and np.sum(anchors == 100) == 5
    rng = np.random.default_rng(0)
    for _ in range(20):
        t = mixed.sample(100, rng)
        assert np.sum(real[t.negatives]) >= 6 and not np.any(groups[t.negatives] == 1)  # 8 real negatives exist
        assert len(set(t.negatives)) == len(t.negatives)
    for anchor, miner in [(5, mixed), (100, TupleMiner(pos, groups, TupleConfig(real_anchor_repeat=5), real))]:
        # a simulated anchor, or real_negatives 0: the draws of before
        a, b = miner.sample(anchor, np.random.default_rng(3)), plain.sample(anchor, np.random.default_rng(3))
        assert np.array_equal(a.indices(), b.indices())
    with pytest.raises(ValueError, match="real_negatives"):
        TupleMiner(pos, groups, TupleConfig(real_negatives=19), real)


def test_lazy_view_without_siblings_is_the_anchor_augmented_as_before() -> None:
    pos = np.array([[20.0 * k, 0, 0] for k in range(30)])
    pano = torch.rand(30, 8, 8)
    aug = Augmenter(AugmentConfig())
    data = TupleDataset(pano, TupleMiner(pos), aug, views=True, lazy=True)
    assert torch.equal(data.view(5, 1234), data.member(5, 1234))
    twin = np.concatenate([pos, pos])
    sib = TupleDataset(torch.cat([pano, pano.flip(-1)]), TupleMiner(twin, None, TupleConfig(sibling_views=1.0)), None)
    assert torch.equal(sib.view(5, 1234), pano[5].flip(-1))  # the other cut's panorama


# -- loss ------------------------------------------------------------------------------------------------------------
def _hand_example() -> tuple[torch.Tensor, ...]:
    a = torch.tensor([[0.0, 0.0]])
    p = torch.tensor([[[0.5, 0.0], [0.0, 0.3]]])  # squared distances 0.25, 0.09
    n = torch.tensor([[[0.6, 0.0], [0.0, 1.0], [2.0, 0.0]]])  # 0.36, 1.0, 4.0 from the anchor
    o = torch.tensor([[0.6, 0.5]])  # 0.25, 0.61, 2.21 from the negatives
    return a, p, n, o


def test_loss_matches_hand_computation() -> None:
    a, p, n, o = _hand_example()
    # max: [0.5 + 0.25 - 0.36]_+ + [0.2 + 0.25 - 0.25]_+ = 0.39 + 0.20
    assert lazy_quadruplet_loss(a, p, n, o, reduction="max").item() == pytest.approx(0.59, abs=1e-6)
    # mean over the 2 x 3 pairs: first = (0.39 + 0 + 0 + 0.23 + 0 + 0) / 6, second = (0.2 + 0 + 0 + 0.04 + 0 + 0) / 6
    expect = (0.39 + 0.23) / 6 + (0.20 + 0.04) / 6
    assert lazy_quadruplet_loss(a, p, n, o, reduction="mean").item() == pytest.approx(expect, abs=1e-6)
    with pytest.raises(ValueError):
        lazy_quadruplet_loss(a, p, n, o, reduction="sum")


def test_hardest_subset_gives_the_same_loss_and_gradient() -> None:
    torch.manual_seed(0)
    lin = nn.Linear(6, 4)
    x = torch.randn(3, 22, 6)
    emb = nn.functional.normalize(lin(x), dim=-1)
    full = lazy_quadruplet_loss(*split_tuple(emb, 2, 18), reduction="max")
    grad_full = torch.autograd.grad(full, lin.weight)[0]
    idx = hardest_indices(emb.detach(), 2, 18)
    five = nn.functional.normalize(lin(x[torch.arange(3).unsqueeze(1), idx]), dim=-1)
    part = reduced_quadruplet_loss(five)
    grad_part = torch.autograd.grad(part, lin.weight)[0]
    assert part.item() == pytest.approx(full.item(), abs=1e-6)
    assert torch.allclose(grad_full, grad_part, atol=1e-6)


# -- sampler ---------------------------------------------------------------------------------------------------------
def test_sampler_is_seeded_sharded_and_skips() -> None:
    anchors = list(range(10))
    s = AnchorSampler(anchors, seed=3)
    s.set_epoch(0)
    first = list(s)
    s.set_epoch(0)
    assert list(s) == first and sorted(first) == anchors
    s.set_epoch(1)
    assert list(s) != first
    shards = [list(AnchorSampler(anchors, seed=3, num_replicas=2, rank=r)) for r in (0, 1)]
    assert sorted(shards[0] + shards[1]) == anchors
    s.set_epoch(0)
    s.skip(4)
    assert list(s) == first[4:]
    assert list(s) == first  # skipping lasts one iteration only


# -- augmentation ----------------------------------------------------------------------------------------------------
def test_column_roll_equals_projection_of_turned_points() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-40, 40, (20000, 3)).astype(np.float32)
    pts[:, 2] *= 0.2
    cfg = ProjectionConfig(bandwidth=16)
    base = torch.from_numpy(project_numpy(pts, cfg))
    for k in (1, 5, 16):
        turned = project_numpy(transform_points(pts, roll_yaw(k, 16)), cfg)
        rolled = roll_panorama(base, k).numpy()
        mismatch = np.mean(np.abs(turned - rolled) > 1e-4)
        assert mismatch < 0.01, (k, mismatch)  # only points within float error of a column border may differ


def test_augmenter_rolls_and_reprojects() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (5000, 3)).astype(np.float32)
    cfg = ProjectionConfig(bandwidth=8)
    pano = torch.from_numpy(project_numpy(pts, cfg))
    roll_only = Augmenter(AugmentConfig(reproject_probability=0.0, projection=cfg))
    out = roll_only(pano, rng)
    assert any(torch.equal(out, roll_panorama(pano, k)) for k in range(16))
    always = Augmenter(AugmentConfig(reproject_probability=1.0, max_translation=2.0, projection=cfg))
    calls = []
    out = always(pano, rng, lambda: calls.append(1) or pts)
    assert calls and out.shape == pano.shape and torch.isfinite(out).all()
    assert not any(torch.equal(out, roll_panorama(pano, k)) for k in range(16))
    with pytest.raises(ValueError):
        AugmentConfig(reproject_probability=2.0)
    with pytest.raises(ValueError):
        AugmentConfig(revoxel=-1.0)


def test_transform_points_is_the_float64_turn_rounded_once() -> None:
    from spherevlad_ros.core.geometry import yaw_matrix

    rng = np.random.default_rng(5)
    pts = rng.normal(0.0, 30.0, (20000, 4)).astype(np.float32)
    for yaw, shift in ((0.0, None), (1.3, np.array([2.0, -1.0])), (4.0, np.array([0.5, 1.0, -2.0]))):
        xyz = pts[:, :3].astype(np.float64)
        if shift is not None:
            xyz = xyz - np.pad(shift, (0, 3 - len(shift)))
        expected = (xyz @ yaw_matrix(yaw)[:3, :3].T).astype(np.float32)
        np.testing.assert_array_equal(transform_points(pts, yaw, shift), expected)


def test_augmenter_revoxels_in_the_turned_frame() -> None:
    from spherevlad_ros.core.submaps import voxel_downsample

    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (5000, 3)).astype(np.float32)
    pts[:, 2] *= 0.1
    cfg = ProjectionConfig(bandwidth=8)
    pano = torch.from_numpy(project_numpy(pts, cfg))
    aug = Augmenter(AugmentConfig(reproject_probability=1.0, max_translation=2.0, revoxel=4.0, projection=cfg))
    out = aug(pano, np.random.default_rng(3), lambda: pts)
    # the same draws by hand: yaw, then the translation, then a 4 m voxel grid in the turned frame
    draw = np.random.default_rng(3)
    draw.random()
    yaw = draw.uniform(0.0, 2.0 * math.pi)
    shift = draw.uniform(-2.0, 2.0, size=2)
    expected = project_numpy(voxel_downsample(transform_points(pts, yaw, shift), 4.0), cfg)
    assert np.allclose(out.numpy(), expected)
    assert not np.allclose(out.numpy(), project_numpy(transform_points(pts, yaw, shift), cfg))


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread: these tiny models only lose time to thread hand-offs on a shared machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# -- trainer ---------------------------------------------------------------------------------------------------------
class TinyNet(nn.Module):
    """Stand-in for SphereVLAD: panoramas (B, 1, H, W) -> unit descriptors (B, 8), with a batch norm."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(1, 4, 3, padding=1)
        self.bn = nn.BatchNorm2d(4)
        self.fc = nn.Linear(4 * 16, 8)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.bn(self.conv(x)))
        h = nn.functional.adaptive_avg_pool2d(h, (4, 4)).flatten(1)
        return nn.functional.normalize(self.fc(h), dim=1)


def _toy_dataset(seed: int = 0) -> TupleDataset:
    """20 places 30 m apart in two groups, 3 submaps each within 2 m; a place's submaps share a texture (+ noise)."""
    rng = np.random.default_rng(seed)
    place = np.repeat(np.arange(20), 3)
    centres = np.stack([30.0 * (np.arange(20) % 10), np.zeros(20), np.zeros(20)], 1)
    pos = centres[place] + rng.uniform(-1, 1, (60, 3)) * [1, 1, 0]
    textures = rng.normal(size=(20, 8, 8)).astype(np.float32)
    pano = torch.from_numpy(textures[place] + 0.3 * rng.normal(size=(60, 8, 8)).astype(np.float32))
    miner = TupleMiner(pos, place // 10)
    return TupleDataset(pano, miner, Augmenter(AugmentConfig(reproject_probability=0.0)), seed=seed)


def _fixed_tuple_loss(model: nn.Module, ds: TupleDataset) -> float:
    """The paper's ("max") loss of the model in eval mode over every epoch-0 tuple of ds."""
    model.eval()
    with torch.no_grad():
        batch = torch.stack([ds[i]["panoramas"] for i in range(len(ds))])
        emb = model(batch.flatten(0, 1)).view(len(ds), 22, -1)
    model.train()
    return lazy_quadruplet_loss(*split_tuple(emb, 2, 18)).item()


@pytest.mark.parametrize("reduction,mining", [("max", "exact"), ("max", "cached"), ("mean", "none")])
def test_trainer_lowers_the_loss(reduction: str, mining: str) -> None:
    torch.manual_seed(0)
    ds = _toy_dataset()
    net = TinyNet()
    before = _fixed_tuple_loss(net, ds)
    cfg = TrainConfig(lr=1e-2, batch_tuples=4, epochs=3, reduction=reduction, mining=mining, checkpoint_every=0)
    history = Trainer(net, ds, cfg).train()
    assert len(history) == 3 * math.ceil(len(ds) / 4)
    assert _fixed_tuple_loss(net, ds) < 0.7 * before


def test_consistency_term_uses_a_second_view_of_the_anchor() -> None:
    torch.manual_seed(0)
    ds = _toy_dataset()
    plain = ds[0]
    ds.views = True
    item = ds[0]
    assert torch.equal(item["panoramas"], plain["panoramas"])  # the view is drawn after the tuple
    assert item["view"].shape == plain["panoramas"].shape[1:]
    net = TinyNet()
    cfg = TrainConfig(lr=1e-2, batch_tuples=4, epochs=2, mining="cached", consistency_weight=1.0, checkpoint_every=0)
    batch = torch.stack([ds[i]["panoramas"] for i in range(4)])
    indices = torch.stack([ds[i]["indices"] for i in range(4)])
    views = torch.stack([ds[i]["view"] for i in range(4)])

    def loss(view: torch.Tensor | None) -> float:
        trainer = Trainer(net, ds, cfg)  # a fresh descriptor cache each time
        net.eval()  # running batch-norm statistics: the extra view does not change the others' descriptors
        with torch.no_grad():
            return trainer.loss_of(batch, indices, view).item()

    without = loss(None)
    assert loss(views) > without  # the toy's second views differ by their noise
    assert loss(batch[:, 0]) == pytest.approx(without, abs=1e-5)  # identical views add nothing
    net.train()
    assert len(Trainer(net, ds, cfg).train()) == 2 * math.ceil(len(ds) / 4)


def test_ordinal_term_orders_the_positives_by_their_distance() -> None:
    torch.manual_seed(0)
    ds = _toy_dataset()
    batch = torch.stack([ds[i]["panoramas"] for i in range(8)])
    indices = torch.stack([ds[i]["indices"] for i in range(8)])
    net = TinyNet()

    def loss(**ordinal: float) -> float:
        cfg = TrainConfig(batch_tuples=4, mining="cached", checkpoint_every=0, **ordinal)
        trainer = Trainer(net, ds, cfg)  # a fresh descriptor cache each time
        net.eval()  # running batch-norm statistics: the extra positive does not change the others' descriptors
        with torch.no_grad():
            return trainer.loss_of(batch, indices).item()

    plain = loss()
    # the toy's submaps of a place lie within 2.8 m of each other: a 100 m gap orders no pair, a 0.3 m gap most
    assert loss(ordinal_weight=1.0, ordinal_gap=100.0) == pytest.approx(plain, abs=1e-6)
    assert loss(ordinal_weight=1.0, ordinal_gap=0.3, ordinal_margin=1.0) > plain + 0.1
    trainer = Trainer(net, ds, TrainConfig(batch_tuples=4, mining="cached", checkpoint_every=0, ordinal_weight=1.0))
    extra, sign = trainer._ordinal_pairs(indices, torch.ones(8, dtype=torch.long))
    assert torch.equal(extra, torch.full((8,), 2)) and set(sign.tolist()) <= {-1.0, 0.0, 1.0}
    net.train()
    ds.lazy = True  # as the recipe trains: only the forwarded members are augmented
    cfg = TrainConfig(lr=1e-2, batch_tuples=4, epochs=2, mining="cached", ordinal_weight=1.0, ordinal_gap=0.3,
                      consistency_weight=1.0, checkpoint_every=0)  # fmt: skip
    ds.views = True
    assert len(Trainer(net, ds, cfg).train()) == 2 * math.ceil(len(ds) / 4)


def test_ring_key_weight_trains_on_the_model_files_descriptor() -> None:
    from spherevlad_ros.model.ring_key import append_ring_features

    torch.manual_seed(0)
    ds = _toy_dataset()
    net = TinyNet()
    cfg = TrainConfig(lr=1e-2, batch_tuples=4, epochs=1, mining="cached", ring_key_weight=1.0, checkpoint_every=0)
    trainer = Trainer(net, ds, cfg)
    trainer.refresh_cache()
    assert trainer.cache.shape == (60, 8 + 8)  # the toy's 8 descriptor values and 8 panorama rows
    x = ds.panoramas[:3].unsqueeze(1)
    ring = append_ring_features(torch.zeros(3, 8), x, 1.0)[:, 8:]  # the cache holds batch-statistics descriptors
    torch.testing.assert_close(trainer.cache[:3, 8:], ring)
    torch.testing.assert_close(trainer.cache.norm(dim=1), torch.ones(60))
    assert len(trainer.train()) == math.ceil(len(ds) / 4)
    with pytest.raises(ValueError, match="ring_key_weight"):
        TrainConfig(ring_key_weight=-1.0)


def test_ring_spectrum_trains_on_the_model_files_descriptor() -> None:
    from spherevlad_ros.model.ring_key import append_ring_features

    torch.manual_seed(0)
    ds = _toy_dataset()
    spectrum = {"weight": 1.0, "rings": 4, "harmonics": 2}
    cfg = TrainConfig(lr=1e-2, batch_tuples=4, epochs=1, mining="cached", ring_key_weight=1.0,
                      ring_spectrum=spectrum, checkpoint_every=0)  # fmt: skip
    trainer = Trainer(TinyNet(), ds, cfg)
    trainer.refresh_cache()
    assert trainer.cache.shape == (60, 8 + 8 + 4 * 2)  # descriptor, ring key, 4 rings x 2 harmonics
    x = ds.panoramas[:3].unsqueeze(1)
    appended = append_ring_features(torch.zeros(3, 8), x, 1.0, 1.0, 4, 2)[:, 8:]
    torch.testing.assert_close(trainer.cache[:3, 8:], appended)
    torch.testing.assert_close(trainer.cache.norm(dim=1), torch.ones(60))
    assert len(trainer.train()) == math.ceil(len(ds) / 4)
    with pytest.raises(ValueError, match="ring_spectrum"):
        TrainConfig(ring_spectrum={"weight": -1.0})


def test_init_from_starts_from_weights_with_a_fresh_optimiser(tmp_path) -> None:
    torch.manual_seed(0)
    first = Trainer(TinyNet(), _toy_dataset(), TrainConfig(lr=1e-2, batch_tuples=4, max_steps=5,
                                                           checkpoint_dir=str(tmp_path / "a")))  # fmt: skip
    first.train()
    cfg = TrainConfig(lr=1e-3, batch_tuples=4, max_steps=3, checkpoint_dir=str(tmp_path / "b"),
                      init_from=str(tmp_path / "a" / "last.pt"))  # fmt: skip
    second = Trainer(TinyNet(), _toy_dataset(), cfg)
    assert second.resume() is False  # nothing of its own to resume: weights only
    for k, v in first.module.state_dict().items():
        assert torch.equal(v, second.module.state_dict()[k]), k
    assert second.step == 0 and second.scheduler.get_last_lr() == [1e-3]
    second.train()
    assert second.step == 3 and second.resume() is True  # its own checkpoint from now on
    with pytest.raises(FileNotFoundError):
        Trainer(TinyNet(), _toy_dataset(), TrainConfig(init_from=str(tmp_path / "absent.pt"))).resume()


def test_init_from_a_model_file_starts_from_its_network(tmp_path) -> None:
    from spherevlad_ros.model import build_model, export_model

    torch.manual_seed(1)
    shipped = build_model("spherevlad++", 8, variant="invariant")
    with torch.no_grad():
        shipped.attention.gamma.fill_(0.5)  # not the fresh network's 0
    export_model(shipped.eval(), tmp_path / "m.pt", name="spherevlad++", projection=ProjectionConfig(bandwidth=8))
    trainer = Trainer(build_model("spherevlad++", 8), _toy_dataset(),
                      TrainConfig(init_from=str(tmp_path / "m.pt")))  # fmt: skip
    assert trainer.resume() is False
    for k, v in shipped.state_dict().items():
        assert torch.equal(v, trainer.module.state_dict()[k]), k


def test_train_config_rejects_bad_combinations() -> None:
    with pytest.raises(ValueError):
        TrainConfig(reduction="mean", mining="exact")
    with pytest.raises(ValueError):
        TrainConfig(mining="random")
    with pytest.raises(ValueError):
        TrainConfig(mining="exact", consistency_weight=1.0)
    with pytest.raises(ValueError):
        TrainConfig(mining="cached", consistency_weight=-1.0)
    with pytest.raises(ValueError):
        TrainConfig(mining="exact", ordinal_weight=1.0)
    with pytest.raises(ValueError):
        TrainConfig(mining="cached", ordinal_weight=1.0, ordinal_gap=-1.0)


@pytest.mark.parametrize("mining", ["exact", "cached"])
def test_checkpoint_resume_matches_an_uninterrupted_run(tmp_path, mining: str) -> None:
    def run(max_steps: int, ckpt: str, resume: bool) -> Trainer:
        torch.manual_seed(0)
        cfg = TrainConfig(
            lr=1e-2, batch_tuples=4, epochs=2, max_steps=max_steps, checkpoint_dir=ckpt, mining=mining, cache_refresh=7
        )
        trainer = Trainer(TinyNet(), _toy_dataset(), cfg)
        if resume:
            assert trainer.resume()
        trainer.train()
        return trainer

    straight = run(30, str(tmp_path / "a"), False)
    run(13, str(tmp_path / "b"), False)  # interrupted inside epoch 0 ...
    resumed = run(30, str(tmp_path / "b"), True)  # ... and finished, crossing into epoch 1
    assert resumed.step == straight.step == 30
    assert [h["loss"] for h in resumed.history] == pytest.approx([h["loss"] for h in straight.history], abs=1e-6)
    for k, v in straight.module.state_dict().items():
        assert torch.allclose(v.float(), resumed.module.state_dict()[k].float(), atol=1e-6), k
    assert (tmp_path / "b" / "last.pt").exists()


# -- recipe and command line -------------------------------------------------------------------------------------
def test_recipe_runs_without_kitti(tmp_path) -> None:
    from spherevlad_ros.core.submaps import SubmapConfig
    from spherevlad_ros.training.recipe import kitti_sources, load_recipe

    recipe = load_recipe(Path(__file__).resolve().parent.parent / "config" / "default_model.yaml")
    assert recipe["models"] == ["spherevlad", "spherevlad++"] and recipe["data"]["sim"]
    assert recipe["train_per_model"]["spherevlad++"]["init_from_model"] == "spherevlad"  # trained first
    spec = {**recipe["data"]["kitti"], "root": str(tmp_path / "absent")}
    assert kitti_sources(spec, SubmapConfig()) == []


def test_export_command_writes_a_loadable_model(tmp_path) -> None:
    from spherevlad_ros.cli import main
    from spherevlad_ros.model import build_model, load_model

    torch.manual_seed(0)
    net = build_model("spherevlad", bandwidth=8)
    torch.save({"model": net.state_dict(), "step": 3, "config": {"lr": 1e-3}}, tmp_path / "last.pt")
    out = tmp_path / "m.pt"
    args = ["export", "--checkpoint", str(tmp_path / "last.pt"), "--model", "spherevlad", "--output", str(out)]
    assert main([*args, "--bandwidth", "8", "--variant", "official", "--voxel", "0"]) == 0
    loaded = load_model(out, device="cpu")
    assert loaded.metadata["training"]["steps"] == 3 and loaded.metadata["bandwidth"] == 8
    assert loaded.variant == "official" and loaded.projection.voxel == 0.0
    assert loaded.projection.canonical_yaw and loaded.projection.subcolumns == 4  # what ships, by default
    pano = torch.zeros(2, 1, 16, 16)
    with torch.no_grad():
        assert torch.allclose(loaded.encode_panoramas(pano), net.eval()(pano), atol=1e-5)
    assert main([*args, "--bandwidth", "8", "--signal", "height", "--height-offset", "1.7"]) == 0
    height = load_model(out, device="cpu").projection
    assert (height.signal, height.height_offset, height.height_span) == ("height", 1.7, 8.0)
    assert main([*args, "--bandwidth", "8", "--ring-key-weight", "1"]) == 0
    ring = load_model(out, device="cpu")
    assert ring.ring_key_weight == 1.0 and ring.dim == 512 + 16
    assert "--ring-key-weight 1" in ring.metadata["training"]["command"]
    assert main([*args, "--bandwidth", "8", "--ring-spectrum-weight", "1", "--ring-spectrum-rings", "4"]) == 0
    spec = load_model(out, device="cpu")
    assert spec.ring_spectrum is not None and (spec.ring_spectrum.rings, spec.ring_spectrum.harmonics) == (4, 8)
    assert spec.dim == 512 + 4 * 8 and "--ring-spectrum-rings 4" in spec.metadata["training"]["command"]


def test_recipe_ring_key_weight_per_model() -> None:
    from spherevlad_ros.training.run import ring_key_weight_of

    assert ring_key_weight_of({}, "spherevlad++") == 0.0
    assert ring_key_weight_of({"export": {"ring_key_weight": 0.5}}, "spherevlad") == 0.5
    recipe = {"export": {"ring_key_weight": {"spherevlad++": 1}}}
    assert ring_key_weight_of(recipe, "spherevlad++") == 1.0 and ring_key_weight_of(recipe, "spherevlad") == 0.0
    with pytest.raises(ValueError, match="ring_key_weight"):
        ring_key_weight_of({"export": {"ring_key_weight": "high"}}, "spherevlad++")


def test_recipe_ring_spectrum_per_model() -> None:
    from spherevlad_ros.model.ring_key import RingSpectrum
    from spherevlad_ros.training.run import ring_spectrum_of

    assert ring_spectrum_of({}, "spherevlad++") is None
    every = {"export": {"ring_spectrum": {"weight": 0.5}}}
    assert ring_spectrum_of(every, "spherevlad") == RingSpectrum(0.5, 16, 8)
    recipe = {"export": {"ring_spectrum": {"spherevlad++": {"weight": 1, "rings": 8, "harmonics": 4}}}}
    assert ring_spectrum_of(recipe, "spherevlad++") == RingSpectrum(1.0, 8, 4)
    assert ring_spectrum_of(recipe, "spherevlad") is None
    with pytest.raises(ValueError, match="ring_spectrum"):
        ring_spectrum_of({"export": {"ring_spectrum": {"weight": "high"}}}, "spherevlad++")


def _random_training_data(seed: int = 0):
    """Two loops of 30 submaps of random points, projected at bandwidth 8 (a recipe's TrainingData)."""
    from spherevlad_ros.training.recipe import TrainingData

    pos, groups = _two_loops(30)
    rng = np.random.default_rng(seed)
    points = [rng.uniform(-20, 20, (500, 3)).astype(np.float32) for _ in pos]
    pano = torch.from_numpy(np.stack([project_numpy(p, ProjectionConfig(bandwidth=8)) for p in points]))
    return TrainingData(pano, pos, np.zeros(len(pos)), groups, np.arange(len(pos)) * 3.0,
                        [p.astype(np.float16) for p in points])  # fmt: skip


def _two_step_recipe(tmp_path: Path, extra: dict) -> dict:
    """A bandwidth-8 recipe of 2 cached-mining steps without augmentation, checkpoints in tmp_path, plus `extra`."""
    from spherevlad_ros.training.recipe import DEFAULT_RECIPE, merge

    return merge(DEFAULT_RECIPE, {
        "projection": {"bandwidth": 8},
        "train": {"lr": 1e-3, "batch_tuples": 2, "max_steps": 2, "mining": "cached", "checkpoint_every": 0},
        "augment": {"reproject_probability": 0.0},
        "output": {"checkpoint_dir": str(tmp_path)},
        **extra,
    })  # fmt: skip


def test_recipe_finetune_stage_starts_from_the_main_stage(tmp_path) -> None:
    from spherevlad_ros.training.run import train_model

    data = _random_training_data()
    recipe = _two_step_recipe(tmp_path, {
        "finetune": {"spherevlad++": {"train": {"lr": 1e-4, "max_steps": 3, "consistency_weight": 1.0},
                                      "augment": {"reproject_probability": 1.0, "revoxel": 1.0}}},
    })  # fmt: skip
    net, record = train_model("spherevlad++", recipe, data)
    main_state = torch.load(tmp_path / "spherevlad++" / "last.pt", weights_only=True)
    ft_state = torch.load(tmp_path / "spherevlad++-finetune" / "last.pt", weights_only=True)
    assert main_state["step"] == 2 and ft_state["step"] == 3
    assert record["steps"] == 3 and record["stages"][0]["steps"] == 2
    assert record["config"]["init_from"] == str(tmp_path / "spherevlad++" / "last.pt")
    assert record["config"]["consistency_weight"] == 1.0 and record["config"]["lr"] == 1e-4
    assert any(not torch.equal(v, ft_state["model"][k]) for k, v in main_state["model"].items())
    # a rerun resumes both stages: no further step, the same weights
    net2, record2 = train_model("spherevlad++", recipe, data)
    assert record2["steps"] == 3
    for k, v in net.state_dict().items():
        assert torch.equal(v, net2.state_dict()[k]), k


def test_recipe_starts_spherevlad_plus_plus_from_spherevlad(tmp_path) -> None:
    from spherevlad_ros.training.recipe import merge
    from spherevlad_ros.training.run import train_model

    data = _random_training_data()
    recipe = _two_step_recipe(tmp_path, {
        "augment_schedule": [{"step": 1, "reproject_probability": 0.5}],
        "train_per_model": {"spherevlad++": {"init_from_model": "spherevlad", "max_steps": 0}},
        "augment_per_model": {"spherevlad++": {"reproject_probability": 1.0, "schedule": []}},
    })  # fmt: skip
    sv, _ = train_model("spherevlad", recipe, data)
    pp, record = train_model("spherevlad++", recipe, data)
    assert record["config"]["init_from"] == str(tmp_path / "spherevlad" / "last.pt")
    # no step yet: SphereVLAD's weights, and the attention, gamma = 0, is the identity
    pano = data.panoramas[:3].unsqueeze(1)
    with torch.no_grad():
        torch.testing.assert_close(pp.eval()(pano), sv.eval()(pano))
    bad = merge(recipe, {"train_per_model": {"spherevlad": {"init_from_model": "spherevlad++"}},
                         "output": {"checkpoint_dir": str(tmp_path / "other")}})  # fmt: skip
    train_model("spherevlad++", merge(bad, {"train_per_model": {"spherevlad++": {"init_from_model": None}}}), data)
    with pytest.raises(ValueError, match="does not fit the network"):
        train_model("spherevlad", bad, data)


def test_lazy_tuples_augment_only_the_forwarded_members() -> None:
    ds = _toy_dataset()
    calls = []

    def counting(pano, rng, points=None):
        calls.append(1)
        return pano  # deterministic, so the lazy run must equal the eager one

    ds.augmenter, ds.lazy = counting, True
    item = ds[0]
    assert "panoramas" not in item and item["seeds"].shape == (23,)
    assert torch.equal(ds.member(3, 7), ds.member(3, 7))
    calls.clear()
    cfg = TrainConfig(lr=1e-2, batch_tuples=4, epochs=2, mining="cached", checkpoint_every=0)
    histories = []
    for lazy in (True, False):
        torch.manual_seed(0)
        ds.lazy = lazy
        trainer = Trainer(TinyNet(), ds, cfg)
        histories.append([h["loss"] for h in trainer.train()])
        if lazy:
            assert len(calls) == 5 * trainer.tuples_seen  # only the 5 forwarded members of each tuple
    assert histories[0] == pytest.approx(histories[1], abs=1e-6)
    with pytest.raises(ValueError, match="lazy"):
        Trainer(TinyNet(), ds, TrainConfig(mining="exact")).loss_of(
            None, item["indices"][None], seeds=item["seeds"][None]
        )


def test_density_augmentation_draws_a_voxel_and_a_share_of_points() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-20, 20, (4000, 3)).astype(np.float32)
    cfg = AugmentConfig(reproject_probability=1.0, revoxel_choices=(0.0, 2.0), keep_fraction=0.3,
                        projection=ProjectionConfig(bandwidth=8))  # fmt: skip
    aug = Augmenter(cfg)
    panos = [aug(torch.zeros(16, 16), np.random.default_rng(s), lambda: points) for s in range(6)]
    assert all(p.shape == (16, 16) for p in panos)
    assert len({p.numpy().tobytes() for p in panos}) == 6
    for bad in ({"revoxel_choices": (-1.0,)}, {"keep_fraction": 0.0}):
        with pytest.raises(ValueError):
            AugmentConfig(**bad)


def test_recipe_stages_switch_the_network_variant(tmp_path) -> None:
    from spherevlad_ros.training.recipe import DEFAULT_RECIPE, merge
    from spherevlad_ros.training.run import train_model, variant_of

    data = _random_training_data()
    recipe = merge(DEFAULT_RECIPE, {
        "projection": {"bandwidth": 8},
        "train": {"lr": 1e-3, "batch_tuples": 2, "max_steps": 1, "mining": "cached", "checkpoint_every": 0},
        "augment": {"reproject_probability": 0.0},
        "network": {"variant": "official"},
        "finetune": {"spherevlad": [{"train": {"max_steps": 2}},
                                    {"variant": "invariant", "train": {"max_steps": 3}}]},
        "output": {"checkpoint_dir": str(tmp_path)},
    })  # fmt: skip
    assert variant_of(recipe, "spherevlad") == "invariant" and variant_of(recipe, "spherevlad++") == "official"
    net, record = train_model("spherevlad", recipe, data)
    assert net.invariant and record["variant"] == "invariant" and record["steps"] == 3
    assert [s["steps"] for s in record["stages"]] == [1, 2]
    assert (tmp_path / "spherevlad-finetune2" / "last.pt").exists()


def test_recipe_stage_trains_on_its_own_data_section(tmp_path, monkeypatch) -> None:
    from spherevlad_ros.training import run
    from spherevlad_ros.training.recipe import DEFAULT_RECIPE, merge

    data, own = _random_training_data(), _random_training_data(1)
    loaded = []

    def fake_load(recipe: dict, key: str = "data", log=None):
        loaded.append((key, recipe["submap"]["voxel_size"], recipe["projection"]["subcolumns"]))
        return own if key == "data" else None

    monkeypatch.setattr(run, "load_data", fake_load)
    recipe = merge(DEFAULT_RECIPE, {
        "projection": {"bandwidth": 8},
        "train": {"lr": 1e-3, "batch_tuples": 2, "max_steps": 1, "mining": "cached", "checkpoint_every": 0},
        "augment": {"reproject_probability": 0.0},
        "finetune": {"spherevlad": [{"recipe": {"submap": {"voxel_size": 0.2}, "projection": {"subcolumns": 4}},
                                     "train": {"max_steps": 2}}]},
        "output": {"checkpoint_dir": str(tmp_path)},
    })  # fmt: skip
    _, record = run.train_model("spherevlad", recipe, data)
    assert loaded == [("data", 0.2, 4), ("validation", 0.2, 4)]
    assert record["data"]["fingerprint"] == own.fingerprint() != data.fingerprint()
    assert record["steps"] == 2 and record["stages"][0]["steps"] == 1


def test_report_tables_read_a_held_out_section() -> None:
    from spherevlad_ros.training.report import markdown_tables

    cell = {"spherevlad++": {"queries": 9, "recall_at_1": 0.5}, "histogram": {"queries": 9, "recall_at_1": 1.0}}
    text = markdown_tables({"sim_heldout": {"urban/vlp16/seed101": {"revisits_same": cell}}})
    assert "| urban/vlp16/seed101 | revisits_same | 50.0 | n/a | n/a | 100.0 | 9 |" in text


def test_extra_windows_cut_the_same_drive_again_from_fewer_scans(tmp_path) -> None:
    from spherevlad_ros.core.submaps import SubmapCache, SubmapConfig
    from spherevlad_ros.training.recipe import sim_source, window_config

    spec = {"preset": "village", "sensor": "vlp16", "seed": 5, "length": 40.0, "revisit": "none", "scan_spacing": 2.0}
    cfg = SubmapConfig(spacing=5.0, window=20.0, radius=40.0, voxel_size=0.4, max_scans=20)
    assert window_config(cfg, 10.0).max_scans == 10 and window_config(cfg, 10.0).min_step == cfg.min_step
    with pytest.raises(ValueError, match="extra_windows"):
        window_config(cfg, 0.0)
    cache = SubmapCache(tmp_path)
    src = sim_source(spec, cfg, cache, [10.0])
    n = len(src.submaps) // 2
    full, short = src.submaps[:n], src.submaps[n:]
    assert n > 2 and len(short) == n
    # the same key poses, each seen from about half the scans
    np.testing.assert_allclose([s.position for s in short], [s.position for s in full])
    assert all(len(a.scan_stamps) < len(b.scan_stamps) for a, b in zip(short[1:-1], full[1:-1], strict=True))
    again = sim_source(spec, cfg, cache, [10.0])  # both windows come from the cache
    assert [len(s.points) for s in again.submaps] == [len(s.points) for s in src.submaps]


def test_half_windows_cut_each_key_pose_from_one_side_only(tmp_path) -> None:
    from spherevlad_ros.core.submaps import SubmapCache, SubmapConfig, build_one_sided_submaps
    from spherevlad_ros.training.recipe import sim_source

    spec = {"preset": "village", "sensor": "vlp16", "seed": 5, "length": 40.0, "revisit": "none", "scan_spacing": 2.0}
    cfg = SubmapConfig(spacing=5.0, window=20.0, radius=40.0, voxel_size=0.4, max_scans=20)
    src = sim_source(spec, cfg, SubmapCache(tmp_path), half_windows=["ahead", "behind"])
    n = len(src.submaps) // 3
    full, ahead, behind = src.submaps[:n], src.submaps[n : 2 * n], src.submaps[2 * n :]
    assert n > 2 and len(behind) == n
    for f, a, b in zip(full, ahead, behind, strict=True):
        np.testing.assert_allclose([a.position, b.position], [f.position, f.position])
        assert a.scan_stamps.min() >= f.stamp and b.scan_stamps.max() <= f.stamp  # one side of the key scan each
        assert set(a.scan_stamps) | set(b.scan_stamps) <= set(f.scan_stamps)
    # a drive's first full submap is already one-sided: the same scans as its "ahead" cut
    assert np.array_equal(full[0].scan_stamps, ahead[0].scan_stamps)
    with pytest.raises(ValueError, match="side"):
        build_one_sided_submaps([], cfg, "left")


def test_rendered_views_ray_cast_each_submap_again_from_a_moved_pose(tmp_path) -> None:
    from spherevlad_ros.core.submaps import SubmapCache, SubmapConfig
    from spherevlad_ros.training.recipe import RENDERED_ID, RenderedViews, sim_source

    spec = {"preset": "village", "sensor": "vlp16", "seed": 5, "length": 40.0, "revisit": "none", "scan_spacing": 2.0}
    cfg = SubmapConfig(spacing=5.0, window=20.0, radius=40.0, voxel_size=0.4, max_scans=20)
    views = RenderedViews(views=2, max_translation=4.0, scans=3)
    cache = SubmapCache(tmp_path)
    src = sim_source(spec, cfg, cache, rendered=views)
    n = len(src.submaps) // 3
    full, rendered = src.submaps[:n], src.submaps[n:]
    assert n > 2 and len(rendered) == 2 * n
    for k, r in enumerate(rendered):
        f = full[k // 2]
        offset = np.linalg.norm(r.position[:2] - f.position[:2])
        assert 0.0 < offset <= 4.0 + 1e-9 and r.id >= RENDERED_ID
        assert np.allclose(r.pose[2, :3], [0.0, 0.0, 1.0])  # still gravity aligned, turned about z only
        assert 0 < len(r.points) < len(f.points)  # three scans of the twenty
    again = sim_source(spec, cfg, cache, rendered=views)  # from the cache
    assert [len(s.points) for s in again.submaps] == [len(s.points) for s in src.submaps]
    assert RenderedViews.from_recipe({}) is None
    for bad in ({"views": 0}, {"scans": 1.5}, {"max_translation": -1.0}, {"spread": 2}):
        with pytest.raises(ValueError, match="rendered_views"):
            RenderedViews.from_recipe(bad)


@pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
def test_trained_weights_are_exported_as_the_recipe_ships_them(tmp_path) -> None:
    from spherevlad_ros.model import build_model, load_model
    from spherevlad_ros.training.recipe import DEFAULT_RECIPE, merge
    from spherevlad_ros.training.run import export_shipped

    recipe = merge(DEFAULT_RECIPE, {
        "projection": {"bandwidth": 8, "subcolumns": 1},
        "network": {"variant": "official"},
        "export": {"variant": "invariant", "projection": {"subcolumns": 4, "signal": "height"}, "ring_key_weight": 1.0,
                   "ring_spectrum": {"weight": 1.0, "rings": 4, "harmonics": 2}},
    })  # fmt: skip
    torch.manual_seed(0)
    net = build_model("spherevlad", 8, variant="official")  # trained as the official variant
    meta = export_shipped(net, tmp_path / "m.pt", "spherevlad", recipe, {"command": "test"})
    model = load_model(tmp_path / "m.pt", device="cpu")
    assert model.metadata["weights_sha256"] == meta["weights_sha256"] and model.metadata["variant"] == "invariant"
    assert model.projection.subcolumns == 4 and model.projection.signal == "height"
    assert model.dim == 512 + 16 + 4 * 2  # the network's, the ring key's 2b rows and the ring spectrum's
    points = np.random.default_rng(0).uniform(-20, 20, (3000, 3)).astype(np.float32)
    assert model.encode_points(points).shape == (model.dim,)
