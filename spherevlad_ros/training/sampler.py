"""Index-based, seeded anchor sampler: torch's DistributedSampler, plus resuming in the middle of an epoch.

DistributedSampler already gives a seeded permutation per epoch (`set_epoch`) sharded over ranks; it works
with a single process when `num_replicas=1, rank=0`, so one sampler serves CPU, one GPU and torchrun.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch.distributed as dist
from torch.utils.data import DistributedSampler


class AnchorSampler(DistributedSampler):
    """Yields positions into `anchors` (a sequence of anchor submap indices), a seeded shuffle per epoch.

    `skip(n)` drops the first n positions of the current epoch's shard: a resumed run sees exactly the tuples the
    interrupted run had not yet seen.
    """

    def __init__(
        self,
        anchors: Sequence[int],
        seed: int = 0,
        shuffle: bool = True,
        num_replicas: int | None = None,
        rank: int | None = None,
        drop_last: bool = False,
    ):
        if len(anchors) == 0:
            raise ValueError("no anchors to sample from")
        if num_replicas is None:
            num_replicas = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
        if rank is None:
            rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
        super().__init__(anchors, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=drop_last)
        self._skip = 0

    def skip(self, n: int) -> None:
        """Skip the first n items of the next iteration (this epoch only)."""
        self._skip = max(0, int(n))

    def __iter__(self) -> Iterator[int]:
        items = list(super().__iter__())
        skip, self._skip = self._skip, 0
        return iter(items[skip:])

    def __len__(self) -> int:
        return self.num_samples
