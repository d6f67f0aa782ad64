"""From a tuned run to torques on a robot: :class:`RobotInterface` and :class:`ControllerRuntime`.

A runtime is built from a run folder (or its ``tuned_params.json``): the system is rebuilt from the
configuration the file records, the tuned parameters are loaded into it, and its controller — the
virtual structure and the components — is what runs. At a fixed rate (default 1 kHz)
:meth:`ControllerRuntime.step` takes a measured ``(q, q̇)`` and returns the joint torques; between
steps the runtime integrates the virtual structure's state itself.

**The robot interface** (:class:`RobotInterface`) says what the robot does with the torque it is
sent, and is chosen explicitly at every target — there is no default:

* ``gravity="controller"``: the robot applies the torque as sent (simulators, MuJoCo), so the
  controller adds the gravity compensation of its robot model;
* ``gravity="robot"``: the robot adds its own gravity (and friction) compensation, as libfranka
  does (``τ_c = τ_d + τ_f + τ_g``) and franka_ros2's effort interface expects ("desired torques
  without gravity"): the controller leaves it out (``u_vm``, the virtual mechanism's torque);
* ``torque_rate_limit``: the largest ``|dτ/dt|`` per joint the robot accepts [N·m/s] (libfranka
  refuses more than 1000), or ``None``;
* ``effort``: the robot's own torque limits (the runtime clamps to the smaller of these and the
  URDF's), and ``model``: the bundled robot whose kinematic chain the target drives.

:data:`TARGETS` holds the named presets: ``"simulator"`` (gravity by the controller, no rate
limit) and ``"franka"`` (a Panda through libfranka: gravity by the robot, 1000 N·m/s, 87 N·m on
joints 1–4 and 12 N·m on 5–7, 1 kHz).

Integration of the virtual structure: semi-implicit (symplectic) Euler, velocity first from the
forces at the current state, then position with the new velocity. It is the explicit scheme that
keeps a mechanism of springs and inertias passive at a fixed rate: it conserves a modified energy
(within O(dt) of the true one) instead of pumping energy in like explicit Euler, it is stable for
ω·dt < 2 (the stiffest virtual mode of the tuned laparoscopy controller has ω ≈ 80 rad/s, so
ω·dt ≈ 0.08 at 1 kHz), and the virtual dampers only remove energy from it. The measurement noise
channels of tuning are not used; a reference displacement can be passed to each step.

**Each step**, in this order (the exported C step, :mod:`torchvm.export`, does the same):
non-finite measurements or references are a fault; the controller gives the torque, the next
structure state and the stored energy (springs + the structure's kinetic energy) at the measured
state; a non-finite result is a fault, and so is a stored energy above ``max_energy``; the torque is
clamped to the effort limits, then to ``previous ± torque_rate_limit · dt``. A fault raises
:class:`ControllerFault` (its ``code`` is the C step's fault code, :data:`FAULTS`), leaves the
state as it was and keeps :meth:`hold` (the last torque sent) for the caller to send or to stop
on. :meth:`reset` refuses to start above ``max_energy``.

The hot path is a kernel compiled from the same controller code (:mod:`torchvm.codegen`), fed
with preallocated NumPy buffers; ``compiled=False`` runs the eager PyTorch step instead, and so
does a runtime where no kernel can be built (said in one line: no C++ compiler, an unusable kernel
cache) or whose states are not on the CPU.
"""

from __future__ import annotations

import ctypes
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .closed_loop import ClosedLoop
from .codegen.build import BuildError, notice
from .codegen.expr import Unsupported
from .codegen.rows import RowTrace, compile_rows, trace_rows
from .controller import Controller
from .coordinates import mechanism_state
from .errors import RunFileError
from .rigid.dynamics import forward_dynamics, kinetic_energy
from .system import scenario_buffers, select_scenarios

__all__ = ["ControllerRuntime", "ControllerFault", "RobotInterface", "TARGETS", "FAULTS", "robot_interface",
           "load_system"]

