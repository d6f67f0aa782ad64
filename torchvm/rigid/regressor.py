"""The joint-torque regressor: inverse dynamics as a linear map of the inertial parameters.

``rnea(model, q, q̇, q̈) = torque_regressor(model, q, q̇, q̈) @ π`` where ``π`` (10 n,) stacks every
moving body's *dynamic parameters* in body ``i``'s own frame, Pinocchio's order::

    π_i = [m, h_x, h_y, h_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]

with ``h = m c`` the first moment of mass and ``I`` the rotational inertia about the body-frame
origin (not about the centre of mass), in body axes. :func:`dynamic_parameters` gives the model's
own ``π``; :func:`inertias_of` turns a ``π`` back into :class:`~torchvm.rigid.dynamics.BodyInertias`.

The regressor is built from the RNEA's own kinematics (:func:`~torchvm.rigid.kinematics.body_kinematics`):
each body's spatial force ``F_i = I_i A_i + V_i ×* I_i V_i`` is linear in its world-frame inertia,
which is linear in ``π_i``, and ``τ_j = S_jᵀ Σ_{i in subtree(j)} F_i``. Everything is batched over
the leading dimensions and differentiable.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._layout import hat
from .dynamics import DEFAULT_GRAVITY, BodyInertias
from .kinematics import check_q, kinematics_of
from .model import RigidBodyModel

__all__ = ["torque_regressor", "dynamic_parameters", "inertias_of", "PARAMETER_NAMES", "sym3", "unsym3"]

#: Names of the 10 dynamic parameters of a body, in :mod:`torchvm.rigid.regressor` order.
PARAMETER_NAMES = ("m", "h_x", "h_y", "h_z", "I_xx", "I_xy", "I_yy", "I_xz", "I_yz", "I_zz")

# the entries (row, column) of I's six parameters, in PARAMETER_NAMES order
_SYM = ((0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2))


def sym3(v: Tensor) -> Tensor:
    """``(..., 6)`` ``[xx, xy, yy, xz, yz, zz]`` -> the symmetric ``(..., 3, 3)``."""
    xx, xy, yy, xz, yz, zz = v.unbind(-1)
    return torch.stack((torch.stack((xx, xy, xz), -1), torch.stack((xy, yy, yz), -1), torch.stack((xz, yz, zz), -1)), -2)


def unsym3(M: Tensor) -> Tensor:
    """The six independent entries ``[xx, xy, yy, xz, yz, zz]`` (..., 6) of a symmetric ``(..., 3, 3)``."""
    return torch.stack([M[..., i, j] for i, j in _SYM], -1)


def dynamic_parameters(model: RigidBodyModel, inertias: BodyInertias | None = None) -> Tensor:
    """``π`` (n, 10) of ``model`` (or of ``inertias``): per body ``[m, m c, I about the body origin]``."""
    m, c, Ic = (model.mass, model.com, model.inertia) if inertias is None else inertias
    cc = hat(c.unsqueeze(-1)).squeeze(-1)  # (n, 3, 3) c×
    I_origin = Ic - m[:, None, None] * (cc @ cc)  # parallel axes: I_o = I_c + m (|c|² 1 − c cᵀ)
    return torch.cat((m[:, None], m[:, None] * c, unsym3(I_origin)), -1)


def inertias_of(pi: Tensor) -> BodyInertias:
    """:class:`BodyInertias` of dynamic parameters ``π`` (n, 10) (masses must be > 0)."""
    m, h, I_origin = pi[:, 0], pi[:, 1:4], sym3(pi[:, 4:])
    c = h / m[:, None]
    cc = hat(c.unsqueeze(-1)).squeeze(-1)
    return BodyInertias(m, c, I_origin + m[:, None, None] * (cc @ cc))


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return torch.linalg.cross(a, b, dim=-1)


def _inertia_map(w: Tensor) -> Tensor:
    """``L(w)`` (..., 3, 6) with ``I w = L(w) [I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]``."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((torch.stack((x, y, o, z, o, o), -1), torch.stack((o, x, y, o, z, o), -1),
                        torch.stack((o, o, o, x, y, z), -1)), -2)


