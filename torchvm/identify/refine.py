"""Stage 2 of the identification: simulation-error refinement of what is not linear in the torque.

The actuator's lag and delay, the Coulomb friction's smoothing (and, with a prior, the friction
itself) are fitted so that the plant *simulated* from the logged commands follows the logged
motion. Multiple shooting: short windows (``window`` seconds) start at the measured state (the
zero-phase filtered ``q``, ``q̇``), and the plant is integrated over each by RK4 at the log's
period, driven by the applied torque of the logged commands in closed form
(:func:`torchvm.identify.actuator.applied_torque`: zero-order hold, delay, lag). The residuals are
the simulated minus the measured ``q`` and ``q̇`` at every sample of every window, each divided by
that signal's noise (the RMS of raw minus filtered), and, where the log has torque sensors, the
applied minus the sensed torque at every sample. A Gaussian prior centred on stage 1's friction,
with its standard errors, keeps what the torque regression determined; the parameters without
one (lag, delay, smoothing) have a weak prior in log space (:data:`LOG_PRIOR`) at their start,
which holds them there along directions the data cannot see. A Levenberg–Marquardt step that
leaves the physical plants (a value overflowing) is rejected like one that does not lower the cost.

Gradients are exact: the residuals of the discrete simulation are differentiated by automatic
differentiation (forward mode, one pass per parameter, which also gives the Gauss–Newton matrix),
and the parameters move by Levenberg–Marquardt steps. The standard errors are those of the
Gauss–Newton matrix at the end (``σ² (JᵀJ)⁻¹`` with the residuals in noise units).

Parameters are fitted through logarithms (``lag = e^x``, ...), so they stay positive.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from .actuator import applied_torque
from .fit import FitSettings, applied_command
from .log import Log
from ..plant import Plant

__all__ = ["RefineSettings", "Windows", "windows_of", "simulate", "simulation_residual", "actuator_start", "fit_actuator", "refine",
           "FREE"]

#: The parameters stage 2 may fit, per joint.
FREE = ("lag", "delay", "smoothing", "viscous", "coulomb", "armature")


#: The standard deviation, in log space, of the prior that holds a refined parameter without a
#: stage-1 standard error (lag, delay, smoothing) near its start where the data cannot see it.
LOG_PRIOR = 2.0


@dataclass(frozen=True)
class RefineSettings:
    """Settings of stage 2.

    Attributes:
        window: length [s] of each shooting window.
        windows: how many windows, spread evenly over the logs.
        iterations: most Levenberg–Marquardt iterations.
        free: the per-joint parameters fitted (:data:`FREE`).
        start_lag, start_delay: the start values [s] of the lag and the delay without torque
            sensors (with them, :func:`actuator_start` finds each joint's; they are not in
            stage 1).
    """

    window: float = 0.1
    windows: int = 16
    iterations: int = 10
    free: tuple[str, ...] = ("lag", "delay", "smoothing", "viscous", "coulomb")
    start_lag: float = 2e-3
    start_delay: float = 1e-3

    def __post_init__(self) -> None:
        unknown = [f for f in self.free if f not in FREE]
        if unknown:
            raise ValueError(f"identify.refine.free: unknown parameter {unknown[0]!r} (parameters: {', '.join(FREE)})")
        for name in ("window", "start_lag", "start_delay"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"identify.refine.{name}: must be a finite number > 0, got {v!r}")
        for name in ("windows", "iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"identify.refine.{name}: must be an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class Windows:
    """The shooting windows of one log: its commands ``u`` (N, n), ``period``, ``payload``; the window
    start samples ``starts`` (W,) and length ``length`` (samples); the measured (filtered) start
    states ``q0``, ``qd0`` (W, n); the raw measured ``q``, ``qd`` (W, length + 1, n) of every
    window; the sensed torque ``tau`` (N, n) or ``None``; the noise levels ``noise_q``,
    ``noise_qd``, ``noise_tau`` (n,)."""

    u: Tensor
    period: float
    payload: bool
    starts: Tensor
    length: int
    q0: Tensor
    qd0: Tensor
    q: Tensor
    qd: Tensor
    tau: Tensor | None
    noise_q: Tensor
    noise_qd: Tensor
    noise_tau: Tensor | None


def windows_of(logs: Sequence[Log], nominal: Plant, settings: RefineSettings, fit: FitSettings = FitSettings()) -> list[Windows]:
    """The shooting windows of ``logs`` (``settings.windows`` in all, spread evenly over the
    usable samples of every log, in proportion to their lengths)."""
    from scipy.signal import butter, filtfilt

    usable = []
    for log in logs:
        edge = int(round(fit.edge / log.period))
        length = max(2, int(round(settings.window / log.period)))
        usable.append((edge, len(log) - edge - length - 1, length))
    total = sum(max(stop - start, 0) for start, stop, _ in usable)
    if total <= 0:
        raise ValueError(f"identify.refine.window: the logs are too short for {settings.window} s windows")
    out = []
    for log, (start, stop, length) in zip(logs, usable):
        share = max(1, round(settings.windows * max(stop - start, 0) / total)) if stop > start else 0
        if not share:
            continue
        b, a = butter(fit.order, fit.cutoff / (0.5 / log.period))
        qf, qdf = filtfilt(b, a, log.q, axis=0), filtfilt(b, a, log.qd, axis=0)
        starts = np.linspace(start, stop, share).round().astype(int)
        idx = starts[:, None] + np.arange(length + 1)[None]
        edge = slice(start, stop)
        noise = lambda raw, filt: torch.from_numpy(np.sqrt(np.mean((raw - filt)[edge] ** 2, axis=0))).clamp(min=1e-9)  # noqa: E731
        tau = None if log.tau_measured is None else torch.from_numpy(log.tau_measured)
        noise_tau = None
        if log.tau_measured is not None:
            noise_tau = noise(log.tau_measured, filtfilt(b, a, log.tau_measured, axis=0))
        out.append(Windows(torch.from_numpy(applied_command(log, nominal)), log.period, log.payload, torch.from_numpy(starts),
                           length, torch.from_numpy(qf[starts]), torch.from_numpy(qdf[starts]),
                           torch.from_numpy(log.q[idx]), torch.from_numpy(log.qd[idx]), tau,
                           noise(log.q, qf), noise(log.qd, qdf), noise_tau))
    return out


def simulate(plant: Plant, w: Windows) -> tuple[Tensor, Tensor]:
    """``(q, q̇)`` (W, length + 1, n) of the plant simulated over every window of ``w`` from its
    measured start, driven by the applied torque of the logged commands (RK4 at the log's period)."""
    h = w.period
    t0 = w.starts.to(w.u) * h
    steps = torch.arange(w.length, dtype=w.u.dtype)
    # the applied torque at every RK4 stage time: t0 + k h + {0, h/2, h}
    stages = t0[:, None, None] + steps[None, :, None] * h + torch.tensor([0.0, 0.5, 1.0], dtype=w.u.dtype) * h
    tau = applied_torque(w.u, h, plant.lag, plant.delay, stages)  # (W, length, 3, n)

    def f(q, qd, t):
        return qd, plant.forward_dynamics(q, qd, t, payload=w.payload)

    q, qd = w.q0, w.qd0
    qs, qds = [q], [qd]
    for k in range(w.length):
        t_a, t_b, t_c = tau[:, k, 0], tau[:, k, 1], tau[:, k, 2]
        k1q, k1v = f(q, qd, t_a)
        k2q, k2v = f(q + 0.5 * h * k1q, qd + 0.5 * h * k1v, t_b)
        k3q, k3v = f(q + 0.5 * h * k2q, qd + 0.5 * h * k2v, t_b)
        k4q, k4v = f(q + h * k3q, qd + h * k3v, t_c)
        q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        qs.append(q)
        qds.append(qd)
    return torch.stack(qs, 1), torch.stack(qds, 1)


def simulation_residual(plant: Plant, windows: Sequence[Windows], torque: bool = True) -> Tensor:
    """The residual vector of stage 2 (module docstring): simulated minus measured ``q`` and ``q̇``
    over every window, and (``torque``) applied minus sensed torque over every sample, in noise
    units."""
    parts = []
    for w in windows:
        q, qd = simulate(plant, w)
        parts += [((q - w.q) / w.noise_q).reshape(-1), ((qd - w.qd) / w.noise_qd).reshape(-1)]
    if torque and any(w.tau is not None for w in windows):
        parts.append(_torque_residual(windows, plant.lag, plant.delay))
    return torch.cat(parts)


#: The grid of :func:`actuator_start`: delays [s] and lags [s].
DELAY_GRID = tuple(i * 5e-4 for i in range(21))  # 0 to 10 ms
LAG_GRID = tuple(2e-4 * 1.35**i for i in range(16))  # 0.2 to 18 ms
#: The shortest lag or delay :func:`fit_actuator` reports, as a fraction of the log's period.
RESOLVABLE = 0.01
#: The samples per log that :func:`actuator_start` scores (its first ones).
START_SAMPLES = 6000


def _torque_errors(windows: Sequence[Windows], lag: Tensor, delay: Tensor, samples: int | None = None) -> list[Tensor]:
    """The applied minus the sensed torque (N', n) of every log with torque sensors, over its first
    ``samples`` samples (all by default), in noise units."""
    out = []
    for w in windows:
        if w.tau is None:
            continue
        u, tau = w.u[:samples], w.tau[:samples]
        times = torch.arange(u.shape[0], dtype=u.dtype) * w.period
        out.append((applied_torque(u, w.period, lag, delay, times) - tau) / w.noise_tau)
    return out


def _torque_residual(windows: Sequence[Windows], lag: Tensor, delay: Tensor) -> Tensor:
    """:func:`_torque_errors` over every sample, as one residual vector."""
    return torch.cat([e.reshape(-1) for e in _torque_errors(windows, lag, delay)])


def actuator_start(windows: Sequence[Windows]) -> tuple[Tensor, Tensor] | None:
    """Each joint's ``(lag, delay)`` (n,) on :data:`LAG_GRID` × :data:`DELAY_GRID` that best
    explains the sensed torque from the commands (:func:`~torchvm.identify.actuator.applied_torque`
    over the first :data:`START_SAMPLES` samples of every log with torque sensors), or ``None``
    without such logs. The joints are independent and the search global: Levenberg–Marquardt then
    starts in the right basin (lag and delay trade off along a valley that a local start rarely
    leaves)."""
    if all(w.tau is None for w in windows):
        return None
    n = windows[0].u.shape[1]
    best = torch.full((n,), math.inf, dtype=torch.float64)
    lag_best, delay_best = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
    with torch.no_grad():
        for lag in LAG_GRID:
            for delay in DELAY_GRID:
                lags, delays = torch.full((n,), lag, dtype=torch.float64), torch.full((n,), delay, dtype=torch.float64)
                cost = sum(e.pow(2).sum(0) for e in _torque_errors(windows, lags, delays, START_SAMPLES))
                better = cost < best
                best = torch.where(better, cost, best)
                lag_best = torch.where(better, lags, lag_best)
                delay_best = torch.where(better, delays, delay_best)
    return lag_best, delay_best


def _levenberg_marquardt(residual, x: Tensor, iterations: int, progress=None) -> tuple[Tensor, Tensor, int, list[float]]:
    """Minimise ``|residual(x)|²`` from ``x`` by Levenberg–Marquardt on the exact (forward-mode)
    Jacobian: ``(x, r, iterations, history)``. A trial step whose residual cannot be formed (a
    ``ValueError``: the step left the physical plants) is rejected like one that does not lower
    the cost; the loop stops when no step lowers it or the relative decrease falls below 1e-9."""
    r = residual(x)
    cost, mu, history, done = float(r @ r), 1e-3, [], 0
    jac = torch.func.jacfwd(residual)
    for done in range(1, iterations + 1):
        J = jac(x)
        JtJ, g = J.T @ J, J.T @ r
        improved, relative = False, 0.0
        for _ in range(12):
            step = torch.linalg.solve(JtJ + mu * torch.diag(torch.diagonal(JtJ).clamp(min=1e-12)), -g)
            trial = x + step
            try:
                r_t = residual(trial)
                c_t = float(r_t @ r_t)
            except ValueError:
                c_t = math.inf
            if math.isfinite(c_t) and c_t < cost:
                x, r, improved = trial, r_t, True
                relative = (cost - c_t) / cost
                cost, mu = c_t, max(mu / 3, 1e-9)
                break
            mu *= 4
        history.append(cost)
        if progress is not None:
            progress(done, cost)
        if not improved or relative < 1e-9:
            break
    return x, r, done, history


def _covariance(residual, x: Tensor, r: Tensor) -> Tensor:
    """``σ² (JᵀJ)⁺`` at ``x`` with ``σ²`` the residual variance per degree of freedom."""
    J = torch.func.jacfwd(residual)(x)
    return float(r @ r) / max(len(r) - len(x), 1) * torch.linalg.pinv(J.T @ J, hermitian=True)


def fit_actuator(windows: Sequence[Windows], iterations: int = 20) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
    """The lag and delay (n,) of every joint from the logs with torque sensors alone, with their
    standard errors: ``(lag, delay, lag_std, delay_std)``, or ``None`` without such logs. The
    sensed torque is the actuator's output for the logged commands, so it identifies the actuator
    without the rest of the plant: from :func:`actuator_start`'s grid point, Levenberg–Marquardt
    on :func:`~torchvm.identify.actuator.applied_torque` (log parameters). A value under
    :data:`RESOLVABLE` times the log's period is reported as 0 (no actuator state for it in a
    closed loop, and no step-size limit from it). A small lag and a delay trade off: their sum is
    what a log determines best."""
    start = actuator_start(windows)
    if start is None:
        return None
    n = start[0].shape[0]
    x0 = torch.cat((start[0].log(), start[1].clamp(min=1e-4).log()))
    residual = lambda x: _torque_residual(windows, x[:n].exp(), x[n:].exp())  # noqa: E731
    x, r, _, _ = _levenberg_marquardt(residual, x0, iterations)
    std = torch.sqrt(torch.diagonal(_covariance(residual, x, r)).clamp(min=0)) * x.exp()
    # a lag or delay under RESOLVABLE of the log's period is none that the log can tell (log
    # parameters drift towards 0 along a flat valley): 0, so no actuator state and no step limit
    values = x.exp()
    values = torch.where(values < RESOLVABLE * windows[0].period, torch.zeros_like(values), values)
    return values[:n], values[n:], std[:n], std[n:]


def refine(plant: Plant, windows: Sequence[Windows], settings: RefineSettings, prior_std: dict[str, Tensor] | None = None,
           progress=None) -> tuple[Plant, dict]:
    """Stage 2 from ``plant`` (stage 1's): ``(plant, info)`` with ``info["std"]`` ``{name: (n,)}``
    standard errors of the fitted parameters, ``info["rms"]`` the residual RMS in noise units and
    ``info["iterations"]``.

    With torque sensors in the logs, the lag and delay come from the sensed torque alone
    (:func:`fit_actuator`) and stay fixed while the simulation error fits the rest of
    ``settings.free``: the motion would otherwise bend the actuator to absorb what the friction
    model lacks. Without them, they start at ``settings.start_*`` (where the plant has none) and
    are fitted with the rest.

    ``prior_std``: stage 1's standard errors ``{name: (n,)}`` of ``viscous``/``coulomb``/``armature``
    (a prior centred on their stage-1 values; an entry that is not finite adds no prior)."""
    n = plant.nq
    free = list(settings.free)
    std: dict[str, Tensor] = {}
    actuator = fit_actuator(windows)
    if actuator is not None:
        lag, delay, std["lag"], std["delay"] = actuator
        base = replace(plant, lag=lag, delay=delay)
        free = [name for name in free if name not in ("lag", "delay")]
    else:
        base = replace(plant, lag=torch.where(plant.lag > 0, plant.lag, torch.full((n,), settings.start_lag)),
                       delay=torch.where(plant.delay > 0, plant.delay, torch.full((n,), settings.start_delay)))
    centre = {name: getattr(plant, name).detach().clone() for name in free}
    floor = 1e-9

    def plant_of(x: Tensor) -> Plant:
        values = {name: x[i * n : (i + 1) * n].exp() for i, name in enumerate(free)}
        return replace(base, **values)

    x0 = torch.cat([getattr(base, name).clamp(min=floor).log() for name in free]).detach()

    def residual(x: Tensor) -> Tensor:
        p = plant_of(x)
        parts = [simulation_residual(p, windows, torque=actuator is None)]
        for i, name in enumerate(free):
            prior = (prior_std or {}).get(name)
            if prior is None:  # a weak prior in log space (a factor e^LOG_PRIOR is one standard deviation)
                parts.append((x[i * n : (i + 1) * n] - x0[i * n : (i + 1) * n]) / LOG_PRIOR)
                continue
            ok = torch.isfinite(prior) & (prior > 0)
            value = x[i * n : (i + 1) * n].exp()
            parts.append(torch.where(ok, (value - centre[name]) / torch.where(ok, prior, torch.ones_like(prior)), torch.zeros_like(value)))
        return torch.cat(parts)

    if not free:
        return base, {"std": std, "rms": math.nan, "iterations": 0, "history": []}
    x, r, iterations, history = _levenberg_marquardt(residual, x0, settings.iterations, progress)
    cov = _covariance(residual, x, r)
    fitted = plant_of(x)
    std_x = torch.sqrt(torch.diagonal(cov).clamp(min=0))
    std.update({name: getattr(fitted, name) * std_x[i * n : (i + 1) * n] for i, name in enumerate(free)})  # d e^x = e^x dx
    return fitted, {"std": std, "rms": math.sqrt(float(r @ r) / len(r)), "iterations": iterations, "history": history}
