"""Learned passive elements: passivity by construction (property tests over random weights and
inputs, large ones included), the fast path on a learned closed loop, and their weights through the
tuner, ``tuned_params.json`` and the runtime."""

import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from torchvm import Integrator, Metric
from torchvm.components import LearnedDamper, LearnedOptions, LearnedSpring, WeightParameter, softplus_bregman
from torchvm.fast.program import MAX_OPERATIONS, trace_rhs
from torchvm.rollout import rollout_costs, scenario_gradients, tunable_vector
from torchvm.signals import sine_bank
from torchvm.system import check_system
from torchvm.systems.cart import pd_cart_closed_loop

SCALES = [1e-3, 0.1, 1.0, 10.0, 1e3]


def randomised(element, seed: int, scale: float):
    """``element`` with every network weight drawn from N(0, scale²) (its linear part kept)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        theta = element.network.theta
        theta.copy_(scale * torch.randn(theta.shape, generator=g, dtype=theta.dtype))
    return element


class _Potential(torch.autograd.Function):
    """``V(z)`` whose backward is the spring's own force: gradcheck then compares ``F`` with the
    finite differences of ``V``."""

    @staticmethod
    def forward(ctx, z, spring):
        ctx.save_for_backward(z)
        ctx.spring = spring
        return spring.energy(z)

    @staticmethod
    def backward(ctx, grad):
        (z,) = ctx.saved_tensors
        return grad[..., None] * ctx.spring.force(z), None


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), weights=st.sampled_from(SCALES), inputs=st.sampled_from([1e-9, 1e-2, 1.0, 1e2, 1e6]),
       dim=st.integers(1, 3), layers=st.integers(1, 3))
def test_learned_spring_potential_is_nonnegative_zero_at_rest_and_convex(seed, weights, inputs, dim, layers):
    spring = randomised(LearnedSpring(50.0, dim, (5,) * layers, length_scale=0.1, seed=seed), seed, weights)
    z = inputs * torch.randn(64, dim, generator=torch.Generator().manual_seed(seed + 1), dtype=torch.float64)
    with torch.no_grad():
        V, F = spring.energy(z), spring.force(z)
        assert bool(torch.isfinite(V).all()) and bool(torch.isfinite(F).all())
        assert bool((V >= 0).all()), float(V.min())
        assert bool((V >= 0.5 * 50.0 * (z * z).sum(-1) * (1 - 1e-12)).all())  # the linear part bounds it below
        zero = torch.zeros(3, dim, dtype=torch.float64)
        assert bool((spring.energy(zero) == 0).all()) and bool((spring.force(zero) == 0).all())
        # convex and restoring: V at a midpoint <= the mean of the ends; Fᵀz >= V(z) >= 0
        a, b = z[:32], z[32:]
        mid, mean = spring.energy(0.5 * (a + b)), 0.5 * (spring.energy(a) + spring.energy(b))
        assert bool((mid <= mean + 1e-9 * mean.abs() + 1e-300).all())
        work = (F * z).sum(-1)
        assert bool((work >= V - 1e-9 * (F.abs() * z.abs()).sum(-1)).all())


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), weights=st.sampled_from([0.1, 1.0, 3.0]), inputs=st.sampled_from([1e-3, 0.1, 1.0, 5.0]),
       dim=st.integers(1, 3))
def test_learned_spring_force_is_the_gradient_of_its_potential(seed, weights, inputs, dim):
    """F = ∂V/∂z (gradcheck: the spring's own force against central differences of its energy)."""
    spring = randomised(LearnedSpring(20.0, dim, (6, 4), length_scale=0.5, seed=seed), seed, weights)
    z = inputs * torch.randn(4, dim, generator=torch.Generator().manual_seed(seed + 2), dtype=torch.float64)
    z.requires_grad_(True)
    eps = 1e-6 * max(inputs, 1e-2)
    # central differences of V carry a rounding error of about ε|V| / eps (|V| reaches 1e5 here)
    rounding = 20 * torch.finfo(torch.float64).eps * float(_Potential.apply(z, spring).detach().abs().max()) / eps
    assert torch.autograd.gradcheck(lambda x: _Potential.apply(x, spring), (z,), eps=eps, atol=1e-7 + rounding, rtol=1e-6)


def test_gradcheck_of_the_potential_fails_for_a_wrong_force():
    """The negative control: a force with one term off is caught by the same gradcheck."""
    spring = randomised(LearnedSpring(20.0, 2, (6, 4), length_scale=0.5, seed=3), 3, 1.0)
    wrong = LearnedSpring(20.0, 2, (6, 4), length_scale=0.5, seed=3)
    wrong.network = spring.network
    wrong.force = lambda z: spring.force(z) * 1.001  # noqa: E731
    wrong.energy = spring.energy
    z = torch.randn(4, 2, dtype=torch.float64, requires_grad=True)
    assert not torch.autograd.gradcheck(lambda x: _Potential.apply(x, wrong), (z,), eps=1e-6, atol=1e-7, rtol=1e-6,
                                        raise_exception=False)


@settings(max_examples=40, deadline=None)
@given(a=st.floats(-800, 800), delta=st.one_of(st.floats(-1e6, 1e6), st.floats(-1e-3, 1e-3), st.floats(-40, 40)))
@example(a=-710.0, delta=20.0)  # σ(a) underflows to 0 while D ≈ e^{a+δ} ≈ 2e-300 (found by CI)
@example(a=719.1, delta=-28.4)  # the mirror image, σ(−a) underflowing
@example(a=-80.0, delta=-3e5)  # the log-sum-exp form with a tiny σ(a): D ≈ σ(a)(|δ| − 1)
def test_softplus_bregman_is_nonnegative_and_matches_its_definition(a, delta):
    at, dt = torch.tensor([a], dtype=torch.float64), torch.tensor([delta], dtype=torch.float64)
    D = float(softplus_bregman(at, dt))
    assert D >= 0 and math.isfinite(D)
    if delta == 0:
        assert D == 0
    # the definition, in higher precision where it can be evaluated directly
    import mpmath

    # digits enough for the cancellation: D is at least ~e^-|a| δ² of the terms (~|a| + |δ|)
    mpmath.mp.dps = 60 + int(abs(a) / 2.3) + int(math.log10(1.0 + abs(delta))) + (int(-2 * math.log10(abs(delta))) if 0 < abs(delta) < 1 else 0)
    sp = lambda x: mpmath.log1p(mpmath.exp(x))  # noqa: E731
    exact = sp(mpmath.mpf(a) + mpmath.mpf(delta)) - sp(mpmath.mpf(a)) - mpmath.mpf(delta) / (1 + mpmath.exp(-mpmath.mpf(a)))
    assert D == pytest.approx(float(exact), rel=1e-8, abs=1e-300)


@settings(max_examples=40, deadline=None)
@given(a=st.floats(-700, 700), delta=st.one_of(st.floats(-1e3, 1e3), st.floats(-1e-6, 1e-6), st.floats(-3, 3)))
def test_softplus_and_sigmoid_differences_match_their_definitions(a, delta):
    """s(a + δ) − s(a) and σ(a + δ) − σ(a) to relative accuracy (the learned spring's force and potential
    propagate these differences; a plain subtraction would lose a small δ against a large a)."""
    import mpmath

    from torchvm.components import sigmoid_difference, softplus_difference

    at, dt = torch.tensor([a], dtype=torch.float64), torch.tensor([delta], dtype=torch.float64)
    mpmath.mp.dps = 60 + int(abs(a) / 2.3) + int(abs(delta) / 2.3) + (int(-math.log10(abs(delta))) if 0 < abs(delta) < 1 else 0)
    A, D = mpmath.mpf(a), mpmath.mpf(delta)
    sp = lambda x: mpmath.log1p(mpmath.exp(x))  # noqa: E731
    sg = lambda x: 1 / (1 + mpmath.exp(-x))  # noqa: E731
    assert float(softplus_difference(at, dt)) == pytest.approx(float(sp(A + D) - sp(A)), rel=1e-9, abs=1e-300)
    exact = float(sg(A + D) - sg(A))
    assert float(sigmoid_difference(at, dt)) == pytest.approx(exact, rel=1e-9, abs=1e-300)
    if delta == 0:
        assert float(softplus_difference(at, dt)) == 0 and float(sigmoid_difference(at, dt)) == 0


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), weights=st.sampled_from(SCALES), inputs=st.sampled_from([1e-9, 1e-2, 1.0, 1e3, 1e6]),
       dim=st.integers(1, 3), floor=st.sampled_from([1e-3, 0.01, 0.5]))
