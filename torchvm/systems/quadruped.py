"""Solo12 standing under pushes: virtual model control of a floating base (Pratt, Chew, Torres,
Dilworth and Pratt, IJRR 2001), tuned min–max.

The robot is example-robot-data's solo12 (12 joints) with a free-flying base, standing on its SRDF
``standing`` pose on a compliant ground (:func:`~torchvm.ground.ground_contact`: one Hunt–Crossley
point contact with regularised Coulomb friction per foot, at the foot frame's origin). The
virtual model, in Pratt's two kinds:

* joint-torque realisable, hence exactly passive: four *virtual legs* (spring-dampers on the
  hip–foot distances, one stiffness and one damping for the four, rest lengths at the standing
  pose) and joint spring-dampers about the standing pose;
* world-anchored, mapped through the stance feet (:class:`~torchvm.coordinates.StanceMapped`,
  ``τ = J_{foot→torso}ᵀ F``): torso *height*, horizontal *drift* and *tilt* spring-dampers to the
  standing torso pose, and the gravity compensation. They are passive while the feet do not slip;
  the energy audit reports their leftover power.

Every scenario is a push on the torso (:class:`~torchvm.closed_loop.Push`: an impulse [N·s] of a
horizontal direction and a duration) or a ground perturbation (a hole under one foot: that foot's
ground lower by a depth, so the robot starts with the foot in the air). The performance output is
the torso's height error and tilt, ``y = [W_h Δh, W_t tilt_x, W_t tilt_y]``, with the L2 and L∞
cost of ``torchvm.metrics`` (absolute: the loop's input channel carries no signal in these
scenarios). The parameters are tuned min–max over the scenarios with the SQP, as the laparoscopy
loop (``configs/experiment/quadruped.yaml``; ``experiments/quadruped_pushes.py`` reports the
largest push survived before and after).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from importlib import metadata
from pathlib import Path

import torch
from lxml import etree
from torch import Tensor

from ..closed_loop import Channel, ClosedLoop, Output, Push
from ..components import LinearDamper, LinearSpring, PositiveParameter
from ..controller import Controller
from ..coordinates import Distance, Projection, RobotJoints, RobotPoint, Stack, Stance, StanceMapped, Tilt
from ..ground import ground_contact
from ..rigid import DEFAULT_GRAVITY, RigidBodyModel, load_robot, point_position, quaternion_rotation
from ..signals import Sines

__all__ = [
    "LEGS",
    "FEET",
    "TORSO",
    "robot_file",
    "solo12",
    "srdf_state",
    "GroundParameters",
    "standing_state",
    "QuadrupedParameters",
    "PushScenarios",
    "push_scenarios",
    "quadruped_closed_loop",
    "QuadrupedConfig",
    "quadruped_system",
    "quadruped_pushes",
    "survival",
]

URDF = "solo_description/robots/solo12.urdf"
SRDF = "solo_description/srdf/solo.srdf"
LEGS = ("FL", "FR", "HL", "HR")
#: The contact points: the foot frames' origins.
FEET = {leg: (f"{leg}_FOOT", (0.0, 0.0, 0.0)) for leg in LEGS}
#: The virtual legs' upper ends: the hip flexion (HFE) axes, the upper legs' origins.
HIPS = {leg: (f"{leg}_UPPER_LEG", (0.0, 0.0, 0.0)) for leg in LEGS}
TORSO = "base_link"


def robot_file(relative: str) -> Path:
    """A file of the installed example-robot-data collection (``robots/<relative>``); raises
    ``FileNotFoundError`` naming the package when it is not installed."""
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        raise FileNotFoundError(f"the quadruped system needs example-robot-data (pip install example-robot-data) "
                                f"for robots/{relative}") from None
    for f in dist.files or ():
        if f.as_posix().endswith(f"example-robot-data/robots/{relative}"):
            return Path(dist.locate_file(f))
    raise FileNotFoundError(f"example-robot-data {dist.version} has no robots/{relative}")


def solo12() -> RigidBodyModel:
    """solo12 with a free-flying base (Pinocchio's free-flyer conventions)."""
    return load_robot(robot_file(URDF), floating_base=True)


def srdf_state(model: RigidBodyModel, srdf: str | Path, name: str = "standing") -> Tensor:
    """The configuration (nq,) of the SRDF ``<group_state name=…>``: its ``root_joint`` value is the
    base pose (x, y, z, quaternion x y z w) and its joints the rest; joints it leaves out stay 0.
    Raises ``ValueError`` naming the file for a missing state or an unknown joint."""
    root = etree.parse(str(srdf)).getroot()
    states = [s for s in root.iter("group_state") if s.get("name") == name]
    if not states:
        raise ValueError(f"{srdf}: no <group_state name={name!r}>")
    q = torch.zeros(model.nq, dtype=torch.float64)
    if model.floating:
        q[6] = 1.0
    for joint in states[0].iter("joint"):
        values = [float(v) for v in joint.get("value", "").split()]
        jname = joint.get("name")
        if jname == "root_joint" and model.floating:
            if len(values) != 7:
                raise ValueError(f"{srdf}:{joint.sourceline}: root_joint needs 7 values, got {values}")
            q[:7] = torch.tensor(values, dtype=torch.float64)
        elif jname in model.joint_names:
            q[model.nq - model.nj + model.joint_names.index(jname)] = values[0]
        else:
            raise ValueError(f"{srdf}:{joint.sourceline}: joint {jname!r} is not a joint of {model.name!r}")
    return q


@dataclass(frozen=True)
class GroundParameters:
    """The ground (:func:`~torchvm.ground.ground_contact`): Hunt–Crossley ``k δⁿ + λ δⁿ δ̇`` with
    ``k`` [N/mⁿ], ``λ`` [N·s/mⁿ⁺¹], ``n``; Coulomb ``μ`` regularised below ``ε`` [m/s]. The
    defaults sink solo12's feet 1 mm under its weight (a contact frequency of ~20 Hz under the
    whole robot); the friction's viscous slope ``μN/ε`` on a foot's 21 g of tangential inertia is
    the stiffest mode, which RK4 resolves at 0.2 ms with ``ε = 0.05`` m/s."""

    stiffness: float = 2.0e5
    damping: float = 5.0e5
    friction: float = 0.8
    exponent: float = 1.5
    slip_velocity: float = 0.05


def standing_state(robot: RigidBodyModel, ground: GroundParameters = GroundParameters()) -> Tensor:
    """The SRDF standing pose with the base lowered onto the ground: every foot sinks by
    ``δ₀ = (N/k)^(1/n)`` under its share ``N`` of the weight (the least-norm distribution of the
    base's gravity wrench over the feet, vertical and equal on solo12's symmetric pose), so the
    pose is at rest under the controller's gravity compensation."""
    q = srdf_state(robot, robot_file(SRDF))
    heights = torch.stack([point_position(robot, q, link, torch.tensor(point))[2] for link, point in FEET.values()])
    weight = -float(robot.base_mass + robot.mass.sum()) * DEFAULT_GRAVITY[2]
    sink = (weight / len(FEET) / ground.stiffness) ** (1.0 / ground.exponent)
    q[2] = q[2] - float(heights.mean()) - sink
    return q


@dataclass(frozen=True)
class QuadrupedParameters:
    """Initial (untuned) values: virtual legs ``leg_k`` [N/m], ``leg_c`` [N·s/m]; joints ``joint_k``
    [N·m/rad], ``joint_c`` [N·m·s/rad]; torso height ``height_k`` [N/m], ``height_c`` [N·s/m];
    horizontal drift ``drift_k`` [N/m], ``drift_c`` [N·s/m]; tilt ``tilt_k`` [N·m], ``tilt_c``
    [N·m·s] (the tilt is ``(R e_z)_xy``, about the tilt angle in rad)."""

    leg_k: float = 200.0
    leg_c: float = 4.0
    joint_k: float = 1.0
    joint_c: float = 0.03
    height_k: float = 200.0
    height_c: float = 10.0
    drift_k: float = 50.0
    drift_c: float = 5.0
    tilt_k: float = 10.0
    tilt_c: float = 0.5


#: The tuned parameters and the fields of :class:`QuadrupedParameters` holding their values.
PARAMETERS = {
    "legs_spring.stiffness": "leg_k", "legs_damper.damping": "leg_c",
    "joint_spring.stiffness": "joint_k", "joint_damper.damping": "joint_c",
    "height_spring.stiffness": "height_k", "height_damper.damping": "height_c",
    "drift_spring.stiffness": "drift_k", "drift_damper.damping": "drift_c",
    "tilt_spring.stiffness": "tilt_k", "tilt_damper.damping": "tilt_c",
}


@dataclass(frozen=True)
class PushScenarios:
    """One row per scenario: ``impulse`` (B, 3) [N·s] on the torso origin, ``start`` (B,) and
    ``duration`` (B,) [s] of the push, and the ground ``heights`` (B, 4) under each foot (order of
    :data:`LEGS`) [m]; ``labels`` names each row."""

    impulse: Tensor
    start: Tensor
    duration: Tensor
    heights: Tensor
    labels: tuple[str, ...]

    def __post_init__(self) -> None:
        B = self.impulse.shape[0]
        shapes = {"impulse": (B, 3), "start": (B,), "duration": (B,), "heights": (B, len(LEGS))}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if tuple(value.shape) != shape or not bool(torch.isfinite(value).all()):
                raise ValueError(f"quadruped scenarios: {name} must be finite with shape {shape}, got {tuple(value.shape)}")
        if not bool((self.duration > 0).all()):
            raise ValueError(f"quadruped scenarios: durations must be > 0, got {self.duration.tolist()}")
        if len(self.labels) != B:
            raise ValueError(f"quadruped scenarios: {len(self.labels)} labels for {B} scenarios")

    def __len__(self) -> int:
        return self.impulse.shape[0]

    @staticmethod
    def cat(parts: Sequence["PushScenarios"]) -> "PushScenarios":
        return PushScenarios(*(torch.cat([getattr(p, f) for p in parts]) for f in ("impulse", "start", "duration", "heights")),
                             tuple(label for p in parts for label in p.labels))


def push_scenarios(
    impulses: Sequence[float] = (0.5,),
    directions: int = 8,
    durations: Sequence[float] = (0.05, 0.2),
    start: float = 0.05,
    holes: Sequence[float] = (),
) -> PushScenarios:
    """Pushes of every impulse [N·s] in ``directions`` horizontal directions evenly spaced from +x,
    each with every duration [s], starting at ``start`` [s] on flat ground; then one scenario per
    hole depth [m] and foot, unpushed, with that foot's ground lower by the depth."""
    for name, values in (("impulses", impulses), ("durations", durations), ("holes", holes)):
        if any(not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) for v in values):
            raise ValueError(f"quadruped.{name}: must be finite numbers >= 0, got {list(values)}")
    if isinstance(directions, bool) or not isinstance(directions, int) or directions < 1:
        raise ValueError(f"quadruped.directions: must be an integer >= 1, got {directions!r}")
    rows, labels = [], []
    for J in impulses:
        for k in range(directions):
            a = 2.0 * math.pi * k / directions
            for T in durations:
                rows.append((J * math.cos(a), J * math.sin(a), 0.0, T, 0.0, 0.0, 0.0, 0.0))
                labels.append(f"push {J:g} N·s at {math.degrees(a):g}° over {1000 * T:g} ms")
    for depth in holes:
        for i, leg in enumerate(LEGS):
            h = [0.0] * len(LEGS)
            h[i] = -depth
            rows.append((0.0, 0.0, 0.0, 0.1, *h))
            labels.append(f"hole {1000 * depth:g} mm under {leg}")
    t = torch.tensor(rows, dtype=torch.float64).reshape(-1, 8)
    B = t.shape[0]
    return PushScenarios(t[:, :3], torch.full((B,), float(start), dtype=torch.float64), t[:, 3], t[:, 4:], tuple(labels))