#: Fault codes of a control step (the exported C step returns them; 0 is no fault).
FAULTS = {
    "ok": 0,
    "nonfinite_input": 1,   # a measured position or velocity, or the reference, is NaN or infinite
    "nonfinite_output": 2,  # the controller's torque or structure state would be NaN or infinite
    "energy": 3,            # the stored energy exceeds max_energy
    "state_size": 4,        # the caller's state has the wrong number of joints
    "not_reset": 5,         # a step before reset (or a state struct that was never reset)
    "work_size": 6,         # the work buffer given to the C step is missing or too small
}


class ControllerFault(RuntimeError):
    """A control step refused to produce a torque: ``code`` (see :data:`FAULTS`) and ``name``."""

    def __init__(self, name: str, message: str):
        super().__init__(f"{name}: {message}")
        self.name, self.code = name, FAULTS[name]


@dataclass(frozen=True)
class RobotInterface:
    """What the robot does with the torque it is sent (see the module docstring).

    Args:
        gravity: ``"controller"`` (the controller adds gravity compensation) or ``"robot"`` (the
            robot adds its own; the controller must not).
        torque_rate_limit: largest ``|dτ/dt|`` per joint [N·m/s], or ``None`` (no limit).
        rate: control rate [Hz].
        effort: the robot's own torque limits (n,) [N·m], or ``None`` (the URDF's only).
        model: name of the bundled robot (``torchvm.rigid.load_robot``) whose kinematic chain the
            target drives, or ``None`` (any robot).
        name: a label (the presets' names).
    """

    gravity: str
    torque_rate_limit: float | None = None
    rate: float = 1000.0
    effort: tuple[float, ...] | None = None
    model: str | None = None
    name: str = "custom"

    def __post_init__(self):
        if self.gravity not in ("controller", "robot"):
            raise ValueError(f"gravity: must be 'controller' (the controller compensates gravity: simulators) or "
                             f"'robot' (the robot does: libfranka, franka_ros2), got {self.gravity!r}")
        if not (isinstance(self.rate, (int, float)) and math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"rate: must be a finite number > 0 [Hz], got {self.rate!r}")
        limit = self.torque_rate_limit
        if limit is not None and not (isinstance(limit, (int, float)) and math.isfinite(limit) and limit > 0):
            raise ValueError(f"torque_rate_limit: must be a finite number > 0 [N·m/s] or None, got {limit!r}")
        if self.effort is not None and not all(math.isfinite(e) and e > 0 for e in self.effort):
            raise ValueError(f"effort: must be finite torque limits > 0 [N·m], got {self.effort!r}")

    def check(self, robot) -> None:
        """Raise ``ValueError`` if this target cannot drive ``robot`` (another number of joints, or
        another kinematic chain than the bundled ``model``)."""
        if self.effort is not None and len(self.effort) != robot.nq:
            raise ValueError(f"target {self.name!r} drives {len(self.effort)} joints; the controller's robot "
                             f"{robot.name!r} has {robot.nq}")
        if self.model is not None:
            _check_chain(robot, self.model, self.name)


def _check_chain(robot, model: str, target: str) -> None:
    """``robot``'s moving bodies move as those of the bundled ``model`` (same joints, frames and
    axes; payloads and fixed links may differ)."""
    from .rigid import body_kinematics, load_robot

    reference = load_robot(model)
    if robot.nq != reference.nq:
        raise ValueError(f"target {target!r} drives a {model} ({reference.nq} joints); the run's robot "
                         f"{robot.name!r} has {robot.nq} joints")
    q = torch.linspace(-1.0, 1.0, 3 * robot.nq, dtype=torch.float64).reshape(3, robot.nq)
    a, b = body_kinematics(robot, q.to(robot.mass)), body_kinematics(reference, q.to(reference.mass))
    gap = max(float((a.p - b.p).abs().max()), float((a.R - b.R).abs().max()))
    if not gap < 1e-9:
        raise ValueError(f"target {target!r} drives a {model}; the run's robot {robot.name!r} has another kinematic "
                         f"chain (its joint frames differ by {gap:.3g})")