def test_learned_damper_dissipates(seed, weights, inputs, dim, floor):
    damper = randomised(LearnedDamper(7.0, dim, (5, 4), length_scale=0.1, velocity_scale=0.3, floor=floor, seed=seed),
                        seed, weights)
    g = torch.Generator().manual_seed(seed + 3)
    z = inputs * torch.randn(64, dim, generator=g, dtype=torch.float64)
    zd = inputs * torch.randn(64, dim, generator=g, dtype=torch.float64)
    with torch.no_grad():
        F, power = damper.force(z, zd), damper.power(z, zd)
        c = float(damper.damping.value)
        assert bool(torch.isfinite(F).all())
        assert bool((power >= 0).all())
        assert bool((power >= floor * c * (zd * zd).sum(-1) * (1 - 1e-12)).all())  # at least the floor
        work = (F * zd).sum(-1)  # żᵀF as the rollout's energy audit computes it
        assert bool((work >= -1e-12 * (F.abs() * zd.abs()).sum(-1)).all())
        torch.testing.assert_close(work, power, rtol=1e-9, atol=1e-12 * float((F.abs() * zd.abs()).sum(-1).max()))
        D = damper.matrix(z, zd)
        torch.testing.assert_close(D, D.transpose(-1, -2), rtol=1e-12, atol=0.0)
        torch.testing.assert_close((D @ zd.unsqueeze(-1)).squeeze(-1), F, rtol=1e-9, atol=1e-9 * float(F.abs().max()))
        if weights <= 10 and inputs <= 1e3:
            assert bool((torch.linalg.eigvalsh(D) >= floor * c * (1 - 1e-9)).all())
        assert bool((damper.force(z, torch.zeros_like(zd)) == 0).all())


