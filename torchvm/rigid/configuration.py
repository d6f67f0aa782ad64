"""The configuration space of a floating base: SE(3) × ℝⁿ with Pinocchio's conventions.

``q = [p (3), quaternion (x, y, z, w), joints (n)]`` and ``v = [linear (3), angular (3), joints
(n)]``, the base's linear and angular velocity in *base* axes (Pinocchio's free-flyer joint). On a
fixed-base model both are plain vectors (``integrate`` adds, ``difference`` subtracts).

* :func:`integrate` ``(q, v) -> q ⊕ v``: the base moves along the screw ``exp(v)`` expressed in the
  base frame, ``M₁ = M₀ · exp₆(v)``, as ``pinocchio.integrate``; the joints add.
* :func:`difference` ``(q₀, q₁) -> v`` with ``q₀ ⊕ v = q₁``: ``log₆(M₀⁻¹ M₁)``, as
  ``pinocchio.difference``.
* :func:`configuration_rate` ``(q, v) -> dq/dt``: the ODE of the configuration a closed loop
  integrates (the quaternion moves tangent to its sphere).
* :func:`quaternion_rotation`: the rotation matrix of a quaternion (normalised first, so any
  non-zero quaternion gives a rotation).

Every function is batched (``(..., nq)``), differentiable and branch free: the small-angle
series and the exact formulas are blended with ``torch.where`` on safe arguments, so values and
gradients are finite at zero rotation.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .model import RigidBodyModel

__all__ = ["quaternion_rotation", "quaternion_multiply", "integrate", "difference", "neutral", "check_quaternion",
           "configuration_rate"]

# Below this rotation angle (rad) the series replace the closed forms (their error is ~θ⁶ ≈ 1e-18).
_SMALL = 1e-3


def quaternion_rotation(quat: Tensor) -> Tensor:
    """Rotation matrix (..., 3, 3) of the quaternion ``quat`` (..., 4) = (x, y, z, w), after
    normalisation: ``R(q) = R(q/‖q‖)``, so rotating by R maps base axes to world axes."""
    x, y, z, w = quat.unbind(-1)
    s = 2.0 / (x * x + y * y + z * z + w * w)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz, xw, yw, zw = s * x * y, s * x * z, s * y * z, s * x * w, s * y * w, s * z * w
    rows = (
        (1.0 - yy - zz, xy - zw, xz + yw),
        (xy + zw, 1.0 - xx - zz, yz - xw),
        (xz - yw, yz + xw, 1.0 - xx - yy),
    )
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a ⊗ b`` of quaternions (..., 4) in (x, y, z, w) order (rotation by b, then a)."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + torch.linalg.cross(av, bv)
    w = aw * bw - (av * bv).sum(-1, keepdim=True)
    return torch.cat((v, w), -1)


def _hat(a: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) with ``hat(a) b = a × b``."""
    x, y, z = a.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((torch.stack((o, -z, y), -1), torch.stack((z, o, -x), -1), torch.stack((-y, x, o), -1)), -2)


def _safe(theta: Tensor) -> tuple[Tensor, Tensor]:
    """``(small, θ with 1 where small)``: a mask and an argument safe for the closed forms."""
    small = theta < _SMALL
    return small, torch.where(small, torch.ones_like(theta), theta)


def _exp3(w: Tensor) -> tuple[Tensor, Tensor]:
    """``(quaternion of exp(ŵ) (..., 4), left Jacobian V(w) (..., 3, 3))`` of SO(3):
    ``V = I + (1 − cos θ)/θ² ŵ + (θ − sin θ)/θ³ ŵ²``, the translation part of ``exp₆``."""
    t2 = (w * w).sum(-1)
    theta = torch.sqrt(torch.where(t2 > 0, t2, torch.ones_like(t2))) * (t2 > 0)
    small, ts = _safe(theta)
    half = 0.5 * ts
    sinc_half = torch.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, torch.sin(half) / ts)  # sin(θ/2)/θ
    cos_half = torch.where(small, 1.0 - t2 / 8.0 + t2 * t2 / 384.0, torch.cos(half))
    quat = torch.cat((sinc_half.unsqueeze(-1) * w, cos_half.unsqueeze(-1)), -1)
    a = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(ts)) / (ts * ts))
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (ts - torch.sin(ts)) / (ts * ts * ts))
    W = _hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    V = eye + a[..., None, None] * W + b[..., None, None] * (W @ W)
    return quat, V


