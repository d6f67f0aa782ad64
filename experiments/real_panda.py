"""The "real" robot of the data-driven experiment: a MuJoCo Panda that differs from the bundled
model in ways the identification is not told.

:class:`Perturbation` says how (its JSON form is what ``--plant`` of
:mod:`experiments.data_driven` reads; the committed default is ``experiments/real_panda.json``):

* ``links``: ``{link: {"mass_scale", "com_shift" [m, link frame], "inertia_scale"}}`` — the link's
  mass scaled, its centre of mass moved, its inertia about the centre of mass scaled;
* ``payload``: the tool on ``link8`` as it really is, ``{"mass", "com" [m], "inertia" (3,) [kg·m²,
  principal, link8 axes]}`` (the nominal instrument is 0.3 kg at [0.1095, 0, 0.042], 0.01 I);
* ``damping`` [N·m·s/rad], ``frictionloss`` [N·m], ``armature`` [kg·m²] per joint (MuJoCo's own
  joint friction, a dry friction solved as a constraint, and reflected rotor inertia);
* ``lag``, ``delay`` [s] per joint: the actuator: the commanded torque reaches the joint ``delay``
  late, through a first-order lag ``lag`` (zero-order hold between the 1 kHz commands);
* ``noise``: standard deviations of the 1 kHz measurements ``{"q", "qd", "tau"}``;
* ``seed``: of the measurement noise.

:class:`RealPanda` steps it at 1 kHz: :meth:`RealPanda.step` takes the torque the controller sends
and returns the noisy measurement of the next period (``q``, ``q̇``, the joint torque sensors'
reading of the applied torque). Between commands MuJoCo integrates with RK4 at 0.25 ms; the lag is
integrated exactly over every sub-step (the applied torque is its mean over the sub-step).

:meth:`Perturbation.truth` is the :class:`~torchvm.identify.Plant` the perturbations make: it is
read only to score the identification, never by it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchvm.identify import Plant
from torchvm.rigid import bundled_urdf, read_urdf
from torchvm.rigid.dynamics import BodyInertias
from torchvm.rigid.regressor import dynamic_parameters

DEFAULT = Path(__file__).with_name("real_panda.json")
#: The nominal instrument on link8 (paper reference): mass, com, principal inertia.
INSTRUMENT = {"mass": 0.3, "com": [0.1095, 0.0, 0.042], "inertia": [0.01, 0.01, 0.01]}
JOINTS = 7


@dataclass(frozen=True)
class Perturbation:
    """How the real robot differs from the bundled model (module docstring)."""

    links: dict = field(default_factory=dict)
    payload: dict = field(default_factory=lambda: dict(INSTRUMENT))
    damping: tuple = (0.0,) * JOINTS
    frictionloss: tuple = (0.0,) * JOINTS
    armature: tuple = (0.0,) * JOINTS
    lag: tuple = (0.0,) * JOINTS
    delay: tuple = (0.0,) * JOINTS
    noise: dict = field(default_factory=lambda: {"q": 0.0, "qd": 0.0, "tau": 0.0})
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("damping", "frictionloss", "armature", "lag", "delay"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != JOINTS or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"perturbation.{name}: {JOINTS} finite values >= 0, got {list(v)}")
            object.__setattr__(self, name, v)
        links = set(read_urdf("panda").inertials)
        for link, change in self.links.items():
            if link not in links:
                raise ValueError(f"perturbation.links.{link}: no such link of the Panda")
            unknown = set(change) - {"mass_scale", "com_shift", "inertia_scale"}
            if unknown:
                raise ValueError(f"perturbation.links.{link}.{sorted(unknown)[0]}: unknown (mass_scale, com_shift, inertia_scale)")
        for key in ("q", "qd", "tau"):
            if not (isinstance(self.noise.get(key, 0.0), int | float) and self.noise.get(key, 0.0) >= 0):
                raise ValueError(f"perturbation.noise.{key}: must be a number >= 0")

    @classmethod
    def load(cls, path: str | Path = DEFAULT) -> Perturbation:
        data = json.loads(Path(path).read_text())
        data.pop("about", None)
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"{path}: unknown key {sorted(unknown)[0]!r} (keys: {', '.join(cls.__dataclass_fields__)})")
        return cls(**data)

    # ------------------------------------------------------------------------- inertials
    def inertials(self) -> dict[str, tuple[float, np.ndarray, np.ndarray]]:
        """``{link: (mass, com (3,), inertia about the com (3, 3))}`` of every link, perturbed."""
        out = {}
        for name, inertial in read_urdf("panda").inertials.items():
            m, c, I = float(inertial.mass), np.array(inertial.com, dtype=float), np.array(inertial.inertia, dtype=float)
            change = self.links.get(name, {})
            m *= float(change.get("mass_scale", 1.0))
            c = c + np.array(change.get("com_shift", [0.0, 0.0, 0.0]), dtype=float)
            I = I * float(change.get("inertia_scale", 1.0))
            out[name] = (m, c, I)
        return out

    def truth(self, nominal: Plant) -> Plant:
        """The plant these perturbations make, on ``nominal``'s kinematics (for scoring only)."""
        robot = nominal.robot
        inertials = self.inertials()
        tree = read_urdf("panda")
        from torchvm.rigid import Inertial, build_model

        model = build_model(tree.root, tree.joints, {k: Inertial(m, tuple(c), I) for k, (m, c, I) in inertials.items()},
                            tree.joint_order, name=robot.name)
        p = self.payload
        payload = BodyInertias(torch.tensor(float(p["mass"])), torch.tensor(p["com"], dtype=torch.float64),
                               torch.diag(torch.tensor(p["inertia"], dtype=torch.float64)))
        pi_payload = dynamic_parameters(model, BodyInertias(*(x[None] for x in payload)))[0]
        n = robot.nq
        t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
        return Plant(robot, dynamic_parameters(model), pi_payload, nominal.flange, viscous=t(self.damping),
                     coulomb=t(self.frictionloss), smoothing=torch.full((n,), 1e-3), armature=t(self.armature),
                     lag=t(self.lag), delay=t(self.delay))


