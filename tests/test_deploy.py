"""The deployment runtime: the compiled step equals the eager one; on MuJoCo's independent Panda at
1 kHz it reproduces the torchvm closed loop within the zero-order-hold error, with the gravity
compensated by the controller or (the Franka's way) by the plant — and a wrong torque sign, or
gravity="robot" on a plant that adds none, does not; the Franka's torque-rate limit holds and its
absence shows; bad runs, missing targets and bad states are refused by name."""

import json

import numpy as np
import pytest
import torch

from torchvm.deploy import TARGETS, ControllerFault, ControllerRuntime, RobotInterface, load_system
from torchvm.io import save_tuned_params
from torchvm.systems.laparoscopy import laparoscopy_system


CONFIG = {"name": "lap", "seed": 0, "system": {"name": "laparoscopy"}, "scenarios": {"kind": "laparoscopy_table3", "count": 7}}


@pytest.fixture(scope="module")
def loop():
    return laparoscopy_system()


@pytest.fixture()
def run(tmp_path, loop):
    save_tuned_params(tmp_path / "tuned_params.json", loop, 0.01, 7, CONFIG)
    return tmp_path


@pytest.mark.parametrize("target", ["simulator", "franka"])
def test_compiled_step_equals_eager_step(loop, target):
    compiled, eager = (ControllerRuntime(loop.controller, target, qc0=loop.qc0, compiled=c) for c in (True, False))
    q0 = loop.q0.numpy()
    for rt in (compiled, eager):
        rt.reset(q0, np.zeros(7))
    g = np.random.default_rng(0)
    for _ in range(3):
        q, qd, r = q0 + 0.01 * g.standard_normal(7), 0.1 * g.standard_normal(7), 0.01 * g.standard_normal(3)
        np.testing.assert_allclose(compiled.step(q, qd, r), eager.step(q, qd, r), rtol=1e-10, atol=1e-10)
        for a, b in zip(compiled.structure_state, eager.structure_state):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)
        assert abs(compiled.energy - eager.energy) <= 1e-12


