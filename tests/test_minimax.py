"""The min–max solver on problems whose solution is known in closed form."""

import math

import pytest
import torch

from torchvm.metrics import Metric
from torchvm.minimax import LimitedMemorySQP, MinimaxSQP, SoftLimits, SolverSettings, Start, certificate, minimize_max
from torchvm.rollout import Integrator
from torchvm.signals import Sines
from torchvm.tuning import TunerSettings, tune
from user_systems import ScalarLoop

TIGHT = SolverSettings(iterations=200, tolerance=1e-9)


def max_of_quadratics(P: int, active: int, inactive: int, seed: int):
    """``J_i(x) = c_i + g_iᵀ(x − x*) + ½ (x − x*)ᵀ Q_i (x − x*)``, convex, with ``Σ λ*_i g_i = 0``
    over the first ``active`` pieces (equal at x*) and the others below: x* is the min–max point,
    λ* its multipliers."""
    g = torch.Generator().manual_seed(seed)
    x_star = torch.randn(P, generator=g, dtype=torch.float64)
    lam = torch.rand(active, generator=g, dtype=torch.float64) + 0.2
    lam = lam / lam.sum()
    grads = torch.randn(active + inactive, P, generator=g, dtype=torch.float64)
    if active > 1:
        grads[active - 1] = -(lam[:-1, None] * grads[: active - 1]).sum(0) / lam[-1]
    else:
        grads[0] = 0.0
    Q = torch.randn(active + inactive, P, P, generator=g, dtype=torch.float64)
    Q = Q @ Q.transpose(1, 2) + 0.1 * torch.eye(P, dtype=torch.float64)
    c = torch.cat([torch.full((active,), 2.0), 2.0 - 0.2 - torch.rand(inactive, generator=g)]).double()

    def fun(x):
        d = x - x_star
        return c + grads @ d + 0.5 * torch.einsum("i,bij,j->b", d, Q, d)

    return fun, x_star, lam


@pytest.mark.parametrize("hessian", ["dense", "limited"])
@pytest.mark.parametrize(("P", "active", "inactive"), [(5, 3, 5), (3, 4, 2), (4, 1, 3), (1, 2, 1)],
                         ids=["kink", "vertex", "smooth", "one-dof"])
def test_reaches_the_min_max_point_of_convex_quadratics(P, active, inactive, hessian):
    fun, x_star, lam = max_of_quadratics(P, active, inactive, seed=P + 10 * active)
    settings = SolverSettings(iterations=200, tolerance=1e-9, hessian=hessian)
    best, _ = minimize_max(fun, torch.zeros(P, dtype=torch.float64), settings=settings)
    assert best.status == "converged" and best.certificate.measure <= TIGHT.tolerance
    torch.testing.assert_close(best.x, x_star, atol=1e-8, rtol=0)
    assert sorted(best.certificate.active) == list(range(active))
    torch.testing.assert_close(torch.tensor(best.certificate.multipliers, dtype=torch.float64), lam, atol=1e-6, rtol=0)


def test_a_sign_flipped_gradient_does_not_reach_it():
    """The negative control: the same solver fed −∇J climbs instead; the point and the certificate fail."""
    fun, x_star, _ = max_of_quadratics(5, 3, 5, seed=35)
    flipped = lambda x: fun(x.detach()) - 2 * (fun(x) - fun(x.detach()))  # noqa: E731  same values, −gradient
    best, _ = minimize_max(flipped, torch.zeros(5, dtype=torch.float64), settings=TIGHT)
    assert best.status != "converged"
    assert float((best.x - x_star).abs().max()) > 1e-2


def test_a_start_at_the_optimum_stops_at_once():
    fun, x_star, _ = max_of_quadratics(4, 3, 2, seed=7)
    best, records = minimize_max(fun, x_star.clone(), settings=SolverSettings(tolerance=1e-9))
    assert best.status == "converged" and best.iterations == 0 and records == []
    assert best.certificate.measure <= 1e-9


