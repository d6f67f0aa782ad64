"""A closed loop on a plant other than the controller's model (an identified one): the nominal
plant reproduces the plain loop, the fast path equals the eager one, the energy audit balances with
friction, armature, actuators and a gravity model the controller does not share, and the
actuator states start at rest."""

from dataclasses import replace

import pytest
import torch

from torchvm.closed_loop import Channel, ClosedLoop, EnergyAudit, Output
from torchvm.components import LinearDamper, LinearSpring
from torchvm.controller import Controller
from torchvm.coordinates import RobotJoints
from torchvm.metrics import Metric
from torchvm.plant import Plant, nominal_plant
from torchvm.rigid import load_robot
from torchvm.rigid.dynamics import BodyInertias
from torchvm.rollout import Integrator, final_state, rollout_costs
from torchvm.signals import Sines
from torchvm.structures import Body, rigid_tree
from torchvm.systems.laparoscopy import laparoscopy_closed_loop, panda_with_instrument, table3_signals

INSTRUMENT = BodyInertias(torch.tensor(0.3), torch.tensor([0.1095, 0.0, 0.042]), 0.01 * torch.eye(3))


def two_link_loop(plant: Plant | None = None, compensation: str = "identified") -> ClosedLoop:
    """A 2-DOF arm swinging in a vertical plane, held by joint springs and dampers, the controller
    compensating gravity with ``plant``'s model (``"identified"``) or its own."""
    arm = rigid_tree([Body("upper", "revolute", (0.0, 1.0, 0.0), mass=2.0, com=(0.2, 0.0, 0.0), inertia=0.02),
                      Body("lower", "revolute", (0.0, 1.0, 0.0), parent="upper", xyz=(0.4, 0.0, 0.0), mass=1.0,
                           com=(0.15, 0.0, 0.0), inertia=0.01)], name="arm")
    robot = plant.model() if plant is not None and compensation == "identified" else arm
    joints = RobotJoints(["upper", "lower"])
    controller = Controller(robot, {"spring": (joints, LinearSpring(torch.tensor([40.0, 20.0]))),
                                    "damper": (joints, LinearDamper(torch.tensor([2.0, 1.0])))})
    channels = {"d": Channel("force", 2.0, at=joints), "n": Channel("qd_noise", 0.1)}
    return ClosedLoop(controller, [0.1, -0.2], channels, {"q": Output(joints)}, plant=plant)


def two_link_plant(arm_model, **changes) -> Plant:
    p = nominal_plant(arm_model)
    return replace(p, **changes)


def two_link_signals(n_w: int, batch: int = 3) -> Sines:
    g = torch.Generator().manual_seed(0)
    a = torch.randn(batch, 2, n_w, generator=g)
    f = 1.0 + 10 * torch.rand(batch, 2, generator=g)
    return Sines(a, f, torch.zeros_like(f))


def test_a_plant_equal_to_the_model_is_the_plain_loop_and_its_actuators_start_at_rest():
    plain = two_link_loop()
    same = two_link_loop(two_link_plant(plain.robot))
    signals = two_link_signals(plain.n_w)
    integrator = Integrator(dt=1e-3, horizon=0.2, fast=False)
    torch.testing.assert_close(rollout_costs(same, signals, Metric(), integrator),
                               rollout_costs(plain, signals, Metric(), integrator), rtol=1e-12, atol=0)
    lagging = two_link_loop(two_link_plant(plain.robot, lag=torch.full((2,), 4e-3), delay=torch.full((2,), 2e-3)))
    x0 = lagging.initial_state(2)
    rest = lagging.controller.forces(lagging._states(x0, {})[0])[0]  # noqa: SLF001 - the torque at rest
    torch.testing.assert_close(x0[:, -4:], torch.cat((rest, rest), -1).expand(2, 4))


