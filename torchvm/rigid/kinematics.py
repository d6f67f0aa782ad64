"""Forward kinematics and point Jacobians (batched, differentiable).

The kinematics of a batch of configurations is computed once, by :func:`body_kinematics`, into a
:class:`BodyKinematics` — the "data" of that state, in the sense of Pinocchio's Model/Data split.
Every other stage (:func:`link_pose`, :func:`point_position`, :func:`point_jacobian`, and the
dynamics of :mod:`torchvm.rigid.dynamics`) takes either that object or the configuration ``q``
itself (then it computes the kinematics first).

All results are in the root (world) frame. Public Jacobians have rows ``[v; ω]``: the linear
velocity of the point and the angular velocity of its link, both in world axes.

A floating-base model (:mod:`torchvm.rigid.model`) takes ``q = [p, quaternion (x, y, z, w),
joints]`` (..., nq); its Jacobians have ``nv = nj + 6`` columns, the base's linear and angular
velocity (base axes) first, as Pinocchio's ``LOCAL_WORLD_ALIGNED`` frame Jacobians. The quaternion
is normalised before use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor

from ._layout import BLOCK, from_batch_last, hat, matmul, matvec, to_batch_last
from .configuration import quaternion_rotation
from .model import RigidBodyModel

__all__ = [
    "BodyKinematics",
    "body_kinematics",
    "kinematics_of",
    "forward_kinematics",
    "link_pose",
    "point_position",
    "point_jacobian",
    "check_q",
    "check_v",
]


@dataclass(frozen=True)
class BodyKinematics:
    """World-frame kinematics of the moving bodies of a model at a batch of configurations.

    Stored batch-last (see :mod:`torchvm.rigid._layout`), as the dynamics consume it: ``R_bl``
    (n, 3, 3, B), ``p_bl`` (n, 3, B), ``S_bl`` (n, 6, B) with ``B = prod(batch)``; ``batch`` is the
    batch shape of the configurations. The batch-first views are :attr:`R` (..., n, 3, 3) and
    :attr:`p` (..., n, 3), the body poses, and :attr:`S` (..., n, 6), the joint motion subspaces
    as spatial motion vectors ``[ω; v]`` about the world origin (a revolute joint with world axis
    ``a`` through ``p`` gives ``[a; p × a]``, a prismatic one ``[0; a]``).

    For a floating-base model also the base pose ``base_R_bl`` (3, 3, B), ``base_p_bl`` (3, B)
    (views :attr:`base_R`, :attr:`base_p`); ``None`` for a fixed base. The views are made once.
    """

    R_bl: Tensor
    p_bl: Tensor
    S_bl: Tensor
    batch: torch.Size
    base_R_bl: Tensor | None = None
    base_p_bl: Tensor | None = None

    @cached_property
    def R(self) -> Tensor:
        return from_batch_last(self.R_bl, self.batch)

    @cached_property
    def p(self) -> Tensor:
        return from_batch_last(self.p_bl, self.batch)

    @cached_property
    def S(self) -> Tensor:
        return from_batch_last(self.S_bl, self.batch)

    @property
    def like(self) -> Tensor:
        """A tensor with the dtype and device of the kinematics."""
        return self.p_bl

    @cached_property
    def base_R(self) -> Tensor:
        return from_batch_last(self.base_R_bl, self.batch)

    @cached_property
    def base_p(self) -> Tensor:
        return from_batch_last(self.base_p_bl, self.batch)

    def base_batch_last(self, batch: torch.Size) -> tuple[Tensor, Tensor]:
        """``(base_R_bl, base_p_bl)`` for a computation over ``batch`` (as :meth:`batch_last`)."""
        if self.batch == batch or math.prod(self.batch) == 1:
            return self.base_R_bl, self.base_p_bl
        return to_batch_last(self.base_R, batch, 2), to_batch_last(self.base_p, batch, 1)

    def batch_last(self, batch: torch.Size) -> tuple[Tensor, Tensor, Tensor]:
        """``(R_bl, p_bl, S_bl)`` for a computation over ``batch`` (which ``self.batch`` must
        broadcast to): the stored tensors when the batches agree or ``self`` has a single state."""
        if self.batch == batch or math.prod(self.batch) == 1:
            return self.R_bl, self.p_bl, self.S_bl
        return to_batch_last(self.R, batch, 3), to_batch_last(self.p, batch, 2), to_batch_last(self.S, batch, 2)


def check_q(model: RigidBodyModel, q: Tensor, name: str = "q") -> None:
    """Raise ``ValueError`` unless ``q`` has shape ``(..., model.nq)``."""
    if q.shape[-1:] != (model.nq,):
        base = " (base position, quaternion x y z w, then the joints)" if model.floating else ""
        raise ValueError(
            f"{name} must have shape (..., {model.nq}) for model {model.name!r}{base} "
            f"(joints {model.joint_names}), got {tuple(q.shape)}"
        )


def check_v(model: RigidBodyModel, v: Tensor, name: str = "qd") -> None:
    """Raise ``ValueError`` unless the velocity-like ``v`` has shape ``(..., model.nv)``."""
    if v.shape[-1:] != (model.nv,):
        base = " (base linear and angular velocity in base axes, then the joints)" if model.floating else ""
        raise ValueError(
            f"{name} must have shape (..., {model.nv}) for model {model.name!r}{base} "
            f"(joints {model.joint_names}), got {tuple(v.shape)}"
        )


def _kinematics_bl(
    model: RigidBodyModel, q: Tensor, origin: Tensor | None, base: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """The tree recursion in the batch-last layout: ``q`` (n, B), ``origin`` (3, B) or ``None``,
    ``base`` the pose ``[R | p]`` (3, 4, B) of a floating base or ``None`` -> ``R`` (n, 3, 3, B),
    ``p`` (n, 3, B), ``S`` (n, 6, B)."""
    n, B = q.shape
    if n == 0:
        return q.new_zeros(0, 3, 3, B), q.new_zeros(0, 3, B), q.new_zeros(0, 6, B)
    buf = lambda key: getattr(model, key).to(q)[..., None]  # noqa: E731
    # Local 4×4 transforms of all bodies at once (affine in sin q, 1 − cos q and q).
    Tl = torch.addcmul(buf("joint_T0"), q.sin()[:, None, None], buf("joint_Tsin"))
    Tl = torch.addcmul(Tl, (1.0 - q.cos())[:, None, None], buf("joint_Tvers"))
    if "prismatic" in model.joint_types:
        Tl = torch.addcmul(Tl, q[:, None, None], buf("joint_Tlin"))
    # World pose [R | p] (3, 4, B) of a body = parent pose @ local transform.
    T: list[Tensor | None] = [None] * n
    for i in model.order:
        parent = model.parents[i]
        if parent >= 0:
            T[i] = matmul(T[parent], Tl[i])
        else:
            T[i] = Tl[i, :3] if base is None else matmul(base, Tl[i])
    Ts = torch.stack(T)  # (n, 3, 4, B)
    R, p = Ts[:, :, :3], Ts[:, :, 3]
    if origin is not None:
        p = p + origin
    a = matvec(R, buf("axis"))  # world joint axes (n, 3, B)
    p_x_a = matvec(hat(p), a)
    if "prismatic" in model.joint_types:
        rev = buf("revolute")[:, None]
        S = torch.cat((rev * a, rev * p_x_a + (1.0 - rev) * a), -2)
    else:
        S = torch.cat((a, p_x_a), -2)
    return R, p, S


def body_kinematics(model: RigidBodyModel, q: Tensor, origin: Tensor | None = None) -> BodyKinematics:
    """Poses and motion subspaces of every body at ``q`` (..., n). This is the one tree recursion
    of torchvm: every other algorithm sums over ``model.ancestors`` instead of recursing.

    ``origin`` (3,) or (..., 3) places the root frame at that world position (default: the world
    origin), e.g. a virtual structure anchored at a different point in each scenario. A
    floating-base model places its base by ``q[..., :7]`` instead (no ``origin``)."""
    check_q(model, q)
    if model.floating:
        if origin is not None:
            raise ValueError(f"body_kinematics: model {model.name!r} has a floating base, placed by q[..., :7]; "
                             "origin only applies to a fixed base")
        return _floating_kinematics(model, q)
    if origin is not None and origin.shape[-1:] != (3,):
        raise ValueError(f"origin must have shape (..., 3), got {tuple(origin.shape)}")
    batch = q.shape[:-1] if origin is None else torch.broadcast_shapes(q.shape[:-1], origin.shape[:-1])
    qb = to_batch_last(q, batch, 1)
    ob = None if origin is None else to_batch_last(origin.to(q), batch, 1)
    B = qb.shape[-1]
    if B <= BLOCK:
        R, p, S = _kinematics_bl(model, qb, ob)
    else:
        cols = lambda x, s: x if x is None or x.shape[-1] == 1 else x[:, s : s + BLOCK]  # noqa: E731 - size 1 broadcasts
        parts = [_kinematics_bl(model, cols(qb, s), cols(ob, s)) for s in range(0, B, BLOCK)]
        R, p, S = (torch.cat(x, -1) for x in zip(*parts))
    return BodyKinematics(R, p, S, batch)


def _floating_kinematics(model: RigidBodyModel, q: Tensor) -> BodyKinematics:
    batch = q.shape[:-1]
    R0 = quaternion_rotation(q[..., 3:7])
    T0 = to_batch_last(torch.cat((R0, q[..., :3].unsqueeze(-1)), -1), batch, 2)  # (3, 4, B)
    qb = to_batch_last(q[..., 7:], batch, 1)
    B = qb.shape[-1]
    if B <= BLOCK:
        R, p, S = _kinematics_bl(model, qb, None, T0)
    else:
        parts = [_kinematics_bl(model, qb[:, s : s + BLOCK], None, T0[..., s : s + BLOCK]) for s in range(0, B, BLOCK)]
        R, p, S = (torch.cat(x, -1) for x in zip(*parts))
    return BodyKinematics(R, p, S, batch, T0[:, :3], T0[:, 3])


def kinematics_of(model: RigidBodyModel, q: Tensor | BodyKinematics) -> BodyKinematics:
    """``q`` itself if it already is a :class:`BodyKinematics`, else ``body_kinematics(model, q)``."""
    return q if isinstance(q, BodyKinematics) else body_kinematics(model, q)


def _buf(model: RigidBodyModel, key: str, like: Tensor) -> Tensor:
    return getattr(model, key).to(like)


def link_pose(model: RigidBodyModel, q: Tensor | BodyKinematics, link: str) -> tuple[Tensor, Tensor]:
    """World pose ``(R (..., 3, 3), p (..., 3))`` of ``link`` at ``q`` (..., n) or its kinematics."""
    kin = kinematics_of(model, q)
    i = model.link_index(link)
    b = model.link_body[i]
    lR, lp = _buf(model, "link_R", kin.like)[i], _buf(model, "link_p", kin.like)[i]
    if b < 0 and not model.floating:
        return lR.expand(*kin.batch, 3, 3), lp.expand(*kin.batch, 3)
    Rb, pb = (kin.base_R, kin.base_p) if b < 0 else (kin.R[..., b, :, :], kin.p[..., b, :])
    return Rb @ lR, pb + (Rb @ lp.unsqueeze(-1)).squeeze(-1)


def forward_kinematics(model: RigidBodyModel, q: Tensor | BodyKinematics) -> Tensor:
    """World poses of all links as homogeneous transforms (..., L, 4, 4), in the order of
    ``model.link_names`` (root first). ``q`` (..., n) or its kinematics."""
    kin = kinematics_of(model, q)
    like, batch, L = kin.like, kin.batch, len(model.link_names)
    lR, lp = _buf(model, "link_R", like), _buf(model, "link_p", like)
    eye = torch.eye(3, dtype=like.dtype, device=like.device)
    if model.floating:  # a link of the base moves with the base
        R0, p0 = kin.base_R.unsqueeze(-3), kin.base_p.unsqueeze(-2)
        if model.nj:
            index = torch.tensor([max(b, 0) for b in model.link_body], device=like.device)
            fixed = torch.tensor([b < 0 for b in model.link_body], device=like.device)
            Rb = torch.where(fixed[:, None, None], R0, kin.R[..., index, :, :])
            pb = torch.where(fixed[:, None], p0, kin.p[..., index, :])
        else:
            Rb, pb = R0.expand(*batch, L, 3, 3), p0.expand(*batch, L, 3)
    elif model.nq:
        index = torch.tensor([max(b, 0) for b in model.link_body], device=like.device)
        fixed = torch.tensor([b < 0 for b in model.link_body], device=like.device)
        Rb = torch.where(fixed[:, None, None], eye, kin.R[..., index, :, :])
        pb = torch.where(fixed[:, None], 0.0, kin.p[..., index, :])
    else:
        Rb = eye.expand(*batch, L, 3, 3)
        pb = like.new_zeros(*batch, L, 3)
    R = Rb @ lR
    p = pb + (Rb @ lp.unsqueeze(-1)).squeeze(-1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=like.dtype, device=like.device).expand(*batch, L, 1, 4)
    return torch.cat((torch.cat((R, p.unsqueeze(-1)), -1), bottom), -2)


def _as_point(point: Tensor | None, like: Tensor) -> Tensor:
    if point is None:
        return like.new_zeros(3)
    point = torch.as_tensor(point, dtype=like.dtype, device=like.device)
    if point.shape[-1:] != (3,):
        raise ValueError(f"point must have shape (..., 3), got {tuple(point.shape)}")
    return point


def point_position(model: RigidBodyModel, q: Tensor | BodyKinematics, link: str, point: Tensor | None = None) -> Tensor:
    """World position (..., 3) of ``point`` (3,) or (..., 3), given in the frame of ``link``, at
    ``q`` (..., n) or its kinematics."""
    R, p = link_pose(model, q, link)
    return p + (R @ _as_point(point, p).unsqueeze(-1)).squeeze(-1)


def point_jacobian(model: RigidBodyModel, q: Tensor | BodyKinematics, link: str, point: Tensor | None = None) -> Tensor:
    """Jacobian (..., 6, n) of a point fixed on ``link``: rows ``[v; ω]`` in world axes, where
    ``v`` is the velocity of the point and ``ω`` the angular velocity of the link.

    ``point`` (3,) or (..., 3) is given in the ``link`` frame (default: the link origin); ``q``
    (..., n) or its kinematics.
    """
    kin = kinematics_of(model, q)
    x = point_position(model, kin, link, point)
    b = model.link_body[model.link_index(link)]
    batch = torch.broadcast_shapes(x.shape[:-1], kin.batch)
    if model.floating:
        return _floating_point_jacobian(model, kin, b, x, batch)
    if b < 0:
        return x.new_zeros(*batch, 6, model.nq)
    mask = _buf(model, "ancestors", x)[b]  # (n,)
    S = kin.S
    w, v0 = S[..., :3], S[..., 3:]
    w, x = torch.broadcast_tensors(w, x.unsqueeze(-2))
    v = v0 + torch.linalg.cross(w, x)
    J = torch.cat((v, w), -1) * mask.unsqueeze(-1)  # (..., n, 6)
    return J.transpose(-1, -2).expand(*batch, 6, model.nq)


def _floating_point_jacobian(model: RigidBodyModel, kin: BodyKinematics, b: int, x: Tensor, batch) -> Tensor:
    """The floating-base Jacobian (..., 6, nv) of the world point ``x`` (..., 3) on body ``b``
    (−1: the base): the base columns ``[R₀, −(x − p₀)× R₀; 0, R₀]`` (velocity of the point, angular
    velocity, for the base's linear and angular velocity in base axes), then the joint columns."""
    R0, p0 = kin.base_R, kin.base_p
    Jv = torch.cat((R0, -torch.linalg.cross((x - p0).unsqueeze(-1).expand(*batch, 3, 3), R0.expand(*batch, 3, 3), dim=-2)), -1)
    Jw = torch.cat((torch.zeros_like(R0), R0), -1).expand(*batch, 3, 6)
    base = torch.cat((Jv, Jw), -2)
    if b < 0 or model.nj == 0:
        return torch.cat((base, x.new_zeros(*batch, 6, model.nj)), -1)
    mask = _buf(model, "ancestors", x)[b]
    S = kin.S
    w, x = torch.broadcast_tensors(S[..., :3], x.unsqueeze(-2))
    v = S[..., 3:] + torch.linalg.cross(w, x)
    J = (torch.cat((v, w), -1) * mask.unsqueeze(-1)).transpose(-1, -2)
    return torch.cat((base.expand(*batch, 6, 6), J.expand(*batch, 6, model.nj)), -1)
