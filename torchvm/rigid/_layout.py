"""The batch-last layout of the rigid-body algorithms (private to :mod:`torchvm.rigid`).

Inside the algorithms a batch of states is kept *batch-last*: structure first, the flattened batch
``B`` last, e.g. rotations ``(n, 3, 3, B)``, motion vectors ``(n, 6, B)``, joint vectors ``(n, B)``.
Every structural entry is then a contiguous run of ``B`` numbers, so the tiny 3×3 / 6×6 algebra of
a tree becomes a handful of large elementwise operations instead of many tiny matrix products.
The public functions take and return batch-first tensors ``(..., inner)``; :func:`batch_last_call`
is the one place where a call crosses between the two layouts.

Spatial vectors here are ``[ω; v]`` (angular first) about the world origin; the power of a force
``[n; f]`` on a motion ``[ω; v]`` is their dot product.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

__all__ = [
    "BLOCK",
    "to_batch_last",
    "from_batch_last",
    "batch_of",
    "batch_last_call",
    "matvec",
    "matmul",
    "hat",
    "crm",
]

# Batch columns processed per block: small enough for the working set (a few hundred numbers per
# sample) to stay in the CPU caches, large enough to amortise the per-operation overhead.
BLOCK = 2048

# Below this batch size a product is one broadcast multiply and a sum (fewest operations); above
# it, it accumulates with ``addcmul`` (no (..., r, k, c, B) temporary, less memory traffic).
_FEW = 64


def to_batch_last(x: Tensor, batch: torch.Size, inner: int) -> Tensor:
    """``(*x_batch, *inner dims) -> (*inner dims, B)`` with ``B = prod(batch)`` and ``x_batch``
    broadcast to ``batch``. A tensor without batch dims keeps a size-1 batch axis (it broadcasts);
    no copy is made for a tensor that came from :func:`from_batch_last`."""
    shape = x.shape[x.dim() - inner :]
    if x.dim() == inner:
        return x.unsqueeze(-1)
    x = x.expand(*batch, *shape).reshape(math.prod(batch), *shape).movedim(0, -1)
    return x if x.stride(-1) == 1 else x.contiguous()


def from_batch_last(x: Tensor, batch: torch.Size) -> Tensor:
    """Inverse of :func:`to_batch_last`: ``(*inner dims, B) -> (*batch, *inner dims)`` (a view)."""
    return x.movedim(-1, 0).reshape(tuple(batch) + tuple(x.shape[:-1]))


def batch_of(*xs: tuple[Tensor | None, int]) -> torch.Size:
    """The broadcast batch shape of ``(tensor, number of inner dims)`` pairs (``None`` skipped)."""
    return torch.broadcast_shapes(*(x.shape[: x.dim() - k] for x, k in xs if x is not None))


def _blocks(fn: Callable, size: int, xs: Sequence[Tensor | None]):
    """``fn(*xs)`` on blocks of at most :data:`BLOCK` batch columns (the last axis of every
    batch-last tensor of batch size ``size``; size-1 axes broadcast), concatenated along it."""
    if size <= BLOCK:
        return fn(*xs)
    parts = [
        fn(*(x[..., s : s + BLOCK] if x is not None and x.shape[-1] == size else x for x in xs))
        for s in range(0, size, BLOCK)
    ]
    if isinstance(parts[0], tuple):
        return tuple(torch.cat(p, -1) for p in zip(*parts))
    return torch.cat(parts, -1)


def batch_last_call(fn: Callable[..., Tensor | tuple[Tensor, ...]], batch: torch.Size, args: Sequence[Tensor | None]):
    """The round trip of a batch-first call through a batch-last algorithm.

    ``args`` are batch-last tensors (see :func:`to_batch_last`) of batch size ``prod(batch)`` or 1;
    ``fn`` runs on blocks of at most :data:`BLOCK` columns and each of its results
    ``(*inner, prod(batch))`` is returned as a contiguous batch-first ``(*batch, *inner)`` tensor.
    """
    out = _blocks(fn, math.prod(batch), args)
    if isinstance(out, tuple):
        return tuple(from_batch_last(o, batch).contiguous() for o in out)
    return from_batch_last(out, batch).contiguous()


def matvec(A: Tensor, x: Tensor) -> Tensor:
    """Batch-last matrix-vector product: ``A`` (..., r, c, B), ``x`` (..., c, B) -> (..., r, B).
    Either batch size may be 1 (broadcast)."""
    if max(A.shape[-1], x.shape[-1]) < _FEW:
        return (A * x.unsqueeze(-3)).sum(-2)
    y = A[..., 0, :] * x[..., 0:1, :]
    for k in range(1, A.shape[-2]):
        y = torch.addcmul(y, A[..., k, :], x[..., k : k + 1, :])
    return y


def matmul(A: Tensor, C: Tensor) -> Tensor:
    """Batch-last matrix product: ``A`` (..., r, k, B), ``C`` (..., k, c, B) -> (..., r, c, B)."""
    if max(A.shape[-1], C.shape[-1]) < _FEW:
        return (A.unsqueeze(-2) * C.unsqueeze(-4)).sum(-3)
    y = A[..., :, 0:1, :] * C[..., 0:1, :, :]
    for k in range(1, A.shape[-2]):
        y = torch.addcmul(y, A[..., :, k : k + 1, :], C[..., k : k + 1, :, :])
    return y


def _hat_basis() -> Tensor:
    """(9, 3): the flattened cross-product matrix of ``v`` is ``H @ v`` (``hat(v) u = v × u``)."""
    H = torch.zeros(3, 3, 3, dtype=torch.float64)
    for (r, c, k, s) in ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 0, 1, -1), (2, 1, 0, 1)):
        H[r, c, k] = s
    return H.reshape(9, 3)


def _crm_basis() -> Tensor:
    """(36, 6): the flattened motion cross-product matrix ``crm(m) = [[ω×, 0], [v×, ω×]]`` of
    ``m = [ω; v]`` is ``C @ m``; ``m × u = crm(m) u`` and ``m ×* f = −crm(m)ᵀ f``."""
    H = _hat_basis().reshape(3, 3, 3)
    C = torch.zeros(6, 6, 6, dtype=torch.float64)
    C[:3, :3, :3] = H  # ω× (top left)
    C[3:, 3:, :3] = H  # ω× (bottom right)
    C[3:, :3, 3:] = H  # v× (bottom left)
    return C.reshape(36, 6)


_HAT, _CRM = _hat_basis(), _crm_basis()


def hat(v: Tensor) -> Tensor:
    """Batch-last cross-product matrices: ``v`` (..., 3, B) -> (..., 3, 3, B), ``hat(v) u = v × u``."""
    return torch.matmul(_HAT.to(v), v).unflatten(-2, (3, 3))


def crm(m: Tensor) -> Tensor:
    """Batch-last motion cross-product matrices: ``m`` (..., 6, B) -> (..., 6, 6, B)."""
    return torch.matmul(_CRM.to(m), m).unflatten(-2, (6, 6))
