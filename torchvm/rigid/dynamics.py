"""Inverse and forward dynamics, mass matrix and energies (batched, differentiable).

Algorithms follow Featherstone (Rigid Body Dynamics Algorithms, 2008) written in the fixed world
frame: after :func:`~torchvm.rigid.kinematics.body_kinematics`, the outward and inward passes of
RNEA and the composite inertias of CRBA are sums over ``model.ancestors``, i.e. batched matrix
products instead of a recursion over the tree.

Conventions: gravity is a (3,) or (..., 3) acceleration in the root frame, default
(0, 0, −9.81) as in Pinocchio; joint forces ``tau`` are torques (N·m) for revolute joints and
forces (N) for prismatic ones; external wrenches ``f_ext`` (..., n, 6) act *on* each moving body
(order of ``q``) and are ``[force; torque]`` in world axes, with the torque about the body-frame
origin.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..spatial import force_cross, inertia_apply, motion_cross
from .kinematics import BodyKinematics, _buf, _check_q, body_kinematics
from .model import RigidBodyModel

__all__ = [
    "rnea",
    "crba",
    "forward_dynamics",
    "gravity_torque",
    "kinetic_energy",
    "potential_energy",
    "DEFAULT_GRAVITY",
]

DEFAULT_GRAVITY = (0.0, 0.0, -9.81)


class _WorldInertia:
    """Body spatial inertias about the world origin: mass (n,), first moment h = m c (..., n, 3),
    rotational inertia about the origin (..., n, 3, 3)."""

    def __init__(self, model: RigidBodyModel, kin: BodyKinematics):
        R, p = kin.R, kin.p
        self.mass = _buf(model, "mass", p)
        c = p + (R @ _buf(model, "com", p).unsqueeze(-1)).squeeze(-1)
        Ic = R @ _buf(model, "inertia", p) @ R.transpose(-1, -2)
        eye = torch.eye(3, dtype=p.dtype, device=p.device)
        m = self.mass[..., None, None]
        self.h = self.mass.unsqueeze(-1) * c
        self.I = Ic + m * ((c * c).sum(-1)[..., None, None] * eye - c.unsqueeze(-1) * c.unsqueeze(-2))

    def apply(self, m: Tensor) -> Tensor:
        return inertia_apply(self.mass, self.h, self.I, m)


def _gravity(gravity: Tensor | None, like: Tensor) -> Tensor:
    if gravity is None:
        return like.new_tensor(DEFAULT_GRAVITY)
    g = torch.as_tensor(gravity, dtype=like.dtype, device=like.device)
    if g.shape[-1:] != (3,):
        raise ValueError(f"gravity must have shape (..., 3), got {tuple(g.shape)}")
    return g


def _subtree_sum(model: RigidBodyModel, x: Tensor) -> Tensor:
    """Sum of ``x`` (..., n, k) over each body's subtree (the body and its descendants)."""
    return torch.einsum("ji,...jk->...ik", _buf(model, "ancestors", x), x)


def _path_sum(model: RigidBodyModel, x: Tensor) -> Tensor:
    """Sum of ``x`` (..., n, k) along each body's path from the root (ancestors and itself)."""
    return torch.einsum("ij,...jk->...ik", _buf(model, "ancestors", x), x)


def _velocities(model: RigidBodyModel, kin: BodyKinematics, qd: Tensor) -> Tensor:
    return _path_sum(model, kin.S * qd.unsqueeze(-1))


def _rnea(
    model: RigidBodyModel,
    kin: BodyKinematics,
    qd: Tensor,
    qdd: Tensor | None,
    gravity: Tensor | None,
    f_ext: Tensor | None,
) -> Tensor:
    V = _velocities(model, kin, qd)
    Sqd = kin.S * qd.unsqueeze(-1)
    acc = motion_cross(V, Sqd)
    if qdd is not None:
        acc = acc + kin.S * qdd.unsqueeze(-1)
    g = _gravity(gravity, kin.p)
    a0 = torch.cat((torch.zeros_like(g), -g), -1).unsqueeze(-2)  # base accelerates against gravity
    A = a0 + _path_sum(model, acc)
    inertia = _WorldInertia(model, kin)
    F = inertia.apply(A) + force_cross(V, inertia.apply(V))
    if f_ext is not None:
        if f_ext.shape[-2:] != (model.nq, 6):
            raise ValueError(f"f_ext must have shape (..., {model.nq}, 6), got {tuple(f_ext.shape)}")
        force, torque = f_ext[..., :3], f_ext[..., 3:]
        F = F - torch.cat((torque + torch.linalg.cross(kin.p, force), force), -1)
    return (kin.S * _subtree_sum(model, F)).sum(-1)


