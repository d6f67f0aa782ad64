"""Tuning over several processes with ``torch.distributed`` (``torchrun --nproc_per_node N train.py …``).

The scenarios are split into contiguous shards, one per rank. Each rank simulates its shard; the
costs of all scenarios are gathered so that every rank sees the same worst case, and the
parameter gradients are summed over the ranks (only the owners of the scenarios that enter the
worst case contribute, so the sum is the single-process gradient). Every rank therefore takes the
same optimiser step. The adversary's random candidates and restarts are sharded the same way.
Checkpoints and results are written by rank 0 only. Without an initialised process group every
function here is the single-process identity.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist
from torch import Tensor

__all__ = ["world", "init_from_environment", "shard", "gather", "sum_gradients", "broadcast_object", "is_writer"]


def world() -> tuple[int, int]:
    """``(rank, size)`` of the process group, ``(0, 1)`` without one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_writer() -> bool:
    """Whether this process writes checkpoints and results (rank 0)."""
    return world()[0] == 0


def init_from_environment() -> bool:
    """Join the process group that ``torchrun`` describes in the environment (``WORLD_SIZE`` > 1):
    gloo on CPU, NCCL when CUDA is available. Returns whether a group is running."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return True


def shard(count: int, rank: int | None = None, size: int | None = None) -> slice:
    """The contiguous slice of ``count`` items that ``rank`` owns (sizes differ by at most one)."""
    r, s = world()
    rank, size = (r if rank is None else rank), (s if size is None else size)
    base, extra = divmod(count, size)
    start = rank * base + min(rank, extra)
    return slice(start, start + base + (1 if rank < extra else 0))


def gather(local: Tensor, count: int) -> list[Tensor]:
    """The ``(n_r, …)`` tensors of every rank's shard (``local`` for this rank, detached copies of
    the others), in rank order; ``count`` is the total number of rows."""
    rank, size = world()
    if size == 1:
        return [local]
    sizes = [shard(count, r, size).stop - shard(count, r, size).start for r in range(size)]
    padded = torch.zeros((max(sizes), *local.shape[1:]), dtype=local.dtype, device=local.device)
    padded[: local.shape[0]] = local.detach()
    parts = [torch.empty_like(padded) for _ in range(size)]
    dist.all_gather(parts, padded)
    return [local if r == rank else parts[r][: sizes[r]] for r in range(size)]


def sum_gradients(params: list[Tensor]) -> None:
    """Sum ``.grad`` of ``params`` over the ranks (in place)."""
    if world()[1] == 1:
        return
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)


def broadcast_object(obj):
    """Rank 0's ``obj`` on every rank."""
    if world()[1] == 1:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]