def test_gravity_setting_leaves_out_exactly_the_gravity_torque(loop):
    from torchvm.rigid import gravity_torque

    sim, robot = (ControllerRuntime(loop.controller, t, qc0=loop.qc0) for t in ("simulator", RobotInterface("robot")))
    q0 = loop.q0.numpy()
    for rt in (sim, robot):
        rt.reset(q0, np.zeros(7))
    q, qd = q0 + 0.002, np.full(7, 0.01)
    g = gravity_torque(loop.robot, torch.from_numpy(q)).numpy()
    np.testing.assert_allclose(sim.step(q, qd) - robot.step(q, qd), g, rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_mujoco_plant_reproduces_the_closed_loop_within_the_zero_order_hold_error(run, loop):
    pytest.importorskip("mujoco")
    from experiments import mujoco_deploy as md

    horizon, q0 = 0.5, loop.q0.numpy()
    _, q_tv = md.run_torchvm(loop, horizon)  # sampled every millisecond

    def deviation(rate=1000.0, gravity="controller", max_energy=1.0, **kw):
        runtime = ControllerRuntime.from_run(run, RobotInterface(gravity, rate=rate), robot="panda+instrument",
                                             max_energy=max_energy)
        ts, q = md.run_mujoco(runtime, q0, horizon, rate=rate, **kw)
        return float(np.abs(q[:: round(rate / 1000)] - q_tv).max())

    at_1khz = deviation()
    at_4khz = deviation(rate=4000.0)
    # the deviation is the discretisation of the control (∝ period): it shrinks ~4x at 4 kHz, and
    # the 1 kHz one is what that rate dependence predicts (e(1 ms) ≈ (e(1) − e(0.25)) / 0.75)
    assert at_4khz < 0.4 * at_1khz
    zoh = (at_1khz - at_4khz) / 0.75
    assert at_1khz <= 1.5 * zoh + 1e-9
    assert at_1khz < 1e-3  # rad, over 0.5 s of figure-8
    # the Franka's semantics: gravity left to a plant that compensates it itself (MuJoCo's own model)
    assert deviation(gravity="robot", plant_gravity=True) <= 1.5 * zoh + 1e-9
    # negative controls: a wrong sign; gravity="robot" on a plant that adds none falls; the
    # controller's gravity on a plant that adds its own too (gravity twice) rises (a large energy
    # bound, else the runtime stops them: the stored energy passes 1 J within 0.1 s)
    assert deviation(torque_sign=-1.0, max_energy=1e6) > 100 * zoh
    assert deviation(gravity="robot", max_energy=1e6) > 100 * zoh
    assert deviation(plant_gravity=True, max_energy=1e6) > 100 * zoh


def test_the_franka_rate_limit_holds_and_its_absence_shows(run, loop):
    pytest.importorskip("mujoco")
    import dataclasses

    from experiments import mujoco_deploy as md

    step = (0.1, np.array([0.01, 0.0, 0.0]))  # a 1 cm step of the reference
    peaks = {}
    for limit in (1000.0, None):
        target = dataclasses.replace(TARGETS["franka"], torque_rate_limit=limit)
        runtime = ControllerRuntime.from_run(run, target)
        _, _, _, torques = md.run_mujoco(runtime, loop.q0.numpy(), 0.2, plant_gravity=True, reference_step=step, record=True)
        peaks[limit] = md.torque_rates(torques).max()
    assert peaks[1000.0] <= 1000.0 * (1 + 1e-9)
    assert peaks[None] > 2000.0  # without the limit, the step commands more than libfranka accepts


def test_runtime_limits_clamps_and_never_emits_non_finite_torques(loop):
    rt = ControllerRuntime(loop.controller, "simulator", qc0=loop.qc0, max_energy=1.0)
    q0 = loop.q0.numpy()
    with pytest.raises(ValueError, match="refusing to start: the initial stored energy .* exceeds max_energy"):
        rt.reset(q0 + 0.2, np.zeros(7))  # far from the start pose: springs stretched
    rt.reset(q0, np.zeros(7))
    with pytest.warns(RuntimeWarning, match="clamped to the effort limits"):
        tau = rt.step(q0, 50.0 * np.ones(7))  # violent motion: large damper torques
    assert rt.clamped.any() and rt.clamp_events == 1
    assert np.all(np.abs(tau) <= loop.robot.effort.numpy())
    safe, state = rt.hold(), rt.structure_state
    for bad, name in ((dict(q=np.full(7, np.nan), qd=np.zeros(7)), "nonfinite_input"),
                      (dict(q=q0, qd=np.full(7, 1e308)), "nonfinite_output"), (dict(q=q0 + 0.2, qd=np.zeros(7)), "energy")):
        with pytest.raises(ControllerFault, match=f"^{name}: ") as fault:
            rt.step(**bad)
        assert fault.value.name == name
        np.testing.assert_array_equal(rt.hold(), safe)
        for a, b in zip(rt.structure_state, state):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="qd: expected 7 values, got shape \\(8,\\)"):
        rt.step(q0, np.zeros(8))
    with pytest.raises(RuntimeError, match="call reset"):
        ControllerRuntime(loop.controller, "simulator", compiled=False).step(q0, np.zeros(7))
    # the rate limit: no torque change beyond limit · dt, from the torque given at reset
    limited = ControllerRuntime(loop.controller, RobotInterface("controller", 200.0), qc0=loop.qc0, compiled=False)
    limited.reset(q0, np.zeros(7), tau=np.full(7, 0.5))
    out = limited.step(q0 + 0.01, np.ones(7))
    assert np.abs(out - 0.5).max() <= 0.2 + 1e-15 and limited.rate_limited.any() and limited.rate_limit_events == 1


