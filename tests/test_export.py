"""The exported C99 control step (torchvm.export): compiled by the system compiler, it gives the
Python runtime's torques along recorded figure-8 trajectories (both gravity settings), it drives
MuJoCo's Panda as the runtime does, and bad runs and bad states get named errors or defined fault
codes."""

import json
import shutil
import subprocess

import numpy as np
import pytest
import torch

from torchvm.deploy import FAULTS, TARGETS, ControllerFault, ControllerRuntime, RobotInterface
from torchvm.export import ExportedStep, build_shared, export, export_run
from torchvm.export.__main__ import main as export_main
from torchvm.io import save_tuned_params
from torchvm.systems.cart import pd_cart_closed_loop
from torchvm.systems.laparoscopy import laparoscopy_system


CONFIG = {"name": "lap", "seed": 0, "system": {"name": "laparoscopy"}, "scenarios": {"kind": "laparoscopy_table3", "count": 7}}
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler")
STEP = (5.0, np.array([0.01, 0.0, 0.0]))  # a 1 cm reference step half-way: the rate limit acts


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    save_tuned_params(folder / "tuned_params.json", laparoscopy_system(), 0.01, 7, CONFIG)
    return folder


@pytest.fixture(scope="module")
def exported(run, tmp_path_factory):
    """Per target: the Python runtime, the export folder and its ctypes step."""
    out = {}
    for name in ("simulator", "franka"):
        runtime = ControllerRuntime.from_run(run, name)
        folder = tmp_path_factory.mktemp(f"export_{name}")
        export(runtime, folder, {"run": str(run)})
        out[name] = (runtime, folder, ExportedStep(folder))
    return out


@pytest.fixture(scope="module")
def recorded(exported):
    """10 000 periods of the figure-8 on MuJoCo's Panda driven by the Python runtime: the simulator
    target on a plant without gravity compensation, the franka target (gravity by the robot, rate
    limit) on a plant with its own, with a reference step at 5 s."""
    pytest.importorskip("mujoco")
    from experiments import mujoco_deploy as md

    out = {}
    for name, plant_gravity in (("simulator", False), ("franka", True)):
        runtime = exported[name][0]
        q0 = runtime.q0.numpy()
        _, _, inputs, torques = md.run_mujoco(runtime, q0, 10.0, plant_gravity=plant_gravity, reference_step=STEP,
                                              record=True)
        out[name] = (inputs, torques, runtime.rate_limit_events)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("target", ["simulator", "franka"])
def test_golden_vectors_replayed_by_the_c_main_equal_the_python_runtime(exported, recorded, target, tmp_path):
    _, folder, _ = exported[target]
    inputs, torques, limited = recorded[target]
    assert len(inputs) == 10_000
    exe = tmp_path / "tvm_replay"
    subprocess.run([CC, "-std=c99", "-O2", "-ffp-contract=off", str(folder / "tvm_controller.c"), str(folder / "replay.c"),
                    "-I", str(folder), "-lm", "-o", str(exe)], check=True, capture_output=True)
    np.savetxt(tmp_path / "trajectory.txt", inputs, fmt="%.17g")
    subprocess.run([str(exe), str(tmp_path / "trajectory.txt"), str(tmp_path / "torques.txt")], check=True)
    replay = np.loadtxt(tmp_path / "torques.txt")
    assert (replay[:, 0] == 0).all()  # no fault
    assert np.abs(replay[:, 1:] - torques).max() <= 1e-12
    if target == "franka":  # the rate limit was active after the step, and held in both
        assert limited > 0
        assert np.abs(np.diff(replay[:, 1:], axis=0)).max() <= 1.0 + 1e-12
    else:
        assert np.abs(np.diff(torques, axis=0)).max() > 1.0  # no limit: the step shows


