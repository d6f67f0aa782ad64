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

import math

from ..spatial import bl_basis, bl_linear, bl_matmul, bl_matvec
from .kinematics import (
    BodyKinematics,
    _buf,
    _check_q,
    _from_batch_last,
    _kinematics_bl,
    _per_block,
    _to_batch_last,
    body_kinematics,
)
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
    """Body spatial inertias about the world origin, batch-last: mass (n,), first moment
    ``h = m c`` (n, 3, B), rotational inertia about the origin ``I`` (n, 3, 3, B) and the 6×6
    spatial inertia ``I6 = [[I, h×], [−h×, m 1]]`` (n, 6, 6, B) acting on ``[ω; v]``."""

    def __init__(self, model: RigidBodyModel, kin: BodyKinematics):
        R, p = kin.R, kin.p
        self.mass = _buf(model, "mass", p)
        m = self.mass[:, None, None]
        c = p + bl_matvec(R, _buf(model, "com", p)[..., None])  # world centres of mass
        Ic = bl_matmul(bl_matmul(R, _buf(model, "inertia", p)[..., None]), R.transpose(-3, -2))
        cx = bl_linear(bl_basis("hat", p), c).unflatten(-2, (3, 3))  # c×
        self.h = m * c
        self.I = torch.addcmul(Ic, m[..., None], bl_matmul(cx, cx), value=-1.0)  # parallel axes
        hx = m[..., None] * cx
        m1 = m[..., None] * torch.eye(3, dtype=p.dtype, device=p.device)[..., None]
        m1 = m1.expand(*hx.shape[:-1], m1.shape[-1] if hx.shape[-1] == 1 else hx.shape[-1])
        self.I6 = torch.cat((torch.cat((self.I, hx), -2), torch.cat((-hx, m1), -2)), -3)


def _gravity(gravity: Tensor | None, like: Tensor) -> Tensor:
    if gravity is None:
        return like.new_tensor(DEFAULT_GRAVITY)
    g = torch.as_tensor(gravity, dtype=like.dtype, device=like.device)
    if g.shape[-1:] != (3,):
        raise ValueError(f"gravity must have shape (..., 3), got {tuple(g.shape)}")
    return g


def _check_f_ext(model: RigidBodyModel, f_ext: Tensor | None) -> None:
    if f_ext is not None and f_ext.shape[-2:] != (model.nq, 6):
        raise ValueError(f"f_ext must have shape (..., {model.nq}, 6), got {tuple(f_ext.shape)}")


def _subtree_sum(model: RigidBodyModel, x: Tensor) -> Tensor:
    """Sum of ``x`` (n, ..., B) over each body's subtree (the body and its descendants): one
    matrix product with ``ancestorsᵀ``."""
    anc = _buf(model, "ancestors", x)
    return (anc.T @ x.reshape(x.shape[0], -1)).view(x.shape)


def _path_sum(model: RigidBodyModel, x: Tensor) -> Tensor:
    """Sum of ``x`` (n, ..., B) along each body's path from the root (ancestors and itself)."""
    anc = _buf(model, "ancestors", x)
    return (anc @ x.reshape(x.shape[0], -1)).view(x.shape)


# ---------------------------------------------------------------------------------------------
# The algorithms in the batch-last layout (see torchvm.spatial): kin fields (n, 3, 3, B),
# (n, 3, B), (n, 6, B); joint vectors (n, B); gravity (3, B); f_ext (n, 6, B). Any B may be 1.
# ---------------------------------------------------------------------------------------------


def _rnea_bl(model, kin, inertia, qd, qdd, g, f_ext):
    Sqd = kin.S * qd.unsqueeze(-2)
    V = _path_sum(model, Sqd)  # body velocities
    crm = bl_linear(bl_basis("crm", V), V).unflatten(-2, (6, 6))  # V× (n, 6, 6, B)
    acc = bl_matvec(crm, Sqd)  # V × S q̇
    if qdd is not None:
        acc = torch.addcmul(acc, kin.S, qdd.unsqueeze(-2))
    a0 = torch.cat((torch.zeros_like(g), -g), -2)  # base accelerates against gravity
    A = a0 + _path_sum(model, acc)
    IA, IV = bl_matvec(inertia.I6, torch.stack((A, V))).unbind(0)
    F = IA - bl_matvec(crm.transpose(-3, -2), IV)  # I A + V ×* I V
    if f_ext is not None:
        force, torque = f_ext[..., :3, :], f_ext[..., 3:, :]
        p_x_f = bl_matvec(bl_linear(bl_basis("hat", kin.p), kin.p).unflatten(-2, (3, 3)), force)
        F = F - torch.cat((torque + p_x_f, force), -2)
    return (kin.S * _subtree_sum(model, F)).sum(-2)


