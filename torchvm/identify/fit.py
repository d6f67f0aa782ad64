"""Stage 1 of the identification: inverse-dynamics least squares on the regressor.

The applied torque is linear in the plant's inertial, friction and armature parameters (the
Coulomb term with its smoothing fixed)::

    τ_a = Y_arm(q, q̇, q̈) π_arm + payload · Y_payload π_payload + diag(q̇) viscous
          + diag(tanh(q̇ / smoothing)) coulomb + offset + diag(q̈) armature

so the stacked samples of every log give one linear problem ``A p ≈ b`` (:func:`regression`).
Before it, each log is low-pass filtered forwards and backwards (no phase lag; the same filter on
``q``, ``q̇`` and the torque), ``q̈`` is the derivative of the filtered ``q̇``, the filter's edges are
dropped and the samples thinned (:func:`prepare`). The torque is the sensed one where the log has
it, else the one sent (plus the nominal model's gravity where the robot added it).

**Identifiability** (:func:`identifiability`). The columns are scaled to unit norm; a QR
decomposition with column pivoting of the scaled ``A`` gives its rank, the *base parameters* (the
independent columns; every other column is a combination of them) and the condition number of the
scaled base regressor. Weighted least squares (each joint by the inverse of its residual spread)
gives the base parameters' values and standard errors, ``σ² (A_bᵀ A_b)⁻¹``. The scaled regressor's
null space is what the data cannot see: a standard parameter with a component there is reported as
not identifiable on its own.

**The physical fit** (:func:`consistent_fit`). The base parameters need not be a physical body. The
plant is fitted again in its physical parametrisation — log-Cholesky for every body and the payload
(:mod:`torchvm.rigid.inertia`), logarithms of viscous, Coulomb friction and armature — by
Levenberg–Marquardt on the same weighted residual, with a prior that pulls the null-space
components towards the nominal model and does nothing along the directions the data sees. Every
body it returns is consistent by construction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ..rigid.dynamics import gravity_torque
from ..rigid.regressor import PARAMETER_NAMES, torque_regressor
from ..rigid.inertia import from_log_cholesky, to_log_cholesky
from .log import Log, LogError
from ..plant import Plant, payload_transform

__all__ = ["FitSettings", "Samples", "IdentificationError", "prepare", "regression", "Regression", "identifiability",
           "independent_columns",
           "Identifiability", "consistent_fit", "column_names"]


class IdentificationError(ValueError):
    """The logs cannot identify what was asked (an unexcited joint, too few samples): the message
    says what and how to fix it."""


@dataclass(frozen=True)
class FitSettings:
    """Settings of stage 1.

    Attributes:
        cutoff: cut-off frequency [Hz] of the zero-phase Butterworth low-pass applied to ``q``,
            ``q̇`` and the torque.
        order: its order.
        edge: seconds dropped at both ends of every log (the filter's start-up).
        decimate: keep every ``decimate``-th filtered sample.
        smoothing: the Coulomb friction's ``tanh`` scale [rad/s] in the regressor.
        rank_tolerance: a pivot of the scaled regressor below this fraction of the largest one
            ends its rank.
        excitation: a joint whose RMS velocity over the logs is below this [rad/s] is not excited.
        prior: weight of the null-space prior, relative to the data's largest curvature.
        allow_unexcited: fit the other joints and report the unexcited ones as not identified
            (default: refuse, naming them).
    """

    cutoff: float = 10.0
    order: int = 4
    edge: float = 0.25
    decimate: int = 5
    smoothing: float = 0.01
    rank_tolerance: float = 1e-6
    excitation: float = 0.02
    prior: float = 1e-2
    allow_unexcited: bool = False

    def __post_init__(self) -> None:
        for name in ("cutoff", "edge", "smoothing", "rank_tolerance", "excitation", "prior"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0) or (name != "edge" and v == 0):
                raise ValueError(f"identify.{name}: must be a finite number > 0, got {v!r}")
        for name in ("order", "decimate"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"identify.{name}: must be an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class Samples:
    """Filtered samples of one or more logs: ``q``, ``qd``, ``qdd``, ``tau`` (N, n) and ``payload``
    (N,) bool (the tool was mounted); ``noise`` (n,): each joint's torque noise (the RMS of the raw
    torque minus its filtered value); ``logs`` (N,): the log each sample comes from."""

    q: Tensor
    qd: Tensor
    qdd: Tensor
    tau: Tensor
    payload: Tensor
    noise: Tensor
    logs: Tensor

    def __len__(self) -> int:
        return self.q.shape[0]


def applied_command(log: Log, nominal: Plant) -> np.ndarray:
    """The torque the actuators were commanded (N, n): ``tau`` plus, where the robot adds gravity,
    the nominal plant's gravity at the measured ``q`` (what the robot's own model adds)."""
    if not log.gravity_by_robot:
        return log.tau
    q = torch.from_numpy(log.q)
    g = gravity_torque(nominal.model(log.payload), q)
    return log.tau + g.detach().numpy()


def prepare(logs: Sequence[Log], nominal: Plant, settings: FitSettings = FitSettings()) -> Samples:
    """The regression samples of ``logs`` (module docstring); raises :class:`~torchvm.identify.log.LogError`
    for a log of another robot or too short to filter."""
    from scipy.signal import butter, filtfilt

    parts = []
    for index, log in enumerate(logs):
        log.check_robot(nominal.nq)
        fs = 1.0 / log.period
        if not settings.cutoff < fs / 2:
            raise LogError(f"{log.source or 'log'}: the filter's cut-off {settings.cutoff} Hz is not below the Nyquist "
                           f"frequency {fs / 2:g} Hz of its {fs:g} Hz samples")
        b, a = butter(settings.order, settings.cutoff / (fs / 2))
        edge = int(round(settings.edge * fs))
        if len(log) <= 2 * edge + 3 * max(len(a), len(b)):
            raise LogError(f"{log.source or 'log'}: {len(log)} samples are too few to filter "
                           f"({2 * edge} are dropped at the edges)")
        raw = log.tau_measured if log.tau_measured is not None else applied_command(log, nominal)
        q, qd, tau = (filtfilt(b, a, x, axis=0) for x in (log.q, log.qd, raw))
        qdd = np.gradient(qd, log.period, axis=0)
        keep = slice(edge, len(log) - edge, settings.decimate)
        noise = np.sqrt(np.mean((raw - tau)[edge:len(log) - edge] ** 2, axis=0))
        count = len(range(*keep.indices(len(log))))
        parts.append((q[keep], qd[keep], qdd[keep], tau[keep], np.full(count, log.payload), noise, np.full(count, index)))
    cat = lambda k: torch.from_numpy(np.concatenate([p[k] for p in parts]))  # noqa: E731
    noise = torch.from_numpy(np.sqrt(np.mean([p[5] ** 2 for p in parts], axis=0)))
    return Samples(cat(0), cat(1), cat(2), cat(3), cat(4), noise, cat(6))


def column_names(plant: Plant) -> list[str]:
    """Names of the regression's columns: ``<body link>.<parameter>`` (:data:`PARAMETER_NAMES`),
    ``payload.<parameter>``, then ``<joint>.viscous|coulomb|offset|armature``."""
    names = [f"{b}.{p}" for b in plant.robot.body_names for p in PARAMETER_NAMES]
    if plant.payload is not None:
        names += [f"payload.{p}" for p in PARAMETER_NAMES]
    for kind in ("viscous", "coulomb", "offset", "armature"):
        names += [f"{j}.{kind}" for j in plant.robot.joint_names]
    return names


@dataclass(frozen=True)
class Regression:
    """The linear problem ``A p ≈ b``: ``A`` (N n, P), ``b`` (N n,), ``weights`` (N n,) (the inverse
    torque noise of each row's joint), ``names`` (P,) and the parameters of the nominal plant,
    ``nominal`` (P,)."""

    A: Tensor
    b: Tensor
    weights: Tensor
    names: list[str]
    nominal: Tensor


def plant_vector(plant: Plant) -> Tensor:
    """The plant's parameters ``p`` (P,) in :func:`column_names` order."""
    parts = [plant.arm.reshape(-1)] + ([plant.payload] if plant.payload is not None else [])
    return torch.cat(parts + [plant.viscous, plant.coulomb, plant.offset, plant.armature])


def regression(samples: Samples, nominal: Plant, smoothing: float) -> Regression:
    """The stacked regressor of ``samples`` for the parameters of :func:`column_names`."""
    n, robot = nominal.nq, nominal.robot
    q, qd, qdd = samples.q, samples.qd, samples.qdd
    Y = torque_regressor(robot, q, qd, qdd)  # (N, n, 10 n)
    blocks = [Y]
    if nominal.payload is not None:
        body, T = payload_transform(robot, nominal.flange)
        Yp = Y[..., 10 * body : 10 * body + 10] @ T.to(Y)
        blocks.append(Yp * samples.payload.to(Y)[:, None, None])
    eye = torch.eye(n, dtype=Y.dtype)
    blocks += [qd[..., None] * eye, torch.tanh(qd / smoothing)[..., None] * eye, eye.expand(len(samples), n, n),
               qdd[..., None] * eye]
    A = torch.cat(blocks, -1).reshape(len(samples) * n, -1)
    weights = (1.0 / samples.noise.clamp(min=1e-12)).repeat(len(samples))
    return Regression(A, samples.tau.reshape(-1), weights, column_names(nominal), plant_vector(nominal))


@dataclass(frozen=True)
class Identifiability:
    """What the data determines (module docstring).

    Attributes:
        rank: the number of base parameters; columns: their column indices (into ``names``).
        condition: the condition number of the column-scaled base regressor.
        base: ``K`` (rank, P): base parameter ``i`` is ``Σ_k K[i, k] p_k`` (1 on its own column).
        values, std: the weighted least-squares base parameters and their standard errors.
        null: an orthonormal basis (P, P − rank) of the scaled regressor's null space (in the
            scaled coordinates ``scale · p``), scale: the column norms (P,).
        identifiable: (P,) bool: parameters with no component in the null space.
        residual: the weighted residual's RMS per joint after the fit [N·m].
    """

    rank: int
    columns: list[int]
    condition: float
    base: Tensor
    values: Tensor
    std: Tensor
    null: Tensor
    scale: Tensor
    identifiable: Tensor
    residual: Tensor
    names: list[str] = field(default_factory=list)

    def describe(self, i: int, terms: int = 4) -> str:
        """Base parameter ``i`` as a combination of named parameters (its largest terms)."""
        k = self.base[i]
        order = torch.argsort(k.abs(), descending=True)[:terms]
        parts = [f"{float(k[j]):+.4g}·{self.names[j]}" for j in order if abs(float(k[j])) > 1e-12]
        return " ".join(parts) + (" ..." if int((k.abs() > 1e-12).sum()) > terms else "")


def independent_columns(A: np.ndarray, tolerance: float) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The independent columns of ``A`` (N, P) by QR with column pivoting on the columns scaled to
    unit norm, the first of every dependent group (a pivot below ``tolerance`` times the first
    ends them): ``(columns, scale (P,), W)`` with ``W = A / scale``. A column that is zero up to
    rounding (norm ≤ 1e-9 × the largest: a first moment along a vertical first axis, ...) is a
    parameter the data cannot see: it gets scale 1 and a zero column in ``W``, where scaled to unit
    norm its rounding noise would read as an independent column."""
    from scipy.linalg import qr

    scale = np.linalg.norm(A, axis=0)
    dead = scale <= 1e-9 * scale.max()
    scale = np.where(dead, 1.0, scale)
    W = np.where(dead[None, :], 0.0, A / scale)
    _, R, piv = qr(W, mode="economic", pivoting=True)
    diag = np.abs(np.diag(R))
    return sorted(int(c) for c in piv[: int((diag > tolerance * diag[0]).sum())]), scale, W


def identifiability(reg: Regression, tolerance: float, joints: int) -> Identifiability:
    """Rank, base parameters, condition number, null space and the weighted least-squares base
    parameters with their standard errors (module docstring)."""
    from scipy.linalg import solve_triangular

    A = (reg.A * reg.weights[:, None]).numpy()
    b = (reg.b * reg.weights).numpy()
    cols, scale, W = independent_columns(A, tolerance)
    rank = len(cols)
    # base parameters: W_dep = W_b K_s (scaled); base value β_i = p_i + Σ_d K[i, d] p_d (unscaled)
    Wb = W[:, cols]
    P = W.shape[1]
    Ks, *_ = np.linalg.lstsq(Wb, W, rcond=None)  # (rank, P): W ≈ W_b Ks
    K = Ks * scale[None, :] / scale[cols][:, None]
    K[np.abs(K) < 1e-12] = 0.0
    Ab = A[:, cols]
    Qb, Rb = np.linalg.qr(Ab / scale[cols])
    beta_s = solve_triangular(Rb, Qb.T @ b)
    beta = beta_s / scale[cols]
    resid = b - Ab @ beta
    dof = max(len(b) - rank, 1)
    sigma2 = float(resid @ resid) / dof
    Rinv = solve_triangular(Rb, np.eye(rank))
    cov = sigma2 * (Rinv @ Rinv.T) / np.outer(scale[cols], scale[cols])
    s = np.linalg.svd(W, compute_uv=True, full_matrices=False)
    U, sv, Vt = s
    null = Vt[sv <= tolerance * sv[0]].T if rank < P else np.zeros((P, 0))
    if null.shape[1] < P - rank:  # the SVD's and the QR's ranks disagree at the tolerance: take the smallest
        null = Vt[-(P - rank):].T
    identifiable = np.linalg.norm(null, axis=1) < 1e-6
    cond = float(np.linalg.cond(Wb))
    raw = (reg.b - reg.A @ torch.from_numpy(_expand(beta, cols, K, P)))  # unweighted residual
    rms = raw.reshape(-1, joints).pow(2).mean(0).sqrt()
    return Identifiability(rank, cols, cond, torch.from_numpy(K), torch.from_numpy(beta), torch.from_numpy(np.sqrt(np.diag(cov))),
                           torch.from_numpy(null), torch.from_numpy(scale), torch.from_numpy(identifiable), rms, list(reg.names))


def _expand(beta: np.ndarray, cols: list[int], K: np.ndarray, P: int) -> np.ndarray:
    """A parameter vector (P,) with the base parameters ``beta`` on their columns and 0 elsewhere
    (it predicts what the base parameters predict)."""
    p = np.zeros(P)
    p[cols] = beta
    return p


def consistent_fit(reg: Regression, ident: Identifiability, nominal: Plant, settings: FitSettings,
                   start: Plant | None = None) -> tuple[Plant, dict]:
    """The physical plant closest to the data (module docstring): ``(plant, info)`` with ``info``
    holding the optimiser's ``iterations``, ``cost`` and ``status`` and the standard errors ``std``
    (P,) of the plant's parameters (``nan`` where not identifiable)."""
    from scipy.optimize import least_squares

    n = nominal.nq
    has_payload = nominal.payload is not None
    A = reg.A * reg.weights[:, None]
    b = reg.b * reg.weights
    Q, R = torch.linalg.qr(A)
    z = Q.T @ b
    scale = ident.scale
    null = ident.null
    p_nom = reg.nominal
    curvature = float(torch.linalg.matrix_norm(R / scale, 2)) ** 2
    lam = math.sqrt(settings.prior * curvature)
    init = start or nominal
    floor = 1e-6

    def unpack(x: Tensor) -> Tensor:
        k = 10 * n
        parts = [from_log_cholesky(x[:k].reshape(n, 10)).reshape(-1)]
        if has_payload:
            parts.append(from_log_cholesky(x[k : k + 10]))
            k += 10
        viscous, coulomb, offset, armature = x[k : k + n], x[k + n : k + 2 * n], x[k + 2 * n : k + 3 * n], x[k + 3 * n :]
        return torch.cat(parts + [viscous.exp(), coulomb.exp(), offset, armature.exp()])

    def start_vector(plant: Plant) -> Tensor:
        parts = [to_log_cholesky(plant.arm).reshape(-1)] + ([to_log_cholesky(plant.payload)] if has_payload else [])
        pos = lambda v: torch.log(v.clamp(min=floor))  # noqa: E731
        return torch.cat(parts + [pos(plant.viscous), pos(plant.coulomb), plant.offset, pos(plant.armature)])

    def residual(x: Tensor) -> Tensor:
        p = unpack(x)
        data = R @ p - z
        prior = lam * (null.T @ (scale * (p - p_nom)))
        return torch.cat((data, prior))

    M = torch.cat((R, lam * null.T * scale))  # the residual is M unpack(x) − [z; prior target]

    def fun(x):
        return residual(torch.from_numpy(x)).numpy()

    def jac(x):
        return (M @ torch.func.jacfwd(unpack)(torch.from_numpy(x))).numpy()

    x0 = start_vector(init).numpy()
    # a trial step that overflows (exp of a log-Cholesky coordinate) has an infinite cost, which
    # the trust region rejects; numpy's overflow warning about it says nothing to the user
    with np.errstate(over="ignore"):
        result = least_squares(fun, x0, jac=jac, method="trf", x_scale="jac", xtol=1e-8, ftol=1e-7, gtol=1e-8,
                               max_nfev=400)
    x = torch.from_numpy(result.x)
    p = unpack(x)
    plant = _plant_of(p, nominal)
    # standard errors from the data alone (delta method), nan where the data cannot see the parameter
    Jp = torch.func.jacfwd(unpack)(x)  # (P, dim x)
    Jd = R @ Jp
    sigma2 = float(((R @ p - z) ** 2).sum() + ((b - Q @ z) ** 2).sum()) / max(len(b) - ident.rank, 1)
    cov = sigma2 * Jp @ torch.linalg.pinv(Jd.T @ Jd, hermitian=True) @ Jp.T
    std = torch.sqrt(torch.diagonal(cov).clamp(min=0.0))
    std = torch.where(ident.identifiable, std, torch.full_like(std, math.nan))
    return plant, {"iterations": int(result.nfev), "cost": float(result.cost), "status": str(result.message), "std": std}


def _plant_of(p: Tensor, nominal: Plant) -> Plant:
    """The plant with the parameters ``p`` (:func:`column_names` order; lag, delay and smoothing
    from ``nominal``)."""
    from dataclasses import replace

    n = nominal.nq
    k = 10 * n
    arm = p[:k].reshape(n, 10)
    payload = None
    if nominal.payload is not None:
        payload = p[k : k + 10]
        k += 10
    return replace(nominal, arm=arm, payload=payload, viscous=p[k : k + n], coulomb=p[k + n : k + 2 * n],
                   offset=p[k + 2 * n : k + 3 * n], armature=p[k + 3 * n : k + 4 * n])
