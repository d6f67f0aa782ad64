import math

import pytest
import torch
from torch import nn

from torchvm.baselines import pd_cart_state_space
from torchvm.metrics import Metric
from torchvm.rollout import Integrator, final_state, rollout_costs
from torchvm.signals import Sines
from torchvm.systems import PDCart


class StaticGain(nn.Module):
    """y = gain * w, one dummy state (protocol-conforming test system)."""

    n_w, n_y = 2, 2
    channels = {"a": slice(0, 1), "b": slice(1, 2)}
    uses_input_rate = False

    def __init__(self, gain=(2.0, 3.0)):
        super().__init__()
        self.register_buffer("gain", torch.tensor(gain, dtype=torch.float64))
        self.tunable = nn.ModuleDict()

    def initial_state(self, batch):
        return self.gain.new_zeros(batch, 1)

    def dynamics(self, t, x, w):
        return torch.zeros_like(x), w * self.gain


def sines(amplitudes, freq):
    a = torch.tensor(amplitudes, dtype=torch.float64)[:, None, :]
    f = torch.full((a.shape[0], 1), freq, dtype=torch.float64)
    return Sines(a, f, torch.zeros_like(f))


def test_cost_state_layout():
    assert Metric().n_states == 2
    assert Metric(l2_inputs=(), l2_outputs=(), linf_inputs=None, linf_outputs=None).n_states == 2
    assert Metric(linf_inputs=None, linf_outputs=None).n_states == 4


def test_l2_and_linf_parts_of_a_static_gain():
    sig = sines([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]], 20.0)
    integ = Integrator(dt=4e-3, horizon=2 * math.pi)  # 20 periods
    both = Metric(linf_inputs=None, linf_outputs=None, tau=4e-3)
    z = final_state(StaticGain(), sig, both, integ)
    parts = both.parts(z[:, 1:])
    expected = torch.tensor([2.0, 3.0, math.hypot(2 * 0.6, 3 * 0.8)], dtype=torch.float64)
    torch.testing.assert_close(parts["l2"], expected, rtol=1e-5, atol=0)
    torch.testing.assert_close(parts["linf"], expected, rtol=1e-3, atol=0)
    torch.testing.assert_close(both.cost(z[:, 1:]), parts["l2"] + parts["linf"])


def _track(derivative, y, T=3.0, dt=1e-3):
    """Integrate ``dc/dt = derivative(c, w, y(t))`` (w = sin t) with RK4; returns c_y on the grid."""
    from torchdiffeq import odeint

    ts = torch.arange(0.0, T + dt / 2, dt, dtype=torch.float64)
    w = lambda t: torch.sin(t).reshape(1, 1)  # noqa: E731
    cs = odeint(lambda t, c: derivative(c, w(t), y(t).reshape(1, 1)), torch.zeros(1, 2, dtype=torch.float64), ts,
                method="rk4", options={"step_size": dt})
    return ts, cs[:, 0, 1]


def test_linf_tracker_is_monotone_and_converges_to_the_peak():
    """``τ ċ = max(c, |y|) − c`` never decreases, stays below sup |y| and ends near it; a tracker
    that follows |y| both ways (``τ ċ = |y| − c``) fails the same checks."""
    tau = 0.01
    m = Metric(l2_inputs=(), l2_outputs=(), linf_inputs=None, linf_outputs=None, tau=tau)
    y = lambda t: 2.0 * torch.sin(3.0 * t) * torch.exp(-0.5 * t)  # noqa: E731
    fine = torch.linspace(0.0, 3.0, 300001, dtype=torch.float64)
    peak = float(y(fine).abs().max())

    def checks(c):
        return bool((c.diff() >= -1e-12).all()), float(c.max()) <= peak * (1 + 1e-9), float(c[-1]) >= 0.97 * peak

    ts, c = _track(m.derivative, y)
    assert checks(c) == (True, True, True), (float(c[-1]), peak)

    both_ways = lambda c, w, y: (torch.cat([w, y], -1).abs() - c) / tau  # noqa: E731
    _, c_bad = _track(both_ways, y)
    monotone, below, near = checks(c_bad)
    assert not monotone and not near


