"""Trees of rigid bodies built in code: virtual structures (and small robots such as a cart).

A virtual structure is a :class:`~torchvm.rigid.RigidBodyModel` like the robot, so the same
algorithms simulate it (``M_c(q_c) q̈_c + C_c(q_c, q̇_c) q̇_c = u_c``, no gravity). Its root link is
``"ground"`` (the world frame). Inerters between one of its points and ground add inertance;
:func:`point_mass_inertias` folds them into the body inertias (an inerter of inertance m from a
point to ground is a point mass m that gravity does not act on).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from .rigid.dynamics import BodyInertias, model_inertias
from .rigid.model import Inertial, Joint, RigidBodyModel, build_model, origin_matrix

__all__ = ["Body", "rigid_tree", "point_mass_inertias", "GROUND"]

GROUND = "ground"


@dataclass(frozen=True)
class Body:
    """One body of a tree built in code and the joint that carries it.

    ``joint`` is ``"revolute"`` or ``"prismatic"``, about/along ``axis`` (joint frame); the joint
    frame sits at ``xyz``/``rpy`` in the ``parent`` body frame (``"ground"`` = world) at q_c = 0.
    ``mass`` (kg), ``com`` (body frame) and ``inertia`` (3×3 about the com, or a scalar s for
    s·I) default to a massless body.
    """

    name: str
    joint: str
    axis: tuple[float, float, float]
    parent: str = GROUND
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mass: float = 0.0
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: float | Sequence[Sequence[float]] = 0.0


def rigid_tree(bodies: Sequence[Body], name: str = "virtual structure") -> RigidBodyModel:
    """Build the model of a virtual structure (or any small tree rooted at ``"ground"``); bodies are listed parents first, and the order
    of their joints is the order of ``q_c``. Raises ``ValueError`` naming the body at fault."""
    joints, inertials, known = [], {}, {GROUND}
    for b in bodies:
        where = f"{name}: body {b.name!r}"
        if b.joint not in ("revolute", "prismatic"):
            raise ValueError(f"{where}: joint must be 'revolute' or 'prismatic', got {b.joint!r}")
        if b.name in known:
            raise ValueError(f"{where}: duplicate name")
        if b.parent not in known:
            raise ValueError(f"{where}: unknown parent {b.parent!r} (list parents first; known: {sorted(known)})")
        I = np.eye(3) * float(b.inertia) if np.isscalar(b.inertia) else np.asarray(b.inertia, dtype=float)
        numbers = [b.mass, *b.com, *b.xyz, *b.rpy, *b.axis, *I.ravel()]
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError(f"{where}: non-finite number in its definition")
        if b.mass < 0:
            raise ValueError(f"{where}: negative mass {b.mass}")
        if I.shape != (3, 3) or np.linalg.eigvalsh(0.5 * (I + I.T))[0] < -1e-12:
            raise ValueError(f"{where}: inertia must be a symmetric positive semi-definite 3×3, got {I.tolist()}")
        known.add(b.name)
        joints.append(Joint(name=b.name, type=b.joint, parent=b.parent, child=b.name, origin=origin_matrix(b.xyz, b.rpy), axis=tuple(b.axis)))
        inertials[b.name] = Inertial(mass=float(b.mass), com=tuple(b.com), inertia=I)
    return build_model(GROUND, joints, inertials, joint_order=[b.name for b in bodies], name=name, source=name)


def point_mass_inertias(model: RigidBodyModel, masses: Sequence[tuple[int, Tensor, Tensor]]) -> BodyInertias:
    """The mass properties of ``model``'s bodies with point masses added: each entry is
    ``(body index, point (3,) in the body frame, mass ())``. Pure tensor arithmetic on the model's
    buffers, differentiable in the masses and points (no model is copied)."""
    inertias = model_inertias(model)
    if not masses:
        return inertias
    dtype = masses[0][2].dtype
    m, c, I = (x.to(dtype) for x in inertias)
    eye = torch.eye(3, dtype=dtype, device=m.device)

    def shift(mass: Tensor, d: Tensor) -> Tensor:  # inertia of a point mass at offset d
        return mass * ((d @ d) * eye - torch.outer(d, d))

    new_m, new_c, new_I = list(m.unbind(0)), list(c.unbind(0)), list(I.unbind(0))
    for body, point, mass in masses:
        mb, cb, Ib = new_m[body], new_c[body], new_I[body]
        total = mb + mass
        com = (mb * cb + mass * point) / total
        new_I[body] = Ib + shift(mb, cb - com) + shift(mass, point - com)
        new_m[body], new_c[body] = total, com
    return BodyInertias(torch.stack(new_m), torch.stack(new_c), torch.stack(new_I))
