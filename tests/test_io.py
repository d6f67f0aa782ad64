import json

import pytest
import torch

from torchvm.io import load_tuned_params, save_tuned_params
from torchvm.systems import PDCart


def saved(tmp_path, k=237.5, b=49.75):
    path = tmp_path / "tuned_params.json"
    doc = save_tuned_params(path, PDCart(k, b), cost=5.5, scenarios=22, config={"name": "x", "tuner": {"lr": 0.1}})
    return path, doc


def test_round_trip_restores_theta_exactly(tmp_path):
    src = PDCart(237.5, 49.75)
    with torch.no_grad():
        src.tunable["spring.stiffness"].theta += 1e-13  # a theta that is not log(float) of a short decimal
    path = tmp_path / "tuned_params.json"
    save_tuned_params(path, src, cost=5.5, scenarios=22, config={"name": "x"})
    dst = PDCart(1.0, 1.0)
    doc = load_tuned_params(path, dst)
    for name in src.tunable:
        assert torch.equal(dst.tunable[name].theta, src.tunable[name].theta)
    assert doc["cost"] == 5.5 and doc["scenarios"] == 22 and doc["config"] == {"name": "x"}
    assert doc["parameters"]["spring.stiffness"]["unit"] == "N/m" and doc["parameters"]["damper.damping"]["value"] == pytest.approx(49.75)
    assert isinstance(doc["torchvm_version"], str)
    assert not list(tmp_path.glob(".*tmp*"))


def test_layout_has_value_unit_theta(tmp_path):
    path, _ = saved(tmp_path)
    doc = json.loads(path.read_text())
    b = doc["parameters"]["damper.damping"]
    assert set(b) >= {"value", "unit", "theta"}
    assert b["theta"] == pytest.approx(float(torch.log(torch.tensor(100 * 49.75, dtype=torch.float64))))


def edit(path, fn):
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("parameters"), "missing key 'parameters'"),
        (lambda d: d["parameters"].pop("damper.damping"), "missing key 'parameters.damper.damping'"),
        (lambda d: d["parameters"]["spring.stiffness"].pop("theta"), "missing key 'parameters.spring.stiffness.theta'"),
        (lambda d: d["parameters"].update(c={"theta": 0.0}), "key 'parameters.c': unknown parameter"),
        (lambda d: d["parameters"]["spring.stiffness"].update(theta="abc"), "key 'parameters.spring.stiffness.theta'"),
        (lambda d: d["parameters"]["spring.stiffness"].update(theta=[1.0, 2.0]), "key 'parameters.spring.stiffness.theta': shape"),
        (lambda d: d["parameters"]["spring.stiffness"].update(value=1.0), "key 'parameters.spring.stiffness.value'.*disagrees"),
    ],
)
def test_errors_name_file_and_key(tmp_path, mutate, message):
    path, _ = saved(tmp_path)
    edit(path, mutate)
    system = PDCart(1.0, 1.0)
    with pytest.raises(ValueError, match=message) as info:
        load_tuned_params(path, system)
    assert str(path) in str(info.value)
    assert system.tunable["spring.stiffness"].value.item() == pytest.approx(1.0)  # nothing half-loaded


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_tuned_params(tmp_path / "nope.json", PDCart())
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        load_tuned_params(bad, PDCart())