def _crba_bl(model, kin, inertia):
    comp = _subtree_sum(model, inertia.I6)  # composite inertias
    F = bl_matvec(comp, kin.S)
    G = (kin.S.unsqueeze(1) * F.unsqueeze(0)).sum(-2)  # G[j, i] = S_j · (Ic_i S_i)   (n, n, B)
    anc = _buf(model, "ancestors", F)
    strict = anc - torch.eye(model.nq, dtype=F.dtype, device=F.device)
    return anc[..., None] * G.transpose(0, 1) + strict.T[..., None] * G


def _spd_solve_bl(M: Tensor, b: Tensor) -> Tensor:
    """Solve ``M x = b`` for symmetric positive definite ``M`` (n, n, B), ``b`` (n, B).

    Small batches use LAPACK; larger ones an unrolled Cholesky factorisation on the batch-last
    layout (~9 vector operations per joint, much faster than LAPACK's per-matrix calls for
    n ≲ 10). Both are differentiable."""
    n = M.shape[0]
    if M.shape[-1] < 32:
        L = torch.linalg.cholesky(M.movedim(-1, 0))
        return torch.cholesky_solve(b.T.unsqueeze(-1), L).squeeze(-1).T
    # Forward: eliminate on the augmented matrix [M | b]; step j yields row j of [Lᵀ | y],
    # i.e. (L_jj, L_{j+1:, j}, y_j) with L y = b.
    A = torch.cat((M, b.unsqueeze(1)), 1)
    rows = []
    for _ in range(n):
        row = A[0] / A[0, 0].sqrt()
        rows.append(row)
        A = A[1:, 1:] - row[1:-1, None] * row[None, 1:]  # Schur complement
    # Backward: Lᵀ x = y.
    x = None
    for row in reversed(rows):
        rhs = row[-1] if x is None else row[-1] - (row[1:-1] * x).sum(0)
        xj = (rhs / row[0]).unsqueeze(0)
        x = xj if x is None else torch.cat((xj, x))
    return x


def _fd_bl(model, kin, qd, tau, g, f_ext):
    inertia = _WorldInertia(model, kin)
    h = _rnea_bl(model, kin, inertia, qd, None, g, f_ext)
    return _spd_solve_bl(_crba_bl(model, kin, inertia), tau - h)


def _batch_of(*xs: tuple[Tensor | None, int]) -> torch.Size:
    return torch.broadcast_shapes(*(x.shape[: x.dim() - k] for x, k in xs if x is not None))


def _kin_bl(kin: BodyKinematics, batch: torch.Size) -> BodyKinematics:
    return BodyKinematics(
        _to_batch_last(kin.R, batch, 3), _to_batch_last(kin.p, batch, 2), _to_batch_last(kin.S, batch, 2)
    )


def _bl_or_none(x: Tensor | None, batch: torch.Size, inner: int) -> Tensor | None:
    return None if x is None else _to_batch_last(x, batch, inner)


def _out(x: Tensor, batch: torch.Size) -> Tensor:
    return _from_batch_last(x, batch).contiguous()


def _rnea(
    model: RigidBodyModel,
    kin: BodyKinematics,
    qd: Tensor,
    qdd: Tensor | None,
    gravity: Tensor | None,
    f_ext: Tensor | None,
) -> Tensor:
    _check_f_ext(model, f_ext)
    g = _gravity(gravity, kin.p)
    batch = _batch_of((kin.p, 2), (qd, 1), (qdd, 1), (g, 1), (f_ext, 2))
    args = (*_kin_bl(kin, batch), _to_batch_last(qd, batch, 1), _bl_or_none(qdd, batch, 1))
    args += (_to_batch_last(g, batch, 1), _bl_or_none(f_ext, batch, 2))
    B = math.prod(batch)

    def run(R, p, S, qd, qdd, g, f_ext):
        kin = BodyKinematics(R, p, S)
        return _rnea_bl(model, kin, _WorldInertia(model, kin), qd, qdd, g, f_ext)

    return _out(_per_block(run, B, *args), batch)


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
    _check_f_ext(model, f_ext)
    g = _gravity(gravity, q)
    batch = _batch_of((q, 1), (qd, 1), (qdd, 1), (g, 1), (f_ext, 2))
    args = [_to_batch_last(x, batch, 1) for x in (q, qd, qdd, g)] + [_bl_or_none(f_ext, batch, 2)]

    def run(q, qd, qdd, g, f_ext):
        kin = _kinematics_bl(model, q)
        return _rnea_bl(model, kin, _WorldInertia(model, kin), qd, qdd, g, f_ext)

    return _out(_per_block(run, math.prod(batch), *args), batch)


