"""The min–max solver on problems whose solution is known in closed form."""

import math

import pytest
import torch

from torchvm.metrics import Metric
from torchvm.minimax import SolverSettings, certificate, minimize_max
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


@pytest.mark.parametrize(("P", "active", "inactive"), [(5, 3, 5), (3, 4, 2), (4, 1, 3), (1, 2, 1)],
                         ids=["kink", "vertex", "smooth", "one-dof"])
def test_reaches_the_min_max_point_of_convex_quadratics(P, active, inactive):
    fun, x_star, lam = max_of_quadratics(P, active, inactive, seed=P + 10 * active)
    best, _ = minimize_max(fun, torch.zeros(P, dtype=torch.float64), settings=TIGHT)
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