def test_hard_bound_and_soft_limit_optima():
    """``J = 3 − 2 x_0 + x_1²`` and ``1 − x_0``: both decrease in x_0. With a hard upper bound 1 on x_0 the
    optimum is on it (the certificate projects the push against the bound away); with the soft limit
    ``w max(0, x_0 − c)²`` instead, it is where the penalty balances the slope: x_0 = c + 2/(2w)."""
    fun = lambda x: torch.stack([3 - 2 * x[0] + x[1] ** 2, 1 - x[0] + x[1] ** 2])  # noqa: E731
    x0 = torch.tensor([-1.0, 0.5], dtype=torch.float64)
    inf = torch.tensor([math.inf, math.inf], dtype=torch.float64)
    best, _ = minimize_max(fun, x0, lo=-inf, hi=torch.tensor([1.0, math.inf], dtype=torch.float64), settings=TIGHT)
    assert best.status == "converged"
    torch.testing.assert_close(best.x, torch.tensor([1.0, 0.0], dtype=torch.float64), atol=1e-9, rtol=0)
    w, c = 4.0, 0.3
    best, _ = minimize_max(fun, x0, upper=torch.tensor([c, math.inf], dtype=torch.float64), weight=w, settings=TIGHT)
    assert best.status == "converged"
    torch.testing.assert_close(best.x, torch.tensor([c + 2 / (2 * w), 0.0], dtype=torch.float64), atol=1e-9, rtol=0)


def test_certificate_is_the_smallest_convex_combination():
    """Two active gradients (1, 0) and (−1, 2) and an inactive one: ``‖λ(1, 0) + (1 − λ)(−1, 2)‖² =
    (2λ − 1)² + (2 − 2λ)²`` is smallest at λ = 3/4, where the combination is (0.5, 0.5)."""
    J = torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    G = torch.tensor([[1.0, 0.0], [-1.0, 2.0], [5.0, 5.0]], dtype=torch.float64)
    zero, inf = torch.zeros(2, dtype=torch.float64), torch.full((2,), math.inf, dtype=torch.float64)
    cert = certificate(J, G, zero, zero, -inf, inf, active_radius=1e-6)
    assert cert.active == [0, 1]
    assert cert.multipliers == pytest.approx([0.75, 0.25], abs=1e-8)
    assert cert.measure == pytest.approx(math.sqrt(0.5), abs=1e-8)


def NoiseOrDisturbance(k: float):
    """A 1-DOF loop with the paper's trade-off in closed form: ``ẋ = −k (x + n) + d``, ``y = x``.

    For the same sinusoid as disturbance (scenario 0) or as measurement noise (scenario 1), linearity
    gives ``x_n = −k x_d`` at every RK4 stage, so ``J_n = k J_d`` exactly: the min–max point is
    ``k = 1`` (θ = 0), where the two costs cross, for any horizon and step."""
    return ScalarLoop(k, lambda k, x, w, c: -k * (x + w[:, 1:2]) + w[:, 0:1], n_w=2, name="k")


def crossing_scenarios(omega: float = 2.0) -> Sines:
    amp = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]], dtype=torch.float64)
    f = torch.full((2, 1), omega, dtype=torch.float64)
    return Sines(amp, f, torch.zeros_like(f))


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "eager"])
def test_one_dof_loop_tunes_to_the_crossing(fast):
    system = NoiseOrDisturbance(4.0)
    settings = TunerSettings(steps=60, tolerance=1e-10)
    res = tune(system, crossing_scenarios(), Metric(), Integrator(dt=0.01, horizon=2.0, fast=fast), settings,
               progress=False)
    theta = system.tunable["k"].theta.item()
    assert abs(theta) < 1e-8, theta
    assert res.certificate["converged"] and res.certificate["measure"] <= 1e-10
    assert sorted(res.certificate["active"]) == [0, 1]
    assert res.stop_reason.startswith("converged")


# ------------------------------------------------------------------------ non-finite points


def quadratic_pieces(X):
    """Two pieces ``(x ∓ 1)²`` summed over the entries, and their gradients, at the points ``X (M, P)``."""
    J = torch.stack([((X - 1) ** 2).sum(1), ((X + 1) ** 2).sum(1)], 1)
    G = torch.stack([2 * (X - 1), 2 * (X + 1)], 1)
    return J, G


def solver(P=2, cls=MinimaxSQP, **kw):
    inf = torch.full((P,), math.inf, dtype=torch.float64)
    return cls(SoftLimits(inf), -inf, inf, SolverSettings(**kw))


