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