def test_the_target_is_explicit_and_checked(run, loop, tmp_path):
    with pytest.raises(ValueError, match="target: required — name the robot interface"):
        ControllerRuntime.from_run(run)
    with pytest.raises(ValueError, match="target: required"):
        ControllerRuntime(loop.controller)
    with pytest.raises(ValueError, match="unknown target 'ros'"):
        ControllerRuntime(loop.controller, "ros")
    with pytest.raises(ValueError, match="gravity: must be 'controller'"):
        RobotInterface("none")
    with pytest.raises(ValueError, match="torque_rate_limit: must be a finite number > 0"):
        RobotInterface("robot", -1.0)
    franka = ControllerRuntime.from_run(run, "franka")
    np.testing.assert_array_equal(franka.effort, [87.0] * 4 + [12.0] * 3)
    assert franka.interface.gravity == "robot" and franka.max_dtau == 1.0
    from mechanisms import random_closed_loop

    other = random_closed_loop(tmp_path, 0)  # a random 6-joint robot
    with pytest.raises(ValueError, match="target 'franka' drives 7 joints"):
        ControllerRuntime(other.controller, "franka")


def test_bad_runs_are_refused_by_name(run, tmp_path):
    doc = json.loads((run / "tuned_params.json").read_text())
    with pytest.raises(ValueError, match="'config.system.name' is 'laparoscopy', expected a run of 'pd_cart'"):
        ControllerRuntime.from_run(run, "simulator", system="pd_cart")
    with pytest.raises(ValueError, match="robot: the run's controller is for 'panda\\+instrument', not 'panda'"):
        ControllerRuntime.from_run(run, "simulator", robot="panda")

    def broken(edit, name):
        d = json.loads(json.dumps(doc))
        edit(d)
        path = tmp_path / name
        path.write_text(json.dumps(d))
        return path

    missing = broken(lambda d: d["parameters"].pop("j4_damper.damping"), "missing.json")
    with pytest.raises(ValueError, match="missing key 'parameters.j4_damper.damping'"):
        load_system(missing)
    nonfinite = broken(lambda d: d["parameters"]["ee_ref_spring.stiffness"].update(theta=float("inf"), value=float("inf")),
                       "nonfinite.json")
    with pytest.raises(ValueError, match="'parameters.ee_ref_spring.stiffness.theta': not finite"):
        load_system(nonfinite)
    other = broken(lambda d: d["parameters"].update({"spring.stiffness": d["parameters"].pop("ee_ref_spring.stiffness")}),
                   "other.json")
    with pytest.raises(ValueError, match="'parameters.spring.stiffness': unknown parameter"):
        load_system(other)
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_system(tmp_path / "nowhere")


def test_runtime_and_mujoco_replay_record_logs_for_identification(loop, tmp_path):
    """ControllerRuntime.start_log and the MuJoCo replay record the same torques, at the runtime's
    period; with the Franka's gravity setting the log says gravity_by_robot, and what MuJoCo
    applied is the torque sent plus the plant's gravity torque (what identification adds back)."""
    from experiments.mujoco_deploy import run_mujoco
    from torchvm.identify import Log
    from torchvm.rigid import gravity_torque

    runtime = ControllerRuntime(loop.controller, "franka", qc0=loop.qc0, compiled=False)
    with pytest.raises(RuntimeError, match="start_log"):
        runtime.stop_log()
    q0 = loop.q0.numpy()

    class Recording:  # start the runtime's log at its reset, as a user would at the start of a run
        def reset(self, q, qd):
            runtime.reset(q, qd)
            runtime.start_log(note="test")

        def step(self, *args):
            return runtime.step(*args)

    _, qs, _, torques, replay = run_mujoco(Recording(), q0, 0.1, plant_gravity=True, record=True, log=True)
    recorded = runtime.stop_log()
    assert len(recorded.t) == len(torques) == 100 and recorded.gravity_by_robot and replay.gravity_by_robot
    np.testing.assert_allclose(np.diff(recorded.t), 1e-3, rtol=1e-12)
    np.testing.assert_array_equal(recorded.tau, torques)
    np.testing.assert_array_equal(replay.tau, torques)
    np.testing.assert_array_equal(replay.q, qs[:-1])
    g = gravity_torque(loop.robot, torch.from_numpy(replay.q)).numpy()
    np.testing.assert_allclose(replay.tau_measured - replay.tau, g, rtol=1e-6, atol=1e-6)
    path = recorded.save(tmp_path / "run.npz")
    np.testing.assert_array_equal(Log.load(path).tau, torques)
