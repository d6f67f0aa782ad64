"""Batched rotations and spatial-vector algebra.

Conventions used throughout torchvm's internals:

* A rotation ``R`` (..., 3, 3) maps coordinates in a child frame to coordinates in its parent
  frame; a pose is the pair ``(R, p)`` with ``p`` (..., 3) the child origin in the parent frame.
* Spatial motion vectors are (..., 6) tensors ``[ω; v]`` (angular first), with ``v`` the velocity
  of the body-fixed point that momentarily coincides with the origin of the frame they are
  expressed in. Spatial force vectors are ``[n; f]`` (moment about that origin, then force).
  The power of force ``f`` on motion ``m`` is ``m · f``.
* Public Jacobians and wrenches use the robotics ordering (linear first); only the internals use
  the angular-first ordering above.

Every function takes any leading batch shape and keeps dtype and device of its inputs.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "skew",
    "rpy_to_matrix",
    "motion_cross",
    "force_cross",
    "inertia_apply",
]


def skew(v: Tensor) -> Tensor:
    """Cross-product matrix: ``skew(v) @ u == v × u``. ``v`` (..., 3) -> (..., 3, 3)."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        (
            torch.stack((o, -z, y), -1),
            torch.stack((z, o, -x), -1),
            torch.stack((-y, x, o), -1),
        ),
        -2,
    )


def rpy_to_matrix(rpy: Tensor) -> Tensor:
    """URDF roll-pitch-yaw (fixed axes X, then Y, then Z): ``R = Rz(y) Ry(p) Rx(r)``.

    ``rpy`` (..., 3) -> (..., 3, 3).
    """
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    return torch.stack(
        (
            torch.stack((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr), -1),
            torch.stack((sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr), -1),
            torch.stack((-sp, cp * sr, cp * cr), -1),
        ),
        -2,
    )


def motion_cross(a: Tensor, b: Tensor) -> Tensor:
    """Spatial motion cross product ``a × b`` for motion vectors ``[ω; v]`` (..., 6)."""
    aw, av = a[..., :3], a[..., 3:]
    bw, bv = b[..., :3], b[..., 3:]
    return torch.cat(
        (torch.linalg.cross(aw, bw), torch.linalg.cross(aw, bv) + torch.linalg.cross(av, bw)), -1
    )


def force_cross(a: Tensor, f: Tensor) -> Tensor:
    """Spatial force cross product ``a ×* f`` for motion ``a`` and force ``f = [n; f]`` (..., 6)."""
    aw, av = a[..., :3], a[..., 3:]
    fn, ff = f[..., :3], f[..., 3:]
    return torch.cat(
        (torch.linalg.cross(aw, fn) + torch.linalg.cross(av, ff), torch.linalg.cross(aw, ff)), -1
    )


def inertia_apply(mass: Tensor, first_moment: Tensor, rot_inertia: Tensor, m: Tensor) -> Tensor:
    """Spatial inertia times a motion vector, with the inertia given by its parameters.

    The inertia is expressed about the frame origin O: ``mass`` (...,), ``first_moment`` = mass ×
    centre of mass (..., 3), ``rot_inertia`` = rotational inertia about O (..., 3, 3).
    ``m = [ω; v]`` (..., 6) -> momentum ``[n; f]`` (..., 6) with
    ``n = I_O ω + h × v`` and ``f = mass v − h × ω``.
    """
    w, v = m[..., :3], m[..., 3:]
    n = (rot_inertia @ w.unsqueeze(-1)).squeeze(-1) + torch.linalg.cross(first_moment, v)
    f = mass.unsqueeze(-1) * v - torch.linalg.cross(first_moment, w)
    return torch.cat((n, f), -1)


# ---------------------------------------------------------------------------------------------
# Batch-last helpers (used by the rigid-body algorithms).
#
# The batched algorithms keep their tensors in a *batch-last* layout: structure first, the
# flattened batch B last, e.g. rotations (n, 3, 3, B), motion vectors (n, 6, B). Every slice of
# a structural index is then a contiguous run of B numbers, so the tiny 3×3 / 6×6 algebra becomes
# a handful of large, vectorised elementwise operations instead of many tiny matrix products.
# ---------------------------------------------------------------------------------------------


# Below this batch size the products are one broadcast multiply and a sum (fewest operations);
# above it they accumulate with ``addcmul`` (no (..., r, k, c, B) temporary, less memory traffic).
_FEW = 64


def bl_matvec(A: Tensor, x: Tensor) -> Tensor:
    """Batch-last matrix-vector product: ``A`` (..., r, c, B), ``x`` (..., c, B) -> (..., r, B).
    Either batch size may be 1 (broadcast)."""
    if max(A.shape[-1], x.shape[-1]) < _FEW:
        return (A * x.unsqueeze(-3)).sum(-2)
    y = A[..., 0, :] * x[..., 0:1, :]
    for k in range(1, A.shape[-2]):
        y = torch.addcmul(y, A[..., k, :], x[..., k : k + 1, :])
    return y


def bl_matmul(A: Tensor, C: Tensor) -> Tensor:
    """Batch-last matrix product: ``A`` (..., r, k, B), ``C`` (..., k, c, B) -> (..., r, c, B)."""
    if max(A.shape[-1], C.shape[-1]) < _FEW:
        return (A.unsqueeze(-2) * C.unsqueeze(-4)).sum(-3)
    y = A[..., :, 0:1, :] * C[..., 0:1, :, :]
    for k in range(1, A.shape[-2]):
        y = torch.addcmul(y, A[..., :, k : k + 1, :], C[..., k : k + 1, :, :])
    return y


def bl_linear(K: Tensor, x: Tensor) -> Tensor:
    """Constant linear map on the structural axis: ``K`` (r, c), ``x`` (..., c, B) -> (..., r, B)."""
    return torch.matmul(K, x)


def _hat_basis() -> Tensor:
    """(9, 3): ``skew(v).flatten() = H @ v``."""
    return skew(torch.eye(3, dtype=torch.float64)).permute(1, 2, 0).reshape(9, 3)


def _crm_basis() -> Tensor:
    """(36, 6): the flattened 6×6 motion cross-product matrix ``crm(m) = [[ω×, 0], [v×, ω×]]``
    of ``m = [ω; v]`` is ``C @ m``; then ``motion_cross(m, u) = crm(m) u`` and
    ``force_cross(m, f) = −crm(m)ᵀ f``."""
    H = _hat_basis().reshape(3, 3, 3)  # H[r, c, k]: entry (r, c) of skew(e_k)
    C = torch.zeros(6, 6, 6, dtype=torch.float64)
    C[:3, :3, :3] = H  # ω× (top left)
    C[3:, 3:, :3] = H  # ω× (bottom right)
    C[3:, :3, 3:] = H  # v× (bottom left)
    return C.reshape(36, 6)


_BASES = {"hat": _hat_basis(), "crm": _crm_basis()}
_BASIS_CACHE: dict[tuple[str, torch.dtype, torch.device], Tensor] = {}


def bl_basis(name: str, like: Tensor) -> Tensor:
    """Constant basis ``"hat"`` (9, 3) or ``"crm"`` (36, 6) in the
    dtype/device of ``like`` (cached)."""
    key = (name, like.dtype, like.device)
    basis = _BASIS_CACHE.get(key)
    if basis is None:
        basis = _BASIS_CACHE[key] = _BASES[name].to(dtype=like.dtype, device=like.device)
    return basis