@pytest.mark.parametrize("compensation", ["identified", "nominal"])
def test_the_energy_audit_balances_with_friction_armature_actuators_and_a_gravity_mismatch(compensation):
    """``E(T) − E(0) = ∫P_supplied − ∫P_dissipated`` (to the integration error) and ``≤ ∫P_supplied``,
    on a plant heavier than the controller's model, with friction, an offset, armature, lag and delay."""
    model = two_link_loop().robot
    plant = two_link_plant(model, viscous=torch.tensor([0.2, 0.1]), coulomb=torch.tensor([0.3, 0.2]),
                           smoothing=torch.tensor([0.05, 0.05]), offset=torch.tensor([0.05, -0.03]),
                           armature=torch.tensor([0.02, 0.01]), lag=torch.tensor([4e-3, 3e-3]),
                           delay=torch.tensor([2e-3, 1e-3]))
    plant = replace(plant, arm=plant.arm * 1.3)  # 30 % heavier than the model
    loop = two_link_loop(plant, compensation)
    audit = EnergyAudit(loop)
    signals = two_link_signals(loop.n_w)
    horizon = 0.3
    with torch.no_grad():
        z = final_state(audit, signals, Metric(), Integrator(dt=1e-3, horizon=horizon, fast=False))
        t0, t1 = torch.tensor(0.0), torch.tensor(horizon)
        x0 = loop.initial_state(signals.batch)
        E0, E1 = loop.storage(t0, x0, signals(t0)), loop.storage(t1, z[:, : loop.n_x], signals(t1))
    supplied, dissipated = z[:, loop.n_x], z[:, loop.n_x + 1]
    residual = (E1 - E0) - (supplied - dissipated)
    assert bool((dissipated > 0).all())
    assert float(residual.abs().max()) <= 1e-7 * float((supplied.abs() + dissipated.abs()).max()), residual
    assert bool((E1 - E0 <= supplied + 1e-9).all())


@pytest.fixture(scope="module")
def nominal():
    p = nominal_plant(load_robot("panda"), INSTRUMENT, "link8")
    return Plant(panda_with_instrument(), p.arm, p.payload, "link8")


def real(nominal: Plant) -> Plant:
    arm = nominal.arm.clone()
    arm[3] *= 1.1
    return replace(nominal, arm=arm, payload=nominal.payload * 1.4, viscous=torch.full((7,), 0.1),
                   coulomb=torch.full((7,), 0.2), smoothing=torch.full((7,), 0.05), offset=torch.full((7,), 0.02),
                   armature=torch.full((7,), 0.05), lag=torch.full((7,), 3e-3), delay=torch.full((7,), 1.5e-3))


@pytest.mark.slow
def test_the_nominal_plant_is_the_plain_laparoscopy_loop(nominal):
    plain, on_plant = laparoscopy_closed_loop(), laparoscopy_closed_loop(plant=nominal, compensation="nominal")
    signals = table3_signals(plain.channels, plain.n_w)
    integrator = Integrator(dt=0.002, horizon=0.1, fast=False)
    torch.testing.assert_close(rollout_costs(on_plant, signals, Metric(), integrator),
                               rollout_costs(plain, signals, Metric(), integrator), rtol=1e-12, atol=0)


@pytest.mark.slow
def test_the_fast_path_equals_the_eager_path_on_an_identified_plant(nominal):
    loop = laparoscopy_closed_loop(plant=real(nominal))
    signals = table3_signals(loop.channels, loop.n_w)[[0, 3, 6]]
    out = []
    for fast in (True, False):
        costs = rollout_costs(loop, signals, Metric(), Integrator(dt=0.002, horizon=0.2, fast=fast))
        grads = torch.autograd.grad(costs.sum(), [p.theta for p in loop.tunable.values()])
        out.append((costs.detach(), torch.stack(grads)))
    torch.testing.assert_close(out[0][0], out[1][0], rtol=1e-9, atol=0)
    torch.testing.assert_close(out[0][1], out[1][1], rtol=1e-8, atol=1e-12 * float(out[1][1].abs().max()))


