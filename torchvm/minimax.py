"""A min–max solver: trust-region SQP on the epigraph form, with a Clarke-stationarity certificate.

The problem, over ``x`` (P,) (the tuner's flattened log-parameters θ)::

    minimise  φ(x) = max_i J_i(x) + p(x)      subject to  lo <= x <= hi,

where the ``J_i`` are the per-scenario costs and ``p`` a smooth penalty (the paper's soft limits).
In epigraph form, ``min_{x, t} t + p(x)`` subject to ``J_i(x) <= t``: the Lagrangian is
``t + p(x) + Σ_i λ_i (J_i(x) − t)`` and its stationarity in ``t`` makes ``λ`` a convex combination.

One iteration at ``x`` (per start) solves the quadratic programme, in ``(d, t)``::

    min  t + p(x + d) + ½ dᵀ B d   s.t.  J_i + G_i d <= t  (every i),  |d|∞ <= Δ,  lo <= x + d <= hi,

with ``G_i = ∇J_i(x)`` (all rows from one adjoint pass), the soft-limit penalty ``p`` kept exact
(it is piecewise quadratic: auxiliary variables make it a QP term), and ``B`` a damped-BFGS
approximation of the Hessian of ``Σ λ_i J_i`` (updated with the QP's multipliers ``λ``; the first
pair sets its scale, ``sᵀy / sᵀs``). The step is taken when the true ``φ`` drops by at least
``accept`` times what the model predicted (the ratio ρ); a rejected step shrinks the radius to a
quarter of its length, a step with ρ > 3/4 on the boundary doubles it (a textbook trust-region SQP
for minimax problems; GRANSO's BFGS-SQP and HANSO's BFGS are its relatives for nonsmooth H∞
tuning). Trial points update ``B`` unless the model missed by more than its own prediction
(ρ < −1: past a cliff, such as the integrator's stability edge) or the rollout diverged. Before
the first pair ``B`` is nearly zero, so the first step is the linear programme's and fills the
trust region. Where both the predicted and the actual decrease are at the rounding level of ``φ``,
the values cannot rank two points and a step is taken if it lowers the stationarity measure.

**Certificate.** At every accepted point a scenario is *active* when, to first order, it reaches the
max within a θ distance ``r = active_radius``: ``max J − J_i <= r (‖∇J_i‖ + ‖∇J_max‖)`` (a
Goldstein-style ε-ball, independent of the cost's scale). The stationarity measure is

    ω(x) = min { ‖Π(Σ_{i active} λ_i ∇J_i + ∇p)‖₂ : λ >= 0, Σ λ_i = 1 },

the norm of the smallest convex combination of the active gradients plus the penalty gradient
(Π drops the components that push against an active hard bound), in θ units. ``ω = 0`` is Clarke
stationarity of φ; the solver stops once ``ω <= tolerance``. Any feasible ``λ`` bounds ω from above,
so an inexact QP solution can only make the certificate more conservative.

The QPs are solved with Clarabel (an interior-point solver, maintained by the Oxford control group):
it takes a positive semi-definite objective (the epigraph variable ``t`` has no curvature), returns
the multipliers, and copes with many nearly active, degenerate constraints (dozens of scenarios tied
at the max), where active-set methods can cycle; the problems are tiny (at most 2P + 1 variables,
B + 4P constraints), so its cost is negligible beside one rollout.

Every start runs in lockstep so that all trial points of an iteration are evaluated in one batched
call (the fast path simulates one parameter row per rollout row).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "SolverSettings",
    "Certificate",
    "SoftLimits",
    "Start",
    "certificate",
    "MinimaxSQP",
    "LimitedMemorySQP",
    "minimax_solver",
    "HESSIANS",
    "minimize_max",
]

#: Relative size of a change in φ that rounding alone can make (a few hundred ulps of float64).
ROUNDING = 1e-13

#: ``evaluate(X (M, P)) -> (J (M, B), G (M, B, P))``: costs and their gradients at M points.
Evaluate = Callable[[Tensor], tuple[Tensor, Tensor]]

#: ``SolverSettings.hessian`` values.
HESSIANS = ("auto", "dense", "limited")


@dataclass(frozen=True)
class SolverSettings:
    """Settings of :class:`MinimaxSQP`.

    Attributes:
        iterations: most iterations (per call of :meth:`MinimaxSQP.run`).
        tolerance: stop when the stationarity measure ω (θ units) is at most this.
        active_radius: scenario ``i`` is active if ``max J − J_i <= active_radius (‖∇J_i‖ + ‖∇J_max‖)``
            (θ units: it reaches the max within this distance, to first order); ``None``: the
            tolerance's value, so that a tighter tolerance also asks for a closer point.
        radius: initial trust radius (∞-norm, θ units).
        radius_max: largest trust radius.
        radius_min: the run stops ("trust region collapsed") when the radius falls below this.
        accept: a step is taken when the actual decrease is at least this fraction of the predicted one.
        hessian: ``"dense"`` (:class:`MinimaxSQP`: dense damped BFGS, the QP in ``(d, t)`` with an
            ∞-norm trust region), ``"limited"`` (:class:`LimitedMemorySQP`: limited-memory BFGS, the
            QP solved in its dual over the scenario multipliers, a 2-norm trust region) or ``"auto"``:
            dense up to ``dense_max`` parameters, limited above (:func:`minimax_solver`).
        memory: curvature pairs kept by the limited-memory matrix.
        dense_max: the most parameters ``"auto"`` solves with the dense matrix.
    """

    iterations: int = 100
    tolerance: float = 1e-6
    active_radius: float | None = None
    radius: float = 0.5
    radius_max: float = 4.0
    radius_min: float = 1e-10
    accept: float = 1e-4
    hessian: str = "auto"
    memory: int = 20
    dense_max: int = 200

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"tuner.steps: must be >= 0, got {self.iterations}")
        for name in ("tolerance", "radius", "radius_max", "radius_min"):
            if not getattr(self, name) > 0:
                raise ValueError(f"tuner.{name}: must be > 0, got {getattr(self, name)}")
        if self.active_radius is not None and not self.active_radius > 0:
            raise ValueError(f"tuner.active_radius: must be > 0 or null, got {self.active_radius}")
        if not 0 < self.accept < 0.25:
            raise ValueError(f"tuner.accept: must be in (0, 0.25), got {self.accept}")
        if self.radius > self.radius_max:
            raise ValueError(f"tuner.radius: must be <= radius_max ({self.radius_max}), got {self.radius}")
        if self.hessian not in HESSIANS:
            raise ValueError(f"tuner.hessian: must be one of {', '.join(map(repr, HESSIANS))}, got {self.hessian!r}")
        for name in ("memory", "dense_max"):
            if getattr(self, name) < 1:
                raise ValueError(f"tuner.{name}: must be >= 1, got {getattr(self, name)}")

    def limited(self, parameters: int) -> bool:
        """Whether a problem of ``parameters`` unknowns is solved with the limited-memory matrix."""
        return self.hessian == "limited" or (self.hessian == "auto" and parameters > self.dense_max)


@dataclass(frozen=True)
class SoftLimits:
    """The smooth penalty ``p(x) = weight · Σ_j max(0, x_j − upper_j)² + ½ Σ_j decay_j (x_j − centre_j)²``
    (``upper_j = +inf``: no limit; ``decay = None``: no second term).

    ``upper`` (P,) in θ units: ``ln(limit / scale)`` of the paper's soft limits; ``decay`` (P,) ``≥ 0``
    and ``centre`` (P,): a weight decay towards ``centre`` (the tuner's ``weight_decay`` on the
    entries of network weights, towards their start)."""

    upper: Tensor
    weight: float = 1.0
    decay: Tensor | None = None
    centre: Tensor | None = None

    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(p (...), ∇p (..., P), diag ∇²p (..., P))`` at ``x`` (..., P)."""
        excess = torch.clamp(x - self.upper.to(x), min=0.0)
        p, g, h = (self.weight * (excess**2).sum(-1), 2 * self.weight * excess,
                   2 * self.weight * (x > self.upper.to(x)).to(x))
        if self.decay is None:
            return p, g, h
        gamma, offset = self.decay.to(x), x - self.centre.to(x)
        return p + 0.5 * (gamma * offset**2).sum(-1), g + gamma * offset, h + gamma


