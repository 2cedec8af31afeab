"""Deterministic batch sampling: which items a rank trains on at a step, from (seed, step, rank,
world size) alone, so runs are reproducible, resumable at any step and identical in their union
for any number of ranks with the same global batch.

The index stream is a sequence of epochs, each a fresh permutation of the dataset seeded by
(seed, epoch); step s of rank r takes positions ``s * B * W + r * B ... + B - 1`` of that stream
(B the per-rank batch, W the world size). Every item is seen once per epoch.

A dataset with its own ``order(seed, epoch, rank, world_size)`` (e.g. `MotionWindows`, which
keeps a streaming dataset's shards together) is sampled in that order instead: rank r's stream
is its per-epoch orders back to back, and step s takes positions ``s * B ... s * B + B - 1``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, default_collate


@functools.lru_cache(maxsize=4)
def _epoch_permutation(num_items: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(num_items)


def batch_indices(num_items: int, batch_size: int, step: int, seed: int, rank: int = 0,
                  world_size: int = 1) -> np.ndarray:
    """(batch_size,) int64 item indices for ``rank`` at ``step`` (0-based)."""
    if num_items <= 0:
        raise ValueError("cannot sample batches from an empty dataset")
    first = (step * world_size + rank) * batch_size
    positions = np.arange(first, first + batch_size)
    epochs, offsets = np.divmod(positions, num_items)
    out = np.empty(batch_size, dtype=np.int64)
    for epoch in np.unique(epochs):
        chosen = epochs == epoch
        out[chosen] = _epoch_permutation(num_items, seed, int(epoch))[offsets[chosen]]
    return out


def stream_seed(*keys: int) -> int:
    """A 63-bit seed from integer keys (e.g. seed, purpose, step, rank)."""
    return int(np.random.SeedSequence(list(keys)).generate_state(2, np.uint64)[0] >> 1)


def step_seed(seed: int, step: int, rank: int = 0) -> int:
    """A 63-bit seed for the random numbers a rank draws at a step (noise, dropout)."""
    return stream_seed(seed, step, rank)


OrderFn = Callable[[int, int, int, int], np.ndarray]
"""``order(seed, epoch, rank, world_size)`` -> this rank's item indices for the epoch."""


def ordered_batch_indices(order: OrderFn, batch_size: int, step: int, seed: int,
                          rank: int = 0, world_size: int = 1) -> np.ndarray:
    """(batch_size,) indices for ``rank`` at ``step`` from a dataset-defined epoch order."""
    first_order = order(seed, 0, rank, world_size)
    per_epoch = len(first_order)
    if per_epoch == 0:
        raise ValueError("cannot sample batches from an empty dataset")
    epochs, offsets = np.divmod(np.arange(step * batch_size, (step + 1) * batch_size), per_epoch)
    out = np.empty(batch_size, dtype=np.int64)
    for epoch in np.unique(epochs):
        chosen = epochs == epoch
        indices = first_order if epoch == 0 else order(seed, int(epoch), rank, world_size)
        out[chosen] = np.asarray(indices)[offsets[chosen]]
    return out


class StepBatchSampler(Sampler[list[int]]):
    """Yields the batch indices of steps ``start_step, start_step + 1, ... < stop_step``
    (`batch_indices`, or `ordered_batch_indices` when an ``order`` is given)."""

    def __init__(self, num_items: int, batch_size: int, seed: int, rank: int, world_size: int,
                 start_step: int, stop_step: int, order: OrderFn | None = None):
        self.args = (num_items, batch_size, seed, rank, world_size)
        self.start_step, self.stop_step = start_step, stop_step
        self.order = functools.lru_cache(maxsize=4)(order) if order is not None else None

    def __iter__(self) -> Iterator[list[int]]:
        num_items, batch_size, seed, rank, world_size = self.args
        for step in range(self.start_step, self.stop_step):
            if self.order is not None:
                yield ordered_batch_indices(self.order, batch_size, step, seed, rank,
                                            world_size).tolist()
            else:
                yield batch_indices(num_items, batch_size, step, seed, rank, world_size).tolist()

    def __len__(self) -> int:
        return max(0, self.stop_step - self.start_step)


BatchSource = Callable[[int, int], Iterator[Any]]
"""``source(start_step, stop_step)`` -> an iterator over the batches of those steps."""


def collate_items(batch: Any) -> Any:
    """`default_collate` for a list of items; a dict is taken as already batched (datasets
    whose ``__getitems__`` gathers a whole batch at once, such as `MotionWindows`)."""
    return batch if isinstance(batch, Mapping) else default_collate(batch)


def dataset_batches(dataset: Dataset, batch_size: int, seed: int, rank: int = 0,
                    world_size: int = 1, num_workers: int = 0,
                    collate: Callable = collate_items) -> BatchSource:
    """A `BatchSource` over a map-style dataset (items collated with ``collate``), in the
    dataset's own ``order`` when it has one."""
    order = getattr(dataset, "order", None)

    def source(start_step: int, stop_step: int) -> Iterator[Any]:
        sampler = StepBatchSampler(len(dataset), batch_size, seed, rank, world_size,
                                   start_step, stop_step, order if callable(order) else None)
        return iter(DataLoader(dataset, batch_sampler=sampler, num_workers=num_workers,
                               collate_fn=collate))
    return source


def callable_batches(sample: Callable[[int], Any]) -> BatchSource:
    """A `BatchSource` from ``sample(step) -> batch`` (which must itself be deterministic)."""
    def source(start_step: int, stop_step: int) -> Iterator[Any]:
        return (sample(step) for step in range(start_step, stop_step))
    return source


def to_device(batch: Any, device: torch.device) -> Any:
    """Move the tensors of a (nested dict/list/tuple) batch to ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch
