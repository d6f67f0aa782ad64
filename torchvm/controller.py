"""The virtual model controller: virtual structure + components on coordinates + gravity
compensation.

Every component sits on a coordinate (``torchvm.coordinates``). Springs and dampers may sit
anywhere — between robot and virtual structure or reference (interface components), on the
robot alone (e.g. joint dampers) or inside the virtual structure; inerters only between a point
of the virtual structure and ground. The control law is::

    u_r = g(q) − Σ_k J_r,kᵀ F_k        (robot joint torques)
    u_c =      − Σ_k J_c,kᵀ F_k        (virtual-structure generalized forces)

with ``F_k`` the force carried by component k (``Spring.force(z)``, ``Damper.force(z, ż)``) and
``g`` the gravity torque of the robot model. Since springs store ``V_k(z)`` and dampers dissipate
``F_k·ż ≥ 0``, the controller is passive (see :meth:`Controller.storage` and
:meth:`Controller.dissipation`).

On a floating-base robot the joint motors cannot hold the base against gravity: gravity
compensation then needs the ``stance`` feet and is mapped through them (``g_j + Pᵀ g_b`` with
``v_b = P q̇`` while the feet stand still, :func:`~torchvm.coordinates.stance_map`): exact while the
feet do not slip, with the rest reported by :meth:`Controller.leftover_power`, like the components
on :class:`~torchvm.coordinates.StanceMapped` coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Mapping

import torch
from torch import Tensor, nn

from .components import Damper, EndStopDamper, EndStopSpring, Inerter, PositiveParameter, Spring, WeightParameter
from .components.positive import ValueLike
from .coordinates import (
    Coordinate,
    CoordinateValue,
    Difference,
    MechanismState,
    RobotJoints,
    Stance,
    StanceMapped,
    StructurePoint,
    WorldPoint,
)
from .rigid.dynamics import BodyInertias, crba, gravity_torque
from .rigid.model import RigidBodyModel
from .structures import point_mass_inertias
from .system import register_scenario_buffer

__all__ = ["Controller", "end_stops"]


def _inerter_point(name: str, coord: Coordinate) -> StructurePoint:
    """The virtual-structure point of an inerter to ground; raise for anything else."""
    if isinstance(coord, StructurePoint):
        return coord
    if isinstance(coord, Difference) and isinstance(coord.a, StructurePoint) and isinstance(coord.b, WorldPoint):
        return coord.a
    if coord.uses_robot:
        raise ValueError(
            f"inerter {name!r} is attached to the robot; inerters may only connect a virtual-structure "
            "point to ground (robot accelerations are not available to the controller)"
        )
    raise ValueError(
        f"inerter {name!r}: its coordinate must be a StructurePoint (to ground) or "
        f"Difference(StructurePoint, WorldPoint), got {type(coord).__name__}"
    )


class Controller(nn.Module):
    """A virtual mechanism acting on ``robot``.

    Args:
        robot: the robot model (gravity compensation and coordinates use it).
        components: ``{name: (coordinate, component)}``; a coordinate object may be shared by
            several components (it is then evaluated once per call).
        structure: the virtual structure (or ``None``); its inertia matrix, with the inerters
            folded in, must be positive definite.
        structure_origin: world position (3,) or per-scenario (B, 3) of the structure's root
            frame (default: the world origin), e.g. a virtual instrument whose pivot differs
            between scenarios.
        gravity_compensation: add ``g(q)`` of the robot model to ``u_r`` (a floating base: mapped
            through the ``stance`` feet).
        gravity: gravity vector used for the compensation (default (0, 0, −9.81)).
        stance: the stance feet (a :class:`~torchvm.coordinates.Stance`, shared with the
            stance-mapped coordinates, or ``{name: (link, point)}``) of a floating-base robot's
            gravity compensation.

    Parameters are named ``component.parameter`` (e.g. ``"spring.stiffness"``); see
    :meth:`parameters_by_name`.

    Raises ``ValueError``/``TypeError`` naming the component for unknown links or joints, an
    inerter attached to the robot, a per-axis parameter whose size is not the coordinate's, an
    unknown component type, or a singular virtual-structure inertia.
    """

    def __init__(
        self,
        robot: RigidBodyModel,
        components: Mapping[str, tuple[Coordinate, nn.Module]],
        structure: RigidBodyModel | None = None,
        gravity_compensation: bool = True,
        gravity: Tensor | None = None,
        structure_origin: Tensor | None = None,
        stance=None,
    ):
        super().__init__()
        self.robot = robot
        self.structure = structure
        if structure is not None and structure.floating:
            raise ValueError(f"structure: the virtual structure {structure.name!r} has a floating base; a virtual "
                             "structure must be a fixed-base tree (rooted at its structure origin)")
        if robot.floating and gravity_compensation and stance is None:
            raise ValueError(
                f"gravity_compensation: robot {robot.name!r} has a floating base, whose weight joint torques cannot "
                "hold alone; give the stance feet (stance={name: (link, point)}) to map it through them, or "
                "gravity_compensation=False")
        self.stance = None
        if stance is not None:
            if not (robot.floating and gravity_compensation):
                raise ValueError("stance: only a floating-base robot's gravity compensation uses stance feet")
            self.stance = stance if isinstance(stance, Stance) else Stance(stance)
            try:
                self.stance.check(robot)
            except ValueError as e:
                raise ValueError(f"stance: {e}") from None
        if structure_origin is not None:
            if structure is None:
                raise ValueError("structure_origin: the controller has no virtual structure")
            origin = torch.as_tensor(structure_origin, dtype=torch.float64).clone()
            if origin.shape[-1:] != (3,) or origin.ndim > 2 or not bool(torch.isfinite(origin).all()):
                raise ValueError(f"structure_origin: must be a finite (3,) or (B, 3) tensor, got {origin.tolist()}")
            if origin.ndim == 2:
                register_scenario_buffer(self, "structure_origin", origin)
            else:
                self.register_buffer("structure_origin", origin)
        else:
            self.structure_origin = None
        self.gravity_compensation = gravity_compensation
        self.gravity = gravity
        self.components = nn.ModuleDict()
        self.coordinates = nn.ModuleDict()
        self._inerters: list[tuple[str, StructurePoint]] = []
        for name, (coord, comp) in components.items():
            if not isinstance(coord, Coordinate):
                raise TypeError(f"component {name!r}: {coord!r} is not a Coordinate")
            if not isinstance(comp, (Spring, Damper, Inerter)):
                raise TypeError(f"component {name!r}: {type(comp).__name__} is not a Spring, Damper or Inerter")
            try:
                coord.check(robot, structure)
            except ValueError as e:
                raise ValueError(f"component {name!r}: {e}") from None
            for pname, param in comp.parameters_physical().items():
                if isinstance(param, PositiveParameter) and param.per_axis and param.theta.shape[0] != coord.dim:
                    raise ValueError(
                        f"component {name!r}: per-axis {pname} has {param.theta.shape[0]} values "
                        f"but its coordinate {type(coord).__name__} has size {coord.dim}"
                    )
            if isinstance(comp, Inerter):
                point = _inerter_point(name, coord)
                if comp.parameters_physical()["inertance"].per_axis:
                    raise ValueError(f"inerter {name!r}: only a scalar inertance can connect a point to ground")
                self._inerters.append((name, point))
            self.components[name] = comp
            self.coordinates[name] = coord
        if structure is not None:
            Mc = self._check_structure()
            if not bool((torch.linalg.eigvalsh(Mc) > 0).all()):
                raise ValueError(
                    f"virtual structure {structure.name!r}: its inertia matrix at q_c = 0 is singular "
                    f"(eigenvalues {torch.linalg.eigvalsh(Mc).tolist()}); give its bodies mass and inertia or attach inerters"
                )

    def _check_structure(self) -> Tensor:
        inertias = self.structure_inertias()
        with torch.no_grad():
            return crba(self.structure, inertias.mass.new_zeros(self.structure.nq), inertias=inertias)

    # ------------------------------------------------------------------------------------
    def structure_inertias(self) -> BodyInertias | None:
        """Mass properties of the virtual structure's bodies with the inerters folded in as point
        masses (differentiable in the inertances); ``None`` without a structure."""
        if self.structure is None:
            return None
        masses = []
        for name, point in self._inerters:
            link = self.structure.link_index(point.link)
            body = self.structure.link_body[link]
            local = self.structure.link_p[link] + self.structure.link_R[link] @ point.point.to(self.structure.link_p)
            masses.append((body, local, self.components[name].parameters_physical()["inertance"].value))
        return point_mass_inertias(self.structure, masses)

    def with_components(self, extra: Mapping[str, tuple[Coordinate, nn.Module]]) -> "Controller":
        """A new controller with this one's robot, structure, options and components (the same
        objects, so the same parameters) plus ``extra`` (e.g. :func:`end_stops`).
        Raises ``ValueError`` for a name this controller already has."""
        clash = sorted(set(extra) & set(self.components))
        if clash:
            raise ValueError(f"with_components: the controller already has components {clash}")
        mine = {name: (self.coordinates[name], self.components[name]) for name in self.components}
        return Controller(self.robot, {**mine, **extra}, structure=self.structure,
                          gravity_compensation=self.gravity_compensation, gravity=self.gravity,
                          structure_origin=self.structure_origin, stance=self.stance)

    def parameters_by_name(self) -> dict[str, PositiveParameter | WeightParameter]:
        """Every parameter, named ``component.parameter`` (in component order): the positive physical
        ones and the weights of learned elements (``component.network``)."""
        return {
            f"{name}.{pname}": p
            for name, comp in self.components.items()
            for pname, p in comp.parameters_physical().items()
        }

    # ------------------------------------------------------------------------------------
    def coordinate_values(self, s: MechanismState) -> dict[str, CoordinateValue]:
        """The coordinate of every spring and damper at the state ``s``, by component name."""
        return self._values(s)

    def _values(self, s: MechanismState) -> dict[str, CoordinateValue]:
        cache: dict[int, CoordinateValue] = {}
        out = {}
        for name, coord in self.coordinates.items():
            if isinstance(self.components[name], Inerter):
                continue
            key = id(coord)
            if key not in cache:
                cache[key] = coord.evaluate(s)
            out[name] = cache[key]
        return out

    def _component_forces(self, s: MechanismState) -> dict[str, tuple[CoordinateValue, Tensor]]:
        out = {}
        for name, v in self._values(s).items():
            comp = self.components[name]
            F = comp.force(v.z, v.zd) if isinstance(comp, Damper) else comp.force(v.z)
            out[name] = (v, F)
        return out

    def forces(self, s: MechanismState) -> tuple[Tensor, Tensor, Tensor]:
        """Control actions at the (measured) state ``s``: ``(u_r (..., n_r), u_c (..., n_c),
        u_vm (..., n_r))`` where ``u_vm`` is the robot torque of the virtual mechanism alone
        (``u_r`` without gravity compensation); ``n_r`` is the robot's ``nv``."""
        batch = torch.broadcast_shapes(s.q.shape[:-1], s.qc.shape[:-1])
        u_vm = s.q.new_zeros(*batch, s.qd.shape[-1])
        u_c = s.q.new_zeros(*batch, s.qc.shape[-1])
        for v, F in self._component_forces(s).values():
            u_vm = u_vm - (v.J_r.transpose(-1, -2) @ F.unsqueeze(-1)).squeeze(-1)
            if u_c.shape[-1]:
                u_c = u_c - (v.J_c.transpose(-1, -2) @ F.unsqueeze(-1)).squeeze(-1)
        u_r = u_vm
        if self.gravity_compensation:
            g = gravity_torque(s.robot, s.kin, gravity=self.gravity)
            if s.robot.floating:  # mapped through the stance feet: g_j + Pᵀ g_b, no base rows
                P = self.stance.map(s)
                g = torch.cat((torch.zeros_like(g[..., :6]), g[..., 6:] + (P.transpose(-1, -2) @ g[..., :6, None])[..., 0]), -1)
            u_r = u_vm + g
        return u_r, u_c, u_vm

    def storage(self, s: MechanismState) -> Tensor:
        """Energy stored in the springs (...,)."""
        total = s.q.new_zeros(s.q.shape[:-1])
        for name, v in self._values(s).items():
            comp = self.components[name]
            if isinstance(comp, Spring):
                total = total + comp.energy(v.z)
        return total

    def dissipation(self, s: MechanismState) -> Tensor:
        """Power dissipated by the dampers (...,), ``Σ F·ż ≥ 0``."""
        total = s.q.new_zeros(s.q.shape[:-1])
        for name, v in self._values(s).items():
            comp = self.components[name]
            if isinstance(comp, Damper):
                total = total + comp.power(v.z, v.zd)
        return total

    def reference_power(self, s: MechanismState) -> Tensor:
        """Power supplied through moving references, ``Σ F·z_t`` (...,), over the components not on
        :class:`~torchvm.coordinates.StanceMapped` coordinates (those are :meth:`leftover_power`)."""
        total = s.q.new_zeros(s.q.shape[:-1])
        for name, (v, F) in self._component_forces(s).items():
            if not isinstance(self.coordinates[name], StanceMapped):
                total = total + (F * v.z_t).sum(-1)
        return total

    def leftover_power(self, s: MechanismState) -> Tensor:
        """The power (...,) the controller puts into the robot beyond its passive elements' balance
        through the stance feet moving: ``Σ F·z_t`` of the components on
        :class:`~torchvm.coordinates.StanceMapped` coordinates plus, with a floating base's gravity
        compensation, ``−g_b·(v_b − P q̇)``. Zero while the stance feet stand still."""
        total = s.q.new_zeros(s.q.shape[:-1])
        for name, (v, F) in self._component_forces(s).items():
            if isinstance(self.coordinates[name], StanceMapped):
                total = total + (F * v.z_t).sum(-1)
        if self.gravity_compensation and s.robot.floating:
            g = gravity_torque(s.robot, s.kin, gravity=self.gravity)[..., :6]
            P = self.stance.map(s)
            slip = s.qd[..., :6] - (P @ s.qd[..., 6:, None])[..., 0]
            total = total - (g * slip).sum(-1)
        return total


