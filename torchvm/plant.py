"""The plant model that identification fits and tuning simulates: a robot's rigid bodies, a payload,
joint friction, armature and actuators.

A :class:`Plant` is immutable. Per joint ``j`` (robot order), the actuator turns the commanded
torque ``u`` into the applied torque ``τ_a`` and the joint obeys::

    τ_a(t) = lag_j ∗ u(t − delay_j)          (first-order lag, time constant lag_j; ZOH samples)
    (M(q) + diag(armature)) q̈ + C(q, q̇) q̇ + g(q) + τ_f(q̇) = τ_a + (external forces)

with the friction ``τ_f`` in one of two forms (``friction``):

* ``"coulomb"``: ``viscous q̇ + coulomb tanh(q̇ / smoothing) + offset``: viscous, Coulomb
  smoothed by ``tanh`` so that gradients stay finite at ``q̇ = 0``, and a constant offset;
* ``"sigmoid"``: Gaz et al. (2019)'s ``φ₁ / (1 + e^{−φ₂ (q̇ + φ₃)}) − φ₁ / (1 + e^{−φ₂ φ₃})`` plus
  ``viscous q̇`` and ``offset``; smooth everywhere (``sigmoid`` (n, 3) holds ``φ₁, φ₂, φ₃``).

Inertial parameters are dynamic parameters ``π`` (:mod:`torchvm.rigid.regressor`): ``arm`` (n, 10),
each moving body in its own frame without the payload, and ``payload`` (10,), the tool fixed to the
link ``flange``, in that link's frame. Every body must be physically consistent (its pseudo-inertia
positive definite, :mod:`torchvm.rigid.inertia`); the constructor refuses one that is not. The
payload is merged into the body that carries ``flange`` when it is mounted (``payload=True`` of
:meth:`Plant.inertias`).

Signs and units: torques in N·m (N for prismatic joints), ``viscous`` N·m·s/rad, ``coulomb`` and
``offset`` N·m, ``smoothing`` rad/s, ``armature`` kg·m², ``lag`` and ``delay`` in s (0: none). The
friction torque opposes the motion (``τ_f · q̇ ≥ 0`` for the passive terms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .rigid.dynamics import BodyInertias, crba, rnea
from .rigid.inertia import consistency
from .rigid.model import RigidBodyModel
from .rigid.regressor import dynamic_parameters, inertias_of, sym3, unsym3

__all__ = ["Plant", "FRICTION_FORMS", "JOINT_FIELDS", "payload_transform", "nominal_plant"]

FRICTION_FORMS = ("coulomb", "sigmoid")
#: The per-joint parameters of a plant, with their units.
JOINT_FIELDS = {"viscous": "N*m*s/rad", "coulomb": "N*m", "smoothing": "rad/s", "offset": "N*m", "armature": "kg*m^2",
                "lag": "s", "delay": "s"}


def payload_transform(robot: RigidBodyModel, flange: str) -> tuple[int, Tensor]:
    """``(body, T)``: the body that carries the link ``flange`` and the (10, 10) linear map taking a
    payload's dynamic parameters in the flange frame to that body's frame (a rotation of ``h`` and
    ``I`` and the move of ``I``'s reference point to the body origin)."""
    i = robot.link_index(flange)
    body = robot.link_body[i]
    if body < 0:
        raise ValueError(f"flange: link {flange!r} is fixed to the root of {robot.name!r}; a payload there does not move")
    R, p = robot.link_R[i].to(torch.float64), robot.link_p[i].to(torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    columns = []
    for e in torch.eye(10, dtype=torch.float64):
        m, h, I = e[0], e[1:4], sym3(e[4:])
        Rh = R @ h
        I_body = R @ I @ R.T + (2 * (Rh @ p) + m * (p @ p)) * eye - (torch.outer(Rh, p) + torch.outer(p, Rh) + m * torch.outer(p, p))
        columns.append(torch.cat((m[None], Rh + m * p, unsym3(I_body))))
    return body, torch.stack(columns, 1)


def _vector(name: str, value, n: int, positive: bool, zero_ok: bool = True) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.float64).detach().clone() if not isinstance(value, Tensor) else value.to(torch.float64)
    if t.ndim == 0:
        t = t.expand(n).clone()
    if t.shape != (n,):
        raise ValueError(f"Plant.{name}: expected {n} values (one per joint), got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"Plant.{name}: must be finite, got {t.tolist()}")
    if positive and not bool(((t >= 0) if zero_ok else (t > 0)).all()):
        raise ValueError(f"Plant.{name}: must be {'>= 0' if zero_ok else '> 0'}, got {t.tolist()}")
    return t


@dataclass(frozen=True, eq=False)
class Plant:
    """A robot as it moves (module docstring). ``robot`` gives the kinematics (its own inertias
    are not used: ``arm`` and ``payload`` are). Tensors are float64; differentiable fields may
    carry gradients (a fit builds plants from its parameter vector)."""

    robot: RigidBodyModel
    arm: Tensor
    payload: Tensor | None = None
    flange: str | None = None
    viscous: Tensor | float = 0.0
    coulomb: Tensor | float = 0.0
    smoothing: Tensor | float = 0.01
    offset: Tensor | float = 0.0
    armature: Tensor | float = 0.0
    lag: Tensor | float = 0.0
    delay: Tensor | float = 0.0
    friction: str = "coulomb"
    sigmoid: Tensor | None = None

    def __post_init__(self) -> None:
        if self.robot.floating:
            raise ValueError(f"Plant.robot: robot {self.robot.name!r} has a floating base; a plant (friction, armature, "
                             "actuators) is supported for fixed-base robots only")
        n = self.robot.nq
        arm = torch.as_tensor(self.arm, dtype=torch.float64)
        if arm.shape != (n, 10):
            raise ValueError(f"Plant.arm: expected dynamic parameters of shape ({n}, 10), got {tuple(arm.shape)}")
        object.__setattr__(self, "arm", arm)
        if (self.payload is None) != (self.flange is None):
            raise ValueError("Plant.payload: a payload needs its flange link, and a flange a payload")
        if self.payload is not None:
            payload = torch.as_tensor(self.payload, dtype=torch.float64)
            if payload.shape != (10,):
                raise ValueError(f"Plant.payload: expected 10 dynamic parameters, got shape {tuple(payload.shape)}")
            object.__setattr__(self, "payload", payload)
            payload_transform(self.robot, self.flange)  # the flange must exist and move
        for name, value in (("arm", arm), ("payload", self.payload)):
            if value is None:
                continue
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"Plant.{name}: not finite")
            report = consistency(value.detach())
            bad = (report["min_eig"] <= 0).reshape(-1)
            if bool(bad.any()):
                which = self.robot.body_names[int(bad.nonzero()[0])] if name == "arm" else "payload"
                raise ValueError(f"Plant.{name}: body {which!r} is not physically consistent (mass "
                                 f"{float(report['mass'].reshape(-1)[int(bad.nonzero()[0])]):.6g}, pseudo-inertia not "
                                 "positive definite)")
        for name in ("viscous", "coulomb", "armature", "lag", "delay"):
            object.__setattr__(self, name, _vector(name, getattr(self, name), n, True))
        object.__setattr__(self, "smoothing", _vector("smoothing", self.smoothing, n, True, zero_ok=False))
        object.__setattr__(self, "offset", _vector("offset", self.offset, n, False))
        if self.friction not in FRICTION_FORMS:
            raise ValueError(f"Plant.friction: must be one of {', '.join(FRICTION_FORMS)}, got {self.friction!r}")
        if self.friction == "sigmoid":
            s = torch.as_tensor(self.sigmoid, dtype=torch.float64) if self.sigmoid is not None else None
            if s is None or s.shape != (n, 3) or not bool(torch.isfinite(s).all()) or not bool((s[:, :2] >= 0).all()):
                raise ValueError(f"Plant.sigmoid: the sigmoid friction needs (φ₁ >= 0, φ₂ >= 0, φ₃) per joint, shape ({n}, 3)")
            object.__setattr__(self, "sigmoid", s)

    # ------------------------------------------------------------------------------ bodies
    @property
    def nq(self) -> int:
        return self.robot.nq

    def dynamic_parameters(self, payload: bool = True) -> Tensor:
        """``π`` (n, 10) of every body in its frame, the payload merged in where mounted."""
        if not payload or self.payload is None:
            return self.arm
        body, T = payload_transform(self.robot, self.flange)
        return self.arm.index_add(0, torch.tensor([body]), (T.to(self.payload) @ self.payload)[None])

    def inertias(self, payload: bool = True) -> BodyInertias:
        """The bodies' :class:`~torchvm.rigid.dynamics.BodyInertias` (payload merged in where mounted)."""
        return inertias_of(self.dynamic_parameters(payload))

    def model(self, payload: bool = True) -> RigidBodyModel:
        """``robot`` with these inertias (for the rigid-body algorithms and the controller)."""
        m, c, I = self.inertias(payload)
        return self.robot.with_inertials(m, c, I)

    # ------------------------------------------------------------------------------ joints
    def shortest_time_constant(self) -> tuple[float, str, str] | None:
        """The shortest positive actuator time constant ``(τ [s], "lag" or "delay", joint name)``,
        or ``None`` when no joint has a lag or a delay (what bounds a fixed step's length)."""
        constants = torch.stack((self.lag, self.delay)).detach()  # (2, n)
        if not bool((constants > 0).any()):
            return None
        index = int(torch.argmin(torch.where(constants > 0, constants, torch.full_like(constants, math.inf))))
        kind, joint = divmod(index, self.nq)
        return float(constants.reshape(-1)[index]), ("lag", "delay")[kind], self.robot.joint_names[joint]

    def friction_torque(self, qd: Tensor) -> Tensor:
        """``τ_f`` (..., n) at the joint velocities ``q̇`` (..., n) (module docstring)."""
        v, off = self.viscous.to(qd), self.offset.to(qd)
        if self.friction == "coulomb":
            return v * qd + self.coulomb.to(qd) * torch.tanh(qd / self.smoothing.to(qd)) + off
        p1, p2, p3 = self.sigmoid.to(qd).unbind(-1)
        return v * qd + p1 * (torch.sigmoid(p2 * (qd + p3)) - torch.sigmoid(p2 * p3)) + off

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor, payload: bool = True, gravity: Tensor | None = None) -> Tensor:
        """The applied torque ``τ_a`` (..., n) that gives ``q̈`` at ``(q, q̇)``."""
        return (rnea(self.robot, q, qd, qdd, gravity=gravity, inertias=self.inertias(payload))
                + self.armature.to(qdd) * qdd + self.friction_torque(qd))

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor, payload: bool = True, gravity: Tensor | None = None) -> Tensor:
        """``q̈`` (..., n) under the applied torque ``τ_a = tau`` (..., n)."""
        inertias = self.inertias(payload)
        M = crba(self.robot, q, inertias=inertias) + torch.diag_embed(self.armature.to(q).expand_as(q))
        h = rnea(self.robot, q, qd, torch.zeros_like(qd), gravity=gravity, inertias=inertias) + self.friction_torque(qd)
        return torch.linalg.solve(M, (tau - h).unsqueeze(-1)).squeeze(-1)


def nominal_plant(robot: RigidBodyModel, payload: BodyInertias | None = None, flange: str | None = None,
                  smoothing: float = 0.01) -> Plant:
    """The plant of ``robot``'s own inertias, no friction, armature or actuator dynamics; with a
    payload (mass, com (3,), inertia about the com (3, 3), in the ``flange`` frame) if given."""
    pi_payload = None
    if payload is not None:
        pi_payload = dynamic_parameters(robot, BodyInertias(*(torch.as_tensor(x, dtype=torch.float64)[None] for x in payload)))[0]
    return Plant(robot, dynamic_parameters(robot), pi_payload, flange if payload is not None else None, smoothing=smoothing)