@pytest.mark.slow
@pytest.mark.parametrize("compensation", ["identified", "nominal"])
def test_the_energy_audit_balances_on_the_laparoscopy_loop_on_an_identified_plant(nominal, compensation):
    loop = laparoscopy_closed_loop(plant=real(nominal), compensation=compensation)
    assert loop.n_x == 2 * (7 + 3) + 14
    x0 = loop.initial_state(2)
    u0 = loop.controller.forces(loop._states(x0, {})[0])[0]  # noqa: SLF001 - the torque at rest
    torch.testing.assert_close(x0[:, -7:], u0.expand(2, 7))  # the actuators start at rest
    audit = EnergyAudit(loop)
    signals = table3_signals(loop.channels, loop.n_w)[[2, 6]]
    with torch.no_grad():
        z = final_state(audit, signals, Metric(), Integrator(dt=5e-4, horizon=0.3, fast=False))
        t0, t1 = torch.tensor(0.0), torch.tensor(0.3)
        E0 = loop.storage(t0, x0, signals(t0))
        E1 = loop.storage(t1, z[:, : loop.n_x], signals(t1))
    supplied, dissipated = z[:, loop.n_x], z[:, loop.n_x + 1]
    residual = (E1 - E0) - (supplied - dissipated)
    assert bool((dissipated > 0).all())  # friction and dampers take energy out
    assert float(residual.abs().max()) <= 1e-6 * float((supplied.abs() + dissipated.abs()).max())
    assert bool((E1 - E0 <= supplied + 1e-9).all())


def test_exogenous_inputs_are_the_forces_the_model_applies():
    """ClosedLoop.exogenous (what drives another plant with a loop's scenarios): its force-channel
    torque is Jᵀ d at the tip (independently, from point_jacobian) plus the RCM channel's, and it is
    what the dynamics add: M(q) Δq̈ = τ between the input and the input with the forces zeroed; the
    noise and reference channels come out scaled by their weights."""
    from torchvm.rigid import crba, point_jacobian

    torch.manual_seed(0)
    loop = laparoscopy_closed_loop()
    x = loop.initial_state(2)
    x = x + 0.01 * torch.randn_like(x)
    w = torch.randn(2, loop.n_w)
    ex = loop.exogenous(x, w, torch.randn(2, loop.n_w))
    q = loop.split(x)[0]
    only_tip = torch.zeros_like(w)
    only_tip[:, loop.channels["d_ee"]] = w[:, loop.channels["d_ee"]]
    d = w[:, loop.channels["d_ee"]] * loop._w_d_ee
    J = point_jacobian(loop.robot, q, "tip")[..., :3, :]
    torch.testing.assert_close(loop.exogenous(x, only_tip)["tau"], (J.transpose(-1, -2) @ d[..., None])[..., 0])
    forces = torch.zeros_like(w)
    for name in ("d_ee", "d_rcm"):
        forces[:, loop.channels[name]] = w[:, loop.channels[name]]
    qdd = lambda inp: loop.dynamics(torch.zeros(()), x, inp)[0][:, loop.n_r + loop.n_c : 2 * loop.n_r + loop.n_c]  # noqa: E731
    M = crba(loop.robot, q)
    torch.testing.assert_close((M @ (qdd(w) - qdd(w - forces))[..., None])[..., 0], ex["tau"], rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(ex["q_noise"], w[:, loop.channels["n_q"]] * loop._w_n_q)
    torch.testing.assert_close(ex["reference"], w[:, loop.channels["r"]] * loop._w_r)
    assert set(ex) == {"tau", "q_noise", "qd_noise", "reference", "reference_rate"}


def test_a_step_too_long_for_the_actuators_is_a_config_error_naming_the_joint():
    """RK4 on an actuator state of time constant τ is stable for dt < 2.785 τ: a longer
    integrator.dt is refused before anything runs, naming the joint and the kind of the shortest
    constant; a shorter one, another method's limit, a plant without actuators and a plain loop pass."""
    from torchvm.config import ConfigError, check_actuator_step

    plain = two_link_loop()
    plant = two_link_plant(plain.robot, lag=torch.tensor([4e-3, 2e-3]), delay=torch.tensor([1e-3, 0.0]))
    assert plant.shortest_time_constant() == (1e-3, "delay", plain.robot.joint_names[0])
    loop = two_link_loop(plant)
    with pytest.raises(ConfigError, match=rf"integrator.dt: 0.003 s .*0.001 s \({plain.robot.joint_names[0]}'s delay\)"):
        check_actuator_step(Integrator(dt=3e-3), loop)
    check_actuator_step(Integrator(dt=2.5e-3), loop)  # below 2.785 ms
    with pytest.raises(ConfigError, match="euler"):
        check_actuator_step(Integrator(method="euler", dt=2.5e-3), loop)  # above 2 ms
    assert two_link_plant(plain.robot).shortest_time_constant() is None
    check_actuator_step(Integrator(dt=1.0), two_link_loop(two_link_plant(plain.robot)))
    check_actuator_step(Integrator(dt=1.0), plain)