#: The named targets.
TARGETS = {
    "simulator": RobotInterface("controller", None, name="simulator"),
    "franka": RobotInterface("robot", 1000.0, 1000.0, (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0), "panda", "franka"),
}


def robot_interface(target: "str | RobotInterface | None") -> RobotInterface:
    """The :class:`RobotInterface` of ``target`` (a name in :data:`TARGETS`, or an interface).
    ``None`` raises: the gravity setting must be chosen, since sending a simulator's torques to a
    Franka commands gravity twice."""
    if isinstance(target, RobotInterface):
        return target
    if target is None:
        raise ValueError("target: required — name the robot interface: 'simulator' (the controller compensates "
                         "gravity), 'franka' (libfranka adds its own gravity compensation; 1000 N·m/s torque rate), or "
                         "a RobotInterface(gravity='controller'|'robot', torque_rate_limit=...)")
    if target not in TARGETS:
        raise ValueError(f"target: unknown target {target!r}; targets are {sorted(TARGETS)} (or a RobotInterface)")
    return TARGETS[target]


def _one_line(exc: BaseException, limit: int = 400) -> str:
    """An exception's message on one line (its first), at most ``limit`` characters."""
    lines = str(exc).strip().splitlines() or [type(exc).__name__]
    return lines[0][:limit] + ("…" if len(lines[0]) > limit or len(lines) > 1 else "")


def load_system(path: str | Path, system_name: str | None = None, *, trust_code: bool = False):
    """The closed loop of a run, rebuilt from its recorded configuration, with the tuned
    parameters loaded: ``(system, document)``. ``path`` is a run folder or a ``tuned_params.json``;
    the file is read once (:func:`torchvm.io.read_run`).

    A run file is data: its ``config.system`` may name a registered system only (a built-in or an
    installed ``torchvm.systems`` entry point). A dotted path ``package.module:function`` there is
    imported only with ``trust_code=True``; without it the load is refused, naming the opt-in, and
    nothing is imported or called (:mod:`torchvm.registry`).

    Raises ``FileNotFoundError`` or :class:`~torchvm.errors.RunFileError` (a ``ValueError``) naming
    the file and the field at fault (a file of another system than ``system_name``, a missing or
    non-finite parameter, an unregistered factory, ...), :class:`~torchvm.errors.WeightFileError`."""
    from .config import ConfigError, build_system, recorded_system
    from .io import load_parameters, read_run

    def refused(exc: ConfigError) -> RunFileError:  # "field: message" -> "FILE: key 'config.field': message"
        field, _, message = _one_line(exc).partition(": ")
        return RunFileError(f"{file}: key '{'config' if field == 'config' else 'config.' + field}': {message}")

    file, doc = read_run(path)
    try:
        system_config, count, seed = recorded_system(doc.get("config"), trusted=trust_code)
    except ConfigError as exc:
        raise refused(exc) from None
    if system_name is not None and doc["config"]["system"]["name"] != system_name:
        raise RunFileError(f"{file}: key 'config.system.name' is {doc['config']['system']['name']!r}, "
                           f"expected a run of {system_name!r}")
    try:
        system = build_system(system_config, count, seed)
    except ConfigError as exc:
        raise refused(exc) from None
    except Exception as exc:  # noqa: BLE001 - a factory failing on the file's parameters is a bad file
        raise RunFileError(f"{file}: key 'config.system': {system_config.name!r} cannot be built from the recorded "
                           f"parameters ({type(exc).__name__}: {_one_line(exc)})") from None
    load_parameters(file, doc, system)
    return system, doc