def test_learned_elements_start_at_their_linear_parts():
    damper = LearnedDamper(3.0, 2, (8, 8), seed=1)
    z, zd = torch.randn(5, 2, dtype=torch.float64), torch.randn(5, 2, dtype=torch.float64)
    torch.testing.assert_close(damper.force(z, zd), 3.0 * zd, rtol=1e-15, atol=0.0)
    spring = LearnedSpring(100.0, 2, (8, 8), length_scale=0.01, init_scale=1e-3, seed=1)
    z = 0.01 * torch.randn(50, 2, dtype=torch.float64)
    share = (spring.force(z) - 100.0 * z).norm(dim=-1) / (100.0 * z.norm(dim=-1))
    assert float(share.detach().max()) < 1e-2  # the network's part: about init_scale of the linear one


def test_bad_options_name_the_field():
    with pytest.raises(ValueError, match=r"learned\.spring\.hidden"):
        LearnedOptions.parse("learned.spring", {"hidden": [0, 3]})
    with pytest.raises(ValueError, match=r"learned\.spring\.width: unknown option"):
        LearnedOptions.parse("learned.spring", {"width": 3})
    with pytest.raises(ValueError, match=r"learned\.wall: unknown component"):
        pd_cart_closed_loop(learned={"wall": {}})
    with pytest.raises(ValueError, match="finite"):
        WeightParameter(torch.tensor([1.0, math.nan]))


def learned_cart(hidden=(6, 5), seed=0):
    system = pd_cart_closed_loop(230.0, 50.0, learned={
        "spring": {"hidden": list(hidden), "length_scale": 0.02, "init_scale": 0.3, "seed": seed},
        "damper": {"hidden": list(hidden), "length_scale": 0.02, "velocity_scale": 0.2, "seed": seed}})
    randomised(system.controller.components["damper"], seed + 7, 0.3)
    return system


def test_a_learned_loop_is_a_closed_loop_system_with_weight_entries():
    system = learned_cart()
    check_system(system)
    kinds = {n: type(p).__name__ for n, p in system.tunable.items()}
    assert kinds == {"spring.stiffness": "PositiveParameter", "spring.network": "WeightParameter",
                     "damper.damping": "PositiveParameter", "damper.network": "WeightParameter"}


def test_fast_path_equals_eager_on_a_learned_closed_loop():
    """Costs to 1e-9 and every scenario's gradient (θ of the scalars and of every weight) equal."""
    system = learned_cart()
    signals = sine_bank(3, 3, generator=torch.Generator().manual_seed(2))
    X = tunable_vector(system)[None]
    X = torch.cat([X, X + 0.01 * torch.randn(X.shape, generator=torch.Generator().manual_seed(4), dtype=X.dtype)])
    J, G = {}, {}
    for fast in (True, False):
        J[fast], G[fast] = scenario_gradients(system, signals, Metric(), Integrator(dt=0.01, horizon=0.3, fast=fast), X)
    torch.testing.assert_close(J[True], J[False], rtol=1e-9, atol=0.0)
    torch.testing.assert_close(G[True], G[False], rtol=1e-9, atol=1e-12 * float(G[False].abs().max()))
    assert float(G[False][..., 2:].abs().max()) > 0  # the weights' gradients are not trivially zero


