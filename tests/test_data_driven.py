"""The data-driven experiment end to end in its quick mode (excite, identify, re-tune with train.py,
deploy both controllers on the perturbed MuJoCo Panda, report), and its measuring chain: the
nominal-tuned controller on an unperturbed, noiseless robot measures what its model predicts."""

import json

import pytest


@pytest.mark.slow
def test_the_quick_loop_writes_every_result_and_measures_what_the_model_predicts(tmp_path):
    from experiments.data_driven import main

    assert main(["--out", str(tmp_path), "--quick"]) == 0
    ident = json.loads((tmp_path / "identification.json").read_text())
    assert ident["consistency"]["min_mass"] > 0 and ident["consistency"]["min_pseudo_inertia_eig"] > 0
    assert ident["consistency"]["min_triangle"] >= 0
    plant = json.loads((tmp_path / "plant" / "plant.json").read_text())
    assert plant  # the identified plant folder the re-tuning read
    run = json.loads((tmp_path / "runs" / "retuned" / "tuned_params.json").read_text())
    assert run["config"]["system"]["plant"].endswith("plant")
    deployment = json.loads((tmp_path / "deployment.json").read_text())
    chain = deployment["nominal_tuned_on_nominal_robot"]
    for predicted, measured in zip(chain["predicted"], chain["measured"]):
        assert abs(measured - predicted) <= 0.03 * predicted, (predicted, measured)
    for part in deployment.values():
        assert len(part["measured"]) == len(part["predicted"]) == 2
    report = (tmp_path / "report.md").read_text()
    assert "Deployment on the real robot" in report and (tmp_path / "deployment.png").exists()
