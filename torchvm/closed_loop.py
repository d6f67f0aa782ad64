"""The closed loop: robot + virtual model controller + exogenous channels + performance output.

State ``x = [q, q_c, q̇, q̇_c]`` (..., 2 (n_r + n_c)). The plant uses the true state; the controller
measures ``q + n_q`` and ``q̇ + n_q̇``; exogenous forces act at robot points; a reference
displacement moves every :class:`~torchvm.coordinates.Reference`. The raw performance input
``w`` (..., n_w) is split into the channels in the order they are given and scaled by their
weights (a diagonal ``W_w``).

Energy audit (gravity compensated): the storage is
``E = T_robot + T_structure + Σ V_springs`` (true state), and along any solution
``dE/dt = P_supplied − P_dissipated`` with ``P_dissipated = Σ_dampers F·ż ≥ 0`` and
``P_supplied`` = power of the exogenous forces + power injected by measurement noise
(``q̇ᵀ Δu_r + q̇_cᵀ Δu_c``, Δ = noisy − noise-free control) + power through moving references.
Hence ``E(t1) − E(t0) ≤ ∫ P_supplied``: see :meth:`ClosedLoop.power_balance` and
:meth:`ClosedLoop.audit_dynamics`.

Floating base (a robot loaded with ``floating_base=True``): the state is ``x = [q (nq), q_c, v
(nv), q̇_c]`` with Pinocchio's ``q`` (base position, unit quaternion, joints) and ``v``; the
configuration moves by :func:`~torchvm.rigid.configuration_rate` — the quaternion along its
tangent, held on the unit sphere (the dynamics read it normalised) — and the motors apply the
joint rows of ``u_r`` only. The robot's gravitational potential is part of the storage unless the
controller compensates gravity (through its stance feet). What the controller could not realise
— the base rows of ``u_r``, and what its stance-mapped elements miss while the feet slip — is the
*leftover* power (:meth:`ClosedLoop.leftover_power`), counted in ``P_supplied`` and reported on its
own. Contacts with the ground are ``environment`` elements
(:class:`~torchvm.components.GroundContact`); pushes (:class:`Push`) supply energy like forces.

**A plant other than the controller's model** (``plant``, a :class:`~torchvm.plant.Plant`, e.g. an
identified one; fixed base only): the robot then moves with the plant's bodies (its payload mounted), armature and
friction, and the controller's torque ``u_r`` reaches the joints through the plant's actuators —
the delay approximated by a first-order lag ``1 / (1 + s d)`` (the same phase, ``−ω d``, to first
order in ``ω d``: a transport delay of a few milliseconds against closed-loop frequencies of at
most a few hundred rad/s), then the lag ``1 / (1 + s T)`` — whose states ``[η (n), ξ (n)]`` follow
the robot's in ``x`` (they start at rest at the initial torque). A joint with ``d = 0`` or
``T = 0`` passes its torque through. The poles at ``1/d`` and ``1/T`` are fast: RK4 needs
``dt < 2.78 min(d, T)``. (Replaying a sampled log, :mod:`torchvm.identify.actuator` uses the exact
zero-order hold, delay and lag instead.) The energy audit then counts, in ``P_supplied``, the actuators' deviation from the
noise-free control ``q̇ᵀ (τ_a − u_true)`` (it replaces the measurement-noise term of the robot),
the gravity the controller's model does not cancel, ``q̇ᵀ (g_controller − g_plant)``, and the
friction offset's ``−q̇ᵀ offset``; ``P_dissipated`` gains the friction's passive part
``q̇ᵀ (τ_f − offset) ≥ 0``. The storage uses the plant's kinetic energy, armature included.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch
from torch import Tensor, nn

from .components import PositiveParameter, WeightParameter
from .controller import Controller
from .coordinates import Coordinate, MechanismState, mechanism_state
from .plant import Plant
from .rigid.configuration import check_quaternion, configuration_rate, integrate
from .rigid.dynamics import BodyInertias, forward_dynamics, gravity_torque, kinetic_energy, potential_energy, rnea
from .system import register_scenario_buffer

__all__ = ["Channel", "Output", "Push", "ClosedLoop", "EnergyAudit", "CHANNEL_KINDS", "QUATERNION_STABILISATION"]

CHANNEL_KINDS = ("force", "q_noise", "qd_noise", "reference")
_ZERO_GRAVITY = (0.0, 0.0, 0.0)
#: ``κ`` [1/s] of :func:`~torchvm.rigid.configuration_rate` in a floating-base closed loop: an
#: integrator's drift of the quaternion's norm decays as ``exp(−2κ t)`` instead of accumulating.
QUATERNION_STABILISATION = 1.0


@dataclass(frozen=True, eq=False)
class Channel:
    """An exogenous input channel.

    ``kind``: ``"force"`` (a force on the coordinate ``at``: a force (N) at a point, a torque at a
    joint coordinate; on robot or virtual structure, acting as ``+Jᵀ d``), ``"q_noise"``
    / ``"qd_noise"`` (added to the measured robot q / q̇), ``"reference"`` (displacement of the
    references, (3,)). ``weight``: scalar or per-element diagonal of this block of W_w.
    """

    kind: str
    weight: float | Sequence[float] = 1.0
    at: Coordinate | None = None


@dataclass(frozen=True, eq=False)
class Output:
    """A performance output block: ``source`` is a coordinate (its value z) or ``"control"``
    (the virtual-mechanism torque u_vm on the robot); ``weight`` scalar or diagonal."""

    source: Coordinate | str
    weight: float | Sequence[float] = 1.0


def _per_scenario(module: nn.Module, name: str, value, tail: tuple[int, ...], positive: bool = False) -> None:
    t = torch.as_tensor(value, dtype=torch.float64).clone()
    if t.ndim not in (len(tail), len(tail) + 1) or tuple(t.shape[t.ndim - len(tail):]) != tail:
        raise ValueError(f"Push: {name} must have shape {tail} or (B, {', '.join(map(str, tail))}), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()) or (positive and not bool((t > 0).all())):
        raise ValueError(f"Push: {name} must be finite{' and > 0' if positive else ''}, got {t.tolist()}")
    if t.ndim > len(tail):
        register_scenario_buffer(module, name, t)
    else:
        module.register_buffer(name, t)


class Push(nn.Module):
    """A push: a force pulse at a point coordinate ``at`` (a :class:`~torchvm.coordinates.RobotPoint`
    on the torso), known in advance — a scenario of the system, not a signal.

    ``f(t) = (impulse / duration) · 2 sin²(π s)`` for ``s = (t − start)/duration`` in [0, 1], zero
    outside: smooth (its rate vanishes at both ends) and of total impulse ``impulse`` [N·s] (3,).
    ``impulse`` (3,) or one per scenario (B, 3); ``start`` [s] and ``duration`` [s] floats or (B,).
    It acts as ``+Jᵀ f`` and supplies the power ``f·ż``."""

    def __init__(self, at: Coordinate, impulse, start=0.0, duration=0.1):
        super().__init__()
        if not isinstance(at, Coordinate) or at.dim != 3:
            raise ValueError(f"Push: `at` must be a point coordinate (size 3), got {at!r}")
        self.at = at
        _per_scenario(self, "impulse", impulse, (3,))
        _per_scenario(self, "start", start, ())
        _per_scenario(self, "duration", duration, (), positive=True)

    def force(self, t: Tensor | float, like: Tensor) -> Tensor:
        """``f(t)`` (B or 1, 3)."""
        duration = self.duration.to(like)
        s = (torch.as_tensor(t, dtype=like.dtype) - self.start.to(like)) / duration
        inside = (s > 0) & (s < 1)
        shape = torch.where(inside, 2.0 * torch.sin(math.pi * s) ** 2, torch.zeros_like(s))
        return (shape / duration).unsqueeze(-1) * self.impulse.to(like)


def _weight(w, dim: int, where: str) -> Tensor:
    t = torch.as_tensor(w, dtype=torch.float64)
    if t.ndim == 0:
        t = t.expand(dim).clone()
    if t.shape != (dim,):
        raise ValueError(f"{where}: weight must be a scalar or have {dim} entries, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{where}: weight must be finite, got {t.tolist()}")
    return t


class ClosedLoop(nn.Module):
    """Robot and controller in feedback, with exogenous channels and a performance output.

    Args:
        controller: the :class:`~torchvm.controller.Controller` (its robot is the plant).
        q0: initial robot configuration (n_r,) or per-scenario (B, n_r).
        channels: ``{name: Channel}``; the raw input w concatenates them in this order.
        outputs: ``{name: Output}``; y concatenates them in this order.
        qd0, qc0, qcd0: initial robot velocity and virtual-structure state (default zero); the
            initial states are copied.
        tunable: names (``component.parameter``, see
            :meth:`Controller.parameters_by_name`) of the parameters the tuner adjusts and
            exports (default: every positive parameter of the controller).
        plant_gravity: gravity acting on the robot (default (0, 0, −9.81)).
        environment: passive springs and dampers acting on the *true* robot state (walls,
            tissue, ground contacts), given as a :class:`Controller` without structure or gravity
            compensation; they enter the storage and the dissipation.
        pushes: ``{name: Push}``, force pulses on the robot, one per scenario if they like.
        plant: the robot as it moves (module docstring; default: the controller's own model,
            without friction, armature or actuator dynamics). Its kinematics must be the
            controller robot's (the same joints); a fixed base only.

    Attributes: ``n_w``, ``n_y``, ``channels`` (name → slice of w), ``outputs_slices``,
    ``tunable`` (``{name: PositiveParameter or WeightParameter}``, a view of the controller's parameters),
    ``uses_input_rate``, ``n_r`` (size of q), ``n_v`` (size of q̇; ``n_r`` but for a floating base),
    ``n_c``.

    Raises ``ValueError`` naming the field for a bad channel, output or initial state (a floating
    base's initial quaternion must be unit).
    """

    def __init__(
        self,
        controller: Controller,
        q0: Sequence[float] | Tensor,
        channels: Mapping[str, Channel] | None = None,
        outputs: Mapping[str, Output] | None = None,
        qd0: Sequence[float] | Tensor | None = None,
        qc0: Sequence[float] | Tensor | None = None,
        qcd0: Sequence[float] | Tensor | None = None,
        tunable: Sequence[str] | None = None,
        plant_gravity: Tensor | None = None,
        environment: Controller | None = None,
        pushes: Mapping[str, Push] | None = None,
        plant: Plant | None = None,
    ):
        super().__init__()
        self.controller = controller
        if environment is not None and (environment.structure is not None or environment.gravity_compensation):
            raise ValueError("environment: a passive environment has no virtual structure and no gravity compensation")
        self.environment = environment
        self.robot = controller.robot
        if environment is not None and environment.robot is not self.robot:
            raise ValueError("environment: its controller must act on the same robot model as the loop's controller")
        self.pushes = nn.ModuleDict(dict(pushes or {}))
        for name, push in self.pushes.items():
            if not isinstance(push, Push):
                raise ValueError(f"pushes.{name}: must be a Push, got {type(push).__name__}")
            push.at.check(self.robot, controller.structure)
        self.n_r = self.robot.nq
        self.n_v = self.robot.nv
        self.floating = self.robot.floating
        self.n_c = controller.structure.nq if controller.structure is not None else 0
        self.plant_gravity = plant_gravity
        self.plant = plant
        self.n_a = 0
        if plant is not None:
            if self.floating or plant.robot.floating:
                raise ValueError(f"plant: robot {self.robot.name!r} has a floating base; a plant model (friction, "
                                 "armature, actuators) is supported for fixed-base robots only")
            if plant.robot.joint_names != self.robot.joint_names:
                raise ValueError(f"plant: its joints {plant.robot.joint_names} are not the controller robot's "
                                 f"{self.robot.joint_names}")
            inertias = plant.inertias(payload=True)
            for name, value in zip(("plant_mass", "plant_com", "plant_inertia"), inertias):
                self.register_buffer(name, value.detach().clone())
            for name in ("viscous", "coulomb", "smoothing", "offset", "armature", "lag", "delay"):
                self.register_buffer(f"plant_{name}", getattr(plant, name).detach().clone())
            self.n_a = 2 * self.n_r
        dims = {"q_noise": self.n_v, "qd_noise": self.n_v, "reference": 3}
        self.channel_specs = dict(channels or {})
        self.channels: dict[str, slice] = {}
        self.ports = nn.ModuleDict()
        start = 0
        for name, ch in self.channel_specs.items():
            if ch.kind not in CHANNEL_KINDS:
                raise ValueError(f"channel {name!r}: unknown kind {ch.kind!r} (kinds: {', '.join(CHANNEL_KINDS)})")
            if ch.kind == "force":
                if ch.at is None:
                    raise ValueError(f"channel {name!r}: a force channel needs `at`, the coordinate it acts on")
                ch.at.check(self.robot, controller.structure)
                self.ports[name] = ch.at
                dim = ch.at.dim
            else:
                if ch.at is not None:
                    raise ValueError(f"channel {name!r}: `at` only applies to force channels")
                if ch.kind in (c.kind for n, c in self.channel_specs.items() if n != name and c.kind != "force"):
                    raise ValueError(f"channel {name!r}: only one {ch.kind!r} channel is allowed")
                dim = dims[ch.kind]
            self.register_buffer(f"_w_{name}", _weight(ch.weight, dim, f"channel {name!r}"))
            self.channels[name] = slice(start, start + dim)
            start += dim
        self.n_w = start
        #: the rollout passes dw/dt to :meth:`dynamics` (references move with the signal)
        self.uses_input_rate = any(c.kind == "reference" for c in self.channel_specs.values())
        self.output_specs = dict(outputs or {})
        self.outputs_slices: dict[str, slice] = {}
        self.output_coordinates = nn.ModuleDict()
        start = 0
        for name, out in self.output_specs.items():
            if isinstance(out.source, Coordinate):
                out.source.check(self.robot, controller.structure)
                self.output_coordinates[name] = out.source
                dim = out.source.dim
            elif out.source == "control":
                dim = self.robot.nj
            else:
                raise ValueError(f"output {name!r}: source must be a Coordinate or 'control', got {out.source!r}")
            self.register_buffer(f"_y_{name}", _weight(out.weight, dim, f"output {name!r}"))
            self.outputs_slices[name] = slice(start, start + dim)
            start += dim
        self.n_y = start
        if self.floating and q0 is not None and not isinstance(q0, Tensor):
            q0 = torch.as_tensor(q0, dtype=torch.float64)
        for name, value, n in (("q0", q0, self.n_r), ("qd0", qd0, self.n_v), ("qc0", qc0, self.n_c), ("qcd0", qcd0, self.n_c)):
            t = self._initial(name, value, n)
            if name == "q0":
                check_quaternion(self.robot, t, "q0")
            if t.ndim == 2 and t.shape[0] == 1:
                t = t[0]
            if t.ndim == 2:  # one initial state per scenario
                register_scenario_buffer(self, name, t)
            else:
                self.register_buffer(name, t)
        available = controller.parameters_by_name()
        names = list(available) if tunable is None else list(tunable)
        unknown = [n for n in names if n not in available]
        if unknown or len(set(names)) != len(names):
            raise ValueError(f"tunable: unknown or repeated parameters {unknown or names} (parameters: {', '.join(available)})")
        self._tunable_names = tuple(names)

    @property
    def tunable(self) -> dict[str, PositiveParameter | WeightParameter]:
        """The tuned parameters by name (a view: the modules live in the controller)."""
        available = self.controller.parameters_by_name()
        return {n: available[n] for n in self._tunable_names}

    @staticmethod
    def _initial(name: str, value, n: int) -> Tensor:
        t = torch.zeros(n, dtype=torch.float64) if value is None else torch.as_tensor(value, dtype=torch.float64).clone()
        if t.shape[-1:] != (n,) or t.ndim > 2:
            raise ValueError(f"{name} must have shape ({n},) or (batch, {n}), got {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite, got {t.tolist()}")
        return t

    # ------------------------------------------------------------------------------------
    @property
    def n_x(self) -> int:
        return self.n_r + self.n_v + 2 * self.n_c + self.n_a

    def initial_state(self, batch: int) -> Tensor:
        """Initial states (batch, n_x) in the dtype/device of the controller's parameters."""
        like = next(iter(self.parameters()), self.q0)
        parts = []
        for t in (self.q0, self.qc0, self.qd0, self.qcd0):
            if t.ndim == 2 and t.shape[0] not in (1, batch):
                raise ValueError(f"initial state has {t.shape[0]} rows but the batch has {batch} scenarios")
            parts.append(t.to(like).expand(batch, t.shape[-1]))
        x = torch.cat(parts, -1)
        if not self.n_a:
            return x
        rest = self._states(torch.cat((x, x.new_zeros(batch, self.n_a)), -1), {})[0]
        u = self.controller.forces(rest)[0].expand(batch, self.n_r)  # the actuators start at rest at the initial torque
        return torch.cat((x, u, u), -1)

    def split(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``x`` (..., n_x) -> ``(q, q_c, q̇, q̇_c)`` (the actuator states, if any, are :meth:`actuators`)."""
        if x.shape[-1] != self.n_x:
            raise ValueError(f"state must have shape (..., {self.n_x}), got {tuple(x.shape)}")
        r, c, v = self.n_r, self.n_c, self.n_v
        return x[..., :r], x[..., r : r + c], x[..., r + c : r + c + v], x[..., r + c + v : r + 2 * c + v]

    def actuators(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The plant's actuators at state ``x`` under the command ``u`` (..., n_r): ``(τ_a, η̇, ξ̇)``,
        the applied torque and the derivatives of the delay and lag states (module docstring)."""
        eta, xi = x[..., -2 * self.n_r : -self.n_r], x[..., -self.n_r :]
        d, T = self.plant_delay.to(u), self.plant_lag.to(u)
        has_d, has_T = d > 0, T > 0
        delayed = torch.where(has_d, eta, u)
        eta_dot = torch.where(has_d, (u - eta) / torch.where(has_d, d, torch.ones_like(d)), torch.zeros_like(u))
        tau = torch.where(has_T, xi, delayed)
        xi_dot = torch.where(has_T, (delayed - xi) / torch.where(has_T, T, torch.ones_like(T)), torch.zeros_like(u))
        return tau, eta_dot, xi_dot

    def _plant_inertias(self) -> BodyInertias:
        return BodyInertias(self.plant_mass, self.plant_com, self.plant_inertia)

    def _friction(self, qd: Tensor) -> tuple[Tensor, Tensor]:
        """The plant's friction torque ``τ_f`` and its offset (..., n_r)."""
        offset = self.plant_offset.to(qd)
        if self.plant.friction == "coulomb":
            tau = self.plant_viscous.to(qd) * qd + self.plant_coulomb.to(qd) * torch.tanh(qd / self.plant_smoothing.to(qd))
        else:
            tau = self.plant.friction_torque(qd) - offset
        return tau + offset, offset.expand_as(tau)

    def _inputs(self, w: Tensor | None, w_dot: Tensor | None, t: Tensor | float | None = None) -> dict[str, Tensor]:
        if w is None:  # no exogenous input: every channel is zero
            return {} if t is None else {"_t": t}
        if w.shape[-1] != self.n_w:
            raise ValueError(f"w must have shape (..., {self.n_w}) for channels {self.channels}, got {tuple(w.shape)}")
        out: dict[str, Tensor] = {}
        for name, sl in self.channels.items():
            weight = getattr(self, f"_w_{name}").to(w)
            kind = self.channel_specs[name].kind
            out[name] = w[..., sl] * weight
            if kind == "reference" and w_dot is not None:
                out["reference_rate"] = w_dot[..., sl] * weight
        if t is not None:
            out["_t"] = t
        return out

    def _kind(self, inputs: dict[str, Tensor], kind: str) -> Tensor | None:
        for name, ch in self.channel_specs.items():
            if ch.kind == kind:
                return inputs.get(name)
        return None

    def _states(self, x: Tensor, inputs: dict[str, Tensor]) -> tuple[MechanismState, MechanismState]:
        q, qc, qd, qcd = self.split(x)
        c = self.controller
        ref, ref_rate = self._kind(inputs, "reference"), inputs.get("reference_rate")
        structure = dict(structure_origin=c.structure_origin, structure_inertias=c.structure_inertias())
        true = mechanism_state(self.robot, q, qd, c.structure, qc, qcd, ref, ref_rate, **structure)
        nq, nqd = self._kind(inputs, "q_noise"), self._kind(inputs, "qd_noise")
        if nq is None and nqd is None:
            return true, true
        qm = q if nq is None else (integrate(self.robot, q, nq) if self.floating else q + nq)
        qdm = qd if nqd is None else qd + nqd
        return true, mechanism_state(self.robot, qm, qdm, c.structure, qc, qcd, ref, ref_rate, **structure)

    def _port_forces(self, s: MechanismState, inputs: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Generalized forces of the exogenous forces on robot (..., n_r) and virtual structure
        (..., n_c), and their power (...,), at the true state ``s``."""
        tau, tau_c = torch.zeros_like(s.qd), torch.zeros_like(s.qcd)
        power = s.q.new_zeros(s.q.shape[:-1])
        for name, coord in self.ports.items():
            if name not in inputs:
                continue
            v = coord.evaluate(s)
            d = inputs[name]
            tau = tau + (v.J_r.transpose(-1, -2) @ d.unsqueeze(-1)).squeeze(-1)
            if self.n_c:
                tau_c = tau_c + (v.J_c.transpose(-1, -2) @ d.unsqueeze(-1)).squeeze(-1)
            power = power + (d * v.zd).sum(-1)
        for push in self.pushes.values():
            v = push.at.evaluate(s)
            f = push.force(inputs.get("_t", 0.0), s.q)
            tau = tau + (v.J_r.transpose(-1, -2) @ f.unsqueeze(-1)).squeeze(-1)
            if self.n_c:
                tau_c = tau_c + (v.J_c.transpose(-1, -2) @ f.unsqueeze(-1)).squeeze(-1)
            power = power + (f * v.zd).sum(-1)
        return tau, tau_c, power

    def exogenous(self, x: Tensor, w: Tensor, w_dot: Tensor | None = None) -> dict[str, Tensor]:
        """What the raw input ``w`` (..., n_w) does at state ``x`` (..., n_x), in physical units
        (the channel weights applied), for driving another plant with this loop's scenarios:
        ``"tau"`` (..., n_r), the generalized force of every force channel on the robot at the
        true state (``Σ Jᵀ d``, gravity not included), and, where the loop has such channels,
        ``"q_noise"``, ``"qd_noise"`` (..., n_r) (added to the measurement), ``"reference"`` and
        ``"reference_rate"`` (the reference displacement [m] and its rate, ``w_dot`` given)."""
        inputs = self._inputs(w, w_dot)
        true, _ = self._states(x, inputs)
        out = {"tau": self._port_forces(true, inputs)[0]}
        for kind in ("q_noise", "qd_noise", "reference"):
            value = self._kind(inputs, kind)
            if value is not None:
                out[kind] = value
        if "reference_rate" in inputs:
            out["reference_rate"] = inputs["reference_rate"]
        return out

    def _output(self, s: MechanismState, u_vm: Tensor) -> Tensor:
        parts = []
        for name, out in self.output_specs.items():
            weight = getattr(self, f"_y_{name}").to(s.q)
            value = u_vm[..., self.n_v - self.robot.nj :] if isinstance(out.source, str) else self.output_coordinates[name].evaluate(s).z
            parts.append(value * weight)
        if not parts:
            return s.q.new_zeros(*s.q.shape[:-1], 0)
        return torch.cat(parts, -1)

    def dynamics(self, t: Tensor, x: Tensor, w: Tensor | None = None, w_dot: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(ẋ (..., n_x), y (..., n_y))`` at time ``t`` for raw input ``w`` (..., n_w) (``None``: all
        channels zero) and, when a
        reference channel exists, its time derivative ``w_dot`` (needed by components on
        references that use velocities; zero if omitted)."""
        inputs = self._inputs(w, w_dot, t)
        true, meas = self._states(x, inputs)
        u_r, u_c, u_vm = self.controller.forces(meas)
        tau_d, tau_dc, _ = self._port_forces(true, inputs)
        if self.environment is not None:
            tau_d = tau_d + self.environment.forces(true)[0]
        if self.floating:  # the motors drive the joints only
            u_r = torch.cat((torch.zeros_like(u_r[..., :6]), u_r[..., 6:]), -1)
        if self.n_a:
            tau_a, eta_dot, xi_dot = self.actuators(x, u_r)
            friction, _ = self._friction(true.qd)
            qdd = forward_dynamics(self.robot, true.kin, true.qd, tau_a + tau_d - friction, gravity=self.plant_gravity,
                                   inertias=self._plant_inertias(), armature=self.plant_armature)
        else:
            qdd = forward_dynamics(self.robot, true.kin, true.qd, u_r + tau_d, gravity=self.plant_gravity)
        batch = qdd.shape[:-1]
        if self.n_c:
            zero_g = true.qc.new_tensor(_ZERO_GRAVITY)
            qcdd = forward_dynamics(true.structure, true.kin_c, true.qcd, (u_c + tau_dc).expand(*batch, self.n_c),
                                    gravity=zero_g, inertias=true.inertias_c)
        else:
            qcdd = qdd.new_zeros(*batch, 0)
        qdot = configuration_rate(self.robot, true.q, true.qd, QUATERNION_STABILISATION) if self.floating else true.qd
        xdot = torch.cat((qdot.expand(*batch, self.n_r), true.qcd.expand(*batch, self.n_c), qdd, qcdd), -1)
        if self.n_a:
            xdot = torch.cat((xdot, eta_dot.expand(*batch, self.n_r), xi_dot.expand(*batch, self.n_r)), -1)
        return xdot, self._output(true, u_vm)

    forward = dynamics

    def element_coordinates(self, x: Tensor, w: Tensor | None = None, w_dot: Tensor | None = None) -> dict:
        """The coordinate (``z``, ``ż``, ...: :class:`~torchvm.coordinates.CoordinateValue`) of every
        spring and damper at the state ``x`` (..., n_x) and input ``w``, as the controller sees it (the
        measured state), by component name."""
        return self.controller.coordinate_values(self._states(x, self._inputs(w, w_dot))[1])

    # ------------------------------------------------------------------------------------
    def storage(self, t: Tensor, x: Tensor, w: Tensor | None = None) -> Tensor:
        """Closed-loop storage ``E`` (...,): robot and virtual-structure kinetic energy plus
        spring energies (gravity is compensated, so the robot's potential does not enter)."""
        inputs = self._inputs(w, None)
        true, _ = self._states(x, inputs)
        if self.n_a:
            E = (kinetic_energy(self.robot, true.kin, true.qd, inertias=self._plant_inertias())
                 + 0.5 * (self.plant_armature.to(true.qd) * true.qd**2).sum(-1) + self.controller.storage(true))
        else:
            E = kinetic_energy(self.robot, true.kin, true.qd) + self.controller.storage(true)
        if self.floating and not self.controller.gravity_compensation:
            E = E + potential_energy(self.robot, true.kin, gravity=self.plant_gravity)
        if self.environment is not None:
            E = E + self.environment.storage(true)
        if self.n_c:
            E = E + kinetic_energy(true.structure, true.kin_c, true.qcd, inertias=true.inertias_c)
        return E

    def power_balance(self, t: Tensor, x: Tensor, w: Tensor | None = None, w_dot: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(P_supplied, P_dissipated)`` (...,) at time ``t``; see the module docstring (a floating
        base's leftover power is part of ``P_supplied``)."""
        inputs = self._inputs(w, w_dot, t)
        true, meas = self._states(x, inputs)
        _, _, power = self._port_forces(true, inputs)
        if meas is not true or self.n_a:
            ur_m, uc_m, _ = self.controller.forces(meas)
            ur_t, uc_t, _ = self.controller.forces(true)
            applied = self.actuators(x, ur_m)[0] if self.n_a else ur_m
            power = power + ((applied - ur_t) * true.qd).sum(-1)
            if self.n_c:
                power = power + ((uc_m - uc_t) * true.qcd).sum(-1)
        power = power + self.controller.reference_power(true)
        dissipated = self.controller.dissipation(true)
        if self.n_a:
            friction, offset = self._friction(true.qd)
            compensated = (gravity_torque(self.robot, true.kin, gravity=self.controller.gravity)
                           if self.controller.gravity_compensation else torch.zeros_like(true.qd))
            actual = rnea(self.robot, true.kin, torch.zeros_like(true.qd), torch.zeros_like(true.qd), gravity=self.plant_gravity,
                          inertias=self._plant_inertias())
            power = power + ((compensated - actual - offset) * true.qd).sum(-1)
            dissipated = dissipated + ((friction - offset) * true.qd).sum(-1)
        if self.environment is not None:
            dissipated = dissipated + self.environment.dissipation(true)
            power = power + self.environment.reference_power(true)
        if self.floating:
            power = power + self._leftover(true, meas)
        return power, dissipated

    def _leftover(self, true: MechanismState, meas: MechanismState) -> Tensor:
        u_r = self.controller.forces(meas)[0]
        return self.controller.leftover_power(true) - (u_r[..., :6] * true.qd[..., :6]).sum(-1)

    def leftover_power(self, t: Tensor, x: Tensor, w: Tensor | None = None) -> Tensor:
        """A floating base's leftover power (...,), part of ``P_supplied``: what the controller
        asks of the base and the motors cannot give (``−v_b·u_r,b``; zero for joint-realisable
        elements) plus what its stance-mapped elements and gravity compensation put in while the
        stance feet move (:meth:`Controller.leftover_power`). Zero for a fixed base."""
        inputs = self._inputs(w, None, t)
        true, meas = self._states(x, inputs)
        if not self.floating:
            return true.q.new_zeros(true.q.shape[:-1])
        return self._leftover(true, meas)

    def audit_dynamics(self, t: Tensor, xa: Tensor, w: Tensor | None = None, w_dot: Tensor | None = None) -> Tensor:
        """Derivative of ``[x, ∫P_supplied, ∫P_dissipated]`` (..., n_x + 2), for checking
        ``E(t1) − E(t0) = ∫P_supplied − ∫P_dissipated ≤ ∫P_supplied`` on a rollout; a floating
        base adds ``∫P_leftover`` (..., n_x + 3), the part of ``∫P_supplied`` that is leftover."""
        x = xa[..., : self.n_x]
        xdot, _ = self.dynamics(t, x, w, w_dot)
        supplied, dissipated = self.power_balance(t, x, w, w_dot)
        parts = [xdot, supplied.unsqueeze(-1), dissipated.unsqueeze(-1)]
        if self.floating:
            parts.append(self.leftover_power(t, x, w).unsqueeze(-1))
        return torch.cat(parts, -1)


class EnergyAudit(nn.Module):
    """A closed loop with two more states, the supplied and the dissipated energy
    (``∫P_supplied``, ``∫P_dissipated``, see :meth:`ClosedLoop.audit_dynamics`): itself a closed-loop
    system, so any rollout of it — the fast path included — is an energy audit of the loop.

    After a rollout to ``x_a(T)``: ``storage(T) − storage(0) = x_a[-2] − x_a[-1]`` up to the
    integration error, and ``≤ x_a[-2]`` (passivity). A floating base's loop has a third state,
    ``∫P_leftover`` (then read ``x_a[-3]``, ``x_a[-2]`` for supplied and dissipated): see
    :meth:`ClosedLoop.leftover_power`."""

    def __init__(self, loop: ClosedLoop):
        super().__init__()
        self.loop = loop
        self.n_w, self.n_y, self.channels, self.uses_input_rate = loop.n_w, loop.n_y, loop.channels, loop.uses_input_rate

    @property
    def tunable(self) -> dict[str, PositiveParameter | WeightParameter]:
        return self.loop.tunable

    def initial_state(self, batch: int) -> Tensor:
        x0 = self.loop.initial_state(batch)
        return torch.cat((x0, x0.new_zeros(batch, 3 if self.loop.floating else 2)), -1)

    def dynamics(self, t: Tensor, xa: Tensor, w: Tensor | None = None, w_dot: Tensor | None = None) -> tuple[Tensor, Tensor]:
        _, y = self.loop.dynamics(t, xa[..., : self.loop.n_x], w, w_dot)
        return self.loop.audit_dynamics(t, xa, w, w_dot), y
