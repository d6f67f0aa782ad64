"""Inverse and forward dynamics, mass matrix and energies (batched, differentiable).

Algorithms follow Featherstone (Rigid Body Dynamics Algorithms, 2008) written in the fixed world
frame: after :func:`~torchvm.rigid.kinematics.body_kinematics`, the outward and inward passes of
RNEA and the composite inertias of CRBA are sums over ``model.ancestors``, i.e. batched matrix
products instead of a recursion over the tree.

Every function takes the configuration as ``q`` (..., n) or as its precomputed
:class:`~torchvm.rigid.kinematics.BodyKinematics` (then the kinematics are not recomputed), and
the keyword arguments

* ``gravity``: a (3,) or (..., 3) acceleration in the root frame, default (0, 0, −9.81) as in
  Pinocchio;
* ``f_ext``: external wrenches (..., n, 6) acting *on* each moving body (order of ``q``),
  ``[force; torque]`` in world axes, with the torque about the body-frame origin;
* ``inertias``: :class:`BodyInertias` replacing the model's mass properties (e.g. a virtual
  structure with inerters folded in; differentiable).

Joint forces ``tau`` are torques (N·m) for revolute joints and forces (N) for prismatic ones.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ._layout import batch_last_call, batch_of, crm, hat, matmul, matvec, to_batch_last
from .kinematics import BodyKinematics, check_q, kinematics_of
from .model import RigidBodyModel

__all__ = [
    "BodyInertias",
    "model_inertias",
    "rnea",
    "crba",
    "forward_dynamics",
    "gravity_torque",
    "kinetic_energy",
    "potential_energy",
    "DEFAULT_GRAVITY",
]

#: Gravity in the root frame [m/s²] where none is given (as Pinocchio's default).
DEFAULT_GRAVITY = (0.0, 0.0, -9.81)


class BodyInertias(NamedTuple):
    """Mass properties of the moving bodies: ``mass`` (n,), centre of mass ``com`` (n, 3) in the
    body frame and rotational inertia ``inertia`` (n, 3, 3) about the com in body axes."""

    mass: Tensor
    com: Tensor
    inertia: Tensor


def model_inertias(model: RigidBodyModel) -> BodyInertias:
    """The mass properties stored in ``model``."""
    return BodyInertias(model.mass, model.com, model.inertia)


class _WorldInertia:
    """Body spatial inertias about the world origin, batch-last: mass (n,), first moment
    ``h = m c`` (n, 3, B), rotational inertia about the origin ``I`` (n, 3, 3, B) and the 6×6
    spatial inertia ``I6 = [[I, h×], [−h×, m 1]]`` (n, 6, 6, B) acting on ``[ω; v]``."""

    def __init__(self, inertias: BodyInertias, R: Tensor, p: Tensor):
        m = inertias.mass.to(p)
        self.mass = m
        m = m[:, None, None]
        c = p + matvec(R, inertias.com.to(p)[..., None])  # world centres of mass
        Ic = matmul(matmul(R, inertias.inertia.to(p)[..., None]), R.transpose(-3, -2))
        cx = hat(c)
        self.h = m * c
        self.I = torch.addcmul(Ic, m[..., None], matmul(cx, cx), value=-1.0)  # parallel axes
        hx = m[..., None] * cx
        m1 = m[..., None] * torch.eye(3, dtype=p.dtype, device=p.device)[..., None]
        m1 = m1.expand(*hx.shape[:-1], hx.shape[-1])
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


def _check_inertias(model: RigidBodyModel, inertias: BodyInertias | None) -> BodyInertias:
    if inertias is None:
        return model_inertias(model)
    n = model.nq
    for field, value, shape in zip(BodyInertias._fields, inertias, ((n,), (n, 3), (n, 3, 3))):
        if tuple(value.shape) != shape:
            raise ValueError(f"inertias.{field} must have shape {shape}, got {tuple(value.shape)}")
    return inertias


def _subtree_sum(model: RigidBodyModel, x: Tensor) -> Tensor:
    """Sum of ``x`` (n, ..., B) over each body's subtree (the body and its descendants): one
    matrix product with ``ancestorsᵀ``."""
    anc = model.ancestors.to(x)
    return (anc.T @ x.flatten(1)).view(x.shape)


def _path_sum(model: RigidBodyModel, x: Tensor) -> Tensor:
    """Sum of ``x`` (n, ..., B) along each body's path from the root (ancestors and itself)."""
    anc = model.ancestors.to(x)
    return (anc @ x.flatten(1)).view(x.shape)