def _log3(quat: Tensor) -> tuple[Tensor, Tensor]:
    """``(w (..., 3), V(w)⁻¹ (..., 3, 3))`` for the rotation of a unit quaternion: ``w`` the rotation
    vector with ``‖w‖ ≤ π`` (the quaternion is taken with ``w ≥ 0``) and the inverse left Jacobian
    ``V⁻¹ = I − ½ ŵ + (1 − (θ/2) cot(θ/2))/θ² ŵ²``."""
    quat = torch.where(quat[..., 3:] < 0, -quat, quat)
    v, c = quat[..., :3], quat[..., 3]
    s2 = (v * v).sum(-1)
    s = torch.sqrt(torch.where(s2 > 0, s2, torch.ones_like(s2))) * (s2 > 0)  # sin(θ/2)
    half = torch.atan2(s, c)  # θ/2
    small, hs = _safe(2.0 * half)
    ss = torch.where(small, torch.ones_like(s), s)
    t2 = 4.0 * half * half
    # θ / sin(θ/2) -> 2/cos(θ/2) · (1 + ...): from θ/2 = atan(s/c), with r = s/c, atan(r)/r = 1 − r²/3 + r⁴/5
    r2 = s2 / (c * c)
    ratio = torch.where(small, 2.0 / c * (1.0 - r2 / 3.0 + r2 * r2 / 5.0), 2.0 * half / ss)
    w = ratio.unsqueeze(-1) * v
    cot = c / ss  # cot(θ/2)
    k = torch.where(small, 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0, (1.0 - 0.5 * hs * cot) / (hs * hs))
    W = _hat(w)
    eye = torch.eye(3, dtype=quat.dtype, device=quat.device)
    return w, eye - 0.5 * W + k[..., None, None] * (W @ W)


def check_quaternion(model: RigidBodyModel, q: Tensor, name: str = "q", tol: float = 1e-9) -> None:
    """Raise ``ValueError`` naming ``name`` and the first bad row unless every base quaternion of
    ``q`` (..., nq) of a floating-base ``model`` has unit norm to ``tol``. (The dynamics normalise
    the quaternion; an initial state must hold a unit one.)"""
    if not model.floating:
        return
    norm = q[..., 3:7].detach().norm(dim=-1)
    bad = ~((norm - 1.0).abs() <= tol)
    if bool(bad.any()):
        index = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name}: the base quaternion (x, y, z, w) = q[3:7] of model {model.name!r} must have unit norm, "
            f"got norm {float(norm[index]):.12g} at {'row ' + str(index) if index else 'q'} "
            f"({q[index][3:7].tolist()})"
        )


def _split(model: RigidBodyModel, q: Tensor, name: str) -> None:
    if q.shape[-1:] != (model.nq,):
        raise ValueError(f"{name} must have shape (..., {model.nq}) for model {model.name!r}, got {tuple(q.shape)}")