#: Output weights: 1 cm of height error and 0.05 (≈ 3°) of tilt count as 1.
HEIGHT_WEIGHT = 100.0
TILT_WEIGHT = 20.0


def quadruped_closed_loop(
    params: QuadrupedParameters = QuadrupedParameters(),
    scenarios: PushScenarios | None = None,
    ground: GroundParameters = GroundParameters(),
    height_weight: float = HEIGHT_WEIGHT,
    tilt_weight: float = TILT_WEIGHT,
    robot: RigidBodyModel | None = None,
) -> ClosedLoop:
    """The closed loop of the module docstring, one scenario per row of ``scenarios`` (default: no
    push, flat ground). Channel ``d_torso``: a force [N] on the torso origin (zero in the push
    scenarios); outputs ``height`` (``W_h Δh``) and ``tilt`` (``W_t (R e_z)_xy``)."""
    robot = solo12() if robot is None else robot
    q0 = standing_state(robot, ground)
    qj = q0[7:]
    stance = Stance(FEET)
    torso = RobotPoint(TORSO)
    legs = Stack([Distance(RobotPoint(*HIPS[leg]), RobotPoint(*FEET[leg]),
                           rest=float((point_position(robot, q0, *HIPS[leg]) - point_position(robot, q0, *FEET[leg])).norm()))
                  for leg in LEGS])
    joints = RobotJoints(robot.joint_names, offset=qj)
    height = StanceMapped(Projection(torso, (0.0, 0.0, 1.0), offset=float(q0[2])), stance)
    drift = StanceMapped(Stack([Projection(torso, (1.0, 0.0, 0.0), offset=float(q0[0])),
                                Projection(torso, (0.0, 1.0, 0.0), offset=float(q0[1]))]), stance)
    tilt = StanceMapped(Tilt(TORSO), stance)

    def spring(value, unit, name):
        return LinearSpring(PositiveParameter(value, 1.0, unit, name))

    def damper(value, unit, name):
        return LinearDamper(PositiveParameter(value, 0.01, unit, name))

    p = params
    components = {
        "legs_spring": (legs, spring(p.leg_k, "N/m", "virtual leg stiffness")),
        "legs_damper": (legs, damper(p.leg_c, "N·s/m", "virtual leg damping")),
        "joint_spring": (joints, spring(p.joint_k, "N·m/rad", "joint stiffness")),
        "joint_damper": (joints, damper(p.joint_c, "N·m·s/rad", "joint damping")),
        "height_spring": (height, spring(p.height_k, "N/m", "torso height stiffness")),
        "height_damper": (height, damper(p.height_c, "N·s/m", "torso height damping")),
        "drift_spring": (drift, spring(p.drift_k, "N/m", "torso drift stiffness")),
        "drift_damper": (drift, damper(p.drift_c, "N·s/m", "torso drift damping")),
        "tilt_spring": (tilt, spring(p.tilt_k, "N·m", "torso tilt stiffness")),
        "tilt_damper": (tilt, damper(p.tilt_c, "N·m·s", "torso tilt damping")),
    }
    controller = Controller(robot, components, gravity_compensation=True, stance=stance)
    pushes, heights = {}, None
    if scenarios is not None:
        pushes = {"push": Push(RobotPoint(TORSO), scenarios.impulse, scenarios.start, scenarios.duration)}
        heights = {leg: scenarios.heights[:, i] for i, leg in enumerate(LEGS)}
    g = ground
    environment = ground_contact(robot, FEET, g.stiffness, g.damping, g.friction, g.exponent, g.slip_velocity, heights)
    outputs = {
        "height": Output(Projection(torso, (0.0, 0.0, 1.0), offset=float(q0[2])), height_weight),
        "tilt": Output(Tilt(TORSO), tilt_weight),
    }
    channels = {"d_torso": Channel("force", 1.0, at=torso)}
    return ClosedLoop(controller, q0, channels, outputs, environment=environment, pushes=pushes)


