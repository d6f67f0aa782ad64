"""Forward kinematics and point Jacobians (batched, differentiable).

All results are in the root (world) frame. Public Jacobians have rows ``[v; ω]``: the linear
velocity of the point and the angular velocity of its link, both in world axes.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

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


def body_kinematics(model: RigidBodyModel, q: Tensor) -> BodyKinematics:
    """Poses and motion subspaces of every body; ``q`` (..., n). This is the one tree recursion
    of torchvm: every other algorithm sums over ``model.ancestors`` instead of recursing."""
    _check_q(model, q)
    tree_R, tree_p = _buf(model, "tree_R", q), _buf(model, "tree_p", q)
    rot_B, rot_C, slide = _buf(model, "rot_B", q), _buf(model, "rot_C", q), _buf(model, "slide", q)
    R: list[Tensor | None] = [None] * model.nq
    p: list[Tensor | None] = [None] * model.nq
    batch = q.shape[:-1]
    for i in model.order:
        qi = q[..., i, None, None]
        if model.joint_types[i] == "prismatic":
            Rl = tree_R[i].expand(*batch, 3, 3)
            pl = tree_p[i] + slide[i] * q[..., i, None]
        else:
            Rl = tree_R[i] + torch.sin(qi) * rot_B[i] + (1.0 - torch.cos(qi)) * rot_C[i]
            pl = tree_p[i].expand(*batch, 3)
        parent = model.parents[i]
        if parent < 0:
            R[i], p[i] = Rl, pl
        else:
            Rp = R[parent]
            R[i] = Rp @ Rl
            p[i] = p[parent] + (Rp @ pl.unsqueeze(-1)).squeeze(-1)
    if model.nq == 0:
        z = q.new_zeros(*batch, 0, 3)
        return BodyKinematics(q.new_zeros(*batch, 0, 3, 3), z, q.new_zeros(*batch, 0, 6))
    Rs, ps = torch.stack(R, -3), torch.stack(p, -2)
    a = (Rs @ _buf(model, "axis", q).unsqueeze(-1)).squeeze(-1)
    rev = _buf(model, "revolute", q).unsqueeze(-1)
    S = torch.cat((rev * a, rev * torch.linalg.cross(ps, a) + (1.0 - rev) * a), -1)
    return BodyKinematics(Rs, ps, S)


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
