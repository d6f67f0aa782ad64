"""The quadruped system (solo12 standing under pushes): its build, its configuration, its
protocol; fast path equal to the eager one; the experiments' quick modes (slow)."""

from __future__ import annotations

import math

import pytest
import torch

import torchvm
from torchvm import Integrator, Metric
from torchvm.system import check_system

qp = pytest.importorskip("torchvm.systems.quadruped")
try:
    qp.robot_file(qp.URDF)
except FileNotFoundError:
    pytest.skip("example-robot-data is not installed", allow_module_level=True)

METRIC = Metric(l2_inputs=None, l2_outputs=None, linf_inputs=None, linf_outputs=None, eps=1.0)


@pytest.fixture(scope="module")
def loop():
    sc = qp.PushScenarios.cat([qp.push_scenarios((0.4,), 2, (0.02,), start=0.0), qp.push_scenarios((), 1, (), holes=(0.002,))])
    return qp.quadruped_closed_loop(scenarios=sc)


def test_standing_pose_is_the_srdf_pose_at_rest(loop):
    q = qp.srdf_state(loop.robot, qp.robot_file(qp.SRDF))
    assert q[7:].tolist() == [0.1, 0.8, -1.6, -0.1, 0.8, -1.6, 0.1, -0.8, 1.6, -0.1, -0.8, 1.6]
    assert torch.equal(loop.q0[3:], q[3:]) and loop.q0[2] < q[2]
    x0 = loop.initial_state(6)
    xdot, y = loop.dynamics(torch.tensor(0.5), x0, torch.zeros(6, loop.n_w))
    assert xdot[:2].abs().max() <= 1e-9  # flat ground after the pushes: the feet's sink carries the weight
    assert xdot[2:].abs().max() > 1.0  # a foot over a hole falls
    assert y.abs().max() == 0.0
    feet = torch.stack([torchvm.point_position(loop.robot, loop.q0, link, torch.tensor(p))[2] for link, p in qp.FEET.values()])
    assert torch.allclose(feet, feet.mean().expand(4)) and -2e-3 < float(feet[0]) < 0


def test_protocol_parameters_and_errors(loop):
    check_system(loop)
    assert list(loop.tunable) == list(qp.PARAMETERS)
    assert loop.n_w == 3 and loop.n_y == 3 and loop.n_x == 19 + 18
    system = qp.quadruped_system(impulses=[1.0], directions=4, durations=[0.05], holes=[0.01], initial={"tilt_spring.stiffness": 30.0})
    assert len(system.build_info["scenarios"]) == 8
    assert math.isclose(float(system.tunable["tilt_spring.stiffness"].value.detach()), 30.0)
    with pytest.raises(ValueError, match="scenarios.count: the quadruped's scenario set has 8"):
        qp.quadruped_system(scenario_count=5, impulses=[1.0], directions=4, durations=[0.05], holes=[0.01])
    with pytest.raises(ValueError, match="quadruped.nope: unknown option"):
        qp.quadruped_system(nope=1)
    with pytest.raises(ValueError, match="quadruped.initial.spring: unknown parameter"):
        qp.quadruped_system(initial={"spring": 1.0})
    with pytest.raises(ValueError, match="quadruped.ground.mu: unknown option"):
        qp.quadruped_system(ground={"mu": 0.5})
    with pytest.raises(ValueError, match="quadruped.impulses: must be finite numbers >= 0"):
        qp.push_scenarios((-1.0,))
    with pytest.raises(ValueError, match="scenarios.count: the quadruped system has 8 scenarios, got 3"):
        qp.quadruped_pushes(system, 3)


def test_registered_and_configured():
    from omegaconf import OmegaConf

    from torchvm import registry
    from torchvm.config import parse_config

    assert registry.resolve("system", "quadruped", "system.name") is qp.quadruped_system
    assert registry.resolve("scenarios", "quadruped_pushes", "scenarios.kind") is qp.quadruped_pushes
    from hydra import compose, initialize_config_dir
    from pathlib import Path

    with initialize_config_dir(str(Path(__file__).resolve().parents[1] / "configs"), version_base=None):
        cfg = compose("config", overrides=["experiment=quadruped"])
    config = parse_config(OmegaConf.to_container(cfg, resolve=True))
    assert config.scenarios.count == len(qp.QuadrupedConfig(**{k: tuple(v) if isinstance(v, list) else v
                                                              for k, v in config.system.params.items()}).scenarios())
    assert set(config.tuner.limits) == set(qp.PARAMETERS)


def test_survival_reads_the_final_pose(loop):
    x = loop.initial_state(3).clone()
    x[1, 2] -= 0.05  # collapsed
    x[2, loop.n_r] = 0.5  # still sliding
    assert qp.survival(loop.robot, loop.q0, x).tolist() == [True, False, False]


@pytest.mark.slow
def test_fast_path_equals_eager_on_the_quadruped(loop, capsys):
    """Costs to 1e-9 and gradients to 1e-8 (relative) over 25 RK4 steps with pushes and a hole."""
    from test_fast import costs_and_grads

    from dataclasses import replace

    sig = qp.quadruped_pushes(loop, 6)
    integ = Integrator(dt=2e-4, horizon=5e-3)
    eager = costs_and_grads(loop, sig, METRIC, replace(integ, fast=False), False)
    fast = costs_and_grads(loop, sig, METRIC, replace(integ, fast=True), False)
    assert "fast path does not apply" not in capsys.readouterr().err
    cost_err = float(((fast[0] - eager[0]).abs() / eager[0].abs()).max())
    grad_err = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(fast[1], eager[1]))
    print(f"quadruped fast vs eager: costs {cost_err:.2g}, gradients {grad_err:.2g} (relative)")
    torch.testing.assert_close(fast[0], eager[0], rtol=1e-9, atol=0)
    for g_fast, g_eager in zip(fast[1], eager[1]):
        torch.testing.assert_close(g_fast, g_eager, rtol=1e-8, atol=1e-8 * float(g_eager.abs().max()))


@pytest.mark.slow
def test_quadruped_experiment_quick(tmp_path):
    from experiments import quadruped_pushes

    results = quadruped_pushes.main(tmp_path, quick=True)
    assert (tmp_path / "table.md").exists() and (tmp_path / "worst_push.png").exists()
    for label in ("untuned", "tuned"):
        assert results[label]["survival"]["largest"] >= 0.0
        m = results[label]["metrics"]
        assert (m["dE"] <= m["supplied"] + 1e-9).all()


@pytest.mark.slow
def test_mujoco_cross_check_quick(tmp_path):
    pytest.importorskip("mujoco")
    from experiments import mujoco_quadruped

    result = mujoco_quadruped.main(None, tmp_path, quick=True)
    for injected in result["injected"]:
        assert max(injected["position"], injected["orientation"], injected["joints"]) <= 1e-6
    assert result["own_contacts"]["agree"] == result["own_contacts"]["of"]
