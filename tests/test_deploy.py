"""The deployment runtime: the compiled step equals the eager one; on MuJoCo's independent Panda at
1 kHz it reproduces the torchvm closed loop within the zero-order-hold error (and a wrong torque
sign or a missing gravity compensation does not); bad runs and bad states are refused by name."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchvm.deploy import ControllerRuntime, load_system
from torchvm.io import save_tuned_params
from torchvm.systems.laparoscopy import laparoscopy_system

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

CONFIG = {"name": "lap", "seed": 0, "system": {"name": "laparoscopy"}, "scenarios": {"kind": "laparoscopy_table3", "count": 7}}


@pytest.fixture(scope="module")
def loop():
    return laparoscopy_system()


@pytest.fixture()
def run(tmp_path, loop):
    save_tuned_params(tmp_path / "tuned_params.json", loop, 0.01, 7, CONFIG)
    return tmp_path


def test_compiled_step_equals_eager_step(loop):
    compiled, eager = (ControllerRuntime(loop.controller, qc0=loop.qc0, compiled=c) for c in (True, False))
    q0 = loop.q0.numpy()
    for rt in (compiled, eager):
        rt.reset(q0, np.zeros(7))
    g = np.random.default_rng(0)
    for _ in range(3):
        q, qd, r = q0 + 0.01 * g.standard_normal(7), 0.1 * g.standard_normal(7), 0.01 * g.standard_normal(3)
        np.testing.assert_allclose(compiled.step(q, qd, r), eager.step(q, qd, r), rtol=1e-10, atol=1e-10)
        for a, b in zip(compiled.structure_state, eager.structure_state):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)


def test_mujoco_plant_reproduces_the_closed_loop_within_the_zero_order_hold_error(run, loop):
    pytest.importorskip("mujoco")
    import mujoco_deploy as md

    horizon, q0 = 0.5, loop.q0.numpy()
    _, q_tv = md.run_torchvm(loop, horizon)  # sampled every millisecond

    def deviation(rate=1000.0, **kw):
        runtime = ControllerRuntime.from_run(run, robot="panda+instrument", rate=rate)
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
    # negative controls: the same comparison fails for a wrong sign or without gravity compensation
    assert deviation(torque_sign=-1.0) > 100 * zoh
    assert deviation(gravity_compensation=False) > 100 * zoh


def test_runtime_limits_clamps_and_never_emits_non_finite_torques(loop):
    rt = ControllerRuntime(loop.controller, qc0=loop.qc0)
    q0 = loop.q0.numpy()
    with pytest.raises(ValueError, match="refusing to start: the initial stored energy .* exceeds max_energy"):
        rt.reset(q0 + 0.2, np.zeros(7))  # far from the start pose: springs stretched
    rt.reset(q0, np.zeros(7))
    with pytest.warns(RuntimeWarning, match="clamped to the effort limits"):
        tau = rt.step(q0 + 0.05, 50.0 * np.ones(7))  # violent motion: large damper torques
    assert rt.clamped.any() and rt.clamp_events == 1
    assert np.all(np.abs(tau) <= loop.robot.effort.numpy())
    safe, state = rt.hold(), rt.structure_state
    with pytest.raises(FloatingPointError, match="non-finite control torque"):
        rt.step(np.full(7, np.nan), np.zeros(7))
    np.testing.assert_array_equal(rt.hold(), safe)
    for a, b in zip(rt.structure_state, state):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(RuntimeError, match="call reset"):
        ControllerRuntime(loop.controller, compiled=False).step(q0, np.zeros(7))


def test_bad_runs_are_refused_by_name(run, tmp_path):
    doc = json.loads((run / "tuned_params.json").read_text())
    with pytest.raises(ValueError, match="'config.system.name' is 'laparoscopy', expected a run of 'pd_cart'"):
        ControllerRuntime.from_run(run, system="pd_cart")
    with pytest.raises(ValueError, match="robot: the run's controller is for 'panda\\+instrument', not 'panda'"):
        ControllerRuntime.from_run(run, robot="panda")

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
