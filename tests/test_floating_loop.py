"""Floating-base closed loops: the base integrated on the manifold, ground contact that keeps the
energy audit, pushes, Pratt's virtual components, and the errors for bad input.

Independent references: the invariants of a free-floating tree (energy, Pinocchio's centroidal
momentum) and the energy balance ``E(T) − E(0) = ∫P_supplied − ∫P_dissipated`` of every rollout.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchdiffeq import odeint

import torchvm
from torchvm import (
    ClosedLoop,
    Controller,
    Distance,
    GroundContact,
    LinearDamper,
    LinearSpring,
    Output,
    Push,
    RobotJoints,
    RobotPoint,
    Stack,
    Stance,
    StanceMapped,
    Tilt,
    ground_contact,
)
from torchvm.closed_loop import EnergyAudit

pin = pytest.importorskip("pinocchio")
quadruped = pytest.importorskip("torchvm.systems.quadruped")
try:
    quadruped.robot_file(quadruped.URDF)
except FileNotFoundError:
    pytest.skip("example-robot-data is not installed", allow_module_level=True)


# ------------------------------------------------------------------------------ the contact element
@settings(max_examples=80, deadline=None)
@given(
    z=st.tuples(*(st.floats(-0.05, 0.05),) * 3),
    zd=st.tuples(*(st.floats(-3.0, 3.0),) * 3),
    k=st.floats(1e2, 1e7), lam=st.floats(1e-2, 1e7), mu=st.floats(1e-3, 2.0), n=st.sampled_from([1.0, 1.5, 2.0]),
)
def test_contact_dissipates_and_stores_its_elastic_energy(z, zd, k, lam, mu, n):
    c = GroundContact(k, lam, mu, exponent=n, slip_velocity=0.01)
    z, zd = torch.tensor([z]), torch.tensor([zd])
    F = c.force(z, zd)
    assert float(c.power(z, zd)) >= 0.0
    assert float(-F[0, 2]) >= 0.0  # the ground pushes, never pulls
    delta = max(0.0, -float(z[0, 2]))
    assert math.isclose(float(c.energy(z)), k * delta ** (n + 1) / (n + 1), rel_tol=1e-12, abs_tol=1e-300)
    # power into the mechanism = −dV/dt − P: the force splits into the elastic part and the dissipation
    dV = -k * delta**n * float(zd[0, 2])  # d/dt k δⁿ⁺¹/(n+1) = k δⁿ δ̇, δ̇ = −ż_z
    assert math.isclose(float(-(F * zd).sum()), -dV - float(c.power(z, zd)), rel_tol=1e-9, abs_tol=1e-9 * (1 + abs(dV)))


def test_contact_is_smooth_where_it_touches():
    c = GroundContact(2e5, 5e5, 0.8)
    z = torch.tensor([[0.1, 0.2, 0.0]], requires_grad=True)
    zd = torch.tensor([[0.3, -0.1, -0.2]], requires_grad=True)
    (g,) = torch.autograd.grad(c.force(z, zd).sum() + c.energy(z).sum() + c.power(z, zd).sum(), z)
    assert bool(torch.isfinite(g).all())
    zin = torch.tensor([[0.1, 0.2, -1e-3]], requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: (c.force(a, b), c.energy(a), c.power(a, b)), (zin, zd))
    assert c.force(torch.tensor([[0.0, 0.0, 0.01]]), zd.detach()).abs().max() == 0.0  # off the ground: nothing


# ------------------------------------------------------------------------------ on the manifold
@pytest.fixture(scope="module")
def bolt():
    return torchvm.load_robot(quadruped.robot_file("bolt_description/robots/bolt.urdf"), floating_base=True)


def test_free_tumbling_tree_keeps_a_unit_quaternion_and_its_invariants(bolt):
    """A free tree in zero gravity, tumbling at ~5 rad/s for 0.6 s: RK4 on the loop's ODE keeps the quaternion
    unit, and the energy and Pinocchio's centroidal momentum constant."""
    g = torch.Generator().manual_seed(0)
    q0 = torchvm.neutral(bolt)
    q0[3:7] = torch.nn.functional.normalize(torch.randn(4, generator=g), dim=0)
    q0[7:] = 0.3 * torch.randn(bolt.nj, generator=g)
    v0 = torch.randn(bolt.nv, generator=g)
    v0[3:6] = torch.tensor([3.0, -2.5, 2.0])
    loop = ClosedLoop(Controller(bolt, {}, gravity_compensation=False), q0, qd0=v0, plant_gravity=torch.zeros(3))
    ts = torch.linspace(0.0, 0.6, 4)
    with torch.no_grad():
        xs = odeint(lambda t, x: loop.dynamics(t, x)[0], loop.initial_state(1), ts, method="rk4", options={"step_size": 2e-3})
    q, v = xs[:, 0, : bolt.nq], xs[:, 0, bolt.nq :]
    model = pin.buildModelFromUrdf(str(quadruped.robot_file("bolt_description/robots/bolt.urdf")), pin.JointModelFreeFlyer())
    data = model.createData()
    momentum = torch.stack([torch.tensor(pin.computeCentroidalMomentum(model, data, a.numpy(), b.numpy()).vector.copy())
                            for a, b in zip(q, v)])
    energy = torchvm.kinetic_energy(bolt, q, v)
    assert (q[:, 3:7].norm(dim=-1) - 1).abs().max() <= 1e-11
    assert (energy - energy[0]).abs().max() <= 1e-8 * energy[0]
    assert (momentum - momentum[0]).abs().max() <= 1e-8 * momentum[0].abs().max()
    assert (torchvm.difference(bolt, q[0], q[-1])[3:6]).norm() > 1.0  # it did tumble