@pytest.mark.slow
def test_two_hidden_layers_of_32_on_the_laparoscopy_loop_stay_within_the_node_budget():
    """The EE-ref spring and the J1/J4 dampers as learned elements (2 × 32): the traced right-hand side
    lowers to a scalar program (dense layers as loops) far inside the node budget."""
    from torchvm.systems.laparoscopy import laparoscopy_system

    big = {"hidden": [32, 32]}
    loop = laparoscopy_system(learned={"ee_ref_spring": {**big, "length_scale": 0.005},
                                       "j1_damper": {**big, "velocity_scale": 0.1}, "j4_damper": {**big, "velocity_scale": 0.1}})
    rhs = trace_rhs(loop, Metric(), 3, loop.n_x)
    assert rhs.n_theta > 3600
    assert rhs.program.operations < MAX_OPERATIONS / 5, rhs.program.operations
    assert any(n.op == "gemm" for n in rhs.program.nodes)


# ------------------------------------------------------------------ tuner, tuned_params.json, runtime
def test_limits_and_bounds_on_weights_are_refused_by_name():
    from torchvm.tuning import TunerSettings, tune

    system = learned_cart()
    signals = sine_bank(2, 3, generator=torch.Generator().manual_seed(0))
    for tuner, field in ((TunerSettings(limits={"spring.network": 3.0}), "tuner.limits.spring.network"),
                         (TunerSettings(bounds={"damper.network": (0.0, 1.0)}), "tuner.bounds.damper.network")):
        with pytest.raises(ValueError, match=rf"{field}: a learned element's weight tensor"):
            tune(system, signals, Metric(), Integrator(dt=0.01, horizon=0.1), tuner, progress=False)