def end_stops(robot, margin: float, stiffness: ValueLike | PositiveParameter, damping: ValueLike | PositiveParameter,
              joints: Sequence[int | str] | None = None, name: str = "end_stop") -> dict:
    """End stops on the joint limits of ``robot``: ``{name + "_spring": (RobotJoints, EndStopSpring),
    name + "_damper": (the same coordinate, EndStopDamper)}``, for a
    :class:`~torchvm.controller.Controller`'s components (or :meth:`Controller.with_components`).

    The safe range of each joint is ``[lower + margin, upper − margin]`` (its URDF limits); the
    spring acts beyond it and the damping reaches ``damping`` at the limit itself (``ramp =
    margin``). ``joints``: indices or names (default: every joint). Raises ``ValueError`` for a
    joint without finite limits, or limits closer than ``2 margin``."""
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 < margin < math.inf:
        raise ValueError(f"end_stops: margin must be a finite number > 0 [rad or m], got {margin!r}")
    coordinate = RobotJoints(list(range(robot.nj)) if joints is None else list(joints))
    index = [robot.joint_names.index(j) if isinstance(j, str) and j in robot.joint_names else j for j in coordinate.joints]
    coordinate.check(robot, None)
    lower, upper = robot.lower[index].double(), robot.upper[index].double()
    for i, lo, hi in zip(index, lower.tolist(), upper.tolist()):
        joint = robot.joint_names[i]
        if not (math.isfinite(lo) and math.isfinite(hi) and hi - lo > 2 * margin):
            raise ValueError(f"end_stops: joint {joint!r} has limits [{lo}, {hi}]: an end stop needs finite limits "
                             f"more than 2 margin = {2 * margin} apart")
    lo, hi = lower + margin, upper - margin
    return {f"{name}_spring": (coordinate, EndStopSpring(lo, hi, stiffness)),
            f"{name}_damper": (coordinate, EndStopDamper(lo, hi, margin, damping))}
