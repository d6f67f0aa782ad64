"""Excitation: Fourier-series joint trajectories that make the regressor well conditioned, and the
tracking controller that plays them on a robot.

A trajectory (Swevers et al., 1997) is, per joint ``j``, a finite Fourier series of fundamental
``ω = 2π / period``::

    q_j(t) = q0_j + Σ_{l=1..L} (a_jl / (ω l)) sin(ω l t) − (b_jl / (ω l)) cos(ω l t)

periodic and band-limited (no frequency above ``L / period``), so zero-phase filtering of the
logs leaves it whole. The coefficients of the first harmonic are set by the others so that it
starts at rest (``q̇(0) = q̈(0) = 0``: ``Σ_l a_jl = 0``, ``Σ_l l b_jl = 0``).

:func:`design` chooses the coefficients of several trajectories together to minimise the condition
number of the column-scaled base regressor over their samples (the arm's inertial parameters,
viscous and Coulomb friction, offsets and armature; the base columns from the structural rank),
by Adam on the log of the condition number. Every iterate is feasible by construction: each
joint's harmonics are scaled down until it stays inside the position limits (less a
margin) and the velocity limits (a fraction of them), its offset moved into the limits; the
effort limits (a fraction of the nominal model's torque) are a penalty.

:class:`Tracker` plays them: a computed-torque tracking controller on the nominal model
(``τ = M(q) (q̈_d + K_d ė + K_p e) + h(q, q̇)``, gravity included unless the robot adds it), after a
quintic approach from where the robot stands to the trajectory's start, with a rest of
``settle`` seconds between trajectories. :meth:`Tracker.step` has the runtime's shape
(``reset(q, q̇)``, ``step(q, q̇) -> τ``) and records a :class:`~torchvm.identify.log.Log`.

``python -m torchvm.identify.excite --robot ROBOT --out DIR`` writes ``DIR/excitation.json`` (the
coefficients, the settings, the limits, the condition number on the design's samples and on the
samples of a 1 kHz log) and ``DIR/excitation.png`` (:func:`write_design`); on the robot,
``Tracker(load_robot(ROBOT), load_design("DIR/excitation.json"))`` plays them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..rigid.dynamics import crba, gravity_torque, rnea
from ..rigid.model import RigidBodyModel
from ..rigid.urdf import load_robot
from ..rigid.regressor import torque_regressor
from .fit import independent_columns
from .log import LogRecorder

__all__ = ["Fourier", "DesignSettings", "design", "base_columns", "condition_number", "Tracker", "write_design",
           "load_design", "main"]


@dataclass(frozen=True, eq=False)
class Fourier:
    """One excitation trajectory (module docstring): ``q0`` (n,), ``a``, ``b`` (n, L), ``period`` [s]."""

    q0: Tensor
    a: Tensor
    b: Tensor
    period: float

    @classmethod
    def from_free(cls, q0: Tensor, a_rest: Tensor, b_rest: Tensor, period: float) -> Fourier:
        """The trajectory whose harmonics 2..L are ``a_rest``, ``b_rest`` (n, L − 1); the first one
        makes it start at rest."""
        L = a_rest.shape[1] + 1
        l = torch.arange(2, L + 1, dtype=a_rest.dtype)
        a1 = -a_rest.sum(1, keepdim=True)
        b1 = -(l * b_rest).sum(1, keepdim=True)
        return cls(q0, torch.cat((a1, a_rest), 1), torch.cat((b1, b_rest), 1), period)

    def __call__(self, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(q, q̇, q̈)`` (..., n) at the times ``t`` (...,) [s]."""
        w = 2 * math.pi / self.period
        l = torch.arange(1, self.a.shape[1] + 1, dtype=self.a.dtype)
        phase = w * l * t.to(self.a)[..., None]  # (..., L)
        s, c = torch.sin(phase), torch.cos(phase)
        q = self.q0 + (s[..., None, :] * (self.a / (w * l)) - c[..., None, :] * (self.b / (w * l))).sum(-1)
        qd = (c[..., None, :] * self.a + s[..., None, :] * self.b).sum(-1)
        qdd = (w * l * (-s[..., None, :] * self.a + c[..., None, :] * self.b)).sum(-1)
        return q, qd, qdd

    def to_dict(self) -> dict:
        return {"q0": self.q0.tolist(), "a": self.a.tolist(), "b": self.b.tolist(), "period": self.period}

    @classmethod
    def from_dict(cls, d: dict) -> Fourier:
        t = lambda k: torch.tensor(d[k], dtype=torch.float64)  # noqa: E731
        return cls(t("q0"), t("a"), t("b"), float(d["period"]))


