"""Batch samplers over whole trajectories, reproducible per epoch, optionally length-bucketed.

The permutation of epoch e depends only on (seed, e), not on the global RNG, so a run resumed at epoch e sees
exactly the batches the uninterrupted run would have seen (Lightning calls ``set_epoch`` on batch samplers).

Bucketing: a batch is padded to its longest trajectory, so mixing a 100-step and a 1000-step demonstration
wastes 90% of the short one's compute. With ``lengths`` given, each epoch shuffles the trajectories, cuts the
order into pools of ``bucket_pool`` batches, sorts each pool by length, cuts it into batches, and shuffles the
batches: batches hold similar lengths while epochs stay random.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from torch.utils.data import Sampler


class TrajectoryBatchSampler(Sampler[list[int]]):
    """
    Args:
        sampler: the number of trajectories, or a sampler whose order is used as is (Lightning re-creates batch
            samplers around a SequentialSampler for prediction, passing it under this name).
        batch_size, drop_last: as in ``torch.utils.data.BatchSampler``.
        shuffle, seed: per-epoch permutation from (seed, epoch).
        lengths, bucket_pool: length bucketing (see the module docstring); None disables it.
    """

    def __init__(self, sampler: int | Sampler, batch_size: int, shuffle: bool = True, seed: int = 0, drop_last: bool = False,
                 lengths: Sequence[int] | None = None, bucket_pool: int = 16) -> None:
        self.fixed_order = None if isinstance(sampler, int) else list(sampler)
        num_items = len(self.fixed_order) if self.fixed_order is not None else sampler
        if self.fixed_order is not None:
            shuffle, lengths = False, None
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if lengths is not None and len(lengths) != num_items:
            raise ValueError(f"lengths has {len(lengths)} entries for {num_items} items")
        self.num_items, self.batch_size, self.shuffle, self.seed, self.drop_last = num_items, batch_size, shuffle, seed, drop_last
        self.lengths = list(lengths) if lengths is not None else None
        self.bucket_pool = bucket_pool
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _batches(self, order: list[int]) -> list[list[int]]:
        out = [order[i : i + self.batch_size] for i in range(0, len(order), self.batch_size)]
        return [b for b in out if len(b) == self.batch_size or not self.drop_last]

    def __iter__(self) -> Iterator[list[int]]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        if self.fixed_order is not None:
            order = list(self.fixed_order)
        else:
            order = torch.randperm(self.num_items, generator=g).tolist() if self.shuffle else list(range(self.num_items))
        if self.lengths is None:
            yield from self._batches(order)
            return
        pool = self.batch_size * max(self.bucket_pool, 1)
        batches: list[list[int]] = []
        for i in range(0, len(order), pool):
            chunk = sorted(order[i : i + pool], key=lambda j: self.lengths[j])
            batches += self._batches(chunk)
        if self.shuffle:
            batches = [batches[i] for i in torch.randperm(len(batches), generator=g).tolist()]
        yield from batches

    def __len__(self) -> int:
        if self.lengths is None:
            full, rest = divmod(self.num_items, self.batch_size)
            return full + (1 if rest and not self.drop_last else 0)
        return sum(1 for _ in self._batches_count())

    def _batches_count(self) -> Iterator[int]:
        pool = self.batch_size * max(self.bucket_pool, 1)
        for i in range(0, self.num_items, pool):
            n = min(pool, self.num_items - i)
            full, rest = divmod(n, self.batch_size)
            yield from range(full + (1 if rest and not self.drop_last else 0))


def padding_fraction(lengths: Sequence[int], batches: Sequence[Sequence[int]]) -> float:
    """Padded steps / all steps of a set of batches (each padded to its longest trajectory)."""
    padded = total = 0
    for b in batches:
        longest = max(lengths[i] for i in b)
        total += longest * len(b)
        padded += sum(longest - lengths[i] for i in b)
    return padded / max(total, 1)