@pytest.mark.slow
@pytest.mark.parametrize("target", ["simulator", "franka"])
def test_mujoco_driven_by_the_c_step_reproduces_the_python_runtime_run(exported, target):
    pytest.importorskip("mujoco")
    from experiments import mujoco_deploy as md

    runtime, _, step = exported[target]
    q0 = runtime.q0.numpy()
    _, q_py = md.run_mujoco(runtime, q0, 2.0, plant_gravity=target == "franka", reference_step=(1.0, STEP[1]))
    _, q_c = md.run_mujoco(step, q0, 2.0, plant_gravity=target == "franka", reference_step=(1.0, STEP[1]))
    assert np.abs(q_c - q_py).max() <= 1e-9
    assert np.abs(q_py - q0).max() > 1e-3  # it moved


@pytest.mark.slow
def test_the_cmake_project_builds_and_replays(exported, recorded, tmp_path):
    if shutil.which("cmake") is None:
        pytest.skip("no cmake")
    _, folder, _ = exported["franka"]
    build = tmp_path / "build"
    subprocess.run(["cmake", "-S", str(folder), "-B", str(build)], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(build)], check=True, capture_output=True)
    inputs, torques, _ = recorded["franka"]
    np.savetxt(tmp_path / "trajectory.txt", inputs[:500], fmt="%.17g")
    subprocess.run([str(build / "tvm_replay"), str(tmp_path / "trajectory.txt"), str(tmp_path / "out.txt")], check=True)
    assert np.abs(np.loadtxt(tmp_path / "out.txt")[:, 1:] - torques[:500]).max() <= 1e-12


def test_bad_states_give_the_runtimes_fault_codes(exported):
    runtime, _, step = exported["franka"]
    q0, zero = runtime.q0.numpy(), np.zeros(7)
    fresh = ExportedStep.__new__(ExportedStep)  # a state struct never reset: not_reset
    fresh.__dict__.update(step.__dict__, state=type(step.state)())
    assert fresh.call(q0, zero)[0] == FAULTS["not_reset"]
    step.reset(q0, zero)
    runtime.reset(q0, zero)
    tau = step.step(q0 + 1e-3, zero)
    tau_py = runtime.step(q0 + 1e-3, zero)
    np.testing.assert_allclose(tau, tau_py, rtol=0, atol=1e-12)
    state = (step.state.steps, *step.structure_state)
    bad = {
        "nonfinite_input": dict(q=np.where(np.arange(7) == 3, np.nan, q0), qd=zero),
        "nonfinite_output": dict(q=q0, qd=np.full(7, 1e308)),
        "energy": dict(q=q0 + 0.3, qd=zero),
    }
    for name, kw in bad.items():
        code, held = step.call(kw["q"], kw["qd"], [0.0, np.inf, 0.0] if name == "nonfinite_input" else None)
        assert code == FAULTS[name], (name, step.fault_name(code))
        np.testing.assert_array_equal(held, tau)  # the last torque sent, again
        with pytest.raises(ControllerFault, match=name) as caught:
            runtime.step(kw["q"], kw["qd"])
        assert caught.value.code == code
        np.testing.assert_array_equal(runtime.hold(), tau_py)
    assert (step.state.steps, *step.structure_state)[0] == state[0]
    for a, b in zip(step.structure_state, state[1:]):
        np.testing.assert_array_equal(a, b)
    assert step.call(q0[:6], zero[:6], nq=6)[0] == FAULTS["state_size"]
    with pytest.raises(ValueError, match="q: expected 7 values, got shape \\(6,\\)"):
        runtime.step(q0[:6], zero[:6])
    assert step.call(q0, zero, n_work=step.n_work - 1)[0] == FAULTS["work_size"]
    with pytest.raises(ControllerFault, match="energy"):
        step.reset(q0 + 0.3, zero)  # far from the start pose: springs stretched
    assert step.call(q0, zero)[0] == FAULTS["not_reset"]  # a refused reset leaves the state unstarted
    with pytest.raises(ValueError, match="refusing to start"):
        runtime.reset(q0 + 0.3, zero)
    assert step.fault_name(99) == "unknown" and all(step.fault_name(c) == n for n, c in FAULTS.items())


