"""Devices and torch.distributed data parallelism for the trainers.

Run a trainer under ``torchrun --nproc-per-node N`` and every process becomes one rank: gloo on
CPU, nccl on CUDA (one GPU per local rank). Without torchrun's environment it is one process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from mocapkit.errors import UsageError


@dataclass(frozen=True)
class DistContext:
    """Where this process sits: rank, world size, local rank and its torch device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``auto`` (CUDA when available, else CPU), ``cpu`` or ``cuda`` -> a torch device."""
    if device not in ("auto", "cpu", "cuda"):
        raise UsageError(f"--device must be auto, cpu or cuda, not {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available")
    if device == "cpu" or not torch.cuda.is_available():
        return torch.device("cpu")
    return torch.device("cuda", local_rank % torch.cuda.device_count())


def setup_distributed(device: str = "auto") -> DistContext:
    """Join the process group torchrun describes (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
    ``MASTER_ADDR``/``PORT``) if there is one, and pick this rank's device."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    torch_device = resolve_device(device, local_rank)
    if world_size > 1 and not dist.is_initialized():
        if torch_device.type == "cuda":
            torch.cuda.set_device(torch_device)
        dist.init_process_group("nccl" if torch_device.type == "cuda" else "gloo",
                                rank=rank, world_size=world_size)
    return DistContext(rank, world_size, local_rank, torch_device)


def teardown_distributed(completed: bool = True) -> None:
    """Leave the process group. After ``completed`` work, all ranks first meet at a barrier so
    that none closes its connections while a peer still talks to it; after a failure they do
    not (the other ranks may never arrive)."""
    if dist.is_initialized():
        if completed:
            dist.barrier()
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def all_reduce_mean(values: dict[str, float], ctx: DistContext) -> dict[str, float]:
    """Average a dict of scalars over all ranks (identity on one process)."""
    if not ctx.distributed or not values:
        return values
    names = sorted(values)
    tensor = torch.tensor([values[n] for n in names], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(tensor)
    return dict(zip(names, (tensor / ctx.world_size).tolist()))


def all_gather_objects(value: Any, ctx: DistContext) -> list[Any]:
    """Every rank's ``value`` (picklable), in rank order, on every rank."""
    if not ctx.distributed:
        return [value]
    gathered: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(gathered, value)
    return gathered