def rnea(
    model: RigidBodyModel,
    q: Tensor,
    qd: Tensor,
    qdd: Tensor,
    gravity: Tensor | None = None,
    f_ext: Tensor | None = None,
) -> Tensor:
    """Inverse dynamics ``τ = M(q) q̈ + C(q, q̇) q̇ + g(q) − Σ Jᵢᵀ f_ext,i``; all (..., n)."""
    _check_q(model, q)
    _check_q(model, qd, "qd")
    _check_q(model, qdd, "qdd")
    return _rnea(model, body_kinematics(model, q), qd, qdd, gravity, f_ext)


def _crba(model: RigidBodyModel, kin: BodyKinematics) -> Tensor:
    inertia = _WorldInertia(model, kin)
    mass = inertia.mass.expand(kin.p.shape[:-1]).unsqueeze(-1)
    flat = torch.cat((mass, inertia.h, inertia.I.flatten(-2)), -1)
    comp = _subtree_sum(model, flat)  # composite inertias, parameters summed over subtrees
    F = inertia_apply(comp[..., 0], comp[..., 1:4], comp[..., 4:].unflatten(-1, (3, 3)), kin.S)
    G = kin.S @ F.transpose(-1, -2)  # G[j, i] = S_j · (Ic_i S_i)
    anc = _buf(model, "ancestors", F)
    strict = anc - torch.eye(model.nq, dtype=F.dtype, device=F.device)
    return anc * G.transpose(-1, -2) + strict.transpose(-1, -2) * G


def crba(model: RigidBodyModel, q: Tensor) -> Tensor:
    """Joint-space inertia matrix M(q) (..., n, n), symmetric positive definite; ``q`` (..., n)."""
    return _crba(model, body_kinematics(model, q))


def forward_dynamics(
    model: RigidBodyModel,
    q: Tensor,
    qd: Tensor,
    tau: Tensor,
    f_ext: Tensor | None = None,
    gravity: Tensor | None = None,
) -> Tensor:
    """Joint accelerations q̈ (..., n) solving ``M(q) q̈ = τ − h(q, q̇)`` by Cholesky, where
    ``h = rnea(q, q̇, 0)`` includes gravity and the external wrenches."""
    _check_q(model, q)
    _check_q(model, qd, "qd")
    _check_q(model, tau, "tau")
    return _forward_dynamics(model, body_kinematics(model, q), qd, tau, f_ext, gravity)


def _forward_dynamics(
    model: RigidBodyModel,
    kin: BodyKinematics,
    qd: Tensor,
    tau: Tensor,
    f_ext: Tensor | None = None,
    gravity: Tensor | None = None,
) -> Tensor:
    h = _rnea(model, kin, qd, None, gravity, f_ext)
    L = torch.linalg.cholesky(_crba(model, kin))
    return torch.cholesky_solve((tau - h).unsqueeze(-1), L).squeeze(-1)


def gravity_torque(model: RigidBodyModel, q: Tensor, gravity: Tensor | None = None) -> Tensor:
    """Generalized gravity force g(q) (..., n): the τ that holds the robot still at ``q``."""
    _check_q(model, q)
    kin = body_kinematics(model, q)
    return _rnea(model, kin, torch.zeros_like(q), None, gravity, None)


def _kinetic_energy(model: RigidBodyModel, kin: BodyKinematics, qd: Tensor) -> Tensor:
    V = _velocities(model, kin, qd)
    return 0.5 * (V * _WorldInertia(model, kin).apply(V)).sum((-1, -2))


def kinetic_energy(model: RigidBodyModel, q: Tensor, qd: Tensor) -> Tensor:
    """Kinetic energy ½ q̇ᵀ M(q) q̇ (...,)."""
    _check_q(model, q)
    _check_q(model, qd, "qd")
    return _kinetic_energy(model, body_kinematics(model, q), qd)


def potential_energy(model: RigidBodyModel, q: Tensor, gravity: Tensor | None = None) -> Tensor:
    """Gravitational potential energy −Σ mᵢ g·cᵢ (...,), zero at the world origin."""
    _check_q(model, q)
    kin = body_kinematics(model, q)
    h = _WorldInertia(model, kin).h.sum(-2)
    return -(h * _gravity(gravity, q)).sum(-1)