def survival(robot: RigidBodyModel, q0: Tensor, x: Tensor, height: float = 0.02, tilt: float = 0.1,
             speed: float = 0.2) -> Tensor:
    """Whether each final state ``x`` (B, n_x) has recovered the standing pose ``q0``: torso height
    within ``height`` [m] of the start, tilt ``|(R e_z)_xy|`` below ``tilt`` and base speed below
    ``speed`` [m/s] (a robot that fell, its torso through the ground without a torso contact, or
    that still slides, has not). (B,) bool."""
    q = x[:, : robot.nq]
    v = x[:, robot.nq : robot.nq + robot.nv] if x.shape[1] >= robot.nq + robot.nv else None
    R = quaternion_rotation(q[:, 3:7])
    ok = ((q[:, 2] - q0[2]).abs() <= height) & (R[:, :2, 2].norm(dim=-1) <= tilt)
    if v is not None:
        ok = ok & (v[:, :3].norm(dim=-1) <= speed)
    return ok


# ------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class QuadrupedConfig:
    """The options of ``system=quadruped`` (``configs/system/quadruped.yaml``).

    Attributes:
        impulses: push impulses [N·s] of the scenario set; directions: how many horizontal
            directions; durations: push durations [s]; start: push start [s]; holes: depths [m]
            of a hole under each foot (one unpushed scenario per depth and foot).
        ground: :class:`GroundParameters` fields.
        height_weight, tilt_weight: output weights (1/m, 1).
        initial: initial values of single parameters by name (:data:`PARAMETERS`), over the
            defaults of :class:`QuadrupedParameters`.
    """

    impulses: tuple[float, ...] = (0.5,)
    directions: int = 8
    durations: tuple[float, ...] = (0.05, 0.2)
    start: float = 0.05
    holes: tuple[float, ...] = (0.01,)
    ground: Mapping[str, float] = None  # type: ignore[assignment]
    height_weight: float = HEIGHT_WEIGHT
    tilt_weight: float = TILT_WEIGHT
    initial: Mapping[str, float] = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        for field, known, what in (("ground", sorted(f.name for f in fields(GroundParameters)), "option"),
                                   ("initial", list(PARAMETERS), "parameter")):
            for name, v in (getattr(self, field) or {}).items():
                if name not in known:
                    raise ValueError(f"quadruped.{field}.{name}: unknown {what} ({what}s: {', '.join(known)})")
                if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                    raise ValueError(f"quadruped.{field}.{name}: must be a finite number > 0, got {v!r}")
        for name in ("height_weight", "tilt_weight", "start"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"quadruped.{name}: must be a finite number >= 0, got {v!r}")

    def parameters(self) -> QuadrupedParameters:
        return replace(QuadrupedParameters(), **{PARAMETERS[n]: float(v) for n, v in (self.initial or {}).items()})

    def ground_parameters(self) -> GroundParameters:
        return replace(GroundParameters(), **{k: float(v) for k, v in (self.ground or {}).items()})

    def scenarios(self) -> PushScenarios:
        return push_scenarios(self.impulses, self.directions, self.durations, self.start, self.holes)


