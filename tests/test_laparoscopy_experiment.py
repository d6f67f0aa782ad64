"""The laparoscopy experiments (paper Sec. VI.B–C) in quick mode: both run through train.py, their
tuned_params.json reproduce the final cost when their scenarios are re-simulated, the worst case
drops, the energy audit passes; bad configurations fail before any simulation, naming the field."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchvm import Integrator, Metric
from torchvm.config import ConfigError, SystemConfig, build_system
from torchvm.deploy import load_system
from torchvm.rollout import rollout_costs
from torchvm.signals import Sines

ROOT = Path(__file__).resolve().parents[1]
RUNS = ("laparoscopy_50",)  # random RCMs in one IK branch, multistart, held-out draws (Table III's bank: test_fast, test_passivity)


@pytest.fixture(scope="module")
def quick_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("laparoscopy")
    p = subprocess.run([sys.executable, "-m", "experiments.laparoscopy_table", "--quick", "--skip-robustness", "--jobs", "2",
                        "--runs", *RUNS,
                        "--out", str(out)], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", RUNS)
def test_tuned_parameters_reproduce_the_final_cost(quick_runs, name):
    run = quick_runs / "runs" / name
    doc = json.loads((run / "tuned_params.json").read_text())
    system, _ = load_system(run, "laparoscopy")
    signals = Sines.from_dict(torch.load(run / "scenarios.pt", weights_only=True))
    cfg = doc["config"]["integrator"]
    with torch.no_grad():
        costs = rollout_costs(system, signals, Metric(), Integrator(**cfg))
    assert float(costs.max()) == pytest.approx(doc["cost"], rel=1e-12)
    rows = list(csv.DictReader((run / "history.csv").open()))
    assert doc["cost"] < float(rows[0]["worst_cost"])  # the worst case dropped below the initial point's


@pytest.mark.slow
def test_report_and_figures(quick_runs):
    table = (quick_runs / "table.md").read_text()
    assert "paper Table V" in table and "RCM draws rejected" in table
    assert table.count("E(T) − E(0) ≤ ∫P_supplied in every scenario: yes") == len(RUNS)
    for f in ("cost_laparoscopy_50.png",):
        assert (quick_runs / f).stat().st_size > 10_000


@pytest.mark.slow
def test_robustness_quick(tmp_path):
    from experiments import laparoscopy_robustness as rob

    res = rob.main(run=None, quick=True, out=tmp_path)
    assert set(res) == {"A", "B", "C", "D"}
    for r in res.values():
        assert r["tip"].max() < 20.0 and r["rcm"].max() < 20.0  # mm: bounded, following the figure-8
        assert r["excess_energy"] <= 1e-3 * max(r["supplied"], 1e-3)  # within the supplied energy
    assert (tmp_path / "robustness.md").exists() and (tmp_path / "robustness.png").stat().st_size > 10_000


@pytest.mark.parametrize(("params", "count", "message"), [
    ({"rcm": [2.0, 0.0, 0.3]}, 7, "laparoscopy.rcm: no robot pose puts the tip"),
    ({"inputs": ["d_ee", "wind"]}, 7, "laparoscopy.inputs: unknown channels \\['wind'\\]"),
    ({"weights": {"d_ee": -1.0}}, 7, "laparoscopy.weights.d_ee: must be a finite number >= 0"),
    ({"rcm_std": 0.05}, 0, "scenarios.count: must be an integer >= 1, got 0"),
    ({"spin": 1}, 7, "laparoscopy.spin: unknown option"),
])
def test_bad_laparoscopy_configs_are_refused_by_name(params, count, message):
    with pytest.raises(ConfigError, match=message):
        build_system(SystemConfig("laparoscopy", params), count, 0)


def test_bad_laparoscopy_config_fails_in_train_before_simulating(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), "experiment=laparoscopy_7", "system.weights.n_q=-2.0"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert p.returncode == 2 and "laparoscopy.weights.n_q: must be a finite number >= 0" in p.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_robustness_quick_with_end_stops(tmp_path):
    from experiments import laparoscopy_robustness as rob
    from torchvm.coordinates import mechanism_state

    res = rob.main(run=None, quick=True, out=tmp_path, stops=True)
    assert all(r["outside"] == 0 and r["excess_energy"] <= 1e-3 * max(r["supplied"], 1e-3) for r in res.values())
    assert "With virtual end stops" in (tmp_path / "robustness_end_stops.md").read_text()
    # the stops act only beyond the safe range, and push back: joint 5 moved 0.1 rad into its stop
    loop = rob.controller_at(rob.POSES["B"], None)
    plain, stopped = loop.controller, rob.with_end_stops(loop.controller)
    q = loop.q0.reshape(1, 7).clone()
    upper = float(loop.robot.upper[4])
    torques = {}
    for where, q5 in (("inside", 0.0), ("beyond", upper - 0.1)):
        q[0, 4] = q5
        s = mechanism_state(loop.robot, q, torch.zeros_like(q), plain.structure, loop.qc0, torch.zeros_like(loop.qc0),
                            structure_origin=plain.structure_origin, structure_inertias=plain.structure_inertias())
        torques[where] = (stopped.forces(s)[0] - plain.forces(s)[0])[0]
    assert (torques["inside"] == 0).all()
    torch.testing.assert_close(torques["beyond"][4], torch.tensor(-rob.END_STOPS["stiffness"] * 0.1, dtype=torch.float64))
    assert (torques["beyond"][[0, 1, 2, 3, 5, 6]] == 0).all()