def _skew(w: Tensor) -> Tensor:
    """``[w×]`` (..., 3, 3)."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((torch.stack((o, -z, y), -1), torch.stack((z, o, -x), -1), torch.stack((-y, x, o), -1)), -2)


def torque_regressor(model: RigidBodyModel, q, qd: Tensor, qdd: Tensor, *, gravity: Tensor | None = None) -> Tensor:
    """``Y`` (..., n, 10 n) with ``rnea(model, q, q̇, q̈, gravity=gravity) = Y @ π`` for the bodies'
    dynamic parameters ``π`` (10 n,) (module docstring; column ``10 i + k`` is parameter ``k`` of
    body ``i``). ``q`` (..., n) or its :class:`~torchvm.rigid.kinematics.BodyKinematics`.

    In body ``i``'s frame, with its spatial velocity ``[ω; v]`` and acceleration ``[ω̇; a]`` at its
    origin and ``a' = a + ω × v`` (the origin's acceleration, gravity included), the Newton–Euler
    force is linear in ``π_i``: ``f = m a' + (ω̇× + ω×ω×) h``, ``n = −a'× h + (L(ω̇) + ω× L(ω)) I``;
    joint ``j`` takes the power of the forces of its subtree along its motion subspace."""
    check_q(model, qd, "qd")
    check_q(model, qdd, "qdd")
    kin = kinematics_of(model, q)
    R, p, S = kin.R, kin.p, kin.S  # (..., n, 3, 3), (..., n, 3), (..., n, 6): [ω; v] about the world origin
    n = model.nq
    anc = model.ancestors.to(p)  # anc[i, j] = 1 iff j is i or an ancestor of i
    Sqd = S * qd.unsqueeze(-1)
    V = torch.einsum("ij,...jk->...ik", anc, Sqd)  # body velocities
    w, v = V[..., :3], V[..., 3:]
    s_w, s_v = Sqd[..., :3], Sqd[..., 3:]
    acc = torch.cat((_cross(w, s_w), _cross(w, s_v) + _cross(v, s_w)), -1) + S * qdd.unsqueeze(-1)  # V × S q̇ + S q̈
    g = torch.as_tensor(DEFAULT_GRAVITY if gravity is None else gravity, dtype=p.dtype, device=p.device)
    A = torch.cat((torch.zeros_like(g), -g), -1).unsqueeze(-2) + torch.einsum("ij,...jk->...ik", anc, acc)
    Rt = R.transpose(-1, -2)
    to_body = lambda x: (Rt @ x.unsqueeze(-1)).squeeze(-1)  # noqa: E731  world axes -> body axes
    w_b, dw_b = to_body(w), to_body(A[..., :3])
    v_b = to_body(v + _cross(w, p))
    a_b = to_body(A[..., 3:] + _cross(A[..., :3], p)) + _cross(w_b, v_b)  # a' of the module docstring
    W, dW = _skew(w_b), _skew(dw_b)
    zero3 = torch.zeros_like(W)
    K_n = torch.cat((torch.zeros_like(a_b).unsqueeze(-1), -_skew(a_b), _inertia_map(dw_b) + W @ _inertia_map(w_b)), -1)
    K_f = torch.cat((a_b.unsqueeze(-1), dW + W @ W, torch.cat((zero3, zero3), -1)), -1)
    K = torch.cat((K_n, K_f), -2)  # (..., n bodies, 6, 10): body-frame force of each unit parameter
    # joint j's motion subspace in body i's frame: [Rᵢᵀ a_j; Rᵢᵀ (v_j + a_j × p_i)] (v_j = p_j × a_j)
    Sw, Sv = S[..., :3], S[..., 3:]  # (..., n joints, 3)
    Sw_i = torch.einsum("...iba,...jb->...jia", R, Sw)  # (..., j, i, 3)
    Sv_i = torch.einsum("...iba,...jib->...jia", R, Sv.unsqueeze(-2) + _cross(Sw.unsqueeze(-2), p.unsqueeze(-3)))
    S_i = torch.cat((Sw_i, Sv_i), -1)  # (..., j, i, 6)
    SF = torch.einsum("...jic,...ick->...jik", S_i, K)  # (..., n joints, n bodies, 10)
    Y = anc.T.unsqueeze(-1) * SF  # body i counts at joint j iff j is i or one of its ancestors
    return Y.reshape(*Y.shape[:-2], n * 10)