def assert_one_dof_step_follows(step, runtime, q0: float, seed: int, atol: float) -> None:
    """The exported step of a 1-DOF controller gives the runtime's torques over 50 random states."""
    runtime.reset([q0], [0.0])
    step.reset([q0], [0.0])
    g = np.random.default_rng(seed)
    for _ in range(50):
        q, qd = g.normal(0, 0.05, 1), g.normal(0, 0.5, 1)
        np.testing.assert_allclose(step.step(q, qd), runtime.step(q, qd), rtol=0, atol=atol)


def test_any_traced_controller_exports_a_one_dof_cart_without_structure(tmp_path):
    loop = pd_cart_closed_loop(k=40.0, b=3.0)
    runtime = ControllerRuntime(loop.controller, RobotInterface("controller", 500.0, rate=2000.0))
    export(runtime, tmp_path)
    step = ExportedStep(tmp_path)
    assert step.manifest["nq"] == 1 and step.manifest["nc"] == 0
    assert_one_dof_step_follows(step, runtime, q0=0.1, seed=0, atol=1e-13)


def test_runs_the_target_cannot_drive_are_refused_at_export_time(run, tmp_path):
    cart = tmp_path / "cart"
    save_tuned_params(cart / "tuned_params.json", pd_cart_closed_loop(), 0.1, 1,
                      {"name": "cart", "seed": 0, "system": {"name": "pd_cart"}, "scenarios": {"count": 1}})
    with pytest.raises(ValueError, match="target 'franka' drives 7 joints; the controller's robot .* has 1"):
        export_run(cart, "franka", tmp_path / "x")
    closed_form = tmp_path / "closed_form"
    save_tuned_params(closed_form / "tuned_params.json", pd_cart_closed_loop(), 0.1, 1,
                      {"name": "cart", "seed": 0, "system": {"name": "pd_cart_closed_form"}, "scenarios": {"count": 1}})
    with pytest.raises(ValueError, match="is not a ClosedLoop"):
        export_run(closed_form, TARGETS["simulator"], tmp_path / "x")
    with pytest.raises(ValueError, match="target: required"):
        export_run(run, None, tmp_path / "x")
    # the command line: a missing gravity setting, a preset overridden, a run of another robot
    for argv, message in (([str(run), "--target", "c", "--out", str(tmp_path / "c")], "needs --gravity"),
                          ([str(run), "--target", "franka", "--gravity", "controller", "--out", str(tmp_path / "c")],
                           "is a preset")):
        with pytest.raises(SystemExit) as exit_:
            export_main(argv)
        assert exit_.value.code == 2
    assert export_main([str(cart), "--target", "franka", "--out", str(tmp_path / "c")]) == 2
    assert export_main([str(run), "--target", "c", "--gravity", "robot", "--torque-rate-limit", "500",
                        "--out", str(tmp_path / "ok")]) == 0
    manifest = json.loads((tmp_path / "ok" / "export.json").read_text())
    assert manifest["gravity"] == "robot" and manifest["torque_rate_limit"] == 500.0 and manifest["max_dtau"] == 0.5
    assert build_shared(tmp_path / "ok").is_file()


def test_franka_export_carries_the_instrument_as_the_robots_load(exported):
    load = json.loads((exported["franka"][1] / "export.json").read_text())["load"]
    assert abs(load["mass"] - 0.3) < 1e-12
    np.testing.assert_allclose(load["com"], [0.1095, 0.0, 0.042], atol=1e-12)  # the payload, in the flange frame
    np.testing.assert_allclose(np.reshape(load["inertia"], (3, 3)), 0.01 * np.eye(3), atol=1e-12)
    header = (exported["franka"][1] / "tvm_controller.h").read_text()
    assert "#define TVM_GRAVITY_BY_ROBOT 1" in header and "#define TVM_MAX_DTAU 1.0" in header
    assert "#define TVM_GRAVITY_BY_ROBOT 0" in (exported["simulator"][1] / "tvm_controller.h").read_text()


