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

Floating base (Pinocchio's free flyer, see :mod:`torchvm.rigid.model`): ``q`` (..., nj + 7),
velocities, accelerations and forces (..., nv = nj + 6) with the base block first — ``[linear;
angular]`` in base axes, the acceleration being the time derivative of those components and the
generalized force on the base the ``[force; torque]`` about the base origin in base axes — as
``pinocchio.rnea`` / ``crba`` / ``aba`` with ``JointModelFreeFlyer``. The bodies are the base, then
one per joint: ``f_ext`` is (..., nj + 1, 6) and ``inertias`` has nj + 1 rows, the base first. The
same ancestor sums run with the base's velocity and acceleration added at the root and its
6-column motion subspace ``S₀ = [[0, R₀], [R₀, p₀× R₀]]`` (``[ω; v]`` about the world origin);
:func:`forward_dynamics` solves the blocked CRBA by Cholesky (its docstring says why, not ABA).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ._layout import batch_last_call, batch_of, crm, hat, matmul, matvec, to_batch_last
from .kinematics import BodyKinematics, check_q, check_v, kinematics_of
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
    """The mass properties stored in ``model`` (a floating base's first)."""
    if model.floating:
        return BodyInertias(torch.cat((model.base_mass.reshape(1), model.mass)),
                            torch.cat((model.base_com.unsqueeze(0), model.com)),
                            torch.cat((model.base_inertia.unsqueeze(0), model.inertia)))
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
    n = model.nj + model.floating
    if f_ext is not None and f_ext.shape[-2:] != (n, 6):
        base = " (the base first)" if model.floating else ""
        raise ValueError(f"f_ext must have shape (..., {n}, 6){base}, got {tuple(f_ext.shape)}")


def _check_inertias(model: RigidBodyModel, inertias: BodyInertias | None) -> BodyInertias:
    if inertias is None:
        return model_inertias(model)
    n = model.nj + model.floating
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


def _body_wrenches(inertia: _WorldInertia, p, V, A, Vx, f_ext):
    """``I A + V ×* I V − f_ext`` (n, 6, B) about the world origin (``Vx = crm(V)``)."""
    IA, IV = matvec(inertia.I6, torch.stack((A, V))).unbind(0)
    F = IA - matvec(Vx.transpose(-3, -2), IV)  # I A + V ×* I V
    if f_ext is not None:
        force, torque = f_ext[..., :3, :], f_ext[..., 3:, :]
        F = F - torch.cat((torque + matvec(hat(p), force), force), -2)
    return F


def _rnea_bl(model, inertia: _WorldInertia, p, S, qd, qdd, g, f_ext, base=None):
    """Joint forces (n, B); with ``base = (V₀, A₀)`` (6, B) each, the velocity and the acceleration
    (gravity included) of a floating base, also the sum of the bodies' wrenches (6, B)."""
    Sqd = S * qd.unsqueeze(-2)
    V = _path_sum(model, Sqd)  # body velocities
    if base is not None:
        V = V + base[0]
    Vx = crm(V)  # V× (n, 6, 6, B)
    acc = matvec(Vx, Sqd)  # V × S q̇
    if qdd is not None:
        acc = torch.addcmul(acc, S, qdd.unsqueeze(-2))
    a0 = torch.cat((torch.zeros_like(g), -g), -2) if base is None else base[1]  # the base accelerates against gravity
    A = a0 + _path_sum(model, acc)
    F = _body_wrenches(inertia, p, V, A, Vx, f_ext)
    tau = (S * _subtree_sum(model, F)).sum(-2)
    return tau if base is None else (tau, F.sum(0))


def _crba_bl(model, inertia: _WorldInertia, S, forces: bool = False):
    """M (n, n, B); with ``forces`` also the composite inertias times the subspaces (n, 6, B)."""
    comp = _subtree_sum(model, inertia.I6)  # composite inertias
    F = matvec(comp, S)
    G = (S.unsqueeze(1) * F.unsqueeze(0)).sum(-2)  # G[j, i] = S_j · (Ic_i S_i)   (n, n, B)
    anc = model.ancestors.to(F)
    strict = anc - torch.eye(model.nj, dtype=F.dtype, device=F.device)
    M = anc[..., None] * G.transpose(0, 1) + strict.T[..., None] * G
    return (M, F) if forces else M


# ---------------------------------------------------------------------------------------------
# Floating base, batch-last: base pose R₀ (3, 3, B), p₀ (3, B); v, a (6 + n, B); f_ext (n + 1, 6, B)
# ---------------------------------------------------------------------------------------------


def _base_subspace(R0: Tensor, p0: Tensor) -> Tensor:
    """S₀ (6, 6, B): the base velocity ``[linear; angular]`` (base axes) as the spatial motion
    ``[ω; v]`` about the world origin: ``ω = R₀ ω_b``, ``v = R₀ v_b + p₀ × R₀ ω_b``."""
    top = torch.cat((torch.zeros_like(R0), R0), 1)
    return torch.cat((top, torch.cat((R0, matmul(hat(p0), R0)), 1)), 0)


def _split_inertias(inertias: BodyInertias) -> tuple[BodyInertias, BodyInertias]:
    """``(base (1 row), joint bodies)`` of a floating model's inertias."""
    return BodyInertias(*(x[:1] for x in inertias)), BodyInertias(*(x[1:] for x in inertias))


class _FloatingInertia:
    """World inertias of the base (``I0``, one row) and of the joint bodies (``joints``)."""

    def __init__(self, inertias: BodyInertias, R0, p0, R, p):
        base, joints = _split_inertias(inertias)
        self.I0 = _WorldInertia(base, R0.unsqueeze(0), p0.unsqueeze(0))
        self.joints = _WorldInertia(joints, R, p)


def _floating_rnea_bl(model, inertia: _FloatingInertia, R0, p0, p, S, v, a, g, f_ext):
    S0 = _base_subspace(R0, p0)
    V0 = matvec(S0, v[:6])
    A0 = torch.cat((torch.zeros_like(g), -g), -2)
    A0 = A0.expand_as(V0) if a is None else A0 + matvec(S0, a[:6])
    f_joints = None if f_ext is None else f_ext[1:]
    tau, F = _rnea_bl(model, inertia.joints, p, S, v[6:], None if a is None else a[6:], g, f_joints, (V0, A0))
    F0 = _body_wrenches(inertia.I0, p0.unsqueeze(0), V0.unsqueeze(0), A0.unsqueeze(0), crm(V0.unsqueeze(0)),
                        None if f_ext is None else f_ext[:1])[0]
    tau0 = (S0 * (F0 + F).unsqueeze(1)).sum(0)  # S₀ᵀ (total wrench)
    return torch.cat((tau0, tau), 0)


def _floating_crba_bl(model, inertia: _FloatingInertia, R0, p0, S):
    S0 = _base_subspace(R0, p0)
    Mjj, F = _crba_bl(model, inertia.joints, S, forces=True)
    Mbj = (S0.unsqueeze(2) * F.transpose(0, 1).unsqueeze(1)).sum(0)  # (6, n, B): S₀ᵀ (Ic_j S_j)
    total = inertia.I0.I6[0] + inertia.joints.I6.sum(0)
    Mbb = matmul(S0.transpose(0, 1), matmul(total, S0))
    Mbb = 0.5 * (Mbb + Mbb.transpose(0, 1))  # exactly symmetric
    return torch.cat((torch.cat((Mbb, Mbj), 1), torch.cat((Mbj.transpose(0, 1), Mjj), 1)), 0)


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
    """Kinematics, checked inertias, the batch of the call and the batch-last kinematics (with a
    floating base: ``(R0, p0, R, p, S)``)."""
    kin = kinematics_of(model, q)
    inertias = _check_inertias(model, inertias)
    batch = torch.broadcast_shapes(kin.batch, batch_of(*extra))
    args = kin.batch_last(batch)
    if model.floating:
        args = kin.base_batch_last(batch) + args
    return kin, inertias, batch, args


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
    """Inverse dynamics ``τ = M(q) q̈ + C(q, q̇) q̇ + g(q) − Σ Jᵢᵀ f_ext,i``; all (..., n)
    (floating base: (..., nv), ``pinocchio.rnea``)."""
    check_v(model, qd, "qd")
    check_v(model, qdd, "qdd")
    _check_f_ext(model, f_ext)
    kin, inertias, batch, kin_args = _setup(model, q, inertias, (qd, 1), (qdd, 1), (gravity, 1), (f_ext, 2))
    g = _gravity(gravity, kin.like)
    args = list(kin_args) + [to_batch_last(x, batch, k) for x, k in ((qd, 1), (qdd, 1), (g, 1))]
    args.append(None if f_ext is None else to_batch_last(f_ext, batch, 2))
    if model.floating:
        def run(R0, p0, R, p, S, v, a, g, f_ext):
            inertia = _FloatingInertia(inertias, R0, p0, R, p)
            return _floating_rnea_bl(model, inertia, R0, p0, p, S, v, a, g, f_ext)

        return batch_last_call(run, batch, args)

    def run(R, p, S, qd, qdd, g, f_ext):
        return _rnea_bl(model, _WorldInertia(inertias, R, p), p, S, qd, qdd, g, f_ext)

    return batch_last_call(run, batch, args)


def crba(model: RigidBodyModel, q: Tensor | BodyKinematics, *, inertias: BodyInertias | None = None) -> Tensor:
    """Joint-space inertia matrix M(q) (..., n, n), symmetric positive definite (floating base:
    (..., nv, nv), the base block first, both triangles filled: Pinocchio's symmetrised ``crba``)."""
    kin, inertias, batch, args = _setup(model, q, inertias)
    if model.floating:
        def run(R0, p0, R, p, S):
            return _floating_crba_bl(model, _FloatingInertia(inertias, R0, p0, R, p), R0, p0, S)

        return batch_last_call(run, batch, args)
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
    (nj,): the joints' reflected rotor inertias (default none; a floating base has none).

    Floating base: ``v̇`` (..., nv) as ``pinocchio.aba`` with a free flyer, from the blocked CRBA
    ``[[M_bb, M_bj], [M_jb, M_jj]]`` (the base block is the composite inertia of the whole robot
    in the base's coordinates) and the same Cholesky solve, not an O(n) articulated-body pass: for
    the trees this library serves (nv ≤ ~40) the factorisation's nv³/6 multiply-adds (~1 000 for a
    quadruped) cost no more than ABA's per-body 6×6 articulated-inertia updates (~13 × 300), its
    passes are ancestor-matrix products over the whole batch instead of a sequential sweep up and
    down the tree, the mass matrix it factors is the one the energies and the stance-mapped
    components use, and it reuses the fixed-base code that is checked against Pinocchio (the
    floating one is too, to 1e-10)."""
    check_v(model, qd, "qd")
    check_v(model, tau, "tau")
    _check_f_ext(model, f_ext)
    kin, inertias, batch, kin_args = _setup(model, q, inertias, (qd, 1), (tau, 1), (gravity, 1), (f_ext, 2))
    g = _gravity(gravity, kin.like)
    args = list(kin_args) + [to_batch_last(x, batch, k) for x, k in ((qd, 1), (tau, 1), (g, 1))]
    args.append(None if f_ext is None else to_batch_last(f_ext, batch, 2))
    if armature is not None and tuple(armature.shape) != (model.nj,):
        raise ValueError(f"armature must have shape ({model.nj},) (one per moving joint), got {tuple(armature.shape)}")
    base = 6 if model.floating else 0

    def with_armature(M: Tensor) -> Tensor:
        """``M`` (nv, nv, B) plus ``diag(armature)`` on its joint block."""
        if armature is None:
            return M
        diag = torch.cat((armature.new_zeros(base), armature)).to(M)
        return M + (torch.eye(model.nv, dtype=M.dtype, device=M.device) * diag[:, None])[..., None]

    if model.floating:
        def run(R0, p0, R, p, S, v, tau, g, f_ext):
            inertia = _FloatingInertia(inertias, R0, p0, R, p)
            h = _floating_rnea_bl(model, inertia, R0, p0, p, S, v, None, g, f_ext)
            return _spd_solve_bl(with_armature(_floating_crba_bl(model, inertia, R0, p0, S)), tau - h)

        return batch_last_call(run, batch, args)

    def run(R, p, S, qd, tau, g, f_ext):
        inertia = _WorldInertia(inertias, R, p)
        h = _rnea_bl(model, inertia, p, S, qd, None, g, f_ext)
        M = _crba_bl(model, inertia, S)
        return _spd_solve_bl(with_armature(M), tau - h)

    return batch_last_call(run, batch, args)


def gravity_torque(model: RigidBodyModel, q: Tensor | BodyKinematics, *, gravity: Tensor | None = None) -> Tensor:
    """Generalized gravity force g(q) (..., n): the τ that holds the robot still at ``q`` (floating
    base: (..., nv), the base rows being the wrench the base would need)."""
    kin = kinematics_of(model, q)
    zero = kin.like.new_zeros(*kin.batch, model.nv)
    return rnea(model, kin, zero, zero, gravity=gravity)


def kinetic_energy(
    model: RigidBodyModel, q: Tensor | BodyKinematics, qd: Tensor, *, inertias: BodyInertias | None = None
) -> Tensor:
    """Kinetic energy ½ q̇ᵀ M(q) q̇ (...,)."""
    check_v(model, qd, "qd")
    kin, inertias, batch, kin_args = _setup(model, q, inertias, (qd, 1))
    if model.floating:
        def run(R0, p0, R, p, S, v):
            inertia = _FloatingInertia(inertias, R0, p0, R, p)
            V0 = matvec(_base_subspace(R0, p0), v[:6])
            V = torch.cat((V0.unsqueeze(0), V0 + _path_sum(model, S * v[6:].unsqueeze(-2))))
            I6 = torch.cat((inertia.I0.I6, inertia.joints.I6))
            return 0.5 * (V * matvec(I6, V)).sum((0, 1))

        return batch_last_call(run, batch, list(kin_args) + [to_batch_last(qd, batch, 1)])
    R, p, S = kin_args

    def run(R, p, S, qd):
        V = _path_sum(model, S * qd.unsqueeze(-2))
        return 0.5 * (V * matvec(_WorldInertia(inertias, R, p).I6, V)).sum((0, 1))

    return batch_last_call(run, batch, [R, p, S, to_batch_last(qd, batch, 1)])


def potential_energy(model: RigidBodyModel, q: Tensor | BodyKinematics, *, gravity: Tensor | None = None) -> Tensor:
    """Gravitational potential energy −Σ mᵢ g·cᵢ (...,), zero at the world origin (floating base:
    the base's included)."""
    kin = kinematics_of(model, q)
    like = kin.like
    c = kin.p + (kin.R @ model.com.to(like).unsqueeze(-1)).squeeze(-1)
    h = (model.mass.to(like).unsqueeze(-1) * c).sum(-2)
    if model.floating:
        c0 = kin.base_p + (kin.base_R @ model.base_com.to(like).unsqueeze(-1)).squeeze(-1)
        h = h + model.base_mass.to(like) * c0
    return -(h * _gravity(gravity, like)).sum(-1)
