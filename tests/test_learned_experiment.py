"""The learned-components experiment in its quick mode (``python -m experiments.learned_components
--quick``): every part runs, writes its tuned run (weights beside ``tuned_params.json``), its table,
results and figure, and the energy audit holds on every final rollout."""

import pytest
import json

import torch

from experiments import learned_components
from torchvm.deploy import ControllerRuntime


@pytest.mark.slow
def test_quick_mode_runs_and_audits(tmp_path):
    results = learned_components.main(["--quick", "--out", str(tmp_path)])
    assert set(results) == {"cart", "laparoscopy_7"}
    cart, lap = results["cart"], results["laparoscopy_7"]
    assert cart["audit"]["learned"]["holds"] and cart["audit"]["linear"]["holds"]
    for design in ("learned", "linear"):
        assert lap[design]["audit_train"]["holds"] and lap[design]["audit_heldout"]["holds"]
        assert lap[design]["heldout_worst"] >= lap[design]["heldout_mean"] > 0
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["laparoscopy_7"]["learned"]["heldout_worst"] == lap["learned"]["heldout_worst"]
    assert "Learned passive components" in (tmp_path / "table.md").read_text()
    assert (tmp_path / "components.png").stat().st_size > 10_000
    for run in ("learned_cart", "learned_laparoscopy_7"):
        doc = json.loads((tmp_path / "runs" / run / "tuned_params.json").read_text())
        assert (tmp_path / "runs" / run / doc["weights"]["file"]).exists()
    run = tmp_path / "runs" / "learned_cart"
    runtime = ControllerRuntime.from_run(run, "simulator", compiled=False)  # the deploy path takes the learned run
    _, system = learned_components.tuned_system(json.loads((run / "tuned_params.json").read_text())["config"], run)
    for name, p in system.tunable.items():
        assert torch.equal(runtime.controller.parameters_by_name()[name].theta, p.theta), name


@pytest.mark.slow
def test_sweep_quick_mode_judges_learned_and_linear_alike(tmp_path):
    from experiments import learned_sweep

    results = learned_sweep.main(["--quick", "--out", str(tmp_path)])
    assert set(results["runs"]) == {"base", "spring_j1"} and set(results["linear"]) == {"laparoscopy_50", "laparoscopy_7"}
    for row in [*results["runs"].values(), *results["linear"].values()]:
        assert row["heldout_worst"] >= row["heldout_mean"] > 0 and row["audit_heldout"]["holds"]
        assert row["local_heldout"]["ee_ref_spring"] > 0
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads(json.dumps(results))
    assert "| base |" in (tmp_path / "table.md").read_text()
