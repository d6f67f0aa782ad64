"""Energy balance of closed loops: conservation without dampers and inputs, monotone decrease with
dampers, and E(t1) − E(t0) ≤ ∫ supplied power with inputs — on the laparoscopy controller and on
random mechanisms."""

import pytest
import torch
from torchdiffeq import odeint

from mechanisms import Sines, random_closed_loop, without_dampers
from torchvm.systems.laparoscopy import laparoscopy_closed_loop

TOL = dict(method="dopri5", rtol=1e-9, atol=1e-10)


def energies(cl, ts, xs, w=None):
    return torch.stack([cl.storage(t, x, None if w is None else w(t)) for t, x in zip(ts, xs)])


def conserved(cl, T):
    ts = torch.linspace(0.0, T, 6)
    with torch.no_grad():
        xs = odeint(lambda t, x: cl.dynamics(t, x)[0], cl.initial_state(1), ts, **TOL)
    E = energies(cl, ts, xs)
    return E, (E - E[0]).abs().max()


def audited(cl, T, seed=0):
    w = Sines(cl.n_w, seed)
    x0 = torch.cat((cl.initial_state(1), torch.zeros(1, 2)), -1)
    ts = torch.linspace(0.0, T, 6)
    with torch.no_grad():
        xa = odeint(lambda t, x: cl.audit_dynamics(t, x, w(t), w.rate(t)), x0, ts, **TOL)
    E = energies(cl, ts, xa[..., : cl.n_x], w)
    return E - E[0], xa[..., -2], xa[..., -1]


@pytest.fixture(scope="module")
def lap():
    return laparoscopy_closed_loop()


def kick(cl, seed=0):
    """Give the loop some initial velocity so that conservation is not trivially true."""
    g = torch.Generator().manual_seed(seed)
    cl.qd0.copy_(0.2 * torch.randn(cl.n_r, generator=g))
    cl.qcd0.copy_(0.1 * torch.randn(cl.n_c, generator=g))
    return cl


@pytest.mark.slow
def test_laparoscopy_without_dampers_conserves_energy(lap):
    cl = kick(without_dampers(lap))
    E, drift = conserved(cl, 0.3)
    assert E[0] > 1e-3
    assert drift <= 1e-6 * E[0], f"drift {drift:.3e} of E0 {E[0].item():.3e}"


@pytest.mark.slow
def test_laparoscopy_with_dampers_dissipates(lap):
    cl = kick(without_dampers(lap))  # same kick, then the dampers back in
    cl_d = laparoscopy_closed_loop()
    cl_d.qd0.copy_(cl.qd0)
    cl_d.qcd0.copy_(cl.qcd0)
    E, _ = conserved(cl_d, 0.3)
    assert bool((E[1:] <= E[:-1] + 1e-10).all()), E
    assert E[-1] < 0.5 * E[0]


@pytest.mark.slow
def test_laparoscopy_with_inputs_is_passive(lap):
    dE, supplied, dissipated = audited(kick(lap), 0.2)
    assert bool((dE <= supplied + 1e-8).all())
    # the balance is an equality up to the solver tolerance: dE = ∫supplied − ∫dissipated
    assert torch.allclose(dE, supplied - dissipated, atol=1e-7)
    assert dissipated[-1] > 0 and supplied.abs().max() > 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0])  # one mechanism (dopri5 at rtol 1e-9 through the end stops' kinks is slow)
def test_random_mechanism_energy_balance(tmp_path, seed):
    cl = random_closed_loop(tmp_path, seed)
    # no dampers, no inputs: conserved
    E, drift = conserved(without_dampers(cl), 0.25)
    assert E[0] > 1e-2 and drift <= 1e-6 * E[0], f"drift {drift:.3e}"
    # dampers, no inputs: never increases
    E, _ = conserved(without_dampers(cl).__class__(cl.controller, cl.q0, None, cl.output_specs,
                                                  qd0=cl.qd0, qc0=cl.qc0, qcd0=cl.qcd0), 0.25)
    assert bool((E[1:] <= E[:-1] + 1e-9).all()) and E[-1] < E[0]
    # with inputs: dE ≤ ∫ supplied, and the balance closes
    dE, supplied, dissipated = audited(cl, 0.25, seed)
    assert bool((dE <= supplied + 1e-7).all())
    assert torch.allclose(dE, supplied - dissipated, atol=1e-6)


@pytest.mark.slow
def test_audit_detects_an_active_component(tmp_path):
    """The audit can fail: a spring whose force is scaled by 1.5 (not a gradient of its energy)
    breaks the balance."""
    cl = without_dampers(random_closed_loop(tmp_path, 0, end_stops=False), keep_inputs=True)  # dopri5 crawls through the stops' kinks
    spring = cl.controller.components["s_robot_vs"]
    original = spring.force
    spring.force = lambda z: 1.5 * original(z)
    dE, supplied, dissipated = audited(cl, 0.5)
    assert (dE - (supplied - dissipated)).abs().max() > 1e-3


def test_rollout_passes_the_reference_rate(tmp_path):
    """Tuning rollouts feed dw/dt to closed loops with a reference channel (dampers on r(t))."""
    from torchvm.metrics import Metric
    from torchvm.rollout import ClosedLoopODE
    from torchvm.signals import sine_bank

    cl = random_closed_loop(tmp_path, 1)
    assert cl.uses_input_rate
    bank = sine_bank(2, cl.n_w, 0.5, 5.0, torch.Generator().manual_seed(0), torch.float64)
    ode = ClosedLoopODE(cl, bank, Metric())
    t = torch.tensor(0.3)
    z = ode.initial()
    expected, _ = cl.dynamics(t, z[:, : cl.n_x], bank(t), bank.rate(t))
    assert torch.allclose(ode(t, z)[:, : cl.n_x], expected, rtol=0, atol=0)
    without, _ = cl.dynamics(t, z[:, : cl.n_x], bank(t))
    assert not torch.allclose(without, expected)  # the rate matters here
