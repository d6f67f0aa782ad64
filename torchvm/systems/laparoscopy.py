"""The laparoscopic virtual instrument on the bundled Panda (paper Sec. IV.B and VI.B–C).

Geometry and nominal parameters are the published ones (see ``shared/reference``):

* robot instrument: a payload fixed to ``link8`` (0.3 kg, com [0.1095, 0, 0.042], inertia 0.01 I);
  tip frame = link8 ∘ translate [0.225, 0, 0.019] ∘ rpy [0, π/2, 0]; the instrument axis is the
  tip frame's z axis; the instrument base point is 0.335 m back along it.
* virtual instrument (3 DOF): revolute about world-aligned y at the RCM, revolute about x,
  prismatic along the resulting z; its tip is at VI point [0, 0, −0.1675] and its base at
  [0, 0, +0.1675]; inertia 0.05 I about its centre plus a 1 kg inerter from its centre to ground.
  It is built at the world origin and placed at the RCM as the controller's structure origin, so
  every scenario may have its own RCM.
* springs and dampers EE–ref, base–VI, EE–VI; joint dampers on J1 and J4.

The starting configuration (:func:`initial_configurations`) is found by damped Gauss–Newton on
the robot: the tip at the reference and the RCM on the instrument axis (both to 1e-12 m),
starting from the Panda's "ready" pose, pulled towards it in the null space; the virtual
instrument is then placed in closed form on the robot instrument (zero spring extensions). Drawn
RCMs (:func:`draw_rcms`) continue from the nominal RCM's pose instead (:func:`branch_poses`), so
that every scenario starts in one IK branch, 0.1 rad or more inside every joint limit.

Scenario sets: :func:`table3_signals` (the seven scenarios of paper Table III) and
:func:`draw_rcms` (paper Sec. VI.C: one random RCM per scenario; the signals are sums of
sinusoids in the frequency ranges :data:`RANGES`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from ..closed_loop import Channel, ClosedLoop, Output
from ..components import (
    DAMPING_SCALE,
    LearnedOptions,
    LinearDamper,
    LinearInerter,
    LinearSpring,
    PositiveParameter,
    TanhSpring,
)
from ..controller import Controller
from ..plant import Plant
from ..coordinates import (
    AxisPointNearest,
    Difference,
    RCMError,
    Reference,
    RobotJoints,
    RobotPoint,
    StructurePoint,
    WorldPoint,
    mechanism_state,
)
from ..rigid import Inertial, Joint, RigidBodyModel, build_model, link_pose, origin_matrix, point_jacobian, read_urdf
from ..signals import Sines
from ..structures import Body, rigid_tree

__all__ = [
    "RCM",
    "REFERENCE",
    "REFERENCE_OFFSET",
    "TIP_R",
    "TIP_P",
    "READY",
    "CHANNELS",
    "WEIGHTS",
    "panda_with_instrument",
    "virtual_instrument",
    "initial_configurations",
    "initial_configuration",
    "laparoscopy_closed_loop",
    "LaparoscopyParameters",
    "table3_signals",
    "TABLE3",
    "draw_rcms",
    "branch_poses",
    "RcmDraw",
    "JOINT_MARGIN",
    "RANGES",
    "LaparoscopyConfig",
    "LEARNABLE",
    "laparoscopy_system",
]

RCM = (0.48, 0.15, 0.35)
#: The tip reference relative to the RCM at the start (paper Sec. VI.C: +100 mm in x, −100 mm in z).
REFERENCE_OFFSET = (0.1, 0.0, -0.1)
REFERENCE = tuple(r + o for r, o in zip(RCM, REFERENCE_OFFSET))  # (0.58, 0.15, 0.25)
READY = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
HALF_PI = math.pi / 2
_TIP = origin_matrix((0.225, 0.0, 0.019), (0.0, HALF_PI, 0.0))
TIP_R = torch.as_tensor(_TIP[:3, :3])
TIP_P = torch.as_tensor(_TIP[:3, 3])
INSTRUMENT_LENGTH = 0.335
VI_HALF = 0.1675
#: The input channels in the order of ``w`` and their weights W_w (paper eq. (weighting_Ww)).
CHANNELS = ("d_ee", "d_rcm", "n_q", "n_qd", "r")
WEIGHTS = {"d_ee": 8.0, "d_rcm": 4.0, "n_q": 0.002, "n_qd": 0.1, "r": 0.05}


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


def virtual_instrument() -> RigidBodyModel:
    """The 3-DOF virtual instrument with its joints at its root frame (placed at the RCM by the
    controller's structure origin)."""
    return rigid_tree(
        [
            Body("vi_pitch", "revolute", (0.0, 1.0, 0.0)),
            Body("vi_roll", "revolute", (1.0, 0.0, 0.0), parent="vi_pitch"),
            Body("vi_insert", "prismatic", (0.0, 0.0, 1.0), parent="vi_roll", inertia=0.05),
        ],
        name="virtual instrument",
    )


@dataclass(frozen=True)
class LaparoscopyParameters:
    """Nominal physical values (paper Table II, initial column: θ = 6.91, i.e. stiffness 1000 N/m
    and damping exp(6.91)/100 ≈ 10 N·s/m)."""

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


def _as_rows(x, name: str) -> Tensor:
    t = torch.as_tensor(x, dtype=torch.float64)
    if t.shape[-1:] != (3,) or t.ndim > 2 or not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: must be a finite (3,) or (B, 3) position, got {t.tolist()}")
    return t.reshape(-1, 3)


def initial_configurations(
    robot: RigidBodyModel,
    rcm,
    reference,
    start=READY,
    iterations: int = 300,
    tol: float = 1e-12,
    margin: float = 0.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Robot ``q`` (B, 7) with the instrument tip at ``reference`` and the RCM on its axis, and the
    virtual-instrument ``q_c`` (B, 3) placed on the instrument (zero spring extensions), for every
    row of ``rcm`` and ``reference`` ((3,) or (B, 3) each), solved from ``start`` ((7,) or (B, 7))
    and pulled towards it in the null space; and ``ok`` (B,): whether the row's solve converged to
    ``tol`` (m) with every joint at least ``margin`` (rad) inside its limits (rows that did not are
    infeasible)."""
    dtype = torch.float64
    rcm_t, ref_t = _as_rows(rcm, "rcm"), _as_rows(reference, "reference")
    B = max(rcm_t.shape[0], ref_t.shape[0])
    rcm_t, ref_t = rcm_t.expand(B, 3), ref_t.expand(B, 3)
    q0 = torch.as_tensor(start, dtype=dtype).expand(B, 7)
    q = q0.clone()
    rcm_err = RCMError("tip", rcm_t if B > 1 else rcm_t[0])
    done = torch.zeros(B, dtype=torch.bool)
    eye5, eye7 = torch.eye(5, dtype=dtype), torch.eye(7, dtype=dtype)
    for _ in range(iterations):
        s = mechanism_state(robot, q, torch.zeros_like(q))
        value = rcm_err.evaluate(s)
        e = torch.cat((link_pose(robot, s.kin, "tip")[1] - ref_t, value.z.expand(B, 2)), -1)
        done = done | (e.norm(dim=-1) < tol)
        if bool(done.all()):
            break
        J = torch.cat((point_jacobian(robot, s.kin, "tip")[:, :3], value.J_r.expand(B, 2, 7)), -2)
        # damped least-squares step on the task (at most 0.2 rad), plus a null-space pull towards
        # the start pose; converged rows stay where they are
        step = (J.transpose(-1, -2) @ torch.linalg.solve(J @ J.transpose(-1, -2) + 1e-6 * eye5, e.unsqueeze(-1))).squeeze(-1)
        step = step * (0.2 / step.norm(dim=-1, keepdim=True)).clamp(max=1.0)
        null = eye7 - torch.linalg.pinv(J) @ J
        update = -step + 0.1 * (null @ (q0 - q).unsqueeze(-1)).squeeze(-1)
        q = torch.where(done[:, None], q, q + update)
    inside = ((q >= robot.lower.to(dtype) + margin) & (q <= robot.upper.to(dtype) - margin)).all(-1)
    ok = done & inside
    p = link_pose(robot, q, "tip")[1]
    u = rcm_t - p  # from the tip towards the RCM: the VI z axis (tip at −z)
    dist = u.norm(dim=-1)
    u = u / dist[:, None]
    qc = torch.stack((torch.atan2(u[:, 0], u[:, 2]), -torch.asin(u[:, 1]), VI_HALF - dist), -1)
    return q, qc, ok


def initial_configuration(robot: RigidBodyModel, rcm=RCM, reference=REFERENCE, start=READY) -> tuple[Tensor, Tensor]:
    """:func:`initial_configurations` for one RCM: ``(q (7,), q_c (3,))``; raises ``ValueError``
    if no start pose reaches the reference with the RCM on the instrument axis."""
    q, qc, ok = initial_configurations(robot, rcm, reference, start)
    if not bool(ok[0]):
        raise ValueError(f"laparoscopy: no robot pose puts the tip at {list(reference)} with the RCM {list(rcm)} on the "
                         f"instrument axis inside the joint limits (best q = {q[0].tolist()})")
    return q[0], qc[0]


def laparoscopy_closed_loop(
    params: LaparoscopyParameters = LaparoscopyParameters(),
    rcm=RCM,
    reference=None,
    inputs: Sequence[str] = CHANNELS,
    weights: Mapping[str, float] | None = None,
    start: tuple[Tensor, Tensor] | None = None,
    learned: Mapping[str, LearnedOptions] | None = None,
    plant: Plant | None = None,
    compensation: str = "identified",
) -> ClosedLoop:
    """The closed loop of paper Sec. VI.B: channels ``d_ee`` (8 N at the tip), ``d_rcm`` (4 N on
    the instrument at the point nearest the RCM), ``n_q`` (0.002 rad), ``n_qd`` (0.1 rad/s),
    ``r`` (0.05 m reference displacement) — a subset may be chosen with ``inputs`` and the weights
    changed with ``weights``; output ``y = Q [x_ee − r_ee; e_rcm]`` with Q² = diag(1, 1, 1, 0.2, 0.2).

    ``rcm`` (3,) or one row per scenario (B, 3); ``reference`` the tip reference at the start
    (default: ``rcm + REFERENCE_OFFSET``); ``start`` the start poses ``(q, q_c)`` if already solved
    (:func:`initial_configurations`). ``learned``: ``{component: options}`` puts a learned element
    (:class:`~torchvm.components.LearnedSpring` / :class:`~torchvm.components.LearnedDamper`, whose
    linear part has the parameter's value) in place of a spring or damper (:data:`LEARNABLE`).
    ``plant``: the robot as it moves (an identified :class:`~torchvm.plant.Plant` on the
    :func:`panda_with_instrument` kinematics, its payload the instrument), with ``compensation``
    saying which model the controller's gravity compensation uses: ``"identified"`` (the plant's
    bodies and payload) or ``"nominal"`` (the bundled Panda and the paper's instrument). Raises
    ``ValueError`` naming the field for an unknown channel or component, a negative or non-finite
    weight, or an RCM no start pose can reach.
    """
    unknown = [c for c in inputs if c not in CHANNELS]
    if unknown:
        raise ValueError(f"laparoscopy.inputs: unknown channels {unknown} (channels: {', '.join(CHANNELS)})")
    weights = {**WEIGHTS, **(weights or {})}
    for name, w in weights.items():
        if name not in CHANNELS:
            raise ValueError(f"laparoscopy.weights.{name}: unknown channel (channels: {', '.join(CHANNELS)})")
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
            raise ValueError(f"laparoscopy.weights.{name}: must be a finite number >= 0, got {w!r}")
    rcm_t = _as_rows(rcm, "laparoscopy.rcm")
    ref_t = rcm_t + torch.tensor(REFERENCE_OFFSET, dtype=torch.float64) if reference is None else _as_rows(reference, "laparoscopy.reference")
    if rcm_t.shape[0] != ref_t.shape[0] and 1 not in (rcm_t.shape[0], ref_t.shape[0]):
        raise ValueError(f"laparoscopy: {rcm_t.shape[0]} RCMs but {ref_t.shape[0]} references")
    if compensation not in COMPENSATIONS:
        raise ValueError(f"laparoscopy.compensation: must be one of {', '.join(COMPENSATIONS)}, got {compensation!r}")
    robot = panda_with_instrument()
    if plant is not None and compensation == "identified":
        robot = plant.model(payload=True)
    if start is None:
        q0, qc0, ok = initial_configurations(robot, rcm_t, ref_t)
        if not bool(ok.all()):
            b = int((~ok).nonzero()[0])
            raise ValueError(f"laparoscopy.rcm: no robot pose puts the tip at {ref_t[min(b, len(ref_t) - 1)].tolist()} with the "
                             f"RCM {rcm_t[min(b, len(rcm_t) - 1)].tolist()} on the instrument axis inside the joint limits")
    else:
        q0, qc0 = start
    per_scenario = max(rcm_t.shape[0], ref_t.shape[0]) > 1
    here = (lambda t: t.expand(max(rcm_t.shape[0], ref_t.shape[0]), 3)) if per_scenario else (lambda t: t[0])  # noqa: E731
    rcm_v, ref_v = here(rcm_t), here(ref_t)
    if not per_scenario:
        q0, qc0 = q0.reshape(-1, 7)[0], qc0.reshape(-1, 3)[0]

    tip = RobotPoint("tip")
    base = RobotPoint("tip", (0.0, 0.0, -INSTRUMENT_LENGTH))
    vi_tip = StructurePoint("vi_insert", (0.0, 0.0, -VI_HALF))
    vi_base = StructurePoint("vi_insert", (0.0, 0.0, VI_HALF))
    ee_ref, base_vi, ee_vi = Difference(tip, Reference(ref_v)), Difference(base, vi_base), Difference(tip, vi_tip)

    learned = dict(learned or {})
    unknown = sorted(set(learned) - set(LEARNABLE))
    if unknown:
        raise ValueError(f"laparoscopy.learned.{unknown[0]}: not a learnable component (learnable: {', '.join(LEARNABLE)})")

    def spring(component: str, k: float, name: str, saturating: bool = True):
        stiffness = PositiveParameter(k, 1.0, "N/m", name)
        if component in learned:
            return learned[component].spring(stiffness, 3, f"{name.removesuffix(' stiffness')} spring network")
        if params.saturation is None or not saturating:
            return LinearSpring(stiffness)
        return TanhSpring(stiffness, params.saturation)

    def damper(component: str, c: float, name: str, unit: str = "N·s/m", dim: int = 3):
        damping = PositiveParameter(c, DAMPING_SCALE, unit, name)
        if component in learned:
            return learned[component].damper(damping, dim, f"{name.removesuffix(' damping')} damper network")
        return LinearDamper(damping)

    components = {
        "ee_ref_spring": (ee_ref, spring("ee_ref_spring", params.ee_ref_k, "EE-ref stiffness", saturating=False)),
        "base_vi_spring": (base_vi, spring("base_vi_spring", params.base_vi_k, "Base-VI stiffness")),
        "ee_vi_spring": (ee_vi, spring("ee_vi_spring", params.ee_vi_k, "EE-VI stiffness")),
        "ee_ref_damper": (ee_ref, damper("ee_ref_damper", params.ee_ref_c, "EE-ref damping")),
        "base_vi_damper": (base_vi, damper("base_vi_damper", params.base_vi_c, "Base-VI damping")),
        "ee_vi_damper": (ee_vi, damper("ee_vi_damper", params.ee_vi_c, "EE-VI damping")),
        "j1_damper": (RobotJoints(["joint1"]), damper("j1_damper", params.j1_c, "J1 damping", "N·m·s/rad", 1)),
        "j4_damper": (RobotJoints(["joint4"]), damper("j4_damper", params.j4_c, "J4 damping", "N·m·s/rad", 1)),
        "vi_inerter": (Difference(StructurePoint("vi_insert"), WorldPoint(rcm_v)), LinearInerter(params.vi_inertance)),
    }
    controller = Controller(robot, components, structure=virtual_instrument(), structure_origin=rcm_v)
    all_channels = {
        "d_ee": Channel("force", weights["d_ee"], at=RobotPoint("tip")),
        "d_rcm": Channel("force", weights["d_rcm"], at=AxisPointNearest("tip", rcm_v)),
        "n_q": Channel("q_noise", weights["n_q"]),
        "n_qd": Channel("qd_noise", weights["n_qd"]),
        "r": Channel("reference", weights["r"]),
    }
    channels = {k: all_channels[k] for k in CHANNELS if k in inputs}
    outputs = {
        "tip_error": Output(ee_ref, 1.0),
        "rcm_error": Output(RCMError("tip", rcm_v), math.sqrt(0.2)),
    }
    tunable = [n for n in controller.parameters_by_name() if not n.startswith("vi_inerter")]
    return ClosedLoop(controller, q0, channels, outputs, qc0=qc0, tunable=tunable, plant=plant)


#: Which model the controller's gravity compensation uses on an identified plant.
COMPENSATIONS = ("identified", "nominal")


#: The springs and dampers a learned element may replace, and the field of
#: :class:`LaparoscopyParameters` holding each one's value (``initial``).
LEARNABLE = {"ee_ref_spring": "ee_ref_k", "base_vi_spring": "base_vi_k", "ee_vi_spring": "ee_vi_k",
             "ee_ref_damper": "ee_ref_c", "base_vi_damper": "base_vi_c", "ee_vi_damper": "ee_vi_c",
             "j1_damper": "j1_c", "j4_damper": "j4_c"}
#: ``initial`` keys: the tuned parameters' names.
_INITIAL = {f"{name}.{'stiffness' if name.endswith('spring') else 'damping'}": field for name, field in LEARNABLE.items()}

# --------------------------------------------------------------------------------- scenarios

#: Paper Table III: which of noise n, disturbance d and reference r each scenario contains.
TABLE3 = ((True, False, False), (False, True, False), (True, True, False), (False, False, True),
          (True, False, True), (False, True, True), (True, True, True))


def table3_signals(channels: Mapping[str, slice], n_w: int, dtype: torch.dtype = torch.float64) -> Sines:
    """The seven scenarios of paper Table III for a closed loop with these ``channels``:
    ``n_q = n_q̇ = [1…1]ᵀ sin(50 t)/√7``, ``d_ee = d_rcm = [1 1 1]ᵀ sin(2 t)/√3``,
    ``r = [1 0 0]ᵀ sin(3 t)/√3`` (raw inputs w; the loop applies W_w). A signal whose channel
    the loop lacks is left out."""
    terms = {  # group: [(channel, direction, frequency)]
        "n": [("n_q", [1.0] * 7, 50.0), ("n_qd", [1.0] * 7, 50.0)],
        "d": [("d_ee", [1.0] * 3, 2.0), ("d_rcm", [1.0] * 3, 2.0)],
        "r": [("r", [1.0, 0.0, 0.0], 3.0)],
    }
    scale = {"n": 1 / math.sqrt(7), "d": 1 / math.sqrt(3), "r": 1 / math.sqrt(3)}
    freqs = sorted({f for group in terms.values() for _, _, f in group})
    amplitude = torch.zeros(len(TABLE3), len(freqs), n_w, dtype=dtype)
    for s, present in enumerate(TABLE3):
        for group, on in zip("ndr", present):
            for channel, direction, f in terms[group] if on else ():
                if channel in channels:
                    amplitude[s, freqs.index(f), channels[channel]] = torch.tensor(direction, dtype=dtype) * scale[group]
    frequency = torch.tensor(freqs, dtype=dtype).expand(len(TABLE3), -1).clone()
    return Sines(amplitude, frequency, torch.zeros_like(frequency))


@dataclass(frozen=True)
class RcmDraw:
    """RCMs of paper Sec. VI.C: ``rcm`` (B, 3) drawn around the nominal RCM, the start poses
    ``q0`` (B, 7) and ``qc0`` (B, 3) solved for each, and ``redrawn``: how many draws were rejected
    (no start pose in the nominal pose's IK branch with the joint margin reached them)."""

    rcm: Tensor
    q0: Tensor
    qc0: Tensor
    redrawn: int


#: Frequency ranges of paper Table IV [rad/s] (noise, disturbances, reference).
RANGES = {"n_q": (25.0, 100.0), "n_qd": (25.0, 100.0), "d_ee": (0.0, 5.0), "d_rcm": (0.0, 5.0), "r": (0.0, 5.0)}
#: Every drawn start pose keeps this much room to each joint limit [rad].
JOINT_MARGIN = 0.1
#: ... and stays this close to the nominal start pose in every joint [rad] (one IK branch: a pose
#: of another branch differs by 3.8–4 rad).
BRANCH_RADIUS = 1.5
#: Continuation steps from the nominal RCM to a drawn one.
CONTINUATION = 4


def branch_poses(robot: RigidBodyModel, rcm: Tensor, nominal=RCM) -> tuple[Tensor, Tensor, Tensor]:
    """Start poses ``(q0 (B, 7), qc0 (B, 3), ok (B,))`` for the RCMs ``rcm`` (B, 3), each continued
    from the nominal RCM's pose in :data:`CONTINUATION` steps (the RCM and the tip reference moved a
    fraction of the way each time, solved from the previous pose), so that every pose lies in the
    nominal pose's IK branch; ``ok`` also asks for :data:`JOINT_MARGIN` to every joint limit and at
    most :data:`BRANCH_RADIUS` from the nominal pose in every joint."""
    offset = torch.tensor(REFERENCE_OFFSET, dtype=torch.float64)
    centre = _as_rows(nominal, "laparoscopy.rcm")[0]
    q_nom, _, ok_nom = initial_configurations(robot, centre, centre + offset, margin=JOINT_MARGIN)
    if not bool(ok_nom[0]):
        raise ValueError(f"laparoscopy.rcm: the nominal RCM {centre.tolist()} has no start pose {JOINT_MARGIN} rad "
                         "inside the joint limits")
    q = q_nom.expand(rcm.shape[0], 7).clone()
    ok = torch.ones(rcm.shape[0], dtype=torch.bool)
    for k in range(1, CONTINUATION + 1):
        here = centre + (k / CONTINUATION) * (rcm - centre)
        q, qc, converged = initial_configurations(robot, here, here + offset, start=q, margin=JOINT_MARGIN)
        ok &= converged
    ok &= ((q - q_nom).abs() <= BRANCH_RADIUS).all(-1)
    return q, qc, ok


def draw_rcms(count: int, rcm_std: float = 0.05, seed: int = 0, nominal=RCM, rounds: int = 20) -> RcmDraw:
    """``count`` RCMs from a Gaussian around ``nominal`` (std ``rcm_std`` m per axis), each with
    its tip reference at RCM + (0.1, 0, −0.1) m and its start pose (:func:`branch_poses`: one IK
    branch, with a margin to the joint limits); a draw without such a pose is redrawn (and
    counted), at most ``rounds`` times."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"scenarios.count: must be an integer >= 1, got {count!r}")
    if not (math.isfinite(rcm_std) and rcm_std >= 0):
        raise ValueError(f"laparoscopy.rcm_std: must be a finite number >= 0, got {rcm_std!r}")
    g = torch.Generator().manual_seed(seed)
    robot = panda_with_instrument()
    centre = _as_rows(nominal, "laparoscopy.rcm")[0]
    rcm = centre + rcm_std * torch.randn(count, 3, generator=g, dtype=torch.float64)
    q0, qc0, ok = branch_poses(robot, rcm, nominal)
    redrawn = 0
    for _ in range(rounds):
        bad = (~ok).nonzero().flatten()
        if not len(bad):
            break
        redrawn += len(bad)
        rcm[bad] = centre + rcm_std * torch.randn(len(bad), 3, generator=g, dtype=torch.float64)
        q0[bad], qc0[bad], ok[bad] = branch_poses(robot, rcm[bad], nominal)
    if not bool(ok.all()):
        raise ValueError(f"laparoscopy.rcm_std: {int((~ok).sum())} RCM draws stayed unreachable after {rounds} redraws")
    return RcmDraw(rcm, q0, qc0, redrawn)


# ------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class LaparoscopyConfig:
    """The options of ``system=laparoscopy`` (``configs/system/laparoscopy.yaml``).

    Attributes:
        rcm: the (nominal) remote centre of motion [m].
        rcm_std: 0 for one RCM; > 0 draws one RCM per scenario from a Gaussian around ``rcm`` with
            this standard deviation per axis (paper Sec. VI.C; unreachable draws are redrawn).
        reference_offset: the tip reference at the start, relative to the RCM [m].
        saturation: tanh-saturating robot–VI springs at this force [N] (``None``: linear).
        inputs: the input channels (a subset of ``d_ee, d_rcm, n_q, n_qd, r``).
        weights: W_w per channel (default the paper's: 8, 4, 0.002, 0.1, 0.05).
        stiffness, damping: initial values of the three springs [N/m] and of the five dampers
            [N·s/m, N·m·s/rad] (paper: θ = 6.91, i.e. 1000 and 10).
        initial: initial values of single parameters by name (e.g. ``{ee_ref_spring.stiffness: 3000}``),
            over ``stiffness`` / ``damping`` (e.g. to start from another run's tuned point).
        learned: ``{component: options}``: learned elements in place of these springs or dampers
            (:data:`LEARNABLE`; options: :class:`~torchvm.components.LearnedOptions`), with the
            component's value as their linear part.
        plant: an identified plant folder (``python -m torchvm.identify``: ``plant.json`` and
            ``robot.urdf``): the robot as it moves (bodies, payload, friction, armature, actuator),
            or ``None`` (the nominal Panda with the paper's instrument, ideal actuators).
        compensation: the model of the controller's gravity compensation on such a plant:
            ``"identified"`` (the plant's) or ``"nominal"`` (:data:`COMPENSATIONS`).
    """

    rcm: tuple[float, float, float] = RCM
    rcm_std: float = 0.0
    reference_offset: tuple[float, float, float] = REFERENCE_OFFSET
    saturation: float | None = None
    inputs: tuple[str, ...] = CHANNELS
    weights: Mapping[str, float] = None  # type: ignore[assignment]
    stiffness: float = 1000.0
    damping: float = 10.0
    initial: Mapping[str, float] = None  # type: ignore[assignment]
    learned: Mapping[str, Mapping] = None  # type: ignore[assignment]
    plant: str | None = None
    compensation: str = "identified"

    def __post_init__(self) -> None:
        if self.plant is not None and (not isinstance(self.plant, str) or not self.plant):
            raise ValueError(f"laparoscopy.plant: must be the path of an identified plant folder, got {self.plant!r}")
        if self.compensation not in COMPENSATIONS:
            raise ValueError(f"laparoscopy.compensation: must be one of {', '.join(COMPENSATIONS)}, got {self.compensation!r}")
        for name in ("rcm", "reference_offset"):
            v = getattr(self, name)
            if len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
                raise ValueError(f"laparoscopy.{name}: must be 3 finite numbers, got {list(v)}")
        for name in ("stiffness", "damping"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"laparoscopy.{name}: must be a finite number > 0, got {v!r}")
        if self.saturation is not None and not self.saturation > 0:
            raise ValueError(f"laparoscopy.saturation: must be > 0 or null, got {self.saturation!r}")
        unknown = [c for c in self.inputs if c not in CHANNELS]
        if unknown:
            raise ValueError(f"laparoscopy.inputs: unknown channels {unknown} (channels: {', '.join(CHANNELS)})")
        for name, v in (self.initial or {}).items():
            if name not in _INITIAL:
                raise ValueError(f"laparoscopy.initial.{name}: unknown parameter (parameters: {', '.join(_INITIAL)})")
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"laparoscopy.initial.{name}: must be a finite number > 0, got {v!r}")
        if self.learned is not None and not isinstance(self.learned, Mapping):
            raise ValueError(f"laparoscopy.learned: must be a mapping {{component: options}}, got {self.learned!r}")
        for name, options in (self.learned or {}).items():
            if name not in LEARNABLE:
                raise ValueError(f"laparoscopy.learned.{name}: not a learnable component (learnable: {', '.join(LEARNABLE)})")
            LearnedOptions.parse(f"laparoscopy.learned.{name}", options)

    def parameters(self) -> LaparoscopyParameters:
        """The initial physical values: ``stiffness`` / ``damping``, then ``initial``."""
        k, c = self.stiffness, self.damping
        base = LaparoscopyParameters(k, k, k, c, c, c, c, c, saturation=self.saturation)
        return replace(base, **{_INITIAL[name]: float(v) for name, v in (self.initial or {}).items()})

    def learned_options(self) -> dict[str, LearnedOptions]:
        return {name: LearnedOptions.parse(f"laparoscopy.learned.{name}", o) for name, o in (self.learned or {}).items()}


def _dotted(values: Mapping, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}``."""
    out = {}
    for k, v in values.items():
        if isinstance(v, Mapping):
            out.update(_dotted(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def laparoscopy_system(scenario_count: int | None = None, seed: int = 0, **options) -> ClosedLoop:
    """The ``system=laparoscopy`` factory (see :class:`LaparoscopyConfig` for ``options``); with
    ``rcm_std > 0`` it draws ``scenario_count`` RCMs from ``seed``. The loop's ``build_info``
    records how many RCM draws were redrawn."""
    unknown = sorted(set(options) - {f for f in LaparoscopyConfig.__dataclass_fields__})
    if unknown:
        raise ValueError(f"laparoscopy.{unknown[0]}: unknown option (options: {', '.join(LaparoscopyConfig.__dataclass_fields__)})")
    if isinstance(options.get("initial"), Mapping):  # a command line override nests the dotted names
        options = {**options, "initial": _dotted(options["initial"])}
    cfg = LaparoscopyConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in options.items()})
    params, learned = cfg.parameters(), cfg.learned_options()
    offset = torch.tensor(cfg.reference_offset, dtype=torch.float64)
    plant, plant_info = _identified(cfg.plant)
    model = {"plant": plant, "compensation": cfg.compensation}
    if cfg.rcm_std > 0:
        if scenario_count is None:
            raise ValueError("laparoscopy.rcm_std: one RCM per scenario needs the scenario count")
        draw = draw_rcms(scenario_count, cfg.rcm_std, seed, cfg.rcm)
        loop = laparoscopy_closed_loop(params, draw.rcm, draw.rcm + offset, cfg.inputs, cfg.weights,
                                       start=(draw.q0, draw.qc0), learned=learned, **model)
        loop.build_info = {"rcm_draws_rejected": draw.redrawn, "rcm": draw.rcm.tolist(), **plant_info}
        return loop
    rcm = torch.tensor(cfg.rcm, dtype=torch.float64)
    loop = laparoscopy_closed_loop(params, rcm, rcm + offset, cfg.inputs, cfg.weights, learned=learned, **model)
    loop.build_info = dict(plant_info)
    return loop


def _identified(folder: str | None) -> tuple[Plant | None, dict]:
    """The identified plant of ``folder`` on the instrument's kinematics, and what to record of it
    (its path and the SHA-256 of its ``plant.json``)."""
    if folder is None:
        return None, {}
    import hashlib
    from pathlib import Path

    from ..identify.files import PLANT_FILE, PlantFileError, load_plant

    try:
        plant, _ = load_plant(folder, panda_with_instrument())
    except (FileNotFoundError, PlantFileError) as exc:
        raise ValueError(f"laparoscopy.plant: {exc}") from None
    if plant.payload is None or plant.flange != "link8":
        raise ValueError(f"laparoscopy.plant: {folder} has no payload on link8 (the instrument): identify it with the "
                         "instrument's logs (payload on link8)")
    digest = hashlib.sha256((Path(folder) / PLANT_FILE).read_bytes()).hexdigest()
    return plant, {"plant": {"path": str(folder), "sha256": digest}}