# ---------------------------------------------------------------------------------------------
# The algorithms in the batch-last layout: poses (n, 3, 3, B), (n, 3, B), subspaces (n, 6, B);
# joint vectors (n, B); gravity (3, B); f_ext (n, 6, B). Any B may be 1 (it broadcasts).
# ---------------------------------------------------------------------------------------------


def _rnea_bl(model, inertia: _WorldInertia, p, S, qd, qdd, g, f_ext):
    Sqd = S * qd.unsqueeze(-2)
    V = _path_sum(model, Sqd)  # body velocities
    Vx = crm(V)  # V× (n, 6, 6, B)
    acc = matvec(Vx, Sqd)  # V × S q̇
    if qdd is not None:
        acc = torch.addcmul(acc, S, qdd.unsqueeze(-2))
    a0 = torch.cat((torch.zeros_like(g), -g), -2)  # the base accelerates against gravity
    A = a0 + _path_sum(model, acc)
    IA, IV = matvec(inertia.I6, torch.stack((A, V))).unbind(0)
    F = IA - matvec(Vx.transpose(-3, -2), IV)  # I A + V ×* I V
    if f_ext is not None:
        force, torque = f_ext[..., :3, :], f_ext[..., 3:, :]
        F = F - torch.cat((torque + matvec(hat(p), force), force), -2)
    return (S * _subtree_sum(model, F)).sum(-2)


def _crba_bl(model, inertia: _WorldInertia, S):
    comp = _subtree_sum(model, inertia.I6)  # composite inertias
    F = matvec(comp, S)
    G = (S.unsqueeze(1) * F.unsqueeze(0)).sum(-2)  # G[j, i] = S_j · (Ic_i S_i)   (n, n, B)
    anc = model.ancestors.to(F)
    strict = anc - torch.eye(model.nq, dtype=F.dtype, device=F.device)
    return anc[..., None] * G.transpose(0, 1) + strict.T[..., None] * G


def _spd_solve_bl(M: Tensor, b: Tensor) -> Tensor:
    """Solve ``M x = b`` for symmetric positive definite ``M`` (n, n, B), ``b`` (n, B).

    Small batches use LAPACK; larger ones an unrolled Cholesky factorisation on the batch-last
    layout (~9 vector operations per joint, much faster than LAPACK's per-matrix calls for
    n ≲ 10). Both are differentiable."""
    n = M.shape[0]
    if n == 0:
        return b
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


def _setup(model, q, inertias, *extra: tuple[Tensor | None, int]):
    """Kinematics, checked inertias, the batch of the call and the batch-last kinematics."""
    kin = kinematics_of(model, q)
    inertias = _check_inertias(model, inertias)
    batch = torch.broadcast_shapes(kin.batch, batch_of(*extra))
    return kin, inertias, batch, kin.batch_last(batch)


def rnea(
    model: RigidBodyModel,
    q: Tensor | BodyKinematics,
    qd: Tensor,
    qdd: Tensor,
    *,
    gravity: Tensor | None = None,
    f_ext: Tensor | None = None,
    inertias: BodyInertias | None = None,
) -> Tensor:
    """Inverse dynamics ``τ = M(q) q̈ + C(q, q̇) q̇ + g(q) − Σ Jᵢᵀ f_ext,i``; all (..., n)."""
    check_q(model, qd, "qd")
    check_q(model, qdd, "qdd")
    _check_f_ext(model, f_ext)
    kin, inertias, batch, (R, p, S) = _setup(model, q, inertias, (qd, 1), (qdd, 1), (gravity, 1), (f_ext, 2))
    g = _gravity(gravity, kin.like)
    args = [R, p, S] + [to_batch_last(x, batch, k) for x, k in ((qd, 1), (qdd, 1), (g, 1))]
    args.append(None if f_ext is None else to_batch_last(f_ext, batch, 2))

    def run(R, p, S, qd, qdd, g, f_ext):
        return _rnea_bl(model, _WorldInertia(inertias, R, p), p, S, qd, qdd, g, f_ext)

    return batch_last_call(run, batch, args)