class ControllerRuntime:
    """A tuned virtual-model controller running at a fixed rate on a robot (see the module docstring).

    Args:
        controller: the :class:`~torchvm.controller.Controller` (its robot is the plant).
        target: the robot interface, a name in :data:`TARGETS` or a :class:`RobotInterface`
            (required: there is no default gravity setting).
        qc0, qcd0: the virtual structure's initial state (n_c,) (default: zero).
        max_energy: largest stored energy [J] (springs + virtual structure kinetic energy), at
            :meth:`reset` and at every step.
        compiled: run the compiled step (default) or the eager one.

    Attributes: ``interface``, ``rate``, ``dt``, ``effort`` (n_r,) (the smaller of the URDF's and
    the interface's), ``max_dtau`` (the largest torque change per step, ``inf`` without a limit),
    ``clamped``/``clamp_events`` (effort), ``rate_limited``/``rate_limit_events`` (rate),
    ``steps``, ``energy`` (the stored energy at the last measured state [J]).
    """

    def __init__(self, controller: Controller, target: "str | RobotInterface | None" = None, qc0=None, qcd0=None,
                 max_energy: float = 1.0, compiled: bool = True):
        interface = robot_interface(target)
        if not (math.isfinite(max_energy) and max_energy > 0):
            raise ValueError(f"max_energy: must be a finite number > 0 [J], got {max_energy!r}")
        interface.check(controller.robot)
        self.controller, self.interface, self.max_energy = controller, interface, float(max_energy)
        self.rate, self.dt = float(interface.rate), 1.0 / interface.rate
        self.robot, self.structure = controller.robot, controller.structure
        self.n_r, self.n_c = self.robot.nq, (self.structure.nq if self.structure is not None else 0)
        self._qc0 = self._initial(qc0, "qc0")
        self._qcd0 = self._initial(qcd0, "qcd0")
        effort = self.robot.effort.detach().double().numpy().copy()
        if interface.effort is not None:
            effort = np.minimum(effort, np.asarray(interface.effort, dtype=np.float64))
        self.effort = effort
        limit = interface.torque_rate_limit
        self.max_dtau = math.inf if limit is None else limit * self.dt
        self.compiled = compiled
        self._kernel = self._compile() if compiled else None
        self.clamped = np.zeros(self.n_r, dtype=bool)
        self.rate_limited = np.zeros(self.n_r, dtype=bool)
        self.clamp_events = self.rate_limit_events = self.steps = 0
        self._safe = np.zeros(self.n_r)
        self.energy = math.nan
        self._qc = self._qcd = None

    def _initial(self, x, name: str) -> Tensor:
        if x is None:
            return torch.zeros(self.n_c, dtype=torch.float64)
        t = torch.as_tensor(x, dtype=torch.float64).detach().reshape(-1)
        if t.shape != (self.n_c,):
            raise ValueError(f"{name}: expected {self.n_c} virtual-structure coordinates, got {t.numel()}")
        return t.clone()

    # ----------------------------------------------------------------------------- building
    @classmethod
    def from_run(cls, path: str | Path, target: "str | RobotInterface | None" = None, *, robot: str | None = None,
                 system: str | None = None, scenario: int = 0, trust_code: bool = False,
                 **options) -> "ControllerRuntime":
        """The runtime of a tuned run (folder or ``tuned_params.json``) on ``target`` (required: a
        name in :data:`TARGETS` or a :class:`RobotInterface`).

        ``robot``: the name of the robot being controlled; it must be the system's robot model
        (``runtime.robot.name``). ``system``: the expected system name. ``scenario``: for a system
        with per-scenario data (e.g. one RCM per scenario), which scenario's setup to deploy (0 for
        a system without per-scenario data). ``trust_code``: see :func:`load_system` (a run naming
        an unregistered factory is refused without it). ``options`` go to the constructor
        (max_energy, compiled)."""
        interface = robot_interface(target)
        if isinstance(scenario, bool) or not isinstance(scenario, int):
            raise ValueError(f"scenario: must be an integer, got {scenario!r}")
        loop, doc = load_system(path, system, trust_code=trust_code)
        if not isinstance(loop, ClosedLoop):
            raise ValueError(f"{path}: the system {type(loop).__name__} is not a ClosedLoop (no controller to deploy)")
        rows = scenario_buffers(loop)
        count = next(iter(rows.values())).shape[0] if rows else 1
        if not 0 <= scenario < count:
            raise ValueError(f"scenario: must be in [0, {count}) for this system"
                             f"{'' if rows else ' (it holds no per-scenario data)'}, got {scenario}")
        if rows:
            loop = select_scenarios(loop, [scenario])
        if robot is not None and robot != loop.robot.name:
            raise ValueError(f"robot: the run's controller is for {loop.robot.name!r}, not {robot!r}")
        qc0 = loop.qc0.reshape(-1, loop.n_c)[0] if loop.n_c else None
        try:
            runtime = cls(loop.controller, interface, qc0=qc0, **options)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        runtime.q0 = loop.q0.reshape(-1, loop.n_r)[0].clone()
        runtime.run = {"path": str(path), "system": doc["config"]["system"]["name"], "scenario": scenario}
        return runtime

    def _energy(self, s) -> Tensor:
        """Stored energy (...,): the springs plus the virtual structure's kinetic energy."""
        energy = self.controller.storage(s)
        if self.n_c:
            energy = energy + kinetic_energy(self.structure, s.kin_c, s.qcd, inertias=s.inertias_c)
        return energy

    def _state(self, q, qd, qc, qcd, r=None, rd=None):
        c = self.controller
        return mechanism_state(self.robot, q, qd, self.structure, qc, qcd, r, rd, structure_origin=c.structure_origin,
                               structure_inertias=c.structure_inertias())

    def control_step(self, q, qd, qc, qcd, r, rd):
        """One control period on batch-1 tensors, before the limits: ``(τ (1, n_r), q_c⁺ (1, n_c),
        q̇_c⁺ (1, n_c), E (1, 1))`` with τ the torque the interface expects (with the gravity
        compensation for ``gravity="controller"``, without for ``"robot"``) and E the stored energy
        at the measured state. This function is what is compiled and exported."""
        s = self._state(q, qd, qc, qcd, r, rd)
        u_r, u_c, u_vm = self.controller.forces(s)
        tau = u_r if self.interface.gravity == "controller" else u_vm
        energy = self._energy(s).reshape(-1, 1)
        if not self.n_c:
            return tau, qc, qcd, energy
        zero_g = q.new_zeros(3)
        qcdd = forward_dynamics(self.structure, s.kin_c, qcd, u_c, gravity=zero_g, inertias=s.inertias_c)
        qcd_next = qcd + self.dt * qcdd
        return tau, qc + self.dt * qcd_next, qcd_next, energy

    @property
    def sizes(self) -> list[int]:
        """Row sizes of :meth:`control_step`'s inputs ``(q, q̇, q_c, q̇_c, r, ṙ)``."""
        return [self.n_r, self.n_r, self.n_c, self.n_c, 3, 3]

    def trace(self) -> RowTrace:
        """The scalar program of :meth:`control_step` (the compiled kernel's own trace when there is
        one): what :mod:`torchvm.export` prints as C99."""
        if self._kernel is not None:
            return self._rows.trace
        with torch.no_grad():
            return trace_rows(self.control_step, self.sizes)

    def _compile(self):
        """The compiled step with its preallocated buffers, or ``None`` (said in one line) where no
        kernel can be built here: the eager step then runs, with the same torques."""
        try:
            with torch.no_grad():
                # scalar libm as in the exported C step (torchvm.export): the same bits
                kernel = compile_rows(self.control_step, self.sizes, "the control step", vector_math=False)
        except (BuildError, Unsupported) as exc:
            notice(f"the control step runs eagerly ({exc})")
            self.compiled = False
            return None
        self._rows = kernel
        ins = [np.zeros(k) for k in kernel.sizes_in]
        outs = [np.zeros(max(int(np.prod(s)), 1)) for s in kernel.shapes_out]
        valid = np.zeros(1, dtype=np.int8)
        in_ptrs = (ctypes.c_void_p * len(ins))(*[a.ctypes.data for a in ins])
        out_ptrs = (ctypes.c_void_p * len(outs))(*[a.ctypes.data for a in outs])
        return kernel.entry, ins, outs, in_ptrs, out_ptrs, valid

    def step_batch(self, q: Tensor, qd: Tensor, qc: Tensor, qcd: Tensor, reference: Tensor | None = None,
                   reference_rate: Tensor | None = None, previous: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One period for a batch of robots with explicit virtual-structure states (simulation of
        many plants): ``(τ limited (B, n_r), q_c⁺, q̇_c⁺, clamped (B, n_r) bool)``. The torque is
        clamped to the efforts and, with a rate limit, to ``previous ± max_dtau`` (``previous``:
        the torques of the last period, required then). No energy bound. Raises
        ``FloatingPointError`` for a non-finite result."""
        B = q.shape[0]
        r = q.new_zeros(B, 3) if reference is None else reference
        rd = q.new_zeros(B, 3) if reference_rate is None else reference_rate
        if self.compiled and all(x.device.type == "cpu" for x in (q, qd, qc, qcd, r, rd)):
            tau, qc_next, qcd_next, _ = self._rows(q, qd, qc, qcd, r, rd)
        else:
            with torch.no_grad():
                tau, qc_next, qcd_next, _ = self.control_step(q, qd, qc, qcd, r, rd)
        if not (torch.isfinite(tau).all() and torch.isfinite(qc_next).all() and torch.isfinite(qcd_next).all()):
            raise FloatingPointError("non-finite control torque in a batch step")
        effort = torch.as_tensor(self.effort, dtype=tau.dtype)
        out = tau.clamp(-effort, effort)
        if math.isfinite(self.max_dtau):
            if previous is None:
                raise ValueError(f"previous: required with the torque rate limit of target {self.interface.name!r}")
            out = torch.minimum(torch.maximum(out, previous - self.max_dtau), previous + self.max_dtau)
        return out, qc_next.reshape(B, self.n_c), qcd_next.reshape(B, self.n_c), tau.abs() > effort

    # ------------------------------------------------------------------------------ running
    def _vector(self, x, n: int, name: str) -> np.ndarray:
        a = np.asarray(x, dtype=np.float64)
        if a.size != n or a.ndim > 1:
            raise ValueError(f"{name}: expected {n} values, got shape {a.shape}")
        return a.reshape(n)

    def stored_energy(self, q, qd, qc=None, qcd=None) -> float:
        """Energy stored in the springs plus the virtual structure's kinetic energy [J]."""
        q, qd = (torch.from_numpy(self._vector(x, self.n_r, name)) for x, name in ((q, "q"), (qd, "qd")))
        qc = self._qc0 if qc is None else torch.from_numpy(self._vector(qc, self.n_c, "qc"))
        qcd = self._qcd0 if qcd is None else torch.from_numpy(self._vector(qcd, self.n_c, "qcd"))
        with torch.no_grad():
            energy = self._energy(self._state(q[None], qd[None], qc[None], qcd[None]))
        return float(energy.reshape(-1)[0])

    def reset(self, q, qd, qc=None, qcd=None, tau=None) -> None:
        """Start (again) from the measured ``(q, q̇)`` with the virtual structure at ``(q_c, q̇_c)``
        (default: its initial state) and ``tau`` as the last torque sent (default zero: what the
        rate limit starts from). Raises ``ValueError`` for a wrong size or a non-finite value, or
        if the stored energy exceeds the bound."""
        energy = self.stored_energy(q, qd, qc, qcd)
        if not math.isfinite(energy):
            raise ValueError(f"refusing to start: the stored energy at q = {np.asarray(q).tolist()} is not finite")
        if not energy <= self.max_energy:
            raise ValueError(f"refusing to start: the initial stored energy {energy:.6g} J exceeds max_energy = "
                             f"{self.max_energy:g} J (move the robot closer to the controller's start pose)")
        self._qc = self._qc0.numpy().copy() if qc is None else self._vector(qc, self.n_c, "qc").copy()
        self._qcd = self._qcd0.numpy().copy() if qcd is None else self._vector(qcd, self.n_c, "qcd").copy()
        self._safe = np.zeros(self.n_r) if tau is None else self._vector(tau, self.n_r, "tau").copy()
        self.energy = energy
        self.clamped[:] = self.rate_limited[:] = False
        self.clamp_events = self.rate_limit_events = self.steps = 0

    @property
    def initial_structure_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The virtual structure's ``(q_c, q̇_c)`` that :meth:`reset` starts from by default."""
        return self._qc0.numpy().copy(), self._qcd0.numpy().copy()

    @property
    def structure_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The virtual structure's ``(q_c, q̇_c)``."""
        return self._qc.copy(), self._qcd.copy()

    def hold(self) -> np.ndarray:
        """The last torque sent (finite, within the limits)."""
        return self._safe.copy()

    def _evaluate(self, q, qd, r, rd):
        compiled = self._kernel is not None
        if compiled:
            fn, ins, outs, in_ptrs, out_ptrs, valid = self._kernel
            ins[0][:], ins[1][:], ins[4][:], ins[5][:] = q, qd, r, rd
            if self.n_c:
                ins[2][:], ins[3][:] = self._qc, self._qcd
            fn(ctypes.c_int64(1), in_ptrs, out_ptrs, ctypes.c_void_p(valid.ctypes.data), ctypes.c_int(1))
            tau, qc, qcd, energy = outs[0], outs[1][: self.n_c], outs[2][: self.n_c], float(outs[3][0])
            compiled = bool(valid[0])  # else a value the kernel assumed finite was not: the eager step decides
        if not compiled:
            t = lambda x: torch.from_numpy(np.asarray(x, dtype=np.float64))[None]  # noqa: E731
            with torch.no_grad():
                tau, qc, qcd, energy = (x[0].numpy() for x in self.control_step(t(q), t(qd), t(self._qc), t(self._qcd), t(r), t(rd)))
            energy = float(energy[0])
        return tau, qc, qcd, energy

    def step(self, q, qd, reference=None, reference_rate=None) -> np.ndarray:
        """Torques (n_r,) for the measured ``(q, q̇)`` (and the reference displacement and its rate,
        if the controller has a moving reference); advances the virtual structure by one period.
        Raises :class:`ControllerFault` (state unchanged; send :meth:`hold` or stop) and
        ``ValueError`` for a wrong size."""
        if self._qc is None:
            raise RuntimeError("call reset(q, qd) before the first step")
        q, qd = self._vector(q, self.n_r, "q"), self._vector(qd, self.n_r, "qd")
        r = np.zeros(3) if reference is None else self._vector(reference, 3, "reference")
        rd = np.zeros(3) if reference_rate is None else self._vector(reference_rate, 3, "reference_rate")
        if not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(r).all() and np.isfinite(rd).all()):
            raise ControllerFault("nonfinite_input", f"non-finite measured state or reference at step {self.steps} "
                                  f"(q = {q.tolist()}, qd = {qd.tolist()}); the state is unchanged: send hold() or stop")
        tau, qc, qcd, energy = self._evaluate(q, qd, r, rd)
        if not (np.isfinite(tau).all() and np.isfinite(qc).all() and np.isfinite(qcd).all()):
            raise ControllerFault("nonfinite_output", f"non-finite control torque at step {self.steps} (q = {q.tolist()}); "
                                  "the state is unchanged: send hold() or stop")
        if not energy <= self.max_energy:
            raise ControllerFault("energy", f"the stored energy {energy:.6g} J exceeds max_energy = {self.max_energy:g} J "
                                  f"at step {self.steps}; the state is unchanged: send hold() or stop")
        self.clamped = np.abs(tau) > self.effort
        out = np.clip(tau, -self.effort, self.effort)
        if self.clamped.any():
            if self.clamp_events == 0:
                warnings.warn(f"ControllerRuntime: torque clamped to the effort limits on joints "
                              f"{np.flatnonzero(self.clamped).tolist()} at step {self.steps}", RuntimeWarning, stacklevel=2)
            self.clamp_events += 1
        if math.isfinite(self.max_dtau):
            lo, hi = self._safe - self.max_dtau, self._safe + self.max_dtau
            self.rate_limited = (out < lo) | (out > hi)
            out = np.minimum(np.maximum(out, lo), hi)
            self.rate_limit_events += int(self.rate_limited.any())
        self._qc, self._qcd = qc.copy(), qcd.copy()
        self._safe = out.copy()
        self.energy = energy
        self.steps += 1
        return out