def test_weight_decay_is_the_regulariser_towards_the_start():
    from torchvm.tuning import TunerSettings, regulariser

    system = learned_cart()
    settings = TunerSettings(weight_decay=0.3, limits={"spring.stiffness": 100.0})
    centre = tunable_vector(system)
    reg = regulariser(system.tunable, settings, centre)
    x = centre + torch.randn(centre.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    p, g, h = reg(x)
    sizes = [t.theta.numel() for t in system.tunable.values()]
    k, net_s, b, net_d = torch.split(x - centre, sizes)
    excess = max(0.0, float(x[0]) - math.log(100.0))
    assert float(p) == pytest.approx(excess**2 + 0.15 * float((net_s**2).sum() + (net_d**2).sum()), rel=1e-12)
    x.requires_grad_(True)
    (auto,) = torch.autograd.grad(reg(x)[0], x)
    torch.testing.assert_close(g, auto)
    assert float(h[1]) == 0.3 and float(h[sizes[0] + sizes[1]]) == 0.0  # decay on weights only
    assert regulariser(system.tunable, TunerSettings(), centre).decay is None


def test_sqp_tunes_weights_with_the_limited_memory_solver():
    """Above ``dense_max`` parameters the SQP takes the limited-memory mode; it lowers the worst case of a
    learned cart from its start, every iterate's row carries the weights' norms, and the certificate
    is reported."""
    from torchvm.tuning import TunerSettings, tune

    system = learned_cart()
    signals = sine_bank(4, 3, generator=torch.Generator().manual_seed(1))
    integrator = Integrator(dt=0.01, horizon=0.5)
    with torch.no_grad():
        before = float(rollout_costs(system, signals, Metric(), integrator).max())
    settings = TunerSettings(steps=8, dense_max=10, weight_decay=1e-4)
    result = tune(system, signals, Metric(), integrator, settings, progress=False)
    assert result.cost < before
    rows = [r for r in result.history if r["phase"] == "controller"]
    assert "spring.network_norm" in rows[-1] and "damper.network_norm" in rows[-1]
    assert result.certificate is not None and result.certificate["measure"] > 0


def test_weights_round_trip_through_tuned_params_and_a_changed_file_is_refused(tmp_path):
    from torchvm.errors import WeightFileError
    from torchvm.io import load_tuned_params, save_tuned_params, weights_path

    system = learned_cart(seed=1)
    doc = save_tuned_params(tmp_path / "tuned_params.json", system, 1.0, 3)
    assert set(doc["parameters"]) == {"spring.stiffness", "damper.damping"}  # the scalars stay readable
    sha = doc["weights"]["sha256"]
    assert len(sha) == 64 and doc["weights"]["file"] == f"tuned_params.weights.{sha[:16]}.npz"  # named by its content
    assert doc["weights"]["parameters"]["spring.network"]["shape"] == [system.tunable["spring.network"].theta.numel()]
    other = learned_cart(seed=2)
    load_tuned_params(tmp_path / "tuned_params.json", other)
    for name, p in system.tunable.items():
        assert torch.equal(p.theta, other.tunable[name].theta), name
    file = weights_path(tmp_path / "tuned_params.json")
    arrays = dict(np.load(file))
    arrays["spring.network"] = arrays["spring.network"] + 1e-12  # a valid file with other weights
    np.savez(file, **arrays)
    with pytest.raises(WeightFileError, match=r"tuned_params\.weights\.[0-9a-f]{16}\.npz: SHA-256 [0-9a-f]{64} does not match the digest"):
        load_tuned_params(tmp_path / "tuned_params.json", other)
    file.unlink()
    with pytest.raises(WeightFileError, match="no such file"):
        load_tuned_params(tmp_path / "tuned_params.json", other)
    save_tuned_params(tmp_path / "linear.json", pd_cart_closed_loop(), 1.0, 3)
    with pytest.raises(ValueError, match="missing key 'weights'"):
        load_tuned_params(tmp_path / "linear.json", other)


def learned_run(tmp_path, seed=3):
    """A run folder of a learned cart, as ``train.py`` writes one (config + tuned parameters + weights)."""
    from torchvm.config import SystemConfig, build_system
    from torchvm.io import save_tuned_params

    params = {"k": 230.0, "b": 50.0, "learned": {"spring": {"hidden": [6, 5], "length_scale": 0.02, "init_scale": 0.3},
                                                 "damper": {"hidden": [6, 5], "velocity_scale": 0.2}}}
    system = build_system(SystemConfig("pd_cart", params))
    for name in ("spring", "damper"):
        randomised(system.controller.components[name], seed + len(name), 0.5)
    config = {"name": "learned_cart", "seed": 0, "system": {"name": "pd_cart", **params}, "scenarios": {"count": 3}}
    save_tuned_params(tmp_path / "tuned_params.json", system, 1.0, 3, config)
    return system


def test_the_runtime_takes_a_learned_run_and_refuses_a_changed_weights_file(tmp_path):
    from torchvm.deploy import ControllerRuntime
    from torchvm.errors import WeightFileError
    from torchvm.io import weights_path

    system = learned_run(tmp_path)
    runtime = ControllerRuntime.from_run(tmp_path, "simulator")
    eager = ControllerRuntime.from_run(tmp_path, "simulator", compiled=False)
    assert runtime.compiled
    for name, p in system.tunable.items():  # the runtime's controller carries the run's weights
        assert torch.equal(runtime.controller.parameters_by_name()[name].theta, p.theta)
    g = np.random.default_rng(0)
    for rt in (runtime, eager):
        rt.reset(np.zeros(1), np.zeros(1))
    for _ in range(20):
        q, qd = g.normal(0, 0.02, 1), g.normal(0, 0.2, 1)
        tau, tau_eager = runtime.step(q, qd), eager.step(q, qd)
        with torch.no_grad():
            from torchvm.coordinates import mechanism_state

            s = mechanism_state(system.robot, torch.tensor(q)[None], torch.tensor(qd)[None])
            expected = system.controller.forces(s)[0][0].numpy()
        np.testing.assert_allclose(tau, expected, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tau_eager, expected, rtol=1e-12, atol=1e-12)
    # the C export of the learned run: its weights are constants of the source, its step the runtime's
    from torchvm.export import ExportedStep, export_run

    export_run(tmp_path, "simulator", tmp_path / "export")
    source = (tmp_path / "export" / "tvm_controller.c").read_text()
    assert all(repr(w) in source for w in system.tunable["damper.network"].theta.detach().tolist()[:20])
    step = ExportedStep(tmp_path / "export")
    step.reset(np.zeros(1), np.zeros(1))
    eager.reset(np.zeros(1), np.zeros(1))
    for _ in range(20):
        q, qd = g.normal(0, 0.02, 1), g.normal(0, 0.2, 1)
        np.testing.assert_allclose(step.step(q, qd), eager.step(q, qd), rtol=0, atol=1e-12)
    blob = bytearray(weights_path(tmp_path / "tuned_params.json").read_bytes())
    blob[len(blob) // 2] ^= 1
    weights_path(tmp_path / "tuned_params.json").write_bytes(bytes(blob))
    for load in (lambda: ControllerRuntime.from_run(tmp_path, "simulator"),
                 lambda: export_run(tmp_path, "simulator", tmp_path / "export2")):
        with pytest.raises(WeightFileError, match=r"tuned_params\.weights\.[0-9a-f]{16}\.npz: SHA-256 .* does not match the digest"):
            load()
