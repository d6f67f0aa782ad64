"""The laparoscopic virtual instrument on the bundled Panda (paper Sec. IV.B and VI.B).

Geometry and nominal parameters are the published ones (see ``shared/reference``):

* robot instrument: a payload fixed to ``link8`` (0.3 kg, com [0.1095, 0, 0.042], inertia 0.01 I);
  tip frame = link8 ∘ translate [0.225, 0, 0.019] ∘ rpy [0, π/2, 0]; the instrument axis is the
  tip frame's z axis; the instrument base point is 0.335 m back along it.
* virtual instrument (3 DOF): revolute about world-aligned y at the RCM, revolute about x,
  prismatic along the resulting z; its tip is at VI point [0, 0, −0.1675] and its base at
  [0, 0, +0.1675]; inertia 0.05 I about its centre plus a 1 kg inerter from its centre to ground.
* springs and dampers EE–ref, base–VI, EE–VI; joint dampers on J1 and J4.

The starting configuration (:func:`initial_configuration`) is found by damped Gauss–Newton on
the robot: the tip at the reference and the RCM on the instrument axis (both to 1e-12 m),
starting from the Panda's "ready" pose, pulled towards it in the null space; the virtual
instrument is then placed in closed form on the robot instrument (zero spring extensions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..closed_loop import Channel, ClosedLoop, Output
from ..components import DAMPING_SCALE, LinearDamper, LinearInerter, LinearSpring, PositiveParameter, TanhSpring
from ..controller import Controller
from ..coordinates import (
    AxisPointNearest,
    Difference,
    RCMError,
    Reference,
    RobotJoints,
    RobotPoint,
    StructurePoint,
    WorldPoint,
)
from ..rigid import Inertial, Joint, RigidBodyModel, build_model, link_pose, origin_matrix, point_jacobian, read_urdf
from ..structures import Body, rigid_tree

__all__ = [
    "RCM",
    "REFERENCE",
    "TIP_R",
    "TIP_P",
    "READY",
    "panda_with_instrument",
    "virtual_instrument",
    "initial_configuration",
    "laparoscopy_closed_loop",
    "LaparoscopyParameters",
]

RCM = (0.48, 0.15, 0.35)
REFERENCE = (0.58, 0.15, 0.25)
READY = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
HALF_PI = math.pi / 2
_TIP = origin_matrix((0.225, 0.0, 0.019), (0.0, HALF_PI, 0.0))
TIP_R = torch.as_tensor(_TIP[:3, :3])
TIP_P = torch.as_tensor(_TIP[:3, 3])
INSTRUMENT_LENGTH = 0.335
VI_HALF = 0.1675


def panda_with_instrument() -> RigidBodyModel:
    """The bundled Panda with the instrument payload fixed to link8 (a link ``instrument``),
    and a massless ``tip`` link at the instrument tip frame."""
    tree = read_urdf("panda")
    joints = tree.joints + [
        Joint("instrument_joint", "fixed", "link8", "instrument"),
        Joint("tip_joint", "fixed", "link8", "tip", origin=_TIP),
    ]
    inertials = {**tree.inertials, "instrument": Inertial(0.3, (0.1095, 0.0, 0.042), 0.01 * np.eye(3))}
    return build_model(tree.root, joints, inertials, tree.joint_order, name="panda+instrument")


def virtual_instrument(rcm=RCM) -> RigidBodyModel:
    """The 3-DOF virtual instrument with its joints at the RCM (world frame)."""
    return rigid_tree(
        [
            Body("vi_pitch", "revolute", (0.0, 1.0, 0.0), xyz=tuple(rcm)),
            Body("vi_roll", "revolute", (1.0, 0.0, 0.0), parent="vi_pitch"),
            Body("vi_insert", "prismatic", (0.0, 0.0, 1.0), parent="vi_roll", inertia=0.05),
        ],
        name="virtual instrument",
    )


@dataclass(frozen=True)
class LaparoscopyParameters:
    """Nominal physical values (paper Table II, initial column)."""

    ee_ref_k: float = 1000.0
    base_vi_k: float = 1000.0
    ee_vi_k: float = 1000.0
    ee_ref_c: float = 10.0
    base_vi_c: float = 10.0
    ee_vi_c: float = 10.0
    j1_c: float = 10.0
    j4_c: float = 10.0
    vi_inertance: float = 1.0
    saturation: float | None = None  # tanh springs between robot and VI saturating at this force (N)


def initial_configuration(
    robot: RigidBodyModel,
    rcm=RCM,
    reference=REFERENCE,
    start=READY,
    iterations: int = 200,
    tol: float = 1e-12,
) -> tuple[Tensor, Tensor]:
    """Robot q (7,) with the instrument tip at ``reference`` and the RCM on its axis, and the
    virtual-instrument q_c (3,) placed on the instrument (zero spring extensions).

    Raises ``RuntimeError`` if the solve does not converge to ``tol`` (m) or leaves a joint limit.
    """
    dtype = torch.float64
    rcm_t, ref_t = torch.tensor(rcm, dtype=dtype), torch.tensor(reference, dtype=dtype)
    q0 = torch.tensor(start, dtype=dtype)
    q = q0.clone()
    rcm_err = RCMError("tip", rcm_t)
    from ..coordinates import mechanism_state

    for _ in range(iterations):
        s = mechanism_state(robot, q, torch.zeros_like(q))
        R, p = link_pose(robot, q, "tip")
        e = torch.cat((p - ref_t, rcm_err.evaluate(s).z))
        if float(e.norm()) < tol:
            break
        J = torch.cat((point_jacobian(robot, q, "tip")[:3], rcm_err.evaluate(s).J_r))
        # damped least-squares step on the task (at most 0.2 rad), plus a null-space pull
        # towards the start pose
        step = J.T @ torch.linalg.solve(J @ J.T + 1e-6 * torch.eye(5, dtype=dtype), e)
        step = step * min(1.0, 0.2 / float(step.norm()))
        null = torch.eye(7, dtype=dtype) - torch.linalg.pinv(J) @ J
        q = q - step + 0.1 * null @ (q0 - q)
    else:
        raise RuntimeError(f"initial_configuration: no convergence, residual {float(e.norm()):.3e} m")
    lower, upper = robot.lower.to(dtype), robot.upper.to(dtype)
    if bool(((q < lower) | (q > upper)).any()):
        raise RuntimeError(f"initial_configuration: solution {q.tolist()} violates the joint limits")
    R, p = link_pose(robot, q, "tip")
    u = rcm_t - p  # from the tip towards the RCM: the VI z axis (tip at −z)
    dist = u.norm()
    u = u / dist
    pitch = torch.atan2(u[0], u[2])
    roll = -torch.asin(u[1])
    qc = torch.stack((pitch, roll, VI_HALF - dist))
    return q, qc


def laparoscopy_closed_loop(
    params: LaparoscopyParameters = LaparoscopyParameters(),
    rcm=RCM,
    reference=REFERENCE,
    inputs: tuple[str, ...] = ("d_ee", "d_rcm", "n_q", "n_qd", "r"),
    weights: dict[str, float] | None = None,
) -> ClosedLoop:
    """The closed loop of paper Sec. VI.B: channels ``d_ee`` (8 N at the tip), ``d_rcm`` (4 N on
    the instrument at the point nearest the RCM), ``n_q`` (0.002 rad), ``n_qd`` (0.1 rad/s),
    ``r`` (0.05 m reference displacement) — a subset may be chosen with ``inputs``; output
    ``y = Q [x_ee − r_ee; e_rcm]`` with Q² = diag(1, 1, 1, 0.2, 0.2)."""
    robot = panda_with_instrument()
    structure = virtual_instrument(rcm)
    q0, qc0 = initial_configuration(robot, rcm, reference)
    tip = RobotPoint("tip")
    base = RobotPoint("tip", (0.0, 0.0, -INSTRUMENT_LENGTH))
    vi_tip = StructurePoint("vi_insert", (0.0, 0.0, -VI_HALF))
    vi_base = StructurePoint("vi_insert", (0.0, 0.0, VI_HALF))
    ee_ref, base_vi, ee_vi = Difference(tip, Reference(reference)), Difference(base, vi_base), Difference(tip, vi_tip)

    def spring(k: float, name: str):
        stiffness = PositiveParameter(k, 1.0, "N/m", name)
        if params.saturation is None:
            return LinearSpring(stiffness)
        return TanhSpring(stiffness, params.saturation)

    def damper(c: float, name: str, unit: str = "N·s/m"):
        return LinearDamper(PositiveParameter(c, DAMPING_SCALE, unit, name))

    components = {
        "ee_ref_spring": (ee_ref, LinearSpring(PositiveParameter(params.ee_ref_k, 1.0, "N/m", "EE-ref stiffness"))),
        "base_vi_spring": (base_vi, spring(params.base_vi_k, "Base-VI stiffness")),
        "ee_vi_spring": (ee_vi, spring(params.ee_vi_k, "EE-VI stiffness")),
        "ee_ref_damper": (ee_ref, damper(params.ee_ref_c, "EE-ref damping")),
        "base_vi_damper": (base_vi, damper(params.base_vi_c, "Base-VI damping")),
        "ee_vi_damper": (ee_vi, damper(params.ee_vi_c, "EE-VI damping")),
        "j1_damper": (RobotJoints(["joint1"]), damper(params.j1_c, "J1 damping", "N·m·s/rad")),
        "j4_damper": (RobotJoints(["joint4"]), damper(params.j4_c, "J4 damping", "N·m·s/rad")),
        "vi_inerter": (Difference(StructurePoint("vi_insert"), WorldPoint(rcm)), LinearInerter(params.vi_inertance)),
    }
    controller = Controller(robot, components, structure=structure)
    weights = {"d_ee": 8.0, "d_rcm": 4.0, "n_q": 0.002, "n_qd": 0.1, "r": 0.05, **(weights or {})}
    all_channels = {
        "d_ee": Channel("force", weights["d_ee"], at=RobotPoint("tip")),
        "d_rcm": Channel("force", weights["d_rcm"], at=AxisPointNearest("tip", rcm)),
        "n_q": Channel("q_noise", weights["n_q"]),
        "n_qd": Channel("qd_noise", weights["n_qd"]),
        "r": Channel("reference", weights["r"]),
    }
    unknown = sorted(set(inputs) - set(all_channels))
    if unknown:
        raise ValueError(f"laparoscopy: unknown input channels {unknown}; channels are {list(all_channels)}")
    channels = {k: all_channels[k] for k in inputs}
    outputs = {
        "tip_error": Output(ee_ref, 1.0),
        "rcm_error": Output(RCMError("tip", rcm), math.sqrt(0.2)),
    }
    tunable = [n for n in controller.parameters_by_name() if not n.startswith("vi_inerter")]
    return ClosedLoop(controller, q0, channels, outputs, qc0=qc0, tunable=tunable)