def test_zero_input_gives_zero_cost_with_finite_gradient():
    theta = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    c = torch.stack([theta * 0, theta * 0], -1)
    cost = Metric().cost(c)
    cost.sum().backward()
    assert cost.item() == 0 and torch.isfinite(theta.grad).all()


def test_selected_channels_only():
    m = Metric.from_names(StaticGain.channels, 2, 2, l2_inputs=["b"], l2_outputs=[1])
    z = final_state(StaticGain(), sines([[1.0, 1.0]], 10.0), m, Integrator(dt=1e-3, horizon=math.pi))
    assert m.cost(z[:, 1:]).item() == pytest.approx(3.0, rel=1e-5)


def test_pd_cart_sinusoid_cost_matches_frequency_response():
    """L2 ratio of a long sinusoid ~ |G(j Omega) eta| (python-control) for the real direction eta."""
    k, b, omega = 240.0, 50.0, 20.0
    eta = torch.tensor([[0.3, -0.5, 0.81]], dtype=torch.float64)
    eta = eta / eta.norm()
    cost = rollout_costs(PDCart(k, b), sines(eta.tolist(), omega), Metric(), Integrator(dt=4e-3, horizon=5.0))
    G = pd_cart_state_space(k, b)(1j * omega)
    expected = float(abs(torch.as_tensor(G) @ eta[0].to(torch.complex128)).norm())
    assert cost.item() == pytest.approx(expected, rel=5e-3)


def test_metric_validation_names_fields():
    with pytest.raises(ValueError, match="metric.eps"):
        Metric(eps=0.0)
    with pytest.raises(ValueError, match="metric.l2_inputs: unknown channel 'x'"):
        Metric.from_names(StaticGain.channels, 2, 2, l2_inputs=["x"])
    with pytest.raises(ValueError, match="metric.l2_outputs: index 5"):
        Metric.from_names(StaticGain.channels, 2, 2, l2_outputs=[5])
    with pytest.raises(ValueError, match="both empty"):
        Metric(l2_inputs=None, l2_outputs=())


def test_parameter_sweep_matches_individual_rollouts():
    from torchvm.rollout import parameter_sweep
    from torchvm.signals import sine_bank

    sig = sine_bank(3, 3, 1.0, 100.0, torch.Generator().manual_seed(0))
    integ = Integrator(horizon=0.3)
    points = [(50.0, 5.0), (300.0, 40.0)]
    thetas = {"spring.stiffness": torch.log(torch.tensor([k for k, _ in points], dtype=torch.float64)),
              "damper.damping": torch.log(torch.tensor([100 * b for _, b in points], dtype=torch.float64))}
    system = PDCart(7.0, 3.0)
    swept = parameter_sweep(system, sig, Metric(), integ, thetas)
    for row, (k, b) in zip(swept, points):
        torch.testing.assert_close(row, rollout_costs(PDCart(k, b), sig, Metric(), integ).detach())
    assert system.tunable["spring.stiffness"].value.item() == pytest.approx(7.0)  # left unchanged


def test_parameter_sweep_does_not_swallow_errors():
    """A diverging rollout or a bug in the dynamics surfaces (and the system is restored)."""
    from torchvm.rollout import DivergenceError, parameter_sweep
    from torchvm.signals import sine_bank

    class Broken(PDCart):
        def dynamics(self, t, x, w, w_dot=None):
            raise RuntimeError("a bug in the dynamics")

    sig = sine_bank(2, 3, 1.0, 10.0, torch.Generator().manual_seed(0))
    thetas = {"spring.stiffness": torch.log(torch.tensor([50.0, 1e6], dtype=torch.float64)),
              "damper.damping": torch.log(torch.tensor([500.0, 900.0], dtype=torch.float64))}
    with pytest.raises(RuntimeError, match="a bug in the dynamics"):
        parameter_sweep(Broken(), sig, Metric(), Integrator(horizon=0.1), thetas)
    system = PDCart(7.0, 3.0)
    with pytest.raises(DivergenceError):  # k = 1e6 with dt = 0.05: RK4 is unstable
        parameter_sweep(system, sig, Metric(), Integrator(horizon=2.0, dt=0.05), thetas)
    assert system.tunable["spring.stiffness"].value.item() == pytest.approx(7.0)