def quadruped_system(scenario_count: int | None = None, seed: int = 0, **options) -> ClosedLoop:
    """The ``system=quadruped`` factory (:class:`QuadrupedConfig` for ``options``): one scenario per
    push and hole of the configured set; ``scenario_count``, when given, must be its size. The
    loop's ``build_info`` lists the scenarios' labels."""
    unknown = sorted(set(options) - {f.name for f in fields(QuadrupedConfig)})
    if unknown:
        raise ValueError(f"quadruped.{unknown[0]}: unknown option (options: {', '.join(f.name for f in fields(QuadrupedConfig))})")
    cfg = QuadrupedConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in options.items()})
    scenarios = cfg.scenarios()
    if scenario_count is not None and scenario_count != len(scenarios):
        raise ValueError(f"scenarios.count: the quadruped's scenario set has {len(scenarios)} scenarios "
                         f"({cfg.directions} directions × {len(cfg.durations)} durations × {len(cfg.impulses)} impulses "
                         f"+ 4 feet × {len(cfg.holes)} holes), got {scenario_count}")
    loop = quadruped_closed_loop(cfg.parameters(), scenarios, cfg.ground_parameters(), cfg.height_weight, cfg.tilt_weight)
    loop.build_info = {"scenarios": list(scenarios.labels)}
    return loop


def quadruped_pushes(system, count: int, seed: int = 0) -> Sines:
    """The ``scenarios.kind=quadruped_pushes`` builder: the pushes and holes live in the system (one
    row each), so the signals are zero — ``count`` rows of a zero-amplitude constant."""
    rows = getattr(system, "build_info", {}).get("scenarios")
    if rows is not None and len(rows) != count:
        raise ValueError(f"scenarios.count: the quadruped system has {len(rows)} scenarios, got {count}")
    dtype = next(system.parameters()).dtype
    return Sines(torch.zeros(count, 1, system.n_w, dtype=dtype), torch.zeros(count, 1, dtype=dtype),
                 torch.full((count, 1), math.pi / 2, dtype=dtype))