class MlpDamper(torch.nn.Module):
    """A learned component: damping ``c(z) = softplus(MLP(z)) ≥ 0`` (passive), its tensor weights
    baked into the exported source as constants."""

    def __init__(self, d: int, hidden: int = 16):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(d, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, d)).double()
        with torch.no_grad():
            for p in self.net.parameters():
                p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64))

    def parameters_physical(self):
        return {}

    def force(self, z, zd):
        return torch.nn.functional.softplus(self.net(z)) * zd


def test_a_learned_component_with_tensor_weights_exports(tmp_path):
    from torchvm.components import Damper
    from torchvm.coordinates import RobotJoints

    Learned = type("Learned", (MlpDamper, Damper), {})
    loop = pd_cart_closed_loop(k=40.0, b=3.0)
    controller = loop.controller.with_components({"learned": (RobotJoints([0]), Learned(1))})
    runtime = ControllerRuntime(controller, RobotInterface("controller"), compiled=False)
    export(runtime, tmp_path)
    source = (tmp_path / "tvm_controller.c").read_text()
    weights = controller.components["learned"].net[2].weight.detach().reshape(-1).tolist()
    assert all(repr(w) in source for w in weights)  # the weights are constants of the source
    step = ExportedStep(tmp_path)
    assert_one_dof_step_follows(step, runtime, q0=0.05, seed=1, atol=1e-12)


def test_export_json_is_strict_json_with_null_for_a_joint_without_an_effort_limit(tmp_path):
    loop = pd_cart_closed_loop(k=40.0, b=3.0)
    runtime = ControllerRuntime(loop.controller, "simulator")
    runtime.effort = np.array([np.inf])  # a URDF joint without an effort limit
    export(runtime, tmp_path)
    manifest = json.loads((tmp_path / "export.json").read_text(),
                          parse_constant=lambda token: pytest.fail(f"export.json holds the non-JSON token {token}"))
    assert manifest["effort"] == [None] and manifest["torque_rate_limit"] is None and manifest["max_dtau"] is None


def test_a_failed_export_leaves_the_previous_folder_whole(tmp_path, monkeypatch):
    """Every file is written to a staging folder first: a failure while writing leaves the old
    export as it was; a folder mixed behind the exporter's back is refused by its record."""
    import os

    first = ControllerRuntime(pd_cart_closed_loop(k=40.0, b=3.0).controller, "simulator")
    export(first, tmp_path / "out")
    before = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    real, calls = os.fsync, []

    def failing(fd):
        calls.append(fd)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", failing)
    second = ControllerRuntime(pd_cart_closed_loop(k=80.0, b=6.0).controller, "simulator")
    with pytest.raises(OSError, match="No space left"):
        export(second, tmp_path / "out")
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name != "out"]  # no staging folder left behind
    ExportedStep(tmp_path / "out")  # still whole
    export(second, tmp_path / "other")
    (tmp_path / "out" / "tvm_controller.c").write_bytes((tmp_path / "other" / "tvm_controller.c").read_bytes())
    with pytest.raises(ValueError, match="does not match the SHA-256 that .*export.json records"):
        ExportedStep(tmp_path / "out")


def test_a_controller_with_an_overflowed_parameter_is_not_printed_into_c(tmp_path):
    loop = pd_cart_closed_loop(k=40.0, b=3.0)
    with torch.no_grad():
        loop.tunable["spring.stiffness"].theta.fill_(800.0)  # exp(800) = inf
    runtime = ControllerRuntime(loop.controller, "simulator", compiled=False)
    with pytest.raises(ValueError, match=r"not finite \(parameter spring.stiffness = inf"):
        export(runtime, tmp_path / "out")
    assert not (tmp_path / "out").exists()
