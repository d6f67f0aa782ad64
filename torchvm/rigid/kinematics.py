"""Forward kinematics and point Jacobians (batched, differentiable).

All results are in the root (world) frame. Public Jacobians have rows ``[v; ω]``: the linear
velocity of the point and the angular velocity of its link, both in world axes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ..spatial import bl_basis, bl_linear, bl_matmul, bl_matvec
from .model import RigidBodyModel

__all__ = [
    "BodyKinematics",
    "body_kinematics",
    "forward_kinematics",
    "link_pose",
    "point_position",
    "point_jacobian",
]


class BodyKinematics(NamedTuple):
    """World-frame kinematics of the moving bodies at one configuration.

    ``R`` (..., n, 3, 3) and ``p`` (..., n, 3): body poses; ``S`` (..., n, 6): joint motion
    subspaces as spatial motion vectors ``[ω; v]`` about the world origin (a revolute joint with
    world axis ``a`` through ``p`` gives ``[a; p × a]``, a prismatic one ``[0; a]``).
    """

    R: Tensor
    p: Tensor
    S: Tensor


def _check_q(model: RigidBodyModel, q: Tensor, name: str = "q") -> None:
    if q.shape[-1:] != (model.nq,):
        raise ValueError(
            f"{name} must have shape (..., {model.nq}) for model {model.name!r} "
            f"(joints {model.joint_names}), got {tuple(q.shape)}"
        )


def _buf(model: RigidBodyModel, key: str, like: Tensor) -> Tensor:
    return getattr(model, key).to(dtype=like.dtype, device=like.device)


def _to_batch_last(x: Tensor, batch: torch.Size, inner: int) -> Tensor:
    """(*x_batch, *inner dims) -> (*inner dims, B) with B = prod(batch), x_batch broadcast to
    ``batch``. A tensor without batch dims keeps a size-1 batch axis (broadcast); no copy is made
    when ``x`` came from :func:`_from_batch_last`."""
    shape = x.shape[x.dim() - inner :]
    if x.dim() == inner:
        return x.unsqueeze(-1)
    x = x.expand(*batch, *shape).reshape(math.prod(batch), *shape).movedim(0, -1)
    return x if x.stride(-1) == 1 else x.contiguous()


def _from_batch_last(x: Tensor, batch: torch.Size) -> Tensor:
    """Inverse of :func:`_to_batch_last`: (*inner dims, B) -> (*batch, *inner dims) (a view)."""
    return x.movedim(-1, 0).reshape(*batch, *x.shape[:-1])


# Batch columns processed per block by the batched algorithms: small enough for the working set
# (a few hundred numbers per sample) to stay in the CPU caches, large enough to amortise the
# per-operation overhead.
_BLOCK = 2048


def _per_block(fn, size: int, *xs: Tensor | None):
    """``fn(*xs)`` on blocks of at most ``_BLOCK`` batch columns (the last axis of every batch-last
    tensor of batch size ``size``; size-1 axes broadcast), concatenated along that axis.
    ``fn`` returns a tensor or a tuple of tensors."""
    if size <= _BLOCK:
        return fn(*xs)
    parts = [
        fn(*(x[..., s : s + _BLOCK] if x is not None and x.shape[-1] == size else x for x in xs))
        for s in range(0, size, _BLOCK)
    ]
    if isinstance(parts[0], tuple):
        return type(parts[0])(*(torch.cat(p, -1) for p in zip(*parts)))
    return torch.cat(parts, -1)


def _kinematics_bl(model: RigidBodyModel, q: Tensor) -> BodyKinematics:
    """:func:`body_kinematics` in the batch-last layout: ``q`` (n, B) -> ``R`` (n, 3, 3, B),
    ``p`` (n, 3, B), ``S`` (n, 6, B)."""
    n, B = q.shape
    if n == 0:
        return BodyKinematics(q.new_zeros(0, 3, 3, B), q.new_zeros(0, 3, B), q.new_zeros(0, 6, B))
    # Local 4×4 transforms of all bodies at once (affine in sin q, 1 − cos q and q).
    Tl = torch.addcmul(_buf(model, "joint_T0", q)[..., None], q.sin()[:, None, None], _buf(model, "joint_Tsin", q)[..., None])
    Tl = torch.addcmul(Tl, (1.0 - q.cos())[:, None, None], _buf(model, "joint_Tvers", q)[..., None])
    if "prismatic" in model.joint_types:
        Tl = torch.addcmul(Tl, q[:, None, None], _buf(model, "joint_Tlin", q)[..., None])
    # The recursion: world pose [R | p] (3, 4, B) of a body = parent pose @ local transform.
    T: list[Tensor | None] = [None] * n
    for i in model.order:
        parent = model.parents[i]
        T[i] = Tl[i, :3] if parent < 0 else bl_matmul(T[parent], Tl[i])
    Ts = torch.stack(T)  # (n, 3, 4, B)
    R, p = Ts[:, :, :3], Ts[:, :, 3]
    a = bl_matvec(R, _buf(model, "axis", q)[..., None])  # world joint axes (n, 3, B)
    p_x_a = bl_matvec(bl_linear(bl_basis("hat", q), p).unflatten(-2, (3, 3)), a)
    if "prismatic" in model.joint_types:
        rev = _buf(model, "revolute", q)[:, None, None]
        S = torch.cat((rev * a, rev * p_x_a + (1.0 - rev) * a), -2)
    else:
        S = torch.cat((a, p_x_a), -2)
    return BodyKinematics(R, p, S)


def body_kinematics(model: RigidBodyModel, q: Tensor) -> BodyKinematics:
    """Poses and motion subspaces of every body; ``q`` (..., n). This is the one tree recursion
    of torchvm: every other algorithm sums over ``model.ancestors`` instead of recursing.

    Computed in the batch-last layout (see :mod:`torchvm.spatial`); the results are views of it."""
    _check_q(model, q)
    batch = q.shape[:-1]
    qb = _to_batch_last(q, batch, 1)
    kin = _per_block(lambda x: _kinematics_bl(model, x), qb.shape[-1], qb)
    if q.dim() == 1:
        return BodyKinematics(*(x.squeeze(-1) for x in kin))
    return BodyKinematics(*(_from_batch_last(x, batch) for x in kin))


def _link_pose(model: RigidBodyModel, kin: BodyKinematics, link: str) -> tuple[Tensor, Tensor]:
    i = model.link_index(link)
    b = model.link_body[i]
    lR, lp = _buf(model, "link_R", kin.p)[i], _buf(model, "link_p", kin.p)[i]
    if b < 0:
        batch = kin.p.shape[:-2]
        return lR.expand(*batch, 3, 3), lp.expand(*batch, 3)
    Rb, pb = kin.R[..., b, :, :], kin.p[..., b, :]
    return Rb @ lR, pb + (Rb @ lp.unsqueeze(-1)).squeeze(-1)


def link_pose(model: RigidBodyModel, q: Tensor, link: str) -> tuple[Tensor, Tensor]:
    """World pose ``(R (..., 3, 3), p (..., 3))`` of ``link`` at ``q`` (..., n)."""
    return _link_pose(model, body_kinematics(model, q), link)


def forward_kinematics(model: RigidBodyModel, q: Tensor) -> Tensor:
    """World poses of all links as homogeneous transforms (..., L, 4, 4), in the order of
    ``model.link_names`` (root first). ``q`` (..., n)."""
    kin = body_kinematics(model, q)
    batch = q.shape[:-1]
    lR, lp = _buf(model, "link_R", q), _buf(model, "link_p", q)
    index = torch.tensor([max(b, 0) for b in model.link_body], device=q.device)
    fixed = torch.tensor([b < 0 for b in model.link_body], device=q.device)
    if model.nq:
        Rb, pb = kin.R[..., index, :, :], kin.p[..., index, :]
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        Rb = torch.where(fixed[:, None, None], eye, Rb)
        pb = torch.where(fixed[:, None], torch.zeros_like(pb), pb)
    else:
        Rb = torch.eye(3, dtype=q.dtype, device=q.device).expand(*batch, len(model.link_names), 3, 3)
        pb = q.new_zeros(*batch, len(model.link_names), 3)
    R = Rb @ lR
    p = pb + (Rb @ lp.unsqueeze(-1)).squeeze(-1)
    T = q.new_zeros(*batch, len(model.link_names), 4, 4)
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def _as_point(point: Tensor | None, like: Tensor) -> Tensor:
    if point is None:
        return like.new_zeros(3)
    point = torch.as_tensor(point, dtype=like.dtype, device=like.device)
    if point.shape[-1:] != (3,):
        raise ValueError(f"point must have shape (..., 3), got {tuple(point.shape)}")
    return point


def _point_position(model: RigidBodyModel, kin: BodyKinematics, link: str, point: Tensor | None) -> Tensor:
    R, p = _link_pose(model, kin, link)
    return p + (R @ _as_point(point, p).unsqueeze(-1)).squeeze(-1)


def point_position(model: RigidBodyModel, q: Tensor, link: str, point: Tensor | None = None) -> Tensor:
    """World position (..., 3) of ``point`` (3,) or (..., 3), given in the frame of ``link``."""
    return _point_position(model, body_kinematics(model, q), link, point)


def _point_jacobian(model: RigidBodyModel, kin: BodyKinematics, link: str, point: Tensor | None) -> Tensor:
    x = _point_position(model, kin, link, point)
    b = model.link_body[model.link_index(link)]
    batch = torch.broadcast_shapes(x.shape[:-1], kin.S.shape[:-2])
    if b < 0:
        return x.new_zeros(*batch, 6, model.nq)
    mask = _buf(model, "ancestors", x)[b]  # (n,)
    w, v0 = kin.S[..., :3], kin.S[..., 3:]
    w, x = torch.broadcast_tensors(w, x.unsqueeze(-2))
    v = v0 + torch.linalg.cross(w, x)
    J = torch.cat((v, w), -1) * mask.unsqueeze(-1)  # (..., n, 6)
    return J.transpose(-1, -2).expand(*batch, 6, model.nq)


def point_jacobian(model: RigidBodyModel, q: Tensor, link: str, point: Tensor | None = None) -> Tensor:
    """Jacobian (..., 6, n) of a point fixed on ``link``: rows ``[v; ω]`` in world axes, where
    ``v`` is the velocity of the point and ``ω`` the angular velocity of the link.

    ``point`` (3,) or (..., 3) is given in the ``link`` frame (default: the link origin).
    """
    return _point_jacobian(model, body_kinematics(model, q), link, point)