def _crba(model: RigidBodyModel, kin: BodyKinematics) -> Tensor:
    batch = kin.p.shape[:-2]

    def run(R, p, S):
        kin = BodyKinematics(R, p, S)
        return _crba_bl(model, kin, _WorldInertia(model, kin))

    return _out(_per_block(run, math.prod(batch), *_kin_bl(kin, batch)), batch)


def crba(model: RigidBodyModel, q: Tensor) -> Tensor:
    """Joint-space inertia matrix M(q) (..., n, n), symmetric positive definite; ``q`` (..., n)."""
    _check_q(model, q)
    batch = q.shape[:-1]

    def run(q):
        kin = _kinematics_bl(model, q)
        return _crba_bl(model, kin, _WorldInertia(model, kin))

    return _out(_per_block(run, math.prod(batch), _to_batch_last(q, batch, 1)), batch)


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
    _check_f_ext(model, f_ext)
    g = _gravity(gravity, q)
    batch = _batch_of((q, 1), (qd, 1), (tau, 1), (g, 1), (f_ext, 2))
    args = [_to_batch_last(x, batch, 1) for x in (q, qd, tau, g)] + [_bl_or_none(f_ext, batch, 2)]

    def run(q, qd, tau, g, f_ext):
        return _fd_bl(model, _kinematics_bl(model, q), qd, tau, g, f_ext)

    return _out(_per_block(run, math.prod(batch), *args), batch)


def _forward_dynamics(
    model: RigidBodyModel,
    kin: BodyKinematics,
    qd: Tensor,
    tau: Tensor,
    f_ext: Tensor | None = None,
    gravity: Tensor | None = None,
) -> Tensor:
    _check_f_ext(model, f_ext)
    g = _gravity(gravity, kin.p)
    batch = _batch_of((kin.p, 2), (qd, 1), (tau, 1), (g, 1), (f_ext, 2))
    args = (*_kin_bl(kin, batch), _to_batch_last(qd, batch, 1), _to_batch_last(tau, batch, 1))
    args += (_to_batch_last(g, batch, 1), _bl_or_none(f_ext, batch, 2))

    def run(R, p, S, qd, tau, g, f_ext):
        return _fd_bl(model, BodyKinematics(R, p, S), qd, tau, g, f_ext)

    return _out(_per_block(run, math.prod(batch), *args), batch)


def gravity_torque(model: RigidBodyModel, q: Tensor, gravity: Tensor | None = None) -> Tensor:
    """Generalized gravity force g(q) (..., n): the τ that holds the robot still at ``q``."""
    _check_q(model, q)
    return rnea(model, q, torch.zeros_like(q), torch.zeros_like(q), gravity)


def _kinetic_energy(model: RigidBodyModel, kin: BodyKinematics, qd: Tensor) -> Tensor:
    batch = _batch_of((kin.p, 2), (qd, 1))
    kin = _kin_bl(kin, batch)
    V = _path_sum(model, kin.S * _to_batch_last(qd, batch, 1).unsqueeze(-2))
    T = 0.5 * (V * bl_matvec(_WorldInertia(model, kin).I6, V)).sum((0, 1))
    return T.reshape(batch)


def kinetic_energy(model: RigidBodyModel, q: Tensor, qd: Tensor) -> Tensor:
    """Kinetic energy ½ q̇ᵀ M(q) q̇ (...,)."""
    _check_q(model, q)
    _check_q(model, qd, "qd")
    return _kinetic_energy(model, body_kinematics(model, q), qd)


def potential_energy(model: RigidBodyModel, q: Tensor, gravity: Tensor | None = None) -> Tensor:
    """Gravitational potential energy −Σ mᵢ g·cᵢ (...,), zero at the world origin."""
    _check_q(model, q)
    kin = body_kinematics(model, q)
    c = kin.p + (kin.R @ _buf(model, "com", q).unsqueeze(-1)).squeeze(-1)
    h = (_buf(model, "mass", q).unsqueeze(-1) * c).sum(-2)
    return -(h * _gravity(gravity, q)).sum(-1)