def test_quaternion_derivative_is_tangent_and_its_drift_decays(bolt):
    q = torchvm.neutral(bolt)
    q[3:7] = torch.tensor([0.3, -0.2, 0.5, 0.8])  # not unit
    v = torch.randn(bolt.nv, generator=torch.Generator().manual_seed(1))
    rate = torchvm.configuration_rate(bolt, q, v)
    assert abs(float((rate[3:7] * q[3:7]).sum())) <= 1e-15
    pulled = torchvm.configuration_rate(bolt, q, v, stabilise=1.0)
    assert float((pulled[3:7] * q[3:7]).sum()) < 0  # |q| > 1: pulled in
    unit = q.clone()
    unit[3:7] /= unit[3:7].norm()
    # the base position moves with R v_lin, as a finite difference of integrate
    h = 1e-7
    fd = (torchvm.integrate(bolt, unit, h * v) - unit) / h
    assert torch.allclose(torchvm.configuration_rate(bolt, unit, v), fd, atol=1e-6)


# ------------------------------------------------------------------------------ energy audit
@pytest.fixture(scope="module")
def solo():
    return quadruped.solo12()


def audit(loop: ClosedLoop, T: float, dt: float = 2.5e-4):
    """``(E(T) − E(0), ∫P_supplied, ∫P_dissipated, ∫P_leftover)`` per scenario of an RK4 rollout."""
    ea = EnergyAudit(loop)
    B = loop.pushes["push"].impulse.shape[0]
    x0 = ea.initial_state(B)
    w = torch.zeros(B, loop.n_w)
    with torch.no_grad():
        xa = odeint(lambda t, x: loop.audit_dynamics(t, x, w), x0, torch.tensor([0.0, T]), method="rk4",
                    options={"step_size": dt})[-1]
        dE = loop.storage(torch.tensor(T), xa[:, : loop.n_x], w) - loop.storage(torch.tensor(0.0), x0[:, : loop.n_x], w)
    n = loop.n_x
    return dE, xa[:, n], xa[:, n + 1], xa[:, n + 2]


