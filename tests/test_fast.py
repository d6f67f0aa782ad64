"""The fast path equals the eager path: rollout costs to 1e-9 and gradients in the same AD mode,
on the laparoscopy loop, the framework PD cart and a random mechanism; its gradients match
Richardson-extrapolated finite differences; errors (divergence, violated checks) are the eager
ones; the compiled kernel is reused across scenario counts."""

from dataclasses import replace

import pytest
import torch

import torchvm.fast.rollout as fast
from mechanisms import random_closed_loop
from torchvm import Integrator, Metric
from torchvm.rollout import DivergenceError, parameter_sweep, rollout_costs
from torchvm.signals import Sines, sine_bank, sum_of_sines
from torchvm.systems import PDCart
from torchvm.systems.cart import pd_cart_closed_loop
from torchvm.systems.laparoscopy import laparoscopy_closed_loop

L2 = Metric()
LINF = Metric(l2_inputs=(), l2_outputs=(), linf_inputs=None, linf_outputs=None, tau=0.01)


def thetas(system):
    return [p.theta for p in system.tunable.values()]


def costs_and_grads(system, signals, metric, integrator, wrt_signals=False):
    if wrt_signals:
        a, f, p = (x.detach().clone() for x in signals.tensors())
        signals = Sines(a.requires_grad_(), f.requires_grad_(), p)
    tensors = thetas(system) + (list(signals.tensors()[:2]) if wrt_signals else [])
    c = rollout_costs(system, signals, metric, integrator)
    grads = torch.autograd.grad((c * torch.linspace(1.0, 2.0, len(c))).sum(), tensors)
    return c.detach(), grads


def assert_fast_equals_eager(system, signals, metric, integrator, wrt_signals=False):
    eager = costs_and_grads(system, signals, metric, replace(integrator, fast=False), wrt_signals)
    fast_ = costs_and_grads(system, signals, metric, replace(integrator, fast=True), wrt_signals)
    torch.testing.assert_close(fast_[0], eager[0], rtol=1e-9, atol=0)
    for g_fast, g_eager in zip(fast_[1], eager[1]):
        torch.testing.assert_close(g_fast, g_eager, rtol=1e-9, atol=1e-12 * float(g_eager.abs().max()))
    return fast_


