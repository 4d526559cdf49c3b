"""Trainer: Adam + StepLR on the lazy quadruplet loss, seeded tuples, checkpoints and resume, CPU / CUDA / torchrun.

One process per device. Under `torchrun` (WORLD_SIZE > 1 in the environment) it joins the process group
(NCCL on CUDA, Gloo on CPU), wraps the model in DistributedDataParallel and shards the anchors with the
DistributedSampler-based `AnchorSampler`; rank 0 alone writes checkpoints.

Every tuple is a pure function of (seed, epoch, anchor): the tuple's members and augmentations come from
`numpy.random.default_rng([seed, epoch, anchor])`, so a resumed run continues with exactly the tuples the
interrupted one would have seen, whatever the number of workers.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import pickle
import time
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset

from spherevlad_ros.core.allocator import retain_freed_memory
from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.model.model_file import load_model
from spherevlad_ros.model.ring_key import RingSpectrum, append_ring_features
from spherevlad_ros.training.augment import Augmenter
from spherevlad_ros.training.loss import (
    REDUCTIONS,
    hardest_indices,
    lazy_quadruplet_loss,
    reduced_quadruplet_loss,
    split_tuple,
)
from spherevlad_ros.training.sampler import AnchorSampler
from spherevlad_ros.training.tuples import TupleMiner

LOG = logging.getLogger(__name__)
MINING = ("exact", "cached", "none")


@dataclass
class TrainConfig:
    """Optimisation settings (defaults: the paper's Adam at 1e-4, margins 0.5 / 0.2, lazy "max" reduction)."""

    lr: float = 1e-4
    weight_decay: float = 0.0
    lr_step: int = 1000
    """StepLR period in optimiser steps."""
    lr_gamma: float = 0.5
    batch_tuples: int = 2
    epochs: int = 1
    max_steps: int | None = None
    max_time_s: float | None = None
    """Stop (with a checkpoint) after the first step that ends past this many seconds of training."""
    margin1: float = 0.5
    margin2: float = 0.2
    reduction: str = "max"
    mining: str = "exact"
    """How the "max" loss finds the hardest members: "exact" forwards all 22 without gradient, then the 5 that set
    the loss with gradient (the same loss and gradient as "none", about 1.5x cheaper); "cached" picks them from a
    descriptor cache of every submap (refreshed every `cache_refresh` steps, updated by each step's fresh
    descriptors) and forwards only those 5 (about 5x cheaper than "none", stale by up to `cache_refresh` steps,
    like PointNetVLAD's cached hard-negative mining); "none" forwards and back-propagates all 22 (required by
    "mean")."""
    cache_refresh: int = 200
    consistency_weight: float = 0.0
    """Weight of the yaw-consistency term: the squared distance between the anchor's descriptor and that of a
    second, independently augmented view of the anchor (the dataset's "view", see `TupleDataset(views=True)`),
    added to the quadruplet loss. 0 (default): the paper's loss alone."""
    ordinal_weight: float = 0.0
    """Weight of the ordering term between a tuple's positives: when one lies at least `ordinal_gap` metres
    farther from the anchor than another, [ordinal_margin + d(a, nearer) - d(a, farther)]_+ (squared descriptor
    distances), so a neighbour submap a few metres on does not rank above the place itself. Needs mining "cached"
    and 2+ positives; one more member per tuple is forwarded (the positive that is not the hardest). 0 (default):
    off."""
    ordinal_margin: float = 0.05
    ordinal_gap: float = 2.0
    ring_key_weight: float = 0.0
    """Train on the descriptor a model file with this `ring_key_weight` gives (the network's followed by the
    panorama's ring key, `model.ring_key`): mining, the cache and every loss term use it. 0 (default): the
    network's descriptor alone."""
    ring_spectrum: dict | None = None
    """{weight, rings, harmonics}: the ring spectrum as well, as a model file with this `ring_spectrum` appends it
    (`model.ring_key.RingSpectrum`). None (default): none."""
    init_from: str | None = None
    """Checkpoint (a `last.pt`) or model file (a shipped `spherevlad_ros/models/<name>.pt`) whose network weights
    start a run that has no checkpoint of its own to resume; optimiser, scheduler and step count start fresh
    (fine-tuning). A SphereVLAD checkpoint can start SphereVLAD++:
    its attention then keeps its initialisation, gamma = 0, which is the identity."""
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    workers: int = 0
    retain_memory: bool = True
    """Keep freed heap memory in the process for the next step (`core.allocator.retain_freed_memory`): the same
    large activations are allocated every step, and memory returned to the OS is faulted in again."""
    checkpoint_dir: str | None = None
    checkpoint_every: int = 50
    log_every: int = 10
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {self.reduction!r}")
        if self.batch_tuples < 1 or self.epochs < 1:
            raise ValueError("batch_tuples and epochs must be >= 1")
        if self.lr <= 0.0 or self.lr_step < 1 or not 0.0 < self.lr_gamma <= 1.0:
            raise ValueError("need lr > 0, lr_step >= 1 and lr_gamma in (0, 1]")
        if self.mining not in MINING:
            raise ValueError(f"mining must be one of {MINING}, got {self.mining!r}")
        if self.mining != "none" and self.reduction != "max":
            raise ValueError(f"mining {self.mining!r} needs reduction 'max' (the 'mean' loss has gradient everywhere)")
        if self.cache_refresh < 1:
            raise ValueError("cache_refresh must be >= 1")
        if self.consistency_weight < 0.0:
            raise ValueError("consistency_weight must be >= 0")
        if self.consistency_weight > 0.0 and self.mining != "cached":
            raise ValueError("consistency_weight needs mining 'cached'")
        if self.ordinal_weight < 0.0 or self.ordinal_margin < 0.0 or self.ordinal_gap < 0.0:
            raise ValueError("ordinal_weight, ordinal_margin and ordinal_gap must be >= 0")
        if self.ordinal_weight > 0.0 and self.mining != "cached":
            raise ValueError("ordinal_weight needs mining 'cached'")
        if not math.isfinite(self.ring_key_weight) or self.ring_key_weight < 0.0:
            raise ValueError("ring_key_weight must be a finite number >= 0")
        if self.ring_spectrum is not None:
            RingSpectrum.from_dict(self.ring_spectrum)


class TupleDataset(Dataset):
    """Item i = {"panoramas": augmented (1 + P + N + 1, 1, 2b, 2b), "indices": their submaps (1 + P + N + 1,)}
    of the tuple anchored at anchors[i]; with `views`, also "view": a second augmentation of the anchor
    (1, 2b, 2b), or of another cut of its key pose (`TupleConfig.sibling_views`), drawn after the members so the
    tuple itself stays the same.

    With `lazy`, items hold no panoramas but "seeds" (one per member, plus the view's last): the trainer then
    augments only the members it forwards (`member`), which is what cached mining needs (5 of 22).
    """

    def __init__(
        self,
        panoramas: torch.Tensor,
        miner: TupleMiner,
        augmenter: Augmenter | None = None,
        points: Callable[[int], np.ndarray | None] | None = None,
        seed: int = 0,
        anchors: np.ndarray | None = None,
        views: bool = False,
        lazy: bool = False,
    ):
        if panoramas.dim() != 3 or panoramas.shape[0] != len(miner):
            raise ValueError(f"panoramas must be (M, 2b, 2b) with M = {len(miner)} submaps")
        self.panoramas = panoramas
        self.miner = miner
        self.augmenter = augmenter
        self.points = points
        self.seed = int(seed)
        self.anchors = miner.anchors() if anchors is None else np.asarray(anchors, np.int64)
        if len(self.anchors) == 0:
            raise ValueError("no submap has enough positives and negatives to anchor a tuple")
        self.epoch = 0
        self.views = bool(views)
        self.lazy = bool(lazy)

    def __len__(self) -> int:
        return len(self.anchors)

    def member(self, index: int, seed: int) -> torch.Tensor:
        """The augmented panorama (2b, 2b) of submap `index` drawn from `seed` (a lazy item's seeds)."""
        pano = self.panoramas[index]
        if self.augmenter is None:
            return pano
        getter = (lambda: self.points(int(index))) if self.points is not None else None
        return self.augmenter(pano, np.random.default_rng(int(seed)), getter)

    def view(self, anchor: int, seed: int) -> torch.Tensor:
        """The anchor's second view (2b, 2b) drawn from `seed`: the augmented anchor, or with the miner's
        `sibling_views` another cut of its key pose."""
        return self.member(self.miner.view_of(anchor, np.random.default_rng([int(seed), 1])), int(seed))

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        anchor = int(self.anchors[i])
        rng = np.random.default_rng([self.seed, self.epoch, anchor])
        members = self.miner.sample(anchor, rng).indices()
        if self.lazy:
            seeds = rng.integers(0, 2**62, size=len(members) + 1)
            return {"indices": torch.from_numpy(members), "seeds": torch.from_numpy(seeds)}
        out = []
        for m in members:
            pano = self.panoramas[m]
            if self.augmenter is not None:
                getter = (lambda m=m: self.points(int(m))) if self.points is not None else None
                pano = self.augmenter(pano, rng, getter)
            out.append(pano)
        item = {"panoramas": torch.stack(out).unsqueeze(1), "indices": torch.from_numpy(members)}
        if self.views:
            source = self.miner.view_of(anchor, rng)
            pano = self.panoramas[source]
            if self.augmenter is not None:
                getter = (lambda: self.points(source)) if self.points is not None else None
                pano = self.augmenter(pano, rng, getter)
            item["view"] = pano.unsqueeze(0)
        return item


def pick_device(name: str = "auto") -> torch.device:
    """ "auto": the local rank's CUDA device when CUDA is present, else the CPU."""
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        return torch.device("cpu")
    return torch.device(name)


@contextlib.contextmanager
def frozen_bn_stats(model: nn.Module) -> Iterator[None]:
    """Batch norm keeps using batch statistics but stops updating its running statistics."""
    saved = []
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            saved.append((m, m.momentum))
            m.momentum = 0.0
    try:
        yield
    finally:
        for m, momentum in saved:
            m.momentum = momentum


def _starting_weights(path: Path, device: torch.device) -> dict:
    """{"model": state_dict, "step": ...} of a training checkpoint, or of a model file (TorchScript, e.g. a shipped
    spherevlad_ros/models/*.pt, loaded and verified: its network's weights, the step its metadata records)."""
    scripted = False
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            scripted = any(name.split("/", 1)[-1].startswith("code/") for name in archive.namelist())
    if not scripted:
        return load_checkpoint(path, device)
    loaded = load_model(path, device=device)
    tensors = {k.removeprefix("net."): v for k, v in loaded.module.state_dict().items()}
    training = loaded.metadata.get("training") or {}
    record = training.get("record") or training  # `spherevlad train`'s record, or `spherevlad export`'s
    step = record.get("steps", "?") if isinstance(record, dict) else "?"
    return {"model": {k: tensors[k] for k in loaded.metadata["state_keys"]}, "step": step}


def load_checkpoint(path: str | Path, device: torch.device | str = "cpu", *, bare_state_dict: bool = False) -> dict:
    """A training checkpoint (its weights under "model"); with `bare_state_dict`, a plain state_dict is accepted
    as {"model": it}. ValueError naming the file when it is neither (garbage, truncated, another pickle)."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError) as exc:
        raise ValueError(f"{path} is not a readable training checkpoint ({type(exc).__name__})") from exc
    if bare_state_dict and isinstance(state, dict) and "model" not in state:
        state = {"model": state}
    if not isinstance(state, dict) or not isinstance(state.get("model"), dict):
        raise ValueError(f"{path} is not a training checkpoint (no 'model' weights)")
    return state


def _atomic_save(obj: object, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class Trainer:
    """Trains `model` (panoramas (B, 1, 2b, 2b) -> unit descriptors (B, D)) on a TupleDataset."""

    def __init__(self, model: nn.Module, dataset: TupleDataset, config: TrainConfig | None = None):
        self.config = config or TrainConfig()
        spectrum = self.config.ring_spectrum
        self._ring_spectrum = RingSpectrum.from_dict(spectrum) if spectrum is not None else None
        cfg = self.config
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        self.device = pick_device(cfg.device)
        if self.distributed and not dist.is_initialized():
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.rank = dist.get_rank() if self.distributed else 0
        set_torch_threads(cfg.threads or None)
        if cfg.retain_memory:
            retain_freed_memory()
        torch.manual_seed(cfg.seed)
        self.module = model.to(self.device)
        self.model: nn.Module = self.module
        if self.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = nn.parallel.DistributedDataParallel(self.module, device_ids=ids)
        self.dataset = dataset
        self.num_pos = dataset.miner.config.num_positives
        self.num_neg = dataset.miner.config.num_negatives
        if cfg.ordinal_weight > 0.0 and self.num_pos < 2:
            raise ValueError("ordinal_weight needs tuples with 2 or more positives")
        self.optimizer = torch.optim.Adam(self.module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
        self.sampler = AnchorSampler(dataset.anchors, seed=cfg.seed, shuffle=True)
        self.step = 0
        self.epoch = 0
        self.epoch_batches = 0
        self.train_seconds = 0.0
        self.tuples_seen = 0
        self.history: list[dict] = []
        self.cache: torch.Tensor | None = None
        self.cache_step = 0
        self._clock = time.monotonic()

    # -- checkpoints -------------------------------------------------------------------------------------------
    def checkpoint_path(self) -> Path | None:
        """Where the latest checkpoint lives (None when checkpoints are off)."""
        return None if self.config.checkpoint_dir is None else Path(self.config.checkpoint_dir) / "last.pt"

    def state(self) -> dict:
        """Everything needed to resume."""
        return {
            "model": self.module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "epoch_batches": self.epoch_batches,
            "train_seconds": self.train_seconds,
            "tuples_seen": self.tuples_seen,
            "history": self.history,
            "config": asdict(self.config),
            "torch_rng": torch.get_rng_state(),
            "cache": None if self.cache is None else self.cache.cpu(),
            "cache_step": self.cache_step,
        }

    def save_checkpoint(self) -> Path | None:
        """Write the checkpoint atomically (rank 0 only)."""
        path = self.checkpoint_path()
        if path is None or self.rank != 0:
            return None
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_save(self.state(), path)
        return path

    def resume(self, path: str | Path | None = None) -> bool:
        """Load a checkpoint (default: checkpoint_dir/last.pt); False when there is none."""
        path = Path(path) if path is not None else self.checkpoint_path()
        if path is None or not path.exists():
            return self._init_weights()
        state = load_checkpoint(path, self.device)
        self.module.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self.epoch = int(state["epoch"])
        self.epoch_batches = int(state["epoch_batches"])
        self.train_seconds = float(state["train_seconds"])
        self.tuples_seen = int(state["tuples_seen"])
        self.history = list(state["history"])
        torch.set_rng_state(state["torch_rng"])
        cache = state.get("cache")
        self.cache = None if cache is None else cache.to(self.device)
        self.cache_step = int(state.get("cache_step", 0))
        LOG.info("resumed from %s at step %d (epoch %d, batch %d)", path, self.step, self.epoch, self.epoch_batches)
        return True

    def _init_weights(self) -> bool:
        """Start from `init_from`'s model weights (fresh optimiser and schedule); False: nothing resumed."""
        if not self.config.init_from:
            return False
        path = Path(self.config.init_from)
        if not path.exists():
            raise FileNotFoundError(f"init_from checkpoint {path} does not exist")
        state = _starting_weights(path, self.device)
        missing, unexpected = self.module.load_state_dict(state["model"], strict=False)
        if unexpected or any(not k.startswith("attention.") for k in missing):
            raise ValueError(f"init_from checkpoint {path} does not fit the network: missing {missing}, "
                             f"unexpected {unexpected}")  # fmt: skip
        # a SphereVLAD checkpoint in SphereVLAD++: the attention keeps its initialisation, gamma = 0, the identity
        LOG.info("initialised from the weights of %s (step %s of that run)%s", path, state.get("step"),
                 " without attention (it starts as the identity)" if missing else "")  # fmt: skip
        return False

    # -- optimisation --------------------------------------------------------------------------------------------
    @torch.no_grad()
    def refresh_cache(self, batch: int = 32) -> None:
        """Descriptors of every (unaugmented) submap, batch statistics as in training, running stats untouched."""
        pano = self.dataset.panoramas
        parts = []
        with frozen_bn_stats(self.module):
            for i in range(0, len(pano), batch):
                parts.append(self._describe(self.module, pano[i : i + batch].unsqueeze(1).to(self.device)).float())
        self.cache = torch.cat(parts)
        self.cache_step = self.step

    def _describe(self, net: nn.Module, panoramas: torch.Tensor) -> torch.Tensor:
        """The descriptors training works with: the network's, with the ring key and spectrum appended if configured."""
        out = net(panoramas)
        weight = self.config.ring_key_weight
        spectrum = self._ring_spectrum
        if weight <= 0.0 and spectrum is None:
            return out
        if spectrum is None:
            return append_ring_features(out, panoramas, weight)
        return append_ring_features(out, panoramas, weight, spectrum.weight, spectrum.rings, spectrum.harmonics)

    def _lazy_inputs(
        self, indices: torch.Tensor, seeds: torch.Tensor, idx: torch.Tensor, extra: torch.Tensor | None
    ) -> torch.Tensor:
        """Augmented panoramas (B * 5 [+ B views] [+ B extra positives], 1, 2b, 2b) of the chosen members of lazy
        tuples."""
        picked = [self.dataset.member(int(indices[r, c]), int(seeds[r, c])) for r in range(len(idx)) for c in idx[r]]
        if self.config.consistency_weight > 0.0:
            picked += [self.dataset.view(int(indices[r, 0]), int(seeds[r, -1])) for r in range(len(idx))]
        if extra is not None:
            picked += [self.dataset.member(int(indices[r, c]), int(seeds[r, c])) for r, c in enumerate(extra)]
        return torch.stack(picked).unsqueeze(1).to(self.device)

    def _ordinal_pairs(self, indices: torch.Tensor, star: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per tuple, the positive column to forward besides the hardest positive `star` (B,), and +1 / -1 / 0:
        the hardest positive is the farther / nearer one by at least `ordinal_gap` metres, or neither."""
        pos = self.dataset.miner.positions
        idx = indices.cpu().numpy()
        gaps = torch.from_numpy(np.linalg.norm(pos[idx[:, 1 : 1 + self.num_pos], :2] - pos[idx[:, :1], :2], axis=-1))
        star = star.cpu()
        rows = torch.arange(len(idx))
        star_gap = gaps[rows, star - 1]
        # the positive farthest from the hardest one in metres: the pair that says most about the ordering
        other = (gaps - star_gap.unsqueeze(1)).abs().argmax(1)
        diff = star_gap - gaps[rows, other]
        gap = self.config.ordinal_gap
        sign = torch.where(diff >= gap, 1.0, torch.where(-diff >= gap, -1.0, 0.0))
        return other + 1, sign

    def loss_of(
        self,
        batch: torch.Tensor | None,
        indices: torch.Tensor | None = None,
        view: torch.Tensor | None = None,
        seeds: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Loss of a batch of tuples (B, T, 1, 2b, 2b) (indices (B, T): their submaps), with its graph; `view`
        (B, 1, 2b, 2b): second views of the anchors for the consistency term (consistency_weight > 0).
        Lazy tuples (cached mining only) give `seeds` (B, T + 1) instead of `batch` and `view`."""
        cfg = self.config
        lazy = batch is None
        if lazy and (seeds is None or indices is None or cfg.mining != "cached"):
            raise ValueError("lazy tuples need cached mining, their indices and seeds")
        b, t = indices.shape if lazy else batch.shape[:2]
        rows = torch.arange(b, device=self.device).unsqueeze(1)
        if cfg.mining == "cached":
            if indices is None:
                raise ValueError("cached mining needs the tuples' submap indices")
            if self.cache is None or self.step - self.cache_step >= cfg.cache_refresh:
                self.refresh_cache()
            idx = hardest_indices(self.cache[indices.to(self.device)], self.num_pos, self.num_neg)
            consistency = cfg.consistency_weight > 0.0 and (view is not None or lazy)
            extra = sign = None
            if cfg.ordinal_weight > 0.0:
                extra, sign = self._ordinal_pairs(indices, idx[:, 1])
            if lazy:
                inputs = self._lazy_inputs(indices, seeds, idx.cpu(), extra)
            else:
                inputs = batch[rows, idx].flatten(0, 1)
                if consistency:
                    inputs = torch.cat([inputs, view.to(self.device)])
                if extra is not None:
                    inputs = torch.cat([inputs, batch[rows[:, 0], extra.to(self.device)]])
            out = self._describe(self.model, inputs)
            five = out[: b * 5].view(b, 5, -1)
            self.cache[indices.to(self.device)[rows, idx]] = five.detach().float()
            loss = reduced_quadruplet_loss(five, cfg.margin1, cfg.margin2)
            if consistency:
                loss = loss + cfg.consistency_weight * (five[:, 0] - out[b * 5 : b * 6]).pow(2).sum(-1).mean()
            if extra is not None and sign is not None:
                other = out[-b:]
                self.cache[indices.to(self.device)[rows[:, 0], extra.to(self.device)]] = other.detach().float()
                d_star = (five[:, 0] - five[:, 1]).pow(2).sum(-1)
                d_other = (five[:, 0] - other).pow(2).sum(-1)
                order = -sign.to(out) * (d_star - d_other)  # d(a, nearer) - d(a, farther), 0 where unordered
                term = (cfg.ordinal_margin + order).clamp(min=0.0) * sign.abs().to(out)
                loss = loss + cfg.ordinal_weight * term.mean()
            return loss
        if cfg.mining == "exact":
            with torch.no_grad():
                emb = self._describe(self.module, batch.flatten(0, 1)).view(b, t, -1)
            idx = hardest_indices(emb, self.num_pos, self.num_neg)
            with frozen_bn_stats(self.module):
                five = self._describe(self.model, batch[rows, idx].flatten(0, 1)).view(b, 5, -1)
            return reduced_quadruplet_loss(five, cfg.margin1, cfg.margin2)
        emb = self._describe(self.model, batch.flatten(0, 1)).view(b, t, -1)
        a, p, n, o = split_tuple(emb, self.num_pos, self.num_neg)
        return lazy_quadruplet_loss(a, p, n, o, cfg.margin1, cfg.margin2, cfg.reduction)

    def _tick(self) -> None:
        now = time.monotonic()
        self.train_seconds += now - self._clock
        self._clock = now

    def _stop(self) -> bool:
        cfg = self.config
        if cfg.max_steps is not None and self.step >= cfg.max_steps:
            return True
        return cfg.max_time_s is not None and self.train_seconds >= cfg.max_time_s

    def train(self, on_step: Callable[[Trainer, float], None] | None = None) -> list[dict]:
        """Run until epochs, max_steps or max_time_s is reached; returns the loss history."""
        cfg = self.config
        self.model.train()
        self._clock = time.monotonic()
        done = self._stop()
        while self.epoch < cfg.epochs and not done:
            self.sampler.set_epoch(self.epoch)
            self.dataset.epoch = self.epoch
            self.sampler.skip(self.epoch_batches * cfg.batch_tuples)
            loader = DataLoader(
                self.dataset, batch_size=cfg.batch_tuples, sampler=self.sampler, num_workers=cfg.workers
            )
            for item in loader:
                t0 = time.monotonic()
                batch = item["panoramas"].to(self.device, non_blocking=True) if "panoramas" in item else None
                self.optimizer.zero_grad(set_to_none=True)
                loss = self.loss_of(batch, item["indices"], item.get("view"), item.get("seeds"))
                if loss.requires_grad:
                    loss.backward()
                    self.optimizer.step()
                self.scheduler.step()
                self.step += 1
                self.epoch_batches += 1
                self.tuples_seen += item["indices"].shape[0]
                value = float(loss.detach())
                if not math.isfinite(value):
                    raise FloatingPointError(f"loss became {value} at step {self.step}")
                self.history.append(
                    {"step": self.step, "epoch": self.epoch, "loss": value, "seconds": time.monotonic() - t0}
                )
                if self.rank == 0 and cfg.log_every and self.step % cfg.log_every == 0:
                    recent = [h["loss"] for h in self.history[-cfg.log_every :]]
                    LOG.info("step %d epoch %d loss %.4f lr %.2e", self.step, self.epoch, np.mean(recent),
                             self.scheduler.get_last_lr()[0])  # fmt: skip
                if on_step is not None:
                    on_step(self, value)
                self._tick()
                if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                    self.save_checkpoint()
                if self._stop():
                    done = True
                    break
            else:
                self.epoch += 1
                self.epoch_batches = 0
        self._tick()
        self.save_checkpoint()
        return self.history