class RealPanda:
    """The perturbed Panda in MuJoCo, at 1 kHz (module docstring). ``payload``: the tool mounted."""

    def __init__(self, perturbation: Perturbation, payload: bool = True, rate: float = 1000.0, substeps: int = 4):
        import mujoco

        self.p, self.payload, self.rate, self.period = perturbation, payload, rate, 1.0 / rate
        spec = mujoco.MjSpec.from_file(str(bundled_urdf("panda")))
        inertials = perturbation.inertials()
        for body in spec.bodies:
            if body.name in inertials and body.name in perturbation.links:
                m, c, I = inertials[body.name]
                body.mass, body.ipos = m, list(c)
                body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
                body.explicitinertial = True
        if payload:
            link8 = next(b for b in spec.bodies if b.name == "link8")
            tool = link8.add_body(name="instrument")
            tool.mass, tool.ipos, tool.inertia = perturbation.payload["mass"], list(perturbation.payload["com"]), \
                list(perturbation.payload["inertia"])
            tool.explicitinertial = True
        for body in spec.bodies:
            body.gravcomp = 0.0
        model = spec.compile()
        model.jnt_limited[:] = 0
        model.dof_damping[:] = perturbation.damping
        model.dof_frictionloss[:] = perturbation.frictionloss
        model.dof_armature[:] = perturbation.armature
        model.opt.timestep = self.period / substeps
        model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        self.model, self.data, self.substeps = model, mujoco.MjData(model), substeps
        self.lag, self.delay = np.array(perturbation.lag), np.array(perturbation.delay)
        self.rng = np.random.default_rng(perturbation.seed)
        self.commands: list[np.ndarray] = []  # commands[k]: the torque sent at t_k = k period
        self.rest = self.tau_a = np.zeros(JOINTS)
        self.k = 0

    def reset(self, q0, qd0=None, tau0=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start at ``(q0, q̇0)`` with the actuators at rest at ``tau0`` (default: the torque that
        holds ``q0`` against gravity in the true model); returns the first measurement."""
        import mujoco

        d = self.data
        d.qpos[:], d.qvel[:] = q0, (np.zeros(JOINTS) if qd0 is None else qd0)
        mujoco.mj_forward(self.model, d)
        if tau0 is None:
            d.qacc[:] = 0.0
            mujoco.mj_inverse(self.model, d)
            tau0 = d.qfrc_inverse.copy()
        self.rest, self.tau_a = np.array(tau0, dtype=float), np.array(tau0, dtype=float)
        self.commands, self.k = [], 0
        return self.measure()

    def measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The noisy ``(q, q̇, τ_sensed)`` now."""
        n = self.p.noise
        noisy = lambda x, s: x + s * self.rng.standard_normal(JOINTS)  # noqa: E731
        return noisy(self.data.qpos.copy(), n.get("q", 0.0)), noisy(self.data.qvel.copy(), n.get("qd", 0.0)), \
            noisy(self.tau_a.copy(), n.get("tau", 0.0))

    def _input(self, t: float) -> np.ndarray:
        """The actuator input at time ``t``: the last command that has arrived, per joint."""
        k = np.floor((t - self.delay) / self.period + 1e-12).astype(int)
        rows = np.clip(k, 0, len(self.commands) - 1)
        return np.array([self.commands[rows[j]][j] if k[j] >= 0 else self.rest[j] for j in range(JOINTS)])

    def step(self, tau, xfrc: dict | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Send ``tau`` (7,) now, advance one period (``xfrc``: ``{body: (force (3,), torque (3,))}``
        in world axes at the body's com, held over the period); returns the next measurement."""
        import mujoco

        self.commands.append(np.asarray(tau, dtype=float).copy())
        d = self.data
        d.xfrc_applied[:] = 0.0
        for body, (force, torque) in (xfrc or {}).items():
            d.xfrc_applied[body, :3], d.xfrc_applied[body, 3:] = force, torque
        dt = self.period / self.substeps
        t0 = self.k * self.period
        for s in range(self.substeps):
            a, b = t0 + s * dt, t0 + (s + 1) * dt
            mean = self._advance(a, b)
            d.qfrc_applied[:] = mean
            mujoco.mj_step(self.model, d)
        self.k += 1
        return self.measure()

    def _advance(self, a: float, b: float) -> np.ndarray:
        """Integrate the lag exactly from ``a`` to ``b`` (splitting at the input switches); returns
        the mean applied torque over the interval."""
        points = [a, b]
        for j in range(JOINTS):
            first = math.floor((a - self.delay[j]) / self.period) + 1
            for k in range(first, first + 2):
                s = k * self.period + self.delay[j]
                if a < s < b:
                    points.append(s)
        points = sorted(set(points))
        total = np.zeros(JOINTS)
        for lo, hi in zip(points[:-1], points[1:]):
            u = self._input(0.5 * (lo + hi))
            span = hi - lo
            with np.errstate(divide="ignore", invalid="ignore"):
                e = np.where(self.lag > 0, np.exp(-span / np.where(self.lag > 0, self.lag, 1.0)), 0.0)
                mean = np.where(self.lag > 0, u + (self.tau_a - u) * self.lag * (1 - e) / span, u)
            total += mean * span
            self.tau_a = u + (self.tau_a - u) * e
        return total / (b - a)