@dataclass
class Certificate:
    """Clarke stationarity at a point: ``measure`` ω (θ units), the ``active`` scenario indices and
    their ``multipliers`` λ (≥ 0, summing to one) of the smallest convex combination."""

    measure: float
    active: list[int]
    multipliers: list[float]


def _solve_qp(P: np.ndarray, q: np.ndarray, A: np.ndarray, b: np.ndarray, n_eq: int = 0):
    """``min ½ vᵀPv + qᵀv`` s.t. the first ``n_eq`` rows of ``A v = b`` hold with equality and the
    others as ``A v <= b``; returns ``(v, z)`` (z: the rows' multipliers) or raises ``ArithmeticError``."""
    import clarabel
    from scipy import sparse

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-12
    settings.tol_feas = 1e-12
    settings.tol_ktratio = 1e-10
    settings.max_iter = 400
    cones = ([clarabel.ZeroConeT(n_eq)] if n_eq else []) + [clarabel.NonnegativeConeT(A.shape[0] - n_eq)]
    solver = clarabel.DefaultSolver(sparse.triu(sparse.csc_matrix(P)).tocsc(), q, sparse.csc_matrix(A), b, cones, settings)
    sol = solver.solve()
    status = str(sol.status)
    if "Solved" not in status:  # Solved or AlmostSolved
        raise ArithmeticError(f"QP subproblem not solved ({status})")
    return np.asarray(sol.x), np.asarray(sol.z)


#: A coordinate this close to a hard bound (relative) is on it: the interior-point QP solutions stop
#: about this far inside, and steps that end there are snapped onto the bound.
BOUND_SNAP = 1e-9