def test_energy_audit_with_contacts_pushes_and_stance_mapped_components(solo):
    """solo12 under a strong short push and with a hole under one foot: the storage (kinetic,
    springs, contacts) changes by the supplied minus the dissipated energy, the leftover of the
    stance-mapped springs included in the supplied and reported."""
    sc = quadruped.PushScenarios.cat([quadruped.push_scenarios((0.2,), 1, (0.01,), start=0.0),
                                      quadruped.push_scenarios((), 1, (), holes=(0.0005,))])
    loop = quadruped.quadruped_closed_loop(scenarios=sc, robot=solo)
    dE, supplied, dissipated, leftover = audit(loop, 0.006)
    residual = dE - supplied + dissipated
    print(f"audit: dE {dE.tolist()}, supplied {supplied.tolist()}, leftover {leftover.tolist()}, residual {residual.tolist()}")
    assert bool((dissipated >= 0).all())
    assert bool((dE <= supplied + 1e-9).all())
    assert residual[:1].abs().max() <= 1e-6 * supplied[:1].abs().max()  # a push on flat ground
    # a foot landing in a hole: the contact force's δ^1.5 onset costs RK4 its order in that step
    assert residual[1:].abs().max() <= 1e-3 * supplied[1:].abs().max()
    assert supplied[:1].min() > 1e-4  # the push did work
    assert leftover.abs().max() > 0  # the hole leaves the stance mapping a foot in the air


def test_joint_realisable_components_leave_nothing_over(solo):
    """Virtual legs (hip-foot distances) and joint springs only, no gravity compensation (the legs'
    rest lengths carry the weight): the leftover power is roundoff and the loop is passive with the
    gravitational potential stored."""
    q0 = quadruped.standing_state(solo)
    hips, feet = quadruped.HIPS, quadruped.FEET
    share = 9.81 * float(solo.base_mass + solo.mass.sum()) / 4 / 300.0  # each leg's preload at 300 N/m
    rest = [float((torchvm.point_position(solo, q0, *hips[leg]) - torchvm.point_position(solo, q0, *feet[leg])).norm()) + share
            for leg in quadruped.LEGS]
    legs = Stack([Distance(RobotPoint(*hips[leg]), RobotPoint(*feet[leg]), rest=r) for leg, r in zip(quadruped.LEGS, rest)])
    joints = RobotJoints(solo.joint_names, offset=q0[7:])
    ctrl = Controller(solo, {"legs": (legs, LinearSpring(300.0)), "legs_c": (legs, LinearDamper(3.0)),
                             "joints": (joints, LinearSpring(1.0))}, gravity_compensation=False)
    push = Push(RobotPoint(quadruped.TORSO), torch.tensor([[0.2, 0.1, 0.0]]), 0.0, 0.01)
    loop = ClosedLoop(ctrl, q0, environment=ground_contact(solo, quadruped.FEET), pushes={"push": push},
                      outputs={"tilt": Output(Tilt(quadruped.TORSO))})
    dE, supplied, dissipated, leftover = audit(loop, 0.005, dt=1.25e-4)  # RK4 needs the finer step here
    print(f"joint-realisable audit: dE {dE.tolist()}, supplied {supplied.tolist()}, leftover {leftover.tolist()}")
    assert leftover.abs().max() <= 1e-12
    assert bool((dE <= supplied + 1e-9).all())
    assert (dE - supplied + dissipated).abs().max() <= 1e-3 * supplied.abs().max()  # 2e-4: the start's transient


@pytest.mark.slow
def test_energy_audit_on_the_fast_path_over_a_second(solo):
    """Eight scenarios (pushes, holes) over 1 s on the fast path: the balance holds to 1e-4 of the
    supplied energy (a foot landing in a hole is where RK4 loses accuracy) and the robot recovers."""
    from torchvm.metrics import Metric
    from torchvm.rollout import Integrator, final_state

    sc = quadruped.push_scenarios((0.6,), 4, (0.05,), holes=(0.01,))
    loop = quadruped.quadruped_closed_loop(scenarios=sc, robot=solo)
    ea = EnergyAudit(loop)
    z = final_state(ea, quadruped.quadruped_pushes(loop, len(sc)), Metric(eps=1.0), Integrator(dt=2.5e-4, horizon=1.0))
    n = loop.n_x
    dE = loop.storage(torch.tensor(1.0), z[:, :n]) - loop.storage(torch.tensor(0.0), ea.initial_state(len(sc))[:, :n])
    residual = dE - z[:, n] + z[:, n + 1]
    assert residual.abs().max() <= 1e-4 * z[:, n].abs().max()
    assert bool((dE <= z[:, n] + 1e-6).all())
    assert bool(quadruped.survival(solo, loop.q0, z[:, :n]).all())
    assert (z[:, 3:7].norm(dim=-1) - 1).abs().max() <= 1e-12