def test_best_ranks_a_nan_objective_last():
    sqp = solver()
    sqp.initialise(torch.tensor([[0.5, 0.5], [0.2, 0.1]], dtype=torch.float64), quadratic_pieces)
    sqp.starts[0].phi = math.nan  # NaN never compares lower: min() over raw φ would keep start 0
    assert sqp.best() == 1
    sqp.starts[1].phi = math.inf
    sqp.starts[0].phi = 3.0
    assert sqp.best() == 0


def nan_gradient_at(bad_rows):
    def evaluate(X):
        J, G = quadratic_pieces(X)
        for m in range(X.shape[0]):
            if bad_rows(X[m]):
                G[m, 1, 0] = math.nan  # finite costs, a NaN gradient
        return J, G
    return evaluate


@pytest.mark.parametrize("cls", [MinimaxSQP, LimitedMemorySQP], ids=["dense", "limited"])
def test_a_nan_gradient_is_a_diverged_point_at_the_start_and_at_a_trial(cls):
    sqp = solver(cls=cls, tolerance=1e-9)
    X0 = torch.tensor([[0.5, 0.5], [0.25, 0.1]], dtype=torch.float64)
    sqp.initialise(X0, nan_gradient_at(lambda x: float(x[0]) == 0.5))  # start 0: NaN gradient
    assert sqp.starts[0].status == "diverged" and math.isinf(sqp.starts[0].phi)
    assert sqp.starts[1].status == "running" and sqp.best() == 1
    before = (sqp.starts[1].H.clone(), copy_memory(sqp.starts[1]))
    records = sqp.iterate(nan_gradient_at(lambda x: True))  # every trial: a NaN gradient
    (record,) = records
    assert not record["accepted"] and record["ratio"] == -math.inf
    s = sqp.starts[1]
    assert torch.equal(s.H, before[0]) and copy_memory(s) == before[1]  # no curvature from it
    assert bool(torch.isfinite(s.G).all()) and s.x.tolist() == X0[1].tolist()


def copy_memory(s):
    return None if s.memory is None else {k: (v.tolist() if isinstance(v, torch.Tensor) else v) for k, v in s.memory.items()}


def test_the_certificate_of_a_nan_gradient_is_infinite_not_a_crash():
    J = torch.tensor([1.0, 0.5], dtype=torch.float64)
    G = torch.tensor([[math.nan, 0.0], [1.0, 1.0]], dtype=torch.float64)
    zero, inf = torch.zeros(2, dtype=torch.float64), torch.full((2,), math.inf, dtype=torch.float64)
    cert = certificate(J, G, zero, zero, -inf, inf, active_radius=1e-6)
    assert cert.measure == math.inf and cert.active == []


def test_a_singular_limited_memory_matrix_restarts_its_curvature_as_the_dense_one_does():
    """Vanishing curvature pairs make the compact form's inner matrix singular: the limited solver
    drops its pairs and steps on, where it raised ``LinAlgError`` before."""
    sqp = solver(cls=LimitedMemorySQP)
    sqp.initialise(torch.tensor([[0.5, 0.3]], dtype=torch.float64), quadratic_pieces)
    s = sqp.starts[0]
    s.memory = {"S": torch.zeros(2, 2, dtype=torch.float64), "Y": torch.zeros(2, 2, dtype=torch.float64), "sigma": 1.0}
    records = sqp.iterate(quadratic_pieces)
    assert records and s.status in ("running", "converged") and s.memory["S"].shape[0] <= 1
    for _ in range(30):
        if not sqp.iterate(quadratic_pieces):
            break
    assert s.status == "converged" and float(s.x.abs().max()) < 1e-6


def test_empty_problems_are_named_errors():
    fun = lambda x: torch.stack([(x - 1) ** 2, (x + 1) ** 2]).sum(-1)  # noqa: E731
    with pytest.raises(ValueError, match="starts: expected start points of shape"):
        minimize_max(fun, torch.zeros(0, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"fun: must return the costs \(B,\) with B >= 1"):
        minimize_max(lambda x: x[:0], torch.zeros(1, dtype=torch.float64))
    sqp = solver()
    with pytest.raises(ValueError, match="scenarios: the min–max needs at least one scenario"):
        sqp.initialise(torch.zeros(1, 2, dtype=torch.float64), lambda X: (X.new_zeros(1, 0), X.new_zeros(1, 0, 2)))