def _bound_mask(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates at their lower / upper hard bound."""
    eps = BOUND_SNAP * np.maximum(1.0, np.abs(x))
    return x <= lo + eps, x >= hi - eps


def _project(g: np.ndarray, at_lo: np.ndarray, at_hi: np.ndarray) -> np.ndarray:
    """Drop the parts of ``g`` that only push against an active bound (they cannot be descended)."""
    g = g.copy()
    g[at_lo] = np.minimum(g[at_lo], 0.0)
    g[at_hi] = np.maximum(g[at_hi], 0.0)
    return g


def certificate(J: Tensor, G: Tensor, gp: Tensor, x: Tensor, lo: Tensor, hi: Tensor, active_radius: float) -> Certificate:
    """The stationarity certificate at one point (module docstring): ``J`` (B,), ``G`` (B, P),
    penalty gradient ``gp`` (P,), the point ``x`` (P,) and its hard bounds ``lo``, ``hi`` (P,)."""
    Jn, Gn, g0 = J.double().cpu().numpy(), G.double().cpu().numpy(), gp.double().cpu().numpy()
    if not (np.isfinite(Jn).all() and np.isfinite(Gn).all() and np.isfinite(g0).all()) or not len(Jn):
        return Certificate(math.inf, [], [])  # no certificate at a point with non-finite costs or gradients
    at_lo, at_hi = _bound_mask(x.double().cpu().numpy(), lo.double().cpu().numpy(), hi.double().cpu().numpy())
    i_top = int(Jn.argmax())
    norms = np.linalg.norm(Gn, axis=1)
    active = np.flatnonzero(Jn[i_top] - Jn <= active_radius * (norms + norms[i_top]))
    A = Gn[active].T  # (P, k)
    k = len(active)
    if k == 1:
        lam = np.ones(1)
    else:
        free = ~(at_lo | at_hi)  # bound coordinates: their residual is projected, so leave them out of the fit
        M = A[free]
        scale = max(np.abs(M).max(initial=0.0), np.abs(g0[free]).max(initial=0.0), 1e-300)
        M, c = M / scale, g0[free] / scale
        Aeq = np.vstack([np.ones((1, k)), -np.eye(k)])
        beq = np.concatenate([[1.0], np.zeros(k)])
        try:
            lam, _ = _solve_qp(M.T @ M + 1e-14 * np.eye(k), M.T @ c, Aeq, beq, n_eq=1)
        except ArithmeticError:
            lam = np.full(k, 1.0 / k)
        lam = np.maximum(lam, 0.0)
        lam = lam / lam.sum() if lam.sum() > 0 else np.full(k, 1.0 / k)
    residual = _project(A @ lam + g0, at_lo, at_hi)
    return Certificate(float(np.linalg.norm(residual)), [int(i) for i in active], [float(v) for v in lam])


@dataclass
class Start:
    """The state of one start of the solver (all tensors float64 on the CPU).

    Attributes:
        x: the current point (P,); J, G: its costs (B,) and gradients (B, P); phi: φ(x).
        H: the BFGS approximation (P, P) of the Hessian of Σ λ_i J_i (dense mode; empty in the
            limited-memory mode, whose matrix is ``memory``).
        radius: the trust radius.
        certificate: at ``x``.
        status: ``"running"``, ``"converged"``, ``"budget"`` (iterations used up),
            ``"collapsed"`` (trust radius below ``radius_min``, or steps at the rounding level that no
            longer lower the measure, before the certificate), ``"diverged"`` (its rollout diverged at the start point), ``"failed"``
            (a QP subproblem could not be solved) or ``"pruned"`` (stopped by :meth:`MinimaxSQP.halve`
            or :meth:`MinimaxSQP.settle`).
        iterations: iterations taken; accepted: steps accepted.
        scaled: whether ``H`` has been scaled by its first curvature pair.
        memory: the limited-memory matrix ``{"S" (k, P), "Y" (k, P), "sigma"}``: its last ``k`` step
            and gradient-difference pairs and the base ``σ I`` (:class:`LimitedMemorySQP`; else ``None``).
    """

    x: Tensor
    J: Tensor
    G: Tensor
    phi: float
    H: Tensor
    radius: float
    certificate: Certificate
    status: str = "running"
    iterations: int = 0
    accepted: int = 0
    scaled: bool = False
    last: dict = field(default_factory=dict)
    memory: dict | None = None

    def to_dict(self) -> dict:
        def copy(v):
            return v.clone() if isinstance(v, Tensor) else {k: copy(e) for k, e in v.items()} if isinstance(v, dict) else v

        return {k: copy(v) for k, v in vars(self).items() if k != "certificate"} | {
            "certificate": vars(self.certificate).copy()}

    @classmethod
    def from_dict(cls, d: dict) -> Start:
        return cls(**{k: v for k, v in d.items() if k != "certificate"}, certificate=Certificate(**d["certificate"]))


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A⁻¹ b``; ``ArithmeticError`` where ``A`` is singular or the result is not finite (the
    solver then restarts its curvature, in both modes)."""
    try:
        x = np.linalg.solve(A, b)
    except np.linalg.LinAlgError as exc:
        raise ArithmeticError(f"singular limited-memory matrix ({exc})") from None
    if not np.all(np.isfinite(x)):
        raise ArithmeticError("limited-memory matrix not finite")
    return x


def _rank(phi: float) -> float:
    """φ for ranking starts: a non-finite φ (NaN included, which never compares lower) as +∞."""
    return phi if math.isfinite(phi) else math.inf


def _finite(J: Tensor, G: Tensor) -> bool:
    """Whether a point's costs and gradients are all finite (else it counts as diverged)."""
    return bool(torch.isfinite(J).all()) and bool(torch.isfinite(G).all())


def powell_damped(d, y, Bd):
    """Powell's damping of a BFGS pair: ``(y', sᵀy', sᵀBs)`` with ``y' = θy + (1 − θ)Bs`` where
    ``sᵀy < 0.2 sᵀBs`` (so ``sᵀy' = 0.2 sᵀBs > 0`` and the update stays positive definite), else ``y``;
    ``None`` when ``sᵀBs`` is negligible (no update). ``d``, ``y``, ``Bd`` (P,): tensors or arrays."""
    dBd, sy = float(d @ Bd), float(d @ y)
    if dBd <= 1e-300 * max(1.0, float(d @ d)):
        return None
    if sy < 0.2 * dBd:
        theta = 0.8 * dBd / (dBd - sy)
        y = theta * y + (1 - theta) * Bd
        sy = float(d @ y)
    return y, sy, dBd


class MinimaxSQP:
    """The solver over ``N`` starts in lockstep.

    Args:
        penalty: the smooth penalty (:class:`SoftLimits`).
        lo, hi: hard bounds (P,) (``±inf`` where none).
        settings: :class:`SolverSettings`.
    """

    def __init__(self, penalty: SoftLimits, lo: Tensor, hi: Tensor, settings: SolverSettings):
        self.penalty, self.lo, self.hi, self.settings = penalty, lo.double(), hi.double(), settings
        self.starts: list[Start] = []

    # ------------------------------------------------------------------ points
    def _objective(self, x: Tensor, J: Tensor) -> float:
        return float(J.max()) + float(self.penalty(x)[0])

    def _certify(self, x: Tensor, J: Tensor, G: Tensor) -> Certificate:
        r = self.settings.active_radius
        return certificate(J, G, self.penalty(x)[1], x, self.lo, self.hi, self.settings.tolerance if r is None else r)

    def initialise(self, X0: Tensor, evaluate: Evaluate) -> None:
        """Evaluate the starts ``X0`` (N, P) (clipped into the hard bounds is an error: they must lie
        inside) and certify them; a start that is already stationary is ``converged`` at once."""
        X0 = X0.double()
        if X0.ndim != 2 or X0.shape[0] == 0 or X0.shape[1] != len(self.lo):
            raise ValueError(f"starts: expected start points of shape (N >= 1, {len(self.lo)}), got {tuple(X0.shape)}")
        outside = (X0 < self.lo) | (X0 > self.hi)
        if bool(outside.any()):
            n, j = (int(v) for v in outside.nonzero()[0])
            raise ValueError(f"tuner.bounds: start {n} has θ[{j}] = {float(X0[n, j]):.6g} outside "
                             f"[{float(self.lo[j]):.6g}, {float(self.hi[j]):.6g}]")
        J, G = evaluate(X0)
        if J.ndim != 2 or J.shape[1] == 0:
            raise ValueError(f"scenarios: the min–max needs at least one scenario, the costs have shape {tuple(J.shape)}")
        P = X0.shape[1]
        self.starts = []
        for n in range(X0.shape[0]):
            finite = _finite(J[n], G[n])
            cert = self._certify(X0[n], J[n], G[n]) if finite else Certificate(math.inf, [], [])
            s = Start(X0[n].clone(), J[n].clone(), G[n].clone(), self._objective(X0[n], J[n]) if finite else math.inf,
                      self._fresh_curvature(P), self.settings.radius, cert)
            if not finite:
                s.status = "diverged"
            elif cert.measure <= self.settings.tolerance:
                s.status = "converged"
            self.starts.append(s)
        self._initial_hessians()

    #: A step at least this fraction of the trust radius long is on its boundary (the radius may grow).
    boundary = 0.99

    def _fresh_curvature(self, P: int) -> Tensor:
        return torch.eye(P, dtype=torch.float64)

    def _flat_curvature(self, s: Start, value: float) -> None:
        s.H = torch.eye(len(s.x), dtype=torch.float64) * value

    def _size(self, d: Tensor) -> float:
        """The length of a step in the trust region's norm (∞-norm)."""
        return float(d.abs().max())

    def _restart_curvature(self, s: Start) -> None:
        """After a QP failure: the curvature restarts from a multiple of the identity (the geometric
        mean of its eigenvalues)."""
        eig = torch.linalg.eigvalsh(s.H).clamp(min=1e-300)
        s.H = torch.eye(len(s.x), dtype=torch.float64) * float(eig.log().mean().exp())

    def _initial_hessians(self) -> None:
        """A nearly flat ``H`` before the first curvature pair (``1e-6 |φ| / radius²``): the first step
        is the linear programme's and fills the trust region. Costs whose local gradients ripple
        (finite-horizon L2 gains of lightly damped loops do) mislead a curvature guessed from the
        gradient's size into tiny first steps."""
        for s in self.starts:
            if not s.scaled and s.status != "diverged":
                self._flat_curvature(s, max(1e-6 * abs(s.phi) / s.radius**2, 1e-300))

    def rescenario(self, evaluate: Evaluate) -> None:
        """Re-evaluate every start at its point for a new scenario set (warm start: ``H`` and the
        radius are kept; a converged start runs again if its new certificate fails)."""
        X = torch.stack([s.x for s in self.starts])
        J, G = evaluate(X)
        for n, s in enumerate(self.starts):
            if s.status in ("failed", "diverged"):
                continue
            if not _finite(J[n], G[n]):
                s.J, s.G, s.phi = J[n].clone(), G[n].clone(), math.inf
                s.certificate, s.status = Certificate(math.inf, [], []), "diverged"
                continue
            s.J, s.G, s.phi = J[n].clone(), G[n].clone(), self._objective(s.x, J[n])
            s.certificate = self._certify(s.x, s.J, s.G)
            s.status = "converged" if s.certificate.measure <= self.settings.tolerance else "running"
            s.radius = max(s.radius, 1e3 * self.settings.radius_min)

    # ----------------------------------------------------------------- one QP
    def _step(self, s: Start) -> tuple[Tensor, np.ndarray, float]:
        """The QP step ``d`` (P,), its multipliers λ (B,) and the predicted decrease.

        The soft limits enter the QP exactly (not linearised): ``p(x + d) = w Σ_j e_j²`` with
        ``e_j >= max(0, x_j + d_j − upper_j)`` on the limited entries, so the model is exact but for
        the linearised costs and the quasi-Newton curvature ``B``."""
        x, J, G = s.x.numpy(), s.J.numpy(), s.G.numpy()
        H = s.H.numpy()
        B, P = G.shape
        limited = np.flatnonzero(np.isfinite(self.penalty.upper.numpy()))
        L, w = len(limited), self.penalty.weight
        top = J.max()
        scale = max(abs(top), np.abs(G).max() * s.radius, 1e-300)
        upper = np.minimum(s.radius, self.hi.numpy() - x)
        lower = np.minimum(s.radius, x - self.lo.numpy())
        n = P + 1 + L  # v = (d, t, e)
        Q = np.zeros((n, n))
        Q[:P, :P] = H / scale
        Q[P + 1 :, P + 1 :] = 2 * w * np.eye(L) / scale
        q = np.zeros(n)
        q[P] = 1.0
        if self.penalty.decay is not None:  # ½ Σ γ (x + d − centre)²: exact in the QP as well
            gamma = self.penalty.decay.numpy()
            Q[np.arange(P), np.arange(P)] += gamma / scale
            q[:P] += gamma * (x - self.penalty.centre.numpy()) / scale
        rows = [np.hstack([G / scale, -np.ones((B, 1)), np.zeros((B, L))]),
                np.hstack([np.eye(P), np.zeros((P, 1 + L))]),
                np.hstack([-np.eye(P), np.zeros((P, 1 + L))])]
        rhs = [-(J - top) / scale, upper, lower]
        if L:
            pick = np.eye(P)[limited]  # (L, P)
            rows += [np.hstack([np.zeros((L, P + 1)), -np.eye(L)]), np.hstack([pick, np.zeros((L, 1)), -np.eye(L)])]
            rhs += [np.zeros(L), self.penalty.upper.numpy()[limited] - x[limited]]
        v, z = _solve_qp(Q, q, np.vstack(rows), np.concatenate(rhs))
        return self._finish(s, np.clip(v[:P], -lower, upper), z[:B])

    def _quadratic(self, s: Start, d: np.ndarray) -> float:
        """``½ dᵀBd`` of the start's quasi-Newton matrix."""
        return 0.5 * d @ s.H.numpy() @ d

    def _finish(self, s: Start, d: np.ndarray, lam: np.ndarray) -> tuple[Tensor, np.ndarray, float]:
        """A QP's step ``d`` snapped onto the hard bounds it reaches, its multipliers ``lam`` made a
        convex combination (the top scenario alone if they vanish), and the decrease the model
        predicts for it (the linearised max, the exact penalty and ``½ dᵀBd``)."""
        x, J, G = s.x.numpy(), s.J.numpy(), s.G.numpy()
        lo, hi = self.lo.numpy(), self.hi.numpy()
        at_lo, at_hi = _bound_mask(x + d, lo, hi)
        d = np.where(at_lo, lo - x, np.where(at_hi, hi - x, d))
        lam = np.maximum(lam, 0.0)
        lam = lam / lam.sum() if lam.sum() > 0 else np.eye(len(J))[int(J.argmax())]
        step = torch.from_numpy(d)
        model = (J + G @ d).max() + float(self.penalty(s.x + step)[0]) + self._quadratic(s, d)
        return step, lam, float(s.phi - model)

    def _bfgs(self, s: Start, d: Tensor, y: Tensor) -> None:
        """Damped BFGS update (Powell) of ``s.H`` with the pair ``(d, y)``; the first pair also sets
        the scale of ``H`` (``sᵀy / sᵀs``, the curvature along the first step)."""
        sy = float(d @ y)
        if not s.scaled and sy > 0:
            s.H = torch.eye(len(d), dtype=torch.float64) * (sy / float(d @ d))
            s.scaled = True
        Hd = s.H @ d
        damped = powell_damped(d, y, Hd)
        if damped is None:
            return
        y, sy, dHd = damped
        s.H = s.H - torch.outer(Hd, Hd) / dHd + torch.outer(y, y) / sy
        s.H = 0.5 * (s.H + s.H.T)

    # -------------------------------------------------------------- iterations
    def iterate(self, evaluate: Evaluate) -> list[dict]:
        """One iteration of every running start (their trial points evaluated in one call).

        Returns one record per running start: ``start``, ``accepted``, ``ratio``, ``radius`` (after
        the update), ``predicted``, ``actual`` decrease and ``step`` (∞-norm)."""
        cfg = self.settings
        running = [n for n, s in enumerate(self.starts) if s.status == "running"]
        if not running:
            return []
        steps = {}
        for n in running:
            s = self.starts[n]
            try:
                steps[n] = self._step(s)
            except ArithmeticError:
                # an ill-conditioned BFGS matrix can stall the interior-point solver: restart it
                self._restart_curvature(s)
                try:
                    steps[n] = self._step(s)
                except ArithmeticError as exc:
                    s.status, s.last = "failed", {"error": str(exc)}
        running = [n for n in running if n in steps]
        if not running:
            return []
        trial = torch.stack([self.starts[n].x + steps[n][0] for n in running])
        Jt, Gt = evaluate(trial)
        records = []
        for k, n in enumerate(running):
            s = self.starts[n]
            d, lam, predicted = steps[n]
            # a trial with a non-finite cost or gradient is a diverged point: rejected, no curvature
            phi_t = self._objective(trial[k], Jt[k]) if _finite(Jt[k], Gt[k]) else math.inf
            actual = s.phi - phi_t
            ratio = actual / predicted if predicted > 0 else (1.0 if actual >= 0 else -1.0)
            if not math.isfinite(phi_t):
                ratio = -math.inf
            if ratio >= -1.0:  # past a cliff (the model off by more than its own prediction) the
                # secant says nothing about the local curvature, and a diverged trial carries none
                self._bfgs(s, d, (Gt[k] - s.G).T @ torch.from_numpy(lam))
            norm = self._size(d)
            cert_t = None
            noise = ROUNDING * max(abs(s.phi), 1e-300)
            if math.isfinite(phi_t) and abs(predicted) <= noise and abs(actual) <= noise:
                # both decreases are at the rounding level of φ: the values cannot rank the points,
                # so the step is taken if it lowers the stationarity measure (gradients still can)
                cert_t = self._certify(trial[k], Jt[k], Gt[k])
                accepted, ratio = cert_t.measure < s.certificate.measure, 1.0
            else:
                accepted = predicted > 0 and ratio >= cfg.accept
                if not accepted:
                    s.radius = 0.25 * norm
                elif ratio > 0.75 and norm >= self.boundary * s.radius:
                    s.radius = min(2.0 * s.radius, cfg.radius_max)
            if accepted:
                s.x, s.J, s.G, s.phi = trial[k].clone(), Jt[k].clone(), Gt[k].clone(), phi_t
                s.certificate = cert_t or self._certify(s.x, s.J, s.G)
                s.accepted += 1
            s.iterations += 1
            if s.certificate.measure <= cfg.tolerance:
                s.status = "converged"
            elif s.radius < cfg.radius_min:
                s.status = "collapsed"
            elif not accepted and cert_t is not None:
                s.status = "collapsed"  # at the rounding level and no lower measure: no progress is possible
            s.last = {"accepted": accepted, "ratio": ratio, "predicted": predicted, "actual": actual, "step": norm}
            records.append({"start": n, **s.last, "radius": s.radius})
        return records

    def best(self) -> int:
        """Index of the start with the lowest objective φ (a non-finite φ, NaN included, ranks as +∞)."""
        return min(range(len(self.starts)), key=lambda n: _rank(self.starts[n].phi))

    def halve(self) -> list[int]:
        """Stop the worse half (by φ) of the running starts (status ``"pruned"``); returns them.
        A converged start with a lower φ counts as one of the kept ones."""
        running = [n for n, s in enumerate(self.starts) if s.status == "running"]
        live = sorted(running + [n for n, s in enumerate(self.starts) if s.status == "converged"],
                      key=lambda n: _rank(self.starts[n].phi))
        keep = set(live[: -(-len(live) // 2)])
        pruned = [n for n in running if n not in keep]
        for n in pruned:
            self.starts[n].status = "pruned"
        return pruned

    def settle(self) -> list[int]:
        """Once the lowest-φ start is certified, stop the running ones (status ``"pruned"``): with a
        budget, a certified best point ends the search. Returns them."""
        best = self.starts[self.best()]
        if best.status != "converged":
            return []
        pruned = [n for n, s in enumerate(self.starts) if s.status == "running"]
        for n in pruned:
            self.starts[n].status = "pruned"
        return pruned


class LimitedMemorySQP(MinimaxSQP):
    """The solver for many parameters (network weights): the same epigraph SQP, certificate,
    acceptance test and radius updates as :class:`MinimaxSQP`, with two changes that keep an
    iteration's cost linear in ``P``:

    - the curvature is a limited-memory BFGS matrix ``B = σI − W M Wᵀ`` (the compact form of Byrd,
      Nocedal & Schnabel, 1994) of the last ``memory`` damped pairs (Powell damping keeps ``B``
      positive definite), instead of a dense ``P × P`` matrix (110 MB at P = 3 700);
    - the QP is solved in its dual. With the trust region as a proximal term ``μ/2 ‖d‖²`` (a 2-norm
      trust region: ``μ ≥ 0`` is found by bisection so that ``‖d‖`` lies in ``[0.9 Δ, Δ]``, or is 0 when
      the step is inside), the quadratic ``Q = B + Γ + μI`` (``Γ`` the weight decay) is inverted by the
      Woodbury identity, and the dual variables are the ``B`` scenario multipliers ``λ`` (a convex
      combination) plus one per soft-limited or hard-bounded entry (the scalars): the soft limit
      ``w max(0, s)²`` is ``max_{ν ≥ 0} ν s − ν²/(4w)``, a bound ``x_j ≥ lo_j`` a multiplier ``α ≥ 0``. The
      dual QP ``min ½ yᵀ(A Q⁻¹ Aᵀ + diag(0, 1/(2w), 0)) y + (A Q⁻¹ c₀ − b)ᵀ y`` over these few variables
      (``A`` stacks the scenario gradients and the unit rows of the limited and bounded entries) is solved
      with Clarabel, and ``d = −Q⁻¹ (Aᵀ y + c₀)``. The model is exact but for the linearised costs and
      ``B``, as in the dense mode (soft limits and weight decay exact).

    Why a quasi-Newton method on the epigraph and not a first-order one: the per-scenario Jacobian
    (B × P) comes from one adjoint pass anyway, the dual keeps the min–max structure exact (every
    scenario near the max takes part in every step, which is what stops a first-order method on the
    hard max from oscillating between worst scenarios), and the limited-memory matrix carries the
    curvature that makes the steps scale-aware, for ``O(P (B + memory))`` work per QP.
    """

    boundary = 0.9

    def _fresh_curvature(self, P: int) -> Tensor:
        return torch.zeros(0, dtype=torch.float64)

    def _flat_curvature(self, s: Start, value: float) -> None:
        P = len(s.x)
        s.H = torch.zeros(0, dtype=torch.float64)
        s.memory = {"S": torch.zeros(0, P, dtype=torch.float64), "Y": torch.zeros(0, P, dtype=torch.float64),
                    "sigma": float(value)}

    def _size(self, d: Tensor) -> float:
        """The length of a step in the trust region's norm (2-norm)."""
        return float(d.norm())

    def _restart_curvature(self, s: Start) -> None:
        """After a QP failure: the pairs are dropped, ``σ`` is kept."""
        self._flat_curvature(s, s.memory["sigma"])

    # ------------------------------------------------------------ the compact matrix
    @staticmethod
    def _compact(memory: dict) -> tuple[np.ndarray, np.ndarray, float]:
        """``(W (P, 2k), M⁻¹ (2k, 2k), σ)`` of ``B = σI − W M Wᵀ``."""
        S, Y, sigma = memory["S"].numpy(), memory["Y"].numpy(), memory["sigma"]
        SY = S @ Y.T
        lower = np.tril(SY, -1)
        inner = np.block([[sigma * (S @ S.T), lower], [lower.T, -np.diag(np.diag(SY))]])
        return np.hstack([sigma * S.T, Y.T]), inner, sigma

    @classmethod
    def _apply(cls, memory: dict, d: np.ndarray) -> np.ndarray:
        """``B d``."""
        W, inner, sigma = cls._compact(memory)
        if not W.shape[1]:
            return sigma * d
        return sigma * d - W @ _solve(inner, W.T @ d)

    @classmethod
    def _solver_of(cls, memory: dict, diagonal: np.ndarray):
        """``v ↦ (B + diag(diagonal))⁻¹ v`` for ``v`` (P,) or (P, n) (Woodbury)."""
        W, inner, sigma = cls._compact(memory)
        lam = sigma + diagonal
        if not W.shape[1]:
            return lambda v: v / (lam if v.ndim == 1 else lam[:, None])
        LW = W / lam[:, None]
        core = inner - W.T @ LW
        if not np.all(np.isfinite(core)):
            raise ArithmeticError("limited-memory matrix not finite")

        def solve(v):
            lv = v / (lam if v.ndim == 1 else lam[:, None])
            return lv + LW @ _solve(core, W.T @ lv)

        return solve

    # ----------------------------------------------------------------- one QP
    def _step(self, s: Start) -> tuple[Tensor, np.ndarray, float]:
        """The step ``d`` (P,), its multipliers λ (B,) and the predicted decrease (class docstring)."""
        x, J, G = s.x.numpy(), s.J.numpy(), s.G.numpy()
        B, P = G.shape
        lo, hi = self.lo.numpy(), self.hi.numpy()
        upper, w = self.penalty.upper.numpy(), self.penalty.weight
        limited = np.flatnonzero(np.isfinite(upper)) if w > 0 else np.zeros(0, dtype=int)
        below, above = np.flatnonzero(np.isfinite(lo)), np.flatnonzero(np.isfinite(hi))
        gamma = np.zeros(P) if self.penalty.decay is None else self.penalty.decay.numpy()
        c0 = np.zeros(P) if self.penalty.decay is None else gamma * (x - self.penalty.centre.numpy())
        L, nb, na = len(limited), len(below), len(above)
        top = J.max()
        # dual rows: A (n, P) sparse in its last rows, b (n,)
        n = B + L + nb + na
        b = np.concatenate([J - top, x[limited] - upper[limited], lo[below] - x[below], x[above] - hi[above]])
        index = np.concatenate([limited, below, above]).astype(int)
        sign = np.concatenate([np.ones(L), -np.ones(nb), np.ones(na)])

        def A_T(y):  # Aᵀ y (P,)
            v = G.T @ y[:B]
            np.add.at(v, index, sign * y[B:])
            return v

        def solve(mu: float):
            inv = self._solver_of(s.memory, gamma + mu)
            At = np.zeros((P, n))
            At[:, :B] = G.T
            At[index, B + np.arange(n - B)] = sign
            QA = inv(At)  # Q⁻¹ Aᵀ (P, n)
            K = At.T @ QA
            K = 0.5 * (K + K.T)
            lin = QA.T @ c0 - b
            Pm = K.copy()
            Pm[B : B + L, B : B + L] += np.eye(L) / (2 * w) if L else 0.0
            scale = max(np.abs(Pm).max(), np.abs(lin).max(), 1e-300)
            Aeq = np.vstack([np.concatenate([np.ones(B), np.zeros(n - B)])[None], -np.eye(n)])
            beq = np.concatenate([[1.0], np.zeros(n)])
            y, _ = _solve_qp(Pm / scale, lin / scale, Aeq, beq, n_eq=1)
            y = np.maximum(y, 0.0)
            return -inv(A_T(y) + c0), y

        d, y = solve(0.0)
        radius = s.radius
        if not np.linalg.norm(d) <= radius:  # on the boundary: the smallest μ with ‖d(μ)‖ <= Δ, to 10 %
            low, mu = 0.0, max(np.linalg.norm(A_T(y) + c0) / radius, 1e-300)
            for _ in range(60):
                d, y = solve(mu)
                if np.linalg.norm(d) <= radius:
                    break
                low, mu = mu, 4.0 * mu
            high = mu
            for _ in range(60):
                if np.linalg.norm(d) >= self.boundary * radius:
                    break
                mu = math.sqrt(low * high) if low > 0 else high / 4.0
                d_mu, y_mu = solve(mu)
                if np.linalg.norm(d_mu) <= radius:
                    high, d, y = mu, d_mu, y_mu
                else:
                    low = mu
        return self._finish(s, np.clip(d, lo - x, hi - x), y[:B])

    def _quadratic(self, s: Start, d: np.ndarray) -> float:
        return 0.5 * d @ self._apply(s.memory, d)

    def _bfgs(self, s: Start, d: Tensor, y: Tensor) -> None:
        """Damped (Powell) limited-memory update with the pair ``(d, y)``: ``σ = sᵀy / sᵀs`` of the newest
        pair (as the first pair sets the dense mode's scale), the oldest pair dropped past
        ``memory``."""
        dn, yn = d.numpy(), y.numpy()
        try:
            Bd = self._apply(s.memory, dn)
        except ArithmeticError:  # a singular compact form: the pairs restart (as after a QP failure)
            self._restart_curvature(s)
            Bd = self._apply(s.memory, dn)
        damped = powell_damped(dn, yn, Bd)
        if damped is None:
            return
        yn, sy, _ = damped
        memory = s.memory
        S = torch.cat([memory["S"], d[None]])[-self.settings.memory :]
        Y = torch.cat([memory["Y"], torch.from_numpy(yn)[None]])[-self.settings.memory :]
        s.memory = {"S": S, "Y": Y, "sigma": sy / float(dn @ dn)}
        s.scaled = True


def minimax_solver(penalty: SoftLimits, lo: Tensor, hi: Tensor, settings: SolverSettings) -> MinimaxSQP:
    """The solver for ``len(lo)`` parameters: :class:`MinimaxSQP` (dense) or :class:`LimitedMemorySQP`,
    per ``settings.hessian`` (``"auto"``: limited above ``settings.dense_max`` parameters)."""
    cls = LimitedMemorySQP if settings.limited(len(lo)) else MinimaxSQP
    return cls(penalty, lo, hi, settings)


def minimize_max(fun: Callable[[Tensor], Tensor], x0: Tensor, *, upper: Tensor | None = None, weight: float = 1.0,
                 lo: Tensor | None = None, hi: Tensor | None = None,
                 settings: SolverSettings = SolverSettings()) -> tuple[Start, list[dict]]:
    """``min_x max_i fun(x)_i + p(x)`` for a differentiable ``fun: (P,) -> (B,)`` (autograd gives the
    per-scenario gradients), from the starts ``x0`` ((P,) or (N, P)); returns the best start and the
    iteration records (a small driver of :class:`MinimaxSQP` for problems written in torch)."""
    X0 = (x0 if x0.ndim == 2 else x0[None]).double()
    P = X0.shape[1]
    inf = torch.full((P,), math.inf, dtype=torch.float64)

    def evaluate(X: Tensor) -> tuple[Tensor, Tensor]:
        J, G = [], []
        for x in X:
            j = fun(x.detach()).detach()
            if j.ndim != 1 or j.numel() == 0:
                raise ValueError(f"fun: must return the costs (B,) with B >= 1, got shape {tuple(j.shape)}")
            J.append(j)
            G.append(torch.autograd.functional.jacobian(fun, x.detach()))
        return torch.stack(J).double(), torch.stack(G).double()

    solver = minimax_solver(SoftLimits(inf if upper is None else upper.double(), weight),
                            -inf if lo is None else lo.double(), inf if hi is None else hi.double(), settings)
    solver.initialise(X0, evaluate)
    records = []
    for _ in range(settings.iterations):
        step = solver.iterate(evaluate)
        if not step:
            break
        records += step
    for s in solver.starts:
        if s.status == "running":
            s.status = "budget"
    return solver.starts[solver.best()], records
