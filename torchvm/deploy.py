"""From a tuned run to torques on a robot: :class:`ControllerRuntime`.

A runtime is built from a run folder (or its ``tuned_params.json``): the system is rebuilt from the
configuration the file records, the tuned parameters are loaded into it, and its controller — the
virtual structure, the components and the gravity compensation — is what runs. At a fixed rate
(default 1 kHz) :meth:`ControllerRuntime.step` takes a measured ``(q, q̇)`` and returns the joint
torques; between steps the runtime integrates the virtual structure's state itself.

Integration of the virtual structure: semi-implicit (symplectic) Euler, velocity first from the
forces at the current state, then position with the new velocity. It is the explicit scheme that
keeps a mechanism of springs and inertias passive at a fixed rate: it conserves a modified energy
(within O(dt) of the true one) instead of pumping energy in like explicit Euler, it is stable for
ω·dt < 2 (the stiffest virtual mode of the tuned laparoscopy controller has ω ≈ 80 rad/s, so
ω·dt ≈ 0.08 at 1 kHz), and the virtual dampers only remove energy from it. The measurement noise
channels of tuning are not used; a reference displacement can be passed to each step.

Safety: torques are clamped to the joint effort limits of the robot's URDF (:attr:`clamped`,
:attr:`clamp_events` report it, and a warning is issued the first time); the runtime refuses to
start when the stored energy of the initial state exceeds ``max_energy``; a step that would
produce a non-finite torque raises :class:`FloatingPointError`, leaves the runtime's state as it
was and keeps :meth:`hold` (the last safe torque) for the caller to send instead.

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
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .closed_loop import ClosedLoop
from .codegen.build import BuildError, notice
from .codegen.expr import Unsupported
from .codegen.rows import compile_rows
from .controller import Controller
from .coordinates import mechanism_state
from .rigid.dynamics import forward_dynamics, kinetic_energy
from .system import scenario_buffers, select_scenarios

__all__ = ["ControllerRuntime", "load_system"]


def load_system(path: str | Path, system_name: str | None = None):
    """The closed loop of a run, rebuilt from its recorded configuration, with the tuned
    parameters loaded: ``(system, document)``. ``path`` is a run folder or a ``tuned_params.json``.

    Raises ``FileNotFoundError``/``ValueError`` naming the file and the field at fault (a file of
    another system than ``system_name``, a missing or non-finite parameter, ...)."""
    from .config import ConfigError, SystemConfig, build_system
    from .io import load_tuned_params

    path = Path(path)
    file = path / "tuned_params.json" if path.is_dir() else path
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no such file (a run folder or its tuned_params.json)")
    try:
        doc = json.loads(file.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{file}: not valid JSON ({exc})") from None
    config = doc.get("config") if isinstance(doc, dict) else None
    if not isinstance(config, dict) or not isinstance(config.get("system"), dict) or "name" not in config["system"]:
        raise ValueError(f"{file}: missing key 'config.system.name' (the run's system configuration)")
    params = {k: v for k, v in config["system"].items() if k != "name"}
    name = config["system"]["name"]
    if system_name is not None and name != system_name:
        raise ValueError(f"{file}: key 'config.system.name' is {name!r}, expected a run of {system_name!r}")
    count = (config.get("scenarios") or {}).get("count")
    try:
        system = build_system(SystemConfig(name, params), count, int(config.get("seed", 0)))
    except ConfigError as exc:
        raise ValueError(f"{file}: config: {exc}") from None
    load_tuned_params(file, system)
    return system, doc


class ControllerRuntime:
    """A tuned virtual-model controller running at a fixed rate (see the module docstring).

    Args:
        controller: the :class:`~torchvm.controller.Controller` (its robot is the plant).
        qc0, qcd0: the virtual structure's initial state (n_c,) (default: zero).
        rate: control rate [Hz].
        max_energy: largest stored energy [J] (springs + virtual structure kinetic energy) the
            runtime starts with.
        compiled: run the compiled step (default) or the eager one.
    """

    def __init__(self, controller: Controller, qc0=None, qcd0=None, rate: float = 1000.0, max_energy: float = 1.0,
                 compiled: bool = True):
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate: must be a finite number > 0 [Hz], got {rate!r}")
        if not (math.isfinite(max_energy) and max_energy > 0):
            raise ValueError(f"max_energy: must be a finite number > 0 [J], got {max_energy!r}")
        self.controller, self.rate, self.dt, self.max_energy = controller, float(rate), 1.0 / rate, float(max_energy)
        self.robot, self.structure = controller.robot, controller.structure
        self.n_r, self.n_c = self.robot.nq, (self.structure.nq if self.structure is not None else 0)
        self._qc0 = torch.zeros(self.n_c) if qc0 is None else torch.as_tensor(qc0, dtype=torch.float64).reshape(self.n_c)
        self._qcd0 = torch.zeros(self.n_c) if qcd0 is None else torch.as_tensor(qcd0, dtype=torch.float64).reshape(self.n_c)
        self.effort = self.robot.effort.detach().numpy().astype(np.float64)
        self.compiled = compiled
        self._kernel = self._compile() if compiled else None
        self.clamped = np.zeros(self.n_r, dtype=bool)
        self.clamp_events = 0
        self.steps = 0
        self._safe = np.zeros(self.n_r)
        self._qc = self._qcd = None

    # ----------------------------------------------------------------------------- building
    @classmethod
    def from_run(cls, path: str | Path, robot: str | None = None, system: str | None = None, scenario: int = 0,
                 **options) -> "ControllerRuntime":
        """The runtime of a tuned run (folder or ``tuned_params.json``).

        ``robot``: the name of the robot being controlled; it must be the system's robot model
        (``runtime.robot.name``). ``system``: the expected system name. ``scenario``: for a system
        with per-scenario data (e.g. one RCM per scenario), which scenario's setup to deploy.
        ``options`` go to the constructor (rate, max_energy, compiled)."""
        loop, doc = load_system(path, system)
        if not isinstance(loop, ClosedLoop):
            raise ValueError(f"{path}: the system {type(loop).__name__} is not a ClosedLoop (no controller to deploy)")
        rows = scenario_buffers(loop)
        if rows:
            count = next(iter(rows.values())).shape[0]
            if not 0 <= scenario < count:
                raise ValueError(f"scenario: must be in [0, {count}) for this system, got {scenario}")
            loop = select_scenarios(loop, [scenario])
        if robot is not None and robot != loop.robot.name:
            raise ValueError(f"robot: the run's controller is for {loop.robot.name!r}, not {robot!r}")
        qc0 = loop.qc0.reshape(-1, loop.n_c)[0] if loop.n_c else None
        runtime = cls(loop.controller, qc0=qc0, **options)
        runtime.q0 = loop.q0.reshape(-1, loop.n_r)[0].clone()
        return runtime

    def _step_fn(self, q, qd, qc, qcd, r, rd):
        """One control period on batch-1 tensors: ``(τ (1, n_r), q_c⁺ (1, n_c), q̇_c⁺ (1, n_c))``."""
        c = self.controller
        s = mechanism_state(self.robot, q, qd, self.structure, qc, qcd, r, rd, structure_origin=c.structure_origin,
                            structure_inertias=c.structure_inertias())
        u_r, u_c, _ = c.forces(s)
        if not self.n_c:
            return u_r, qc, qcd
        zero_g = q.new_zeros(3)
        qcdd = forward_dynamics(self.structure, s.kin_c, qcd, u_c, gravity=zero_g, inertias=s.inertias_c)
        qcd_next = qcd + self.dt * qcdd
        return u_r, qc + self.dt * qcd_next, qcd_next

    def _compile(self):
        """The compiled step with its preallocated buffers, or ``None`` (said in one line) where no
        kernel can be built here: the eager step then runs, with the same torques."""
        n_r, n_c = self.n_r, self.n_c
        try:
            with torch.no_grad():
                kernel = compile_rows(self._step_fn, [n_r, n_r, n_c, n_c, 3, 3], "the control step")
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
                   reference_rate: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One period for a batch of robots with explicit virtual-structure states (simulation of
        many plants): ``(τ clamped (B, n_r), q_c⁺, q̇_c⁺, clamped (B, n_r) bool)``. Raises
        ``FloatingPointError`` for a non-finite result."""
        B = q.shape[0]
        r = q.new_zeros(B, 3) if reference is None else reference
        rd = q.new_zeros(B, 3) if reference_rate is None else reference_rate
        if self.compiled and all(x.device.type == "cpu" for x in (q, qd, qc, qcd, r, rd)):
            tau, qc_next, qcd_next = self._rows(q, qd, qc, qcd, r, rd)
        else:
            with torch.no_grad():
                tau, qc_next, qcd_next = self._step_fn(q, qd, qc, qcd, r, rd)
        if not (torch.isfinite(tau).all() and torch.isfinite(qc_next).all() and torch.isfinite(qcd_next).all()):
            raise FloatingPointError("non-finite control torque in a batch step")
        effort = torch.as_tensor(self.effort, dtype=tau.dtype)
        return tau.clamp(-effort, effort), qc_next.reshape(B, self.n_c), qcd_next.reshape(B, self.n_c), tau.abs() > effort

    # ------------------------------------------------------------------------------ running
    def stored_energy(self, q, qd, qc=None, qcd=None) -> float:
        """Energy stored in the springs plus the virtual structure's kinetic energy [J]."""
        q, qd = (torch.as_tensor(x, dtype=torch.float64).reshape(self.n_r) for x in (q, qd))
        qc = self._qc0 if qc is None else torch.as_tensor(qc, dtype=torch.float64).reshape(self.n_c)
        qcd = self._qcd0 if qcd is None else torch.as_tensor(qcd, dtype=torch.float64).reshape(self.n_c)
        c = self.controller
        with torch.no_grad():
            s = mechanism_state(self.robot, q[None], qd[None], self.structure, qc[None], qcd[None],
                                structure_origin=c.structure_origin, structure_inertias=c.structure_inertias())
            energy = c.storage(s)
            if self.n_c:
                energy = energy + kinetic_energy(self.structure, s.kin_c, s.qcd, inertias=s.inertias_c)
        return float(energy.reshape(-1)[0])

    def reset(self, q, qd, qc=None, qcd=None) -> None:
        """Start (again) from the measured ``(q, q̇)`` with the virtual structure at ``(q_c, q̇_c)``
        (default: its initial state). Raises ``ValueError`` if the stored energy exceeds the bound."""
        energy = self.stored_energy(q, qd, qc, qcd)
        if not energy <= self.max_energy:
            raise ValueError(f"refusing to start: the initial stored energy {energy:.6g} J exceeds max_energy = "
                             f"{self.max_energy:g} J (move the robot closer to the controller's start pose)")
        self._qc = (self._qc0 if qc is None else torch.as_tensor(qc, dtype=torch.float64)).numpy().astype(np.float64).copy()
        self._qcd = (self._qcd0 if qcd is None else torch.as_tensor(qcd, dtype=torch.float64)).numpy().astype(np.float64).copy()
        self._safe = np.zeros(self.n_r)
        self.clamped[:] = False
        self.clamp_events = 0
        self.steps = 0

    @property
    def structure_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The virtual structure's ``(q_c, q̇_c)``."""
        return self._qc.copy(), self._qcd.copy()

    def hold(self) -> np.ndarray:
        """The last safe (finite, clamped) torque."""
        return self._safe.copy()

    def step(self, q, qd, reference=None, reference_rate=None) -> np.ndarray:
        """Torques (n_r,) for the measured ``(q, q̇)`` (and the reference displacement, if the
        controller has a moving reference); advances the virtual structure by one period."""
        if self._qc is None:
            raise RuntimeError("call reset(q, qd) before the first step")
        q = np.asarray(q, dtype=np.float64).reshape(self.n_r)
        qd = np.asarray(qd, dtype=np.float64).reshape(self.n_r)
        r = np.zeros(3) if reference is None else np.asarray(reference, dtype=np.float64).reshape(3)
        rd = np.zeros(3) if reference_rate is None else np.asarray(reference_rate, dtype=np.float64).reshape(3)
        compiled = self._kernel is not None
        if compiled:
            fn, ins, outs, in_ptrs, out_ptrs, valid = self._kernel
            ins[0][:], ins[1][:], ins[4][:], ins[5][:] = q, qd, r, rd
            if self.n_c:
                ins[2][:], ins[3][:] = self._qc, self._qcd
            fn(ctypes.c_int64(1), in_ptrs, out_ptrs, ctypes.c_void_p(valid.ctypes.data), ctypes.c_int(1))
            tau, qc, qcd = outs[0], outs[1][: self.n_c], outs[2][: self.n_c]
            compiled = bool(valid[0])  # else a value the kernel assumed finite was not: the eager step decides
        if not compiled:
            t = lambda x: torch.from_numpy(np.asarray(x, dtype=np.float64))[None]  # noqa: E731
            with torch.no_grad():
                tau, qc, qcd = (x[0].numpy() for x in self._step_fn(t(q), t(qd), t(self._qc), t(self._qcd), t(r), t(rd)))
        if not (np.isfinite(tau).all() and np.isfinite(qc).all() and np.isfinite(qcd).all()):
            raise FloatingPointError(f"non-finite control torque at step {self.steps} (q = {q.tolist()}); the state is "
                                     "unchanged: send hold(), the last safe torque")
        self.clamped = np.abs(tau) > self.effort
        out = np.clip(tau, -self.effort, self.effort)
        if self.clamped.any():
            if self.clamp_events == 0:
                warnings.warn(f"ControllerRuntime: torque clamped to the effort limits on joints "
                              f"{np.flatnonzero(self.clamped).tolist()} at step {self.steps}", RuntimeWarning, stacklevel=2)
            self.clamp_events += 1
        self._qc, self._qcd = qc.copy(), qcd.copy()
        self._safe = out.copy()
        self.steps += 1
        return out