def lap_signals(loop, n=3, seed=1):
    ranges = {"d_ee": (0.5, 5.0), "d_rcm": (0.5, 5.0), "n_q": (25.0, 100.0), "n_qd": (25.0, 100.0), "r": (0.5, 5.0)}
    return sum_of_sines(n, loop.n_w, loop.channels, ranges, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def laparoscopy():
    return laparoscopy_closed_loop()


@pytest.mark.slow
def test_laparoscopy_fast_equals_eager(laparoscopy):
    assert_fast_equals_eager(laparoscopy, lap_signals(laparoscopy), L2, Integrator(dt=2e-3, horizon=0.06))


@pytest.mark.parametrize("method", ["rk4", "euler", "midpoint"])
@pytest.mark.parametrize("metric", [L2, LINF], ids=["l2", "linf"])
def test_framework_cart_fast_equals_eager(method, metric):
    sig = sine_bank(5, 3, 0.5, 100.0, torch.Generator().manual_seed(0))
    assert_fast_equals_eager(pd_cart_closed_loop(120.0, 20.0), sig, metric, Integrator(method=method, dt=2e-3, horizon=0.5),
                             wrt_signals=True)


@pytest.mark.slow
def test_random_mechanism_fast_equals_eager(tmp_path):
    loop = random_closed_loop(tmp_path, seed=3)
    sig = sum_of_sines(4, loop.n_w, loop.channels, {c: (1.0, 8.0) for c in loop.channels},
                       generator=torch.Generator().manual_seed(2))
    assert_fast_equals_eager(loop, sig, L2, Integrator(dt=1e-3, horizon=0.1), wrt_signals=True)


@pytest.mark.parametrize("gradient", ["adjoint", "forward"])
def test_gradients_match_richardson_extrapolated_differences(gradient):
    """Central differences at h and h/2 combined as (4 D(h/2) − D(h)) / 3 (error O(h⁴))."""
    system, sig = pd_cart_closed_loop(120.0, 20.0), sine_bank(4, 3, 0.5, 50.0, torch.Generator().manual_seed(0))
    integ = Integrator(dt=2e-3, horizon=1.0, gradient=gradient)

    def f():
        with torch.no_grad():
            return rollout_costs(system, sig, L2, integ).sum().item()

    c = rollout_costs(system, sig, L2, integ).sum()
    grads = torch.autograd.grad(c, thetas(system))
    def central(theta, h):
        with torch.no_grad():
            theta.add_(h)
            up = f()
            theta.sub_(2 * h)
            down = f()
            theta.add_(h)
        return (up - down) / (2 * h)

    for theta, g in zip(thetas(system), grads):
        h = 1e-3
        richardson = (4 * central(theta, h / 2) - central(theta, h)) / 3
        assert g.item() == pytest.approx(richardson, rel=1e-9)


@pytest.mark.parametrize("metric", [L2, LINF], ids=["l2", "linf"])
def test_forward_sensitivities_equal_the_adjoint(metric):
    system, integ = pd_cart_closed_loop(80.0, 9.0), Integrator(dt=2e-3, horizon=0.5, gradient="adjoint")
    sig = sine_bank(5, 3, 0.5, 100.0, torch.Generator().manual_seed(0))
    _, adjoint = costs_and_grads(system, sig, metric, integ)
    _, forward = costs_and_grads(system, sig, metric, replace(integ, gradient="forward"))
    for a, f in zip(adjoint, forward):
        torch.testing.assert_close(f, a, rtol=1e-10, atol=1e-14)


def test_auto_gradient_takes_forward_sensitivities_only_for_few_parameters(laparoscopy):
    cart = pd_cart_closed_loop(80.0, 9.0)
    n_cart = sum(p.numel() for p in cart.parameters())
    n_lap = sum(p.numel() for p in laparoscopy.parameters())
    assert fast.gradient_route("auto", n_cart) == "forward"
    assert fast.gradient_route("auto", n_lap) == "adjoint"
    assert fast.gradient_route("adjoint", n_cart) == "adjoint" and fast.gradient_route("forward", n_lap) == "forward"
    with pytest.raises(ValueError, match="integrator.gradient"):
        Integrator(gradient="reverse")


def test_kernel_cache_key_names_the_machine():
    """A library is never loaded on a machine it was not built for: the key names the compiler, the
    flags, the architecture, the libc and the instruction set (probed by test compiles)."""
    from dataclasses import replace as changed

    from torchvm.codegen.build import library_path, target

    here = target()
    source = 'extern "C" int f() { return 1; }'
    path = library_path(source, here)
    for field, value in (("machine", "aarch64"), ("libc", "glibc 2.17"), ("isa", "another-cpu"), ("lanes", 2),
                         ("arch_flags", ()), ("version", "g++ 99"), ("mvec_prefix", None if here.mvec_prefix else "_ZGVbN2v_")):
        assert library_path(source, changed(here, **{field: value})) != path, field
    assert library_path(source, here) == path


def test_divergence_is_reported_like_the_eager_path():
    # RK4 with k = 1e6, dt = 0.01: unstable; scenario 1 is excited first only through its signal
    amp = torch.zeros(3, 1, 3)
    amp[1, 0, 2] = 1.0
    amp[2, 0, 2] = 1e-9
    f = torch.ones(3, 1)
    sig = Sines(amp, f, torch.zeros_like(f))
    errors = []
    for flag in (False, True):
        with pytest.raises(DivergenceError) as info:
            rollout_costs(PDCart(1e4, 5.0), sig, L2, Integrator(dt=0.03, horizon=3.0, bound=100.0, fast=flag))
        errors.append(info.value)
    assert (errors[1].scenario, errors[1].time) == (errors[0].scenario, errors[0].time) == (1, errors[0].time)
    assert "|x| exceeds bound 100" in str(errors[1])


def test_a_violated_check_is_reported_on_the_fast_path(tmp_path):
    from torchvm import Controller, ClosedLoop, LocalisedDamper, RobotJoints
    from torchvm.structures import Body, rigid_tree

    cart = rigid_tree([Body("cart", "prismatic", (1.0, 0.0, 0.0), mass=1.0)])
    joint = RobotJoints(["cart"])
    bad_weight = lambda z: 2.0 * torch.sigmoid(z[..., 0])  # noqa: E731 - exceeds 1 for z > 0
    controller = Controller(cart, {"d": (joint, LocalisedDamper(1.0, bad_weight))}, gravity_compensation=False)
    loop = ClosedLoop(controller, [0.1])
    sig = sine_bank(2, 1, 1.0, 2.0)
    with pytest.raises(ValueError, match=r"mu\(z\) must lie in \[0, 1\].*violated in scenario 0"):
        rollout_costs(loop, Sines(sig.amplitude[:, :, :0], sig.frequency, sig.phase), L2, Integrator(horizon=0.1))


def test_one_kernel_serves_every_scenario_count():
    system = pd_cart_closed_loop()
    fast._KERNELS.pop(system, None)
    for n in (1, 3, 9, 17):
        rollout_costs(system, sine_bank(n, 3), L2, Integrator(horizon=0.1))
    assert len(fast._KERNELS[system]) == 1


def test_changed_buffers_are_traced_again():
    system = pd_cart_closed_loop()
    sig, integ = sine_bank(2, 3), Integrator(horizon=0.2)
    before = rollout_costs(system, sig, L2, integ).detach()
    system.controller.robot.mass.mul_(4.0)  # a heavier cart: a different compiled program
    after = rollout_costs(system, sig, L2, integ).detach()
    torch.testing.assert_close(after, rollout_costs(system, sig, L2, replace(integ, fast=False)).detach(), rtol=1e-9, atol=0)
    assert not torch.allclose(before, after)


def test_parameter_sweep_on_the_fast_path_equals_the_loop():
    system = pd_cart_closed_loop()
    sig, integ = sine_bank(3, 3, 1.0, 50.0), Integrator(horizon=0.3)
    thetas_ = {"spring.stiffness": torch.log(torch.tensor([40.0, 400.0])), "damper.damping": torch.log(torch.tensor([500.0, 3000.0]))}
    torch.testing.assert_close(parameter_sweep(system, sig, L2, integ, thetas_),
                               parameter_sweep(system, sig, L2, replace(integ, fast=False), thetas_), rtol=1e-9, atol=0)


@pytest.mark.slow
def test_per_scenario_buffers(laparoscopy):
    """A closed loop whose reference differs per scenario: row b of the fast rollout sees row b."""
    from torchvm.systems.laparoscopy import REFERENCE

    ref = laparoscopy.output_coordinates["tip_error"].b
    nominal = ref.nominal.clone()
    shifted = torch.stack([nominal, nominal + torch.tensor([0.0, 0.002, 0.0])])
    from torchvm.system import register_scenario_buffer

    del ref._buffers["nominal"]
    register_scenario_buffer(ref, "nominal", shifted)
    try:
        sig, integ = lap_signals(laparoscopy, 2), Integrator(dt=2e-3, horizon=0.02)
        assert_fast_equals_eager(laparoscopy, sig, L2, integ)
        with pytest.raises(ValueError, match="per-scenario buffers for 2 scenarios"):
            rollout_costs(laparoscopy, lap_signals(laparoscopy, 3), L2, integ)
    finally:
        del ref._buffers["nominal"]
        ref._scenario_buffers.discard("nominal")
        ref.register_buffer("nominal", nominal)
    assert REFERENCE  # the module constant is untouched


def test_untraceable_system_falls_back_to_eager(capsys):
    class Branchy(PDCart):
        def dynamics(self, t, x, w, w_dot=None):
            if bool((x[:, 0] > 0.1).any()):  # data-dependent Python control flow
                w = 2 * w
            return super().dynamics(t, x, w)

    system, sig = Branchy(), sine_bank(2, 3)
    c = rollout_costs(system, sig, L2, Integrator(horizon=0.2))
    assert "fast path does not apply" in capsys.readouterr().err
    torch.testing.assert_close(c, rollout_costs(system, sig, L2, Integrator(horizon=0.2, fast=False)))


def test_empty_batches_match_the_eager_path():
    """No scenarios (or no parameter points): the shapes the eager path gives, on every route."""
    from torchvm.deploy import ControllerRuntime
    from torchvm.rollout import scenario_gradients, trajectory, tunable_vector

    system = pd_cart_closed_loop()
    empty = sine_bank(3, system.n_w)[[]]
    integrator = Integrator(horizon=0.05, dt=0.01)
    X = tunable_vector(system)[None]
    for fast_ in (True, False):
        it = replace(integrator, fast=fast_)
        assert rollout_costs(system, empty, L2, it).shape == (0,)
        assert trajectory(system, empty, it)[1].shape == (6, 0, 2)
        J, G = scenario_gradients(system, empty, L2, it, X)
        assert J.shape == (1, 0) and G.shape == (1, 0, 2)
        J, G = scenario_gradients(system, sine_bank(3, system.n_w), L2, it, X[:0])
        assert J.shape == (0, 3) and G.shape == (0, 3, 2)
    none = torch.zeros(0, 1, dtype=torch.float64)
    for compiled in (True, False):
        runtime = ControllerRuntime(system.controller, "simulator", compiled=compiled)
        tau, qc, qcd, clamped = runtime.step_batch(none, none, none[:, :0], none[:, :0])
        assert tau.shape == (0, 1) and qc.shape == (0, 0) and clamped.shape == (0, 1)