@dataclass(frozen=True)
class DesignSettings:
    """Settings of :func:`design`.

    Attributes:
        trajectories: how many trajectories (played one after the other).
        harmonics: ``L``; period: the fundamental period [s].
        samples: samples per trajectory in the condition number.
        margin: kept from every position limit [rad].
        velocity: the largest speed, as a fraction of each joint's velocity limit.
        effort: the largest nominal torque, as a fraction of each joint's effort limit.
        iterations, lr: Adam on the log condition number.
        seed: of the random start.
        smoothing: the Coulomb column's ``tanh`` scale [rad/s].
    """

    trajectories: int = 2
    harmonics: int = 5
    period: float = 10.0
    samples: int = 200
    margin: float = 0.25
    velocity: float = 0.6
    effort: float = 0.7
    iterations: int = 300
    lr: float = 0.02
    seed: int = 0
    smoothing: float = 0.01

    def __post_init__(self) -> None:
        for name in ("trajectories", "harmonics", "samples", "iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (2 if name == "harmonics" else 1):
                raise ValueError(f"excite.{name}: must be an integer >= {2 if name == 'harmonics' else 1}, got {v!r}")
        for name in ("period", "margin", "velocity", "effort", "lr", "smoothing"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"excite.{name}: must be a finite number > 0, got {v!r}")


def _columns(robot: RigidBodyModel, q: Tensor, qd: Tensor, qdd: Tensor, smoothing: float) -> Tensor:
    """The regressor of the arm, friction, offsets and armature (N n, 14 n)."""
    n = robot.nq
    eye = torch.eye(n, dtype=q.dtype)
    Y = torque_regressor(robot, q, qd, qdd)
    blocks = [Y, qd[..., None] * eye, torch.tanh(qd / smoothing)[..., None] * eye, eye.expand(*q.shape[:-1], n, n),
              qdd[..., None] * eye]
    return torch.cat(blocks, -1).reshape(-1, Y.shape[-1] + 4 * n)


def base_columns(robot: RigidBodyModel, smoothing: float = 0.01, samples: int = 400, seed: int = 0) -> list[int]:
    """The independent columns of :func:`_columns` for ``robot`` (its structural base parameters),
    from random states: the first of every dependent group
    (:func:`~torchvm.identify.fit.independent_columns`)."""
    g = torch.Generator().manual_seed(seed)
    n = robot.nq
    q = robot.lower.clamp(min=-math.pi) + (robot.upper.clamp(max=math.pi) - robot.lower.clamp(min=-math.pi)) * torch.rand(
        samples, n, generator=g, dtype=torch.float64)
    qd, qdd = torch.randn(samples, n, generator=g, dtype=torch.float64), torch.randn(samples, n, generator=g, dtype=torch.float64)
    return independent_columns(_columns(robot, q, qd, qdd, smoothing).numpy(), 1e-8)[0]


def condition_number(robot: RigidBodyModel, trajectories: Sequence[Fourier], columns: Sequence[int], samples: int = 200,
                     smoothing: float = 0.01) -> Tensor:
    """The condition number of the column-scaled base regressor over ``samples`` points of every
    trajectory (differentiable in their coefficients)."""
    rows = []
    for traj in trajectories:
        t = torch.linspace(0.0, traj.period, samples + 1, dtype=torch.float64)[:-1]
        rows.append(_columns(robot, *traj(t), smoothing)[:, list(columns)])
    A = torch.cat(rows)
    A = A / A.norm(dim=0).clamp(min=1e-12)
    s = torch.linalg.svdvals(A)
    return s[0] / s[-1]


def _limits(robot: RigidBodyModel, settings: DesignSettings) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    lo, hi = robot.lower.to(torch.float64), robot.upper.to(torch.float64)
    lo = torch.where(torch.isfinite(lo), lo + settings.margin, torch.full_like(lo, -math.pi))
    hi = torch.where(torch.isfinite(hi), hi - settings.margin, torch.full_like(hi, math.pi))
    effort = robot.effort.to(torch.float64)
    return lo, hi, settings.velocity * torch.full_like(lo, 2.0), settings.effort * effort


def _feasible(raw: tuple[Tensor, Tensor, Tensor], period: float, lo: Tensor, hi: Tensor, vmax: Tensor, t: Tensor) -> Fourier:
    """The trajectory of the raw coefficients ``(centre, a, b)`` scaled down per joint (never up)
    until its speed stays within ``vmax`` and its range within ``[lo, hi]`` on the samples ``t``,
    its offset then moved into the limits: feasible by construction, differentiable almost
    everywhere."""
    centre, a, b = raw
    shape = Fourier.from_free(torch.zeros_like(centre), a, b, period)
    q, qd, _ = shape(t)
    q = torch.cat((q, shape(torch.zeros((), dtype=t.dtype))[0][None]))  # the start too
    low, high = q.min(0).values, q.max(0).values
    scale = torch.minimum(vmax / qd.abs().max(0).values.clamp(min=1e-12), (hi - lo) / (high - low).clamp(min=1e-12))
    scale = torch.clamp(scale, max=1.0)
    q0 = torch.minimum(torch.maximum(centre, lo - scale * low), hi - scale * high)
    return Fourier.from_free(q0, a * scale[:, None], b * scale[:, None], period)


def design(robot: RigidBodyModel, settings: DesignSettings = DesignSettings(), velocity_limits: Tensor | None = None,
           progress=None) -> tuple[list[Fourier], dict]:
    """Trajectories for ``robot`` (module docstring): ``(trajectories, info)`` with ``info`` the
    ``condition`` number, the largest ``violation`` of an effort limit (0 when all hold: position
    and velocity limits hold by construction, every trajectory being scaled into them), the
    ``columns`` (base parameters) and the ``history`` of the condition number. ``velocity_limits``
    (n,) [rad/s] default to 2 rad/s for every joint."""
    n, L = robot.nq, settings.harmonics
    lo, hi, vmax, tmax = _limits(robot, settings)
    if velocity_limits is not None:
        vmax = settings.velocity * torch.as_tensor(velocity_limits, dtype=torch.float64)
    columns = base_columns(robot, settings.smoothing)
    g = torch.Generator().manual_seed(settings.seed)
    centre, span = 0.5 * (lo + hi), 0.5 * (hi - lo)
    params = []
    for _ in range(settings.trajectories):
        c = (centre + 0.3 * span * (2 * torch.rand(n, generator=g, dtype=torch.float64) - 1)).requires_grad_()
        a = (vmax[:, None] * torch.randn(n, L - 1, generator=g, dtype=torch.float64)).requires_grad_()
        b = (vmax[:, None] * torch.randn(n, L - 1, generator=g, dtype=torch.float64)).requires_grad_()
        params.append((c, a, b))
    opt = torch.optim.Adam([p for trio in params for p in trio], lr=settings.lr)
    t = torch.linspace(0.0, settings.period, settings.samples + 1, dtype=torch.float64)[:-1]
    # the limits are held on 100 points per period of the highest harmonic (a sine's peak between
    # them is at most 1 - cos(pi / 100) = 0.05 % higher), however few samples the condition number takes
    check = torch.linspace(0.0, settings.period, 100 * L + 1, dtype=torch.float64)

    def build():
        return [_feasible(raw, settings.period, lo, hi, vmax, check) for raw in params]

    def effort(trajs) -> Tensor:
        return sum((torch.relu(rnea(robot, *tr(t)).abs() / tmax - 1) ** 2).sum() for tr in trajs)

    history, best = [], (math.inf, None)
    for it in range(settings.iterations):
        trajs = build()
        cond = condition_number(robot, trajs, columns, settings.samples, settings.smoothing)
        bad = effort(trajs)
        loss = torch.log(cond) + 1e3 * bad
        opt.zero_grad()
        loss.backward()
        opt.step()
        c, v = float(cond.detach()), float(bad.detach())
        history.append(c)
        if v == 0.0 and c < best[0]:
            best = (c, [Fourier(tr.q0.detach(), tr.a.detach(), tr.b.detach(), tr.period) for tr in trajs])
        if progress is not None:
            progress(it, c, v)
    with torch.no_grad():
        trajs = best[1] or build()
        cond = float(condition_number(robot, trajs, columns, settings.samples, settings.smoothing))
        bad = float(effort(trajs))
    trajs = [Fourier(tr.q0.detach(), tr.a.detach(), tr.b.detach(), tr.period) for tr in trajs]
    return trajs, {"condition": cond, "violation": bad, "columns": columns, "history": history,
                   "limits": {"position": [lo.tolist(), hi.tolist()], "velocity": vmax.tolist(), "effort": tmax.tolist()}}


def _quintic(q_from: Tensor, q_to: Tensor, duration: float, t: float) -> tuple[Tensor, Tensor, Tensor]:
    s = min(max(t / duration, 0.0), 1.0)
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    dp = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
    ddp = (60 * s - 180 * s**2 + 120 * s**3) / duration**2
    d = q_to - q_from
    return q_from + p * d, dp * d, ddp * d


class Tracker:
    """Plays trajectories on a robot (module docstring).

    Args:
        model: the nominal robot model (computed torque and gravity).
        trajectories: the :class:`Fourier` trajectories, played ``repeats`` periods each.
        kp, kd: the tracking gains [1/s², 1/s] (scalars or per joint).
        rate: control rate [Hz]; approach, settle: seconds.
        gravity_by_robot: the robot adds its own gravity compensation (the tracker leaves it out).
    """

    def __init__(self, model: RigidBodyModel, trajectories: Sequence[Fourier], kp=400.0, kd=40.0, rate: float = 1000.0,
                 repeats: int = 1, approach: float = 3.0, settle: float = 1.0, gravity_by_robot: bool = False):
        self.model, self.trajectories = model, list(trajectories)
        n = model.nq
        self.kp = torch.as_tensor(kp, dtype=torch.float64).expand(n)
        self.kd = torch.as_tensor(kd, dtype=torch.float64).expand(n)
        self.rate, self.period = float(rate), 1.0 / rate
        self.repeats, self.approach, self.settle = repeats, float(approach), float(settle)
        self.gravity_by_robot = gravity_by_robot
        self.steps, self.recorder, self._start = 0, None, None

    @property
    def duration(self) -> float:
        """Seconds from reset to the end of the last trajectory."""
        return sum(self.approach + self.settle + self.repeats * tr.period for tr in self.trajectories)

    @property
    def done(self) -> bool:
        return self.steps * self.period >= self.duration

    def reference(self, t: float) -> tuple[Tensor, Tensor, Tensor]:
        """The desired ``(q, q̇, q̈)`` at ``t`` seconds after reset."""
        previous = self._start
        for tr in self.trajectories:
            start = tr(torch.zeros((), dtype=torch.float64))[0]
            if t < self.approach:
                return _quintic(previous, start, self.approach, t)
            t -= self.approach
            if t < self.settle:
                return start, torch.zeros_like(start), torch.zeros_like(start)
            t -= self.settle
            if t < self.repeats * tr.period:
                return tr(torch.tensor(t, dtype=torch.float64))
            t -= self.repeats * tr.period
            previous = tr(torch.tensor(self.repeats * tr.period, dtype=torch.float64))[0]
        return previous, torch.zeros_like(previous), torch.zeros_like(previous)

    def reset(self, q, qd, record: bool = True, payload: bool = True, note: str = "") -> None:
        """Start from the measured ``(q, q̇)``; with ``record``, log every step."""
        self._start = torch.as_tensor(np.asarray(q, dtype=np.float64))
        self.steps = 0
        self.recorder = LogRecorder(self.model.nq, self.period, self.gravity_by_robot, payload, self.model.name, note) if record else None

    def step(self, q, qd, tau_measured=None) -> np.ndarray:
        """The torque (n,) for the measured ``(q, q̇)`` (and the sensed torque, logged if given)."""
        qt, qdt = torch.as_tensor(np.asarray(q, dtype=np.float64)), torch.as_tensor(np.asarray(qd, dtype=np.float64))
        q_d, qd_d, qdd_d = self.reference(self.steps * self.period)
        with torch.no_grad():
            a = qdd_d + self.kd * (qd_d - qdt) + self.kp * (q_d - qt)
            M = crba(self.model, qt)
            h = rnea(self.model, qt, qdt, torch.zeros_like(qt))
            if self.gravity_by_robot:
                h = h - gravity_torque(self.model, qt)
            tau = (M @ a + h).numpy()
        if self.recorder is not None:
            self.recorder.append(q, qd, tau, tau_measured)
        self.steps += 1
        return tau

    def log(self):
        """The :class:`~torchvm.identify.log.Log` recorded since :meth:`reset`."""
        if self.recorder is None:
            raise ValueError("the tracker was reset with record=False")
        return self.recorder.log()


def write_design(out: str | Path, robot: RigidBodyModel, trajectories: Sequence[Fourier], info: dict,
                 settings: DesignSettings, rate: float = 1000.0) -> dict[str, Path]:
    """Write ``OUT/excitation.json`` (the robot's name, the trajectories' coefficients, the
    settings, the limits, the condition number on the design's samples and, as
    ``condition_at_rate``, on the samples the robot will log at ``rate`` [Hz]: the number that the
    identification sees, which the design's coarser grid only estimates) and ``OUT/excitation.png``
    (the joint positions); atomically.
    :func:`load_design` reads the trajectories back for :class:`Tracker`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import save_figure, write_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    logged = max(round(settings.period * rate), settings.samples)
    with torch.no_grad():
        denser = float(condition_number(robot, trajectories, info["columns"], logged, settings.smoothing))
    doc = {"robot": robot.name, "settings": dict(settings.__dict__), "condition": info["condition"],
           "condition_at_rate": denser, "rate": rate, "violation": info["violation"],
           "base_columns": len(info["columns"]), "limits": info["limits"],
           "trajectories": [tr.to_dict() for tr in trajectories]}
    json_path = out / "excitation.json"
    write_atomic(json_path, (json.dumps(doc, indent=2) + "\n").encode())
    fig, axes = plt.subplots(len(trajectories), 1, figsize=(7, 2.4 * len(trajectories)), squeeze=False)
    for ax, tr in zip(axes[:, 0], trajectories):
        t = torch.linspace(0.0, tr.period, 400, dtype=torch.float64)
        ax.plot(t.numpy(), tr(t)[0].numpy())
        ax.set_ylabel("q [rad]")
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(f"excitation: condition number {denser:.1f} at {rate:g} Hz ({info['condition']:.1f} on the "
                         f"design's {settings.samples} samples)")
    png = out / "excitation.png"
    save_figure(fig, png)
    plt.close(fig)
    return {"excitation.json": json_path, "excitation.png": png}


def load_design(path: str | Path) -> list[Fourier]:
    """The trajectories of an ``excitation.json`` (:func:`write_design`); ``ValueError`` naming the
    file for one that is not such a file."""
    import json

    path = Path(path)
    try:
        return [Fourier.from_dict(d) for d in json.loads(path.read_text())["trajectories"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not an excitation design (key 'trajectories': {exc})") from None


def main(argv=None) -> int:
    """``python -m torchvm.identify.excite --robot ROBOT --out DIR [options]``: design, write
    (:func:`write_design`), print the paths. Errors are one line, exit status 2."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m torchvm.identify.excite",
                                 description="Fourier excitation trajectories for identification (Swevers 1997)")
    ap.add_argument("--robot", required=True, help="a bundled robot name (panda) or a URDF file")
    ap.add_argument("--out", type=Path, required=True, help="the folder to write")
    ap.add_argument("--velocity-limits", default=None, help="comma-separated joint velocity limits [rad/s] (default 2)")
    defaults = DesignSettings()
    for name, value in defaults.__dict__.items():
        ap.add_argument(f"--{name}", type=type(value), default=value, help=f"DesignSettings.{name} (default {value})")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    from tqdm.auto import tqdm

    try:
        settings = DesignSettings(**{name: getattr(a, name) for name in defaults.__dict__})
        robot = load_robot(a.robot)
        limits = None
        if a.velocity_limits is not None:
            limits = torch.tensor([float(v) for v in a.velocity_limits.split(",")], dtype=torch.float64)
            if limits.shape != (robot.nq,) or not bool((limits > 0).all()):
                raise ValueError(f"--velocity-limits: {robot.nq} numbers > 0, got {a.velocity_limits!r}")
        with tqdm(total=settings.iterations, disable=a.quiet, desc="excite", dynamic_ncols=True) as bar:
            def progress(it, cond, bad):
                bar.update(1)
                bar.set_postfix(condition=f"{cond:.1f}", violation=f"{bad:.2g}")

            trajectories, info = design(robot, settings, limits, progress)
        paths = write_design(a.out, robot, trajectories, info, settings)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in paths.values():
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
