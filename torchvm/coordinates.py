"""Coordinates: where virtual components and exogenous forces attach.

A coordinate maps the mechanism's configuration (robot ``q``, virtual-structure ``q_c``, time)
to a vector ``z`` (..., d) and gives the Jacobians of its velocity::

    ż = J_r q̇ + J_c q̇_c + z_t

``J_r`` (..., d, n_r) for the robot, ``J_c`` (..., d, n_c) for the virtual structure and ``z_t``
(..., d) the explicit time derivative (non-zero only for references r(t)). A force ``F`` carried
by a component on ``z`` acts on the mechanism as the generalized forces ``−J_rᵀ F`` (robot) and
``−J_cᵀ F`` (virtual structure); an exogenous force ``d`` applied *at* a point coordinate acts as
``+J_rᵀ d``. All positions are in the world (root) frame.

On a floating-base robot ``q`` (..., nq) holds the base pose and ``q̇`` is its velocity ``v``
(..., nv) (:mod:`torchvm.rigid.model`); ``J_r`` then has ``nv`` columns, the base's six first.
Joint coordinates index the moving joints. A component on a coordinate whose ``J_r`` has non-zero
base columns asks for a force the joint motors cannot give; the closed loop applies the joint rows
only and reports the rest (``ClosedLoop.leftover_power``). Forces along the line between two robot
points (:class:`Distance`) and joint coordinates have zero base columns: joint torques realise them
exactly. :class:`StanceMapped` maps a coordinate of the base (a world-anchored torso spring) through
the stance feet, which is exact while the feet do not slip.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Mapping
from typing import NamedTuple, Sequence

import torch
from torch import Tensor, nn

from .rigid.dynamics import BodyInertias, model_inertias
from .rigid.kinematics import BodyKinematics, body_kinematics, link_pose, point_jacobian, point_position
from .rigid.model import RigidBodyModel
from .system import register_scenario_buffer

__all__ = [
    "MechanismState",
    "CoordinateValue",
    "Coordinate",
    "RobotPoint",
    "StructurePoint",
    "WorldPoint",
    "Reference",
    "Difference",
    "RobotJoints",
    "StructureJoints",
    "RCMError",
    "AxisPointNearest",
    "Projection",
    "Distance",
    "Stack",
    "Tilt",
    "Stance",
    "StanceMapped",
    "stance_map",
    "mechanism_state",
]


class MechanismState(NamedTuple):
    """Everything a coordinate may read, at one instant, for a batch (...,).

    ``robot``/``structure`` are the models (``structure`` may be ``None``); ``q``, ``qd`` (..., n_r);
    ``qc``, ``qcd`` (..., n_c); ``kin``/``kin_c`` their body kinematics (the structure's placed at
    the controller's structure origin); ``inertias_c`` the structure's mass properties with the
    inerters folded in; ``reference`` (..., k) the reference displacement r(t) and
    ``reference_rate`` its time derivative.
    """

    robot: RigidBodyModel
    q: Tensor
    qd: Tensor
    kin: BodyKinematics
    structure: RigidBodyModel | None
    qc: Tensor
    qcd: Tensor
    kin_c: BodyKinematics | None
    inertias_c: BodyInertias | None
    reference: Tensor | None
    reference_rate: Tensor | None


def mechanism_state(
    robot: RigidBodyModel,
    q: Tensor,
    qd: Tensor,
    structure: RigidBodyModel | None = None,
    qc: Tensor | None = None,
    qcd: Tensor | None = None,
    reference: Tensor | None = None,
    reference_rate: Tensor | None = None,
    *,
    structure_origin: Tensor | None = None,
    structure_inertias: BodyInertias | None = None,
) -> MechanismState:
    """Build a :class:`MechanismState`, computing the body kinematics once.

    ``structure_origin`` (3,) or (..., 3) is the world position of the structure's root frame
    (default: the world origin); ``structure_inertias`` its mass properties (default: the
    structure model's own)."""
    if qc is None:
        qc = q.new_zeros(*q.shape[:-1], 0)
        qcd = qc
    kin_c = inertias_c = None
    if structure is not None:
        kin_c = body_kinematics(structure, qc, structure_origin)
        inertias_c = model_inertias(structure) if structure_inertias is None else structure_inertias
    return MechanismState(robot, q, qd, body_kinematics(robot, q), structure, qc, qcd, kin_c, inertias_c, reference,
                          reference_rate)


class CoordinateValue(NamedTuple):
    """``z`` (..., d), ``zd`` (..., d), ``J_r`` (..., d, n_r), ``J_c`` (..., d, n_c), ``z_t`` (..., d)."""

    z: Tensor
    zd: Tensor
    J_r: Tensor
    J_c: Tensor
    z_t: Tensor


def _velocity(J_r: Tensor, J_c: Tensor, s: MechanismState, z_t: Tensor) -> Tensor:
    zd = (J_r @ s.qd.unsqueeze(-1)).squeeze(-1) + z_t
    if J_c.shape[-1]:
        zd = zd + (J_c @ s.qcd.unsqueeze(-1)).squeeze(-1)
    return zd


def _zeros_jac(z: Tensor, n: int) -> Tensor:
    return z.new_zeros(*z.shape, n)


def _value(z: Tensor, J: Tensor, s: MechanismState, on_robot: bool) -> CoordinateValue:
    """The value of a coordinate with no explicit time dependence whose Jacobian ``J`` acts on the
    robot (``on_robot``) or on the virtual structure."""
    other = _zeros_jac(z, (s.qcd if on_robot else s.qd).shape[-1])
    J_r, J_c = (J, other) if on_robot else (other, J)
    z_t = torch.zeros_like(z)
    return CoordinateValue(z, _velocity(J_r, J_c, s, z_t), J_r, J_c, z_t)


class Coordinate(nn.Module):
    """Base class. Subclasses implement :meth:`evaluate`; ``dim`` is the size d of ``z``;
    ``uses_robot``/``uses_structure`` tell which Jacobians can be non-zero."""

    dim: int = 3
    uses_robot: bool = False
    uses_structure: bool = False

    def evaluate(self, s: MechanismState) -> CoordinateValue:  # pragma: no cover - abstract
        raise NotImplementedError

    def check(self, robot: RigidBodyModel, structure: RigidBodyModel | None) -> None:
        """Raise ``ValueError`` if the coordinate refers to links or joints the models lack."""


def _as_buffer(module: nn.Module, name: str, value, tail: tuple[int, ...]) -> None:
    """Register a copy of ``value`` (float64 unless already a tensor) as a buffer with shape
    ``tail``, or ``(B, *tail)`` for one row per scenario (a per-scenario buffer)."""
    t = (value.detach() if isinstance(value, Tensor) else torch.as_tensor(value, dtype=torch.float64)).clone()
    if t.ndim not in (len(tail), len(tail) + 1) or tuple(t.shape[t.ndim - len(tail):]) != tail:
        raise ValueError(f"{type(module).__name__}: {name} must have shape ({', '.join(map(str, tail))}) or "
                         f"(B, {', '.join(map(str, tail))}), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{type(module).__name__}: {name} must be finite, got {t.tolist()}")
    if t.ndim > len(tail):
        register_scenario_buffer(module, name, t)
    else:
        module.register_buffer(name, t)


class _LinkPoint(Coordinate):
    def __init__(self, link: str, point: Sequence[float] | Tensor = (0.0, 0.0, 0.0)):
        super().__init__()
        self.link = link
        _as_buffer(self, "point", point, (3,))

    def _model(self, robot, structure):
        return robot if self.uses_robot else structure

    def check(self, robot, structure):
        model = self._model(robot, structure)
        where = "robot" if self.uses_robot else "virtual structure"
        if model is None:
            raise ValueError(f"{type(self).__name__}({self.link!r}): the controller has no virtual structure")
        if self.link not in model.link_names:
            raise ValueError(f"{type(self).__name__}: the {where} has no link {self.link!r}; links are {model.link_names}")

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        model, kin = (s.robot, s.kin) if self.uses_robot else (s.structure, s.kin_c)
        point = self.point.to(s.q)
        z = point_position(model, kin, self.link, point)
        J = point_jacobian(model, kin, self.link, point)[..., :3, :]
        return _value(z, J, s, self.uses_robot)


class RobotPoint(_LinkPoint):
    """World position (3,) of a point fixed on a robot link; ``point`` in the link frame."""

    uses_robot = True


class StructurePoint(_LinkPoint):
    """World position (3,) of a point fixed on a virtual-structure link; ``point`` in its frame."""

    uses_structure = True


class WorldPoint(Coordinate):
    """A fixed world point ``position`` (3,) or per-scenario (..., 3); zero Jacobians."""

    def __init__(self, position: Sequence[float] | Tensor):
        super().__init__()
        _as_buffer(self, "position", position, (3,))

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        z = self.position.to(s.q).expand(*torch.broadcast_shapes(self.position.shape[:-1], s.q.shape[:-1]), 3)
        zero = torch.zeros_like(z)
        return CoordinateValue(z, zero, _zeros_jac(z, s.qd.shape[-1]), _zeros_jac(z, s.qcd.shape[-1]), zero)


class Reference(Coordinate):
    """A time-varying reference ``r(t) = nominal + displacement(t)`` (3,), with the displacement
    taken from the closed loop's ``reference`` channel (zero without one). ``nominal`` (3,) or
    per-scenario (..., 3)."""

    def __init__(self, nominal: Sequence[float] | Tensor):
        super().__init__()
        _as_buffer(self, "nominal", nominal, (3,))

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        z = self.nominal.to(s.q).expand(*torch.broadcast_shapes(self.nominal.shape[:-1], s.q.shape[:-1]), 3)
        z_t = torch.zeros_like(z)
        if s.reference is not None:
            z = z + s.reference
            if s.reference_rate is not None:
                z_t = z_t + s.reference_rate
        return CoordinateValue(z, z_t, _zeros_jac(z, s.qd.shape[-1]), _zeros_jac(z, s.qcd.shape[-1]), z_t)


class Difference(Coordinate):
    """``z = a − b`` for two coordinates of the same size (e.g. the extension of a spring
    between a robot point and a virtual-structure point)."""

    def __init__(self, a: Coordinate, b: Coordinate):
        super().__init__()
        if a.dim != b.dim:
            raise ValueError(f"Difference: coordinates of different sizes {a.dim} and {b.dim}")
        self.a, self.b = a, b
        self.dim = a.dim
        self.uses_robot = a.uses_robot or b.uses_robot
        self.uses_structure = a.uses_structure or b.uses_structure

    def check(self, robot, structure):
        self.a.check(robot, structure)
        self.b.check(robot, structure)

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        va, vb = self.a.evaluate(s), self.b.evaluate(s)
        return CoordinateValue(*(x - y for x, y in zip(va, vb)))


class _Joints(Coordinate):
    def __init__(self, joints: Sequence[int | str], offset: Sequence[float] | Tensor | None = None):
        super().__init__()
        self.joints = list(joints)
        self.dim = len(self.joints)
        if not self.joints:
            raise ValueError(f"{type(self).__name__}: no joints given")
        if offset is None:
            self.offset = None
        else:
            _as_buffer(self, "offset", offset, (self.dim,))

    def _indices(self, model: RigidBodyModel | None) -> list[int]:
        where = "robot" if self.uses_robot else "virtual structure"
        if model is None:
            raise ValueError(f"{type(self).__name__}: the controller has no virtual structure")
        out = []
        for j in self.joints:
            if isinstance(j, str):
                if j not in model.joint_names:
                    raise ValueError(f"{type(self).__name__}: the {where} has no joint {j!r}; joints are {model.joint_names}")
                out.append(model.joint_names.index(j))
            else:
                if not 0 <= int(j) < model.nj:
                    raise ValueError(f"{type(self).__name__}: joint index {j} out of range for the {where} ({model.nj} joints)")
                out.append(int(j))
        return out

    def check(self, robot, structure):
        self._indices(robot if self.uses_robot else structure)

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        model, q, qd = (s.robot, s.q, s.qd) if self.uses_robot else (s.structure, s.qc, s.qcd)
        idx = self._indices(model)
        if model.floating:  # skip the base's coordinates
            z = q[..., [7 + i for i in idx]]
            sel = torch.eye(qd.shape[-1], dtype=q.dtype, device=q.device)[[6 + i for i in idx]]
        else:
            z = q[..., idx]
            sel = torch.eye(q.shape[-1], dtype=q.dtype, device=q.device)[idx]
        if self.offset is not None:
            z = z - self.offset.to(z)
        return _value(z, sel.expand(*z.shape, qd.shape[-1]), s, self.uses_robot)


class RobotJoints(_Joints):
    """Robot joint positions ``q[joints] − offset`` (by index or name among the moving joints;
    ``offset`` (d,) or per-scenario (B, d), default zero)."""

    uses_robot = True


class StructureJoints(_Joints):
    """Virtual-structure joint positions ``q_c[joints] − offset`` (by index or name)."""

    uses_structure = True


def _frame(module: nn.Module, s: MechanismState) -> tuple[Tensor, Tensor]:
    """World pose of ``link ∘ (frame_R, frame_p)`` on the robot."""
    R, p = link_pose(s.robot, s.kin, module.link)
    fR, fp = module.frame_R.to(s.q), module.frame_p.to(s.q)
    return R @ fR, p + (R @ fp.unsqueeze(-1)).squeeze(-1)


def _frame_buffers(module: nn.Module, frame_R, frame_p) -> None:
    _as_buffer(module, "frame_R", torch.eye(3, dtype=torch.float64) if frame_R is None else frame_R, (3, 3))
    _as_buffer(module, "frame_p", (0.0, 0.0, 0.0) if frame_p is None else frame_p, (3,))


class RCMError(Coordinate):
    """The RCM error of paper Fig. 10: the x-y position (2,) of a fixed world point ``rcm`` in an
    instrument frame fixed on a robot link (``link`` ∘ ``frame_R``, ``frame_p``), whose z axis is
    the instrument axis; its norm is the distance from the RCM to the axis.

    ``e = [Rᵀ (x_rcm − p)]_{xy}`` and ``ė = −[Rᵀ v_m]_{xy}`` with ``v_m`` the velocity of the link's
    material point at the RCM, so ``J_r = −[Rᵀ J_v(material point at x_rcm)]_{xy}``.
    """

    dim = 2
    uses_robot = True

    def __init__(self, link: str, rcm: Sequence[float] | Tensor, frame_R=None, frame_p=None):
        super().__init__()
        self.link = link
        _as_buffer(self, "rcm", rcm, (3,))
        _frame_buffers(self, frame_R, frame_p)

    def check(self, robot, structure):
        if self.link not in robot.link_names:
            raise ValueError(f"RCMError: the robot has no link {self.link!r}; links are {robot.link_names}")

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        R, p = _frame(self, s)
        x = self.rcm.to(s.q)
        local = (R.transpose(-1, -2) @ (x - p).unsqueeze(-1)).squeeze(-1)
        z = local[..., :2]
        Rl, pl = link_pose(s.robot, s.kin, self.link)
        point_in_link = (Rl.transpose(-1, -2) @ (x - pl).unsqueeze(-1)).squeeze(-1)
        Jv = point_jacobian(s.robot, s.kin, self.link, point_in_link)[..., :3, :]
        return _value(z, -(R.transpose(-1, -2) @ Jv)[..., :2, :], s, on_robot=True)


class AxisPointNearest(Coordinate):
    """The point of an instrument axis (the z axis of ``link`` ∘ frame) closest to a world point
    ``target`` — where a force "at the RCM" acts on the instrument. ``z`` is its world position;
    the Jacobian is that of the *material* point of the link currently there, which is what an
    external force applied at that point does work on (``J_r`` is not dz/dq here)."""

    uses_robot = True

    def __init__(self, link: str, target: Sequence[float] | Tensor, frame_R=None, frame_p=None):
        super().__init__()
        self.link = link
        _as_buffer(self, "target", target, (3,))
        _frame_buffers(self, frame_R, frame_p)

    def check(self, robot, structure):
        if self.link not in robot.link_names:
            raise ValueError(f"AxisPointNearest: the robot has no link {self.link!r}; links are {robot.link_names}")

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        R, p = _frame(self, s)
        axis = R[..., :, 2]
        x = p + ((self.target.to(s.q) - p) * axis).sum(-1, keepdim=True) * axis
        Rl, pl = link_pose(s.robot, s.kin, self.link)
        point_in_link = (Rl.transpose(-1, -2) @ (x - pl).unsqueeze(-1)).squeeze(-1)
        return _value(x, point_jacobian(s.robot, s.kin, self.link, point_in_link)[..., :3, :], s, on_robot=True)


class Projection(Coordinate):
    """``z = nᵀ (c − offset)`` (1,): the component of a coordinate ``c`` along a fixed unit
    direction ``n`` (3,) — e.g. the penetration of a point through a wall with normal −n."""

    dim = 1

    def __init__(self, coordinate: Coordinate, direction: Sequence[float] | Tensor, offset: float = 0.0):
        super().__init__()
        if coordinate.dim != 3:
            raise ValueError(f"Projection: the coordinate must have size 3, got {coordinate.dim}")
        n = torch.as_tensor(direction, dtype=torch.float64)
        if n.shape != (3,) or not bool(n.norm() > 0):
            raise ValueError(f"Projection: direction must be a non-zero (3,) vector, got {n.tolist()}")
        self.c = coordinate
        self.uses_robot, self.uses_structure = coordinate.uses_robot, coordinate.uses_structure
        self.register_buffer("direction", n / n.norm())
        self.offset = float(offset)

    def check(self, robot, structure):
        self.c.check(robot, structure)

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        v = self.c.evaluate(s)
        n = self.direction.to(v.z)
        return CoordinateValue(
            (v.z * n).sum(-1, keepdim=True) - self.offset,
            (v.zd * n).sum(-1, keepdim=True),
            (n.unsqueeze(-1) * v.J_r).sum(-2, keepdim=True),
            (n.unsqueeze(-1) * v.J_c).sum(-2, keepdim=True),
            (v.z_t * n).sum(-1, keepdim=True),
        )


class Distance(Coordinate):
    """``z = |a − b| − rest`` (1,): the length of the line between two point coordinates, less a
    rest length — a virtual leg from hip to foot, a spring from the torso to a foot. Its force acts
    along the line, so on two robot points it is an internal force pair: joint torques realise it
    exactly on a floating base (its base columns vanish). ``J = uᵀ (J_a − J_b)``, ``u`` the unit
    vector from b to a (zero where the points meet)."""

    dim = 1

    def __init__(self, a: Coordinate, b: Coordinate, rest: float = 0.0):
        super().__init__()
        if a.dim != 3 or b.dim != 3:
            raise ValueError(f"Distance: both coordinates must be points (size 3), got {a.dim} and {b.dim}")
        if not math.isfinite(rest):
            raise ValueError(f"Distance: rest must be finite, got {rest}")
        self.line, self.rest = Difference(a, b), float(rest)
        self.uses_robot, self.uses_structure = self.line.uses_robot, self.line.uses_structure

    def check(self, robot, structure):
        self.line.check(robot, structure)

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        d = self.line.evaluate(s)
        r2 = (d.z * d.z).sum(-1, keepdim=True)
        nonzero = r2 > 0
        r = torch.where(nonzero, torch.sqrt(torch.where(nonzero, r2, torch.ones_like(r2))), torch.zeros_like(r2))
        u = d.z / torch.where(nonzero, r, torch.ones_like(r))
        return CoordinateValue(r - self.rest, (u * d.zd).sum(-1, keepdim=True), (u.unsqueeze(-1) * d.J_r).sum(-2, keepdim=True),
                               (u.unsqueeze(-1) * d.J_c).sum(-2, keepdim=True), (u * d.z_t).sum(-1, keepdim=True))


class Stack(Coordinate):
    """The coordinates ``parts`` one after the other: ``z = [z_1; z_2; …]`` (sum of their sizes), so
    one component (one parameter) acts on several — e.g. four virtual legs sharing one stiffness."""

    def __init__(self, parts: Sequence[Coordinate]):
        super().__init__()
        if not parts:
            raise ValueError("Stack: no coordinates given")
        self.parts = nn.ModuleList(parts)
        self.dim = sum(c.dim for c in parts)
        self.uses_robot = any(c.uses_robot for c in parts)
        self.uses_structure = any(c.uses_structure for c in parts)

    def check(self, robot, structure):
        for c in self.parts:
            c.check(robot, structure)

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        values = [c.evaluate(s) for c in self.parts]
        return CoordinateValue(*(torch.cat(xs, -2 if k in (2, 3) else -1) for k, xs in enumerate(zip(*values))))


class Tilt(Coordinate):
    """The tilt of a robot link (2,): the world x and y components of its z axis, ``(R e_z)_xy``
    (zero when upright, norm sin of the tilt angle; ≈ (pitch, −roll) for small angles). Its
    velocity is ``(ω × R e_z)_xy``."""

    dim = 2
    uses_robot = True

    def __init__(self, link: str):
        super().__init__()
        self.link = link

    def check(self, robot, structure):
        if self.link not in robot.link_names:
            raise ValueError(f"Tilt: the robot has no link {self.link!r}; links are {robot.link_names}")

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        R, _ = link_pose(s.robot, s.kin, self.link)
        a = R[..., :, 2]
        Jw = point_jacobian(s.robot, s.kin, self.link)[..., 3:, :]
        J = -torch.linalg.cross(a.unsqueeze(-1).expand_as(Jw), Jw, dim=-2)  # (ω × a) = −a × ω
        return _value(a[..., :2], J[..., :2, :], s, on_robot=True)


def stance_map(robot: RigidBodyModel, kin: BodyKinematics, feet: Sequence[tuple[str, Tensor]]) -> Tensor:
    """``P`` (..., 6, nj): the base velocity that joint velocities ``q̇`` give a floating-base robot
    whose stance feet do not move, ``v_b = P q̇`` — the least-squares solution of
    ``J_c,b v_b + J_c,j q̇ = 0`` over the feet's point Jacobians ``J_c`` (3 rows per foot): exact for
    three or more feet not on one line. ``feet``: ``(link, point in the link frame)`` pairs."""
    if not robot.floating:
        raise ValueError(f"stance_map: robot {robot.name!r} has a fixed base; stance feet only map a floating base")
    J = torch.cat([point_jacobian(robot, kin, link, point)[..., :3, :] for link, point in feet], -2)
    Jb, Jj = J[..., :6], J[..., 6:]
    L = torch.linalg.cholesky(Jb.transpose(-1, -2) @ Jb)
    return -torch.cholesky_solve(Jb.transpose(-1, -2) @ Jj, L)


# The last stance maps by (stance, kinematics): several coordinates and the gravity compensation on
# one Stance share one computation per state. Outside the modules, so no kernel digest reads it.
_STANCE_MAPS: dict[tuple[int, int], tuple[weakref.ref, Tensor]] = {}


class Stance(nn.Module):
    """The stance feet of a floating-base robot: ``{name: (link, point in the link frame)}`` or a
    sequence of ``(link, point)``, three or more not on one line. :meth:`map` is
    :func:`stance_map` at a state, computed once per state however many coordinates share it."""

    def __init__(self, feet):
        super().__init__()
        pairs = list(feet.values()) if isinstance(feet, Mapping) else list(feet)
        if len(pairs) < 3:
            raise ValueError(f"Stance: needs three or more stance feet (not on one line), got {len(pairs)}")
        self.feet = [str(link) for link, _ in pairs]
        for k, (_, point) in enumerate(pairs):
            _as_buffer(self, f"foot{k}", point, (3,))

    def points(self, like: Tensor | None = None) -> list[tuple[str, Tensor]]:
        """``[(link, point)]``, the points in the dtype/device of ``like``."""
        return [(link, getattr(self, f"foot{k}") if like is None else getattr(self, f"foot{k}").to(like))
                for k, link in enumerate(self.feet)]

    def check(self, robot: RigidBodyModel) -> None:
        if not robot.floating:
            raise ValueError(f"Stance: robot {robot.name!r} has a fixed base; stance feet only map a floating base")
        missing = [link for link in self.feet if link not in robot.link_names]
        if missing:
            raise ValueError(f"Stance: the robot has no foot links {missing}; links are {robot.link_names}")

    def map(self, s: MechanismState) -> Tensor:
        """``P`` (..., 6, nj) at the state ``s`` (:func:`stance_map`)."""
        key = (id(self), id(s.kin))
        hit = _STANCE_MAPS.get(key)
        if hit is not None and hit[0]() is s.kin:
            return hit[1]
        P = stance_map(s.robot, s.kin, self.points(s.q))
        if len(_STANCE_MAPS) >= 16:
            _STANCE_MAPS.clear()
        _STANCE_MAPS[key] = (weakref.ref(s.kin), P)
        return P


class StanceMapped(Coordinate):
    """A coordinate of a floating-base robot whose force is realised through the stance feet
    (Pratt's virtual model control of a torso: ``τ = J_{foot→torso}ᵀ F``).

    ``z`` and ``ż`` are those of ``coordinate`` (e.g. the torso height or tilt, anchored to the
    world); ``J_r = [0 | J_j + J_b P]`` is its Jacobian with the feet held still
    (:func:`stance_map`), so its base columns are zero and the joint motors realise ``−J_rᵀ F``.
    ``z_t = ż − J_r q̇ − J_c q̇_c`` is the rate the mapping misses — zero while the feet do not
    slip; the power ``F·z_t`` of a component here is the leftover the energy audit reports
    (:meth:`torchvm.controller.Controller.leftover_power`).

    ``stance``: a :class:`Stance` (share one among coordinates: its map is computed once per state)
    or the feet it takes.
    """

    def __init__(self, coordinate: Coordinate, stance):
        super().__init__()
        if coordinate.uses_structure:
            raise ValueError("StanceMapped: the coordinate must be on the robot alone")
        self.c = coordinate
        self.dim = coordinate.dim
        self.uses_robot = True
        self.stance = stance if isinstance(stance, Stance) else Stance(stance)

    def check(self, robot, structure):
        try:
            self.stance.check(robot)
        except ValueError as e:
            raise ValueError(f"StanceMapped: {e}") from None
        self.c.check(robot, structure)

    def evaluate(self, s: MechanismState) -> CoordinateValue:
        v = self.c.evaluate(s)
        P = self.stance.map(s)
        Jj = v.J_r[..., 6:] + v.J_r[..., :6] @ P
        J = torch.cat((torch.zeros_like(v.J_r[..., :6]), Jj), -1)
        z_t = v.zd - (J @ s.qd.unsqueeze(-1)).squeeze(-1)
        if v.J_c.shape[-1]:
            z_t = z_t - (v.J_c @ s.qcd.unsqueeze(-1)).squeeze(-1)
        return CoordinateValue(v.z, v.zd, J, v.J_c, z_t)