# ------------------------------------------------------------------------------ errors
def test_bad_input_is_named(solo):
    q0 = quadruped.standing_state(solo)
    bad = q0.clone()
    bad[3:7] = torch.tensor([0.0, 0.0, 0.1, 1.0])
    ctrl = Controller(solo, {}, gravity_compensation=False)
    with pytest.raises(ValueError, match=r"q0: the base quaternion .* must have unit norm"):
        ClosedLoop(ctrl, bad)
    with pytest.raises(ValueError, match="foot 'FL' is on link 'FL_TOE', which robot"):
        ground_contact(solo, {"FL": ("FL_TOE", (0.0, 0.0, 0.0)), **{k: v for k, v in quadruped.FEET.items() if k != "FL"}})
    with pytest.raises(ValueError, match=r"component 'c': RobotPoint: the robot has no link 'nope'"):
        Controller(solo, {"c": (RobotPoint("nope"), GroundContact(1e5, 1e5, 0.5))}, gravity_compensation=False)
    with pytest.raises(ValueError, match=r"Stance: the robot has no foot links \['nope'\]"):
        Controller(solo, {}, gravity_compensation=True, stance={**quadruped.FEET, "X": ("nope", (0, 0, 0))})
    with pytest.raises(ValueError, match="gravity_compensation: robot .* has a floating base"):
        Controller(solo, {})
    with pytest.raises(ValueError, match="the virtual structure .* has a floating base"):
        Controller(solo, {}, structure=solo, gravity_compensation=False)
    panda = torchvm.load_robot("panda")
    with pytest.raises(ValueError, match="StanceMapped: Stance: robot 'panda' has a fixed base"):
        Controller(panda, {"s": (StanceMapped(Tilt("panda_link7"), quadruped.FEET), LinearSpring(1.0))})
    with pytest.raises(ValueError, match="three or more stance feet"):
        Stance({"a": ("FL_FOOT", (0, 0, 0))})
    with pytest.raises(ValueError, match="GroundContact: exponent must be >= 1"):
        GroundContact(1e5, 1e5, 0.5, exponent=0.5)
    with pytest.raises(ValueError, match="Push: duration must be finite and > 0"):
        Push(RobotPoint(quadruped.TORSO), (1.0, 0.0, 0.0), 0.0, 0.0)
    from torchvm.plant import nominal_plant

    with pytest.raises(ValueError, match=r"Plant.robot: robot .* has a floating base"):
        nominal_plant(solo)
    fixed = torchvm.load_robot(quadruped.robot_file(quadruped.URDF))
    with pytest.raises(ValueError, match=r"plant: robot .* has a floating base; a plant model"):
        ClosedLoop(ctrl, q0, plant=nominal_plant(fixed))
    from torchvm.deploy import ControllerRuntime, RobotInterface
    from torchvm.export import export

    with pytest.raises(ValueError, match="has a floating base, which no robot-side gravity compensation holds"):
        ControllerRuntime(ctrl, RobotInterface("robot"), compiled=False)
    runtime = ControllerRuntime(ctrl, "simulator", compiled=False)
    assert (runtime.n_r, runtime.n_v, runtime.n_u) == (solo.nq, solo.nv, solo.nj)
    with pytest.raises(ValueError, match=r"refusing to start: q: the base quaternion .* must have unit norm"):
        runtime.reset(bad.numpy(), torch.zeros(solo.nv).numpy())
    with pytest.raises(ValueError, match="export: the C step .* serves fixed-base robots"):
        export(runtime, "unused")
    stops = torchvm.end_stops(solo, 0.05, 10.0, 1.0)  # every moving joint of a floating robot
    assert stops["end_stop_spring"][0].dim == solo.nj