def integrate(model: RigidBodyModel, q: Tensor, v: Tensor) -> Tensor:
    """``q ⊕ v`` (..., nq): the configuration reached from ``q`` (..., nq) after moving with the
    constant velocity ``v`` (..., nv) for a unit time; as ``pinocchio.integrate``. The quaternion is
    kept in the hemisphere of ``q``'s and normalised."""
    _split(model, q, "q")
    if v.shape[-1:] != (model.nv,):
        raise ValueError(f"v must have shape (..., {model.nv}) for model {model.name!r}, got {tuple(v.shape)}")
    if not model.floating:
        return q + v
    batch = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    q, v = q.expand(*batch, model.nq), v.expand(*batch, model.nv)
    p0, quat0 = q[..., :3], q[..., 3:7]
    dq, V = _exp3(v[..., 3:6])
    R0 = quaternion_rotation(quat0)
    p1 = p0 + (R0 @ (V @ v[..., :3].unsqueeze(-1))).squeeze(-1)
    quat1 = quaternion_multiply(quat0, dq)
    quat1 = torch.where((quat1 * quat0).sum(-1, keepdim=True) < 0, -quat1, quat1)
    quat1 = quat1 / quat1.norm(dim=-1, keepdim=True)
    return torch.cat((p1, quat1, q[..., 7:] + v[..., 6:]), -1)


def difference(model: RigidBodyModel, q0: Tensor, q1: Tensor) -> Tensor:
    """``v`` (..., nv) with ``integrate(q0, v) = q1``: the base part is ``log₆(M₀⁻¹ M₁)`` (linear,
    angular; the rotation of angle ≤ π), as ``pinocchio.difference``; the joints subtract."""
    _split(model, q0, "q0")
    _split(model, q1, "q1")
    if not model.floating:
        return q1 - q0
    q0, q1 = torch.broadcast_tensors(q0, q1)
    n0 = q0[..., 3:7] / q0[..., 3:7].norm(dim=-1, keepdim=True)
    n1 = q1[..., 3:7] / q1[..., 3:7].norm(dim=-1, keepdim=True)
    conj = torch.cat((-n0[..., :3], n0[..., 3:]), -1)
    w, Vinv = _log3(quaternion_multiply(conj, n1))
    R0 = quaternion_rotation(n0)
    local = (R0.transpose(-1, -2) @ (q1[..., :3] - q0[..., :3]).unsqueeze(-1)).squeeze(-1)
    return torch.cat(((Vinv @ local.unsqueeze(-1)).squeeze(-1), w, q1[..., 7:] - q0[..., 7:]), -1)


def neutral(model: RigidBodyModel, dtype: torch.dtype = torch.float64) -> Tensor:
    """The neutral configuration (nq,): base at the origin with the identity orientation (w = 1),
    joints at zero (``pinocchio.neutral``)."""
    q = torch.zeros(model.nq, dtype=dtype)
    if model.floating:
        q[6] = 1.0
    return q


def configuration_rate(model: RigidBodyModel, q: Tensor, v: Tensor, stabilise: float = 0.0) -> Tensor:
    """``dq/dt`` (..., nq) of the configuration ``q`` (..., nq) moving with the velocity ``v``
    (..., nv): the base position moves with ``R v_lin``, the quaternion with ``½ q ⊗ (ω, 0)`` —
    tangent to the sphere of ``q``'s norm, which the exact flow keeps — and the joints with their
    velocities. ``stabilise`` ``κ`` [1/s] adds ``−κ (‖q‖² − 1) q``, which pulls a quaternion that an
    integrator's error moved off the unit sphere back to it. A fixed base gives ``v``."""
    _split(model, q, "q")
    if v.shape[-1:] != (model.nv,):
        raise ValueError(f"v must have shape (..., {model.nv}) for model {model.name!r}, got {tuple(v.shape)}")
    if not model.floating:
        return v
    batch = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    quat = q[..., 3:7].expand(*batch, 4)
    R = quaternion_rotation(quat)
    pdot = (R @ v[..., :3].unsqueeze(-1)).squeeze(-1)
    omega = torch.cat((v[..., 3:6], torch.zeros_like(v[..., :1])), -1)
    qdot = 0.5 * quaternion_multiply(quat, omega.expand(*batch, 4))
    if stabilise:
        qdot = qdot - stabilise * ((quat * quat).sum(-1, keepdim=True) - 1.0) * quat
    return torch.cat((pdot, qdot, v[..., 6:].expand(*batch, model.nj)), -1)