def crba(model: RigidBodyModel, q: Tensor | BodyKinematics, *, inertias: BodyInertias | None = None) -> Tensor:
    """Joint-space inertia matrix M(q) (..., n, n), symmetric positive definite."""
    kin, inertias, batch, args = _setup(model, q, inertias)
    return batch_last_call(lambda R, p, S: _crba_bl(model, _WorldInertia(inertias, R, p), S), batch, args)


def forward_dynamics(
    model: RigidBodyModel,
    q: Tensor | BodyKinematics,
    qd: Tensor,
    tau: Tensor,
    *,
    gravity: Tensor | None = None,
    f_ext: Tensor | None = None,
    inertias: BodyInertias | None = None,
    armature: Tensor | None = None,
) -> Tensor:
    """Joint accelerations q̈ (..., n) solving ``(M(q) + diag(armature)) q̈ = τ − h(q, q̇)`` by
    Cholesky, where ``h = rnea(q, q̇, 0)`` includes gravity and the external wrenches; ``armature``
    (n,): the reflected rotor inertias (default none)."""
    check_q(model, qd, "qd")
    check_q(model, tau, "tau")
    _check_f_ext(model, f_ext)
    kin, inertias, batch, (R, p, S) = _setup(model, q, inertias, (qd, 1), (tau, 1), (gravity, 1), (f_ext, 2))
    g = _gravity(gravity, kin.like)
    args = [R, p, S] + [to_batch_last(x, batch, k) for x, k in ((qd, 1), (tau, 1), (g, 1))]
    args.append(None if f_ext is None else to_batch_last(f_ext, batch, 2))
    if armature is not None and tuple(armature.shape) != (model.nq,):
        raise ValueError(f"armature must have shape ({model.nq},), got {tuple(armature.shape)}")

    def run(R, p, S, qd, tau, g, f_ext):
        inertia = _WorldInertia(inertias, R, p)
        h = _rnea_bl(model, inertia, p, S, qd, None, g, f_ext)
        M = _crba_bl(model, inertia, S)
        if armature is not None:
            eye = torch.eye(model.nq, dtype=M.dtype, device=M.device)
            M = M + (eye * armature.to(M)[:, None])[..., None]
        return _spd_solve_bl(M, tau - h)

    return batch_last_call(run, batch, args)


def gravity_torque(model: RigidBodyModel, q: Tensor | BodyKinematics, *, gravity: Tensor | None = None) -> Tensor:
    """Generalized gravity force g(q) (..., n): the τ that holds the robot still at ``q``."""
    kin = kinematics_of(model, q)
    zero = kin.like.new_zeros(*kin.batch, model.nq)
    return rnea(model, kin, zero, zero, gravity=gravity)


def kinetic_energy(
    model: RigidBodyModel, q: Tensor | BodyKinematics, qd: Tensor, *, inertias: BodyInertias | None = None
) -> Tensor:
    """Kinetic energy ½ q̇ᵀ M(q) q̇ (...,)."""
    check_q(model, qd, "qd")
    kin, inertias, batch, (R, p, S) = _setup(model, q, inertias, (qd, 1))

    def run(R, p, S, qd):
        V = _path_sum(model, S * qd.unsqueeze(-2))
        return 0.5 * (V * matvec(_WorldInertia(inertias, R, p).I6, V)).sum((0, 1))

    return batch_last_call(run, batch, [R, p, S, to_batch_last(qd, batch, 1)])


def potential_energy(model: RigidBodyModel, q: Tensor | BodyKinematics, *, gravity: Tensor | None = None) -> Tensor:
    """Gravitational potential energy −Σ mᵢ g·cᵢ (...,), zero at the world origin."""
    kin = kinematics_of(model, q)
    like = kin.like
    c = kin.p + (kin.R @ model.com.to(like).unsqueeze(-1)).squeeze(-1)
    h = (model.mass.to(like).unsqueeze(-1) * c).sum(-2)
    return -(h * _gravity(gravity, like)).sum(-1)
