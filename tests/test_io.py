import json
import math
from pathlib import Path

import pytest
import torch

from torchvm.io import load_tuned_params, save_tuned_params
from torchvm.systems import PDCart
from torchvm.systems.cart import pd_cart_closed_loop


def learned_cart_system(seed: int):
    """A PD cart with a learned spring and damper, their weights drawn from ``seed``."""
    system = pd_cart_closed_loop(230.0, 50.0, learned={"spring": {"hidden": [4], "length_scale": 0.02},
                                                       "damper": {"hidden": [4], "velocity_scale": 0.2}})
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in system.tunable.values():
            p.theta.copy_(p.theta + 0.1 * torch.randn(p.theta.shape, generator=g, dtype=p.theta.dtype))
    return system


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
    assert set(b) >= {"value", "unit", "theta", "scale"}
    assert b["theta"] == pytest.approx(float(torch.log(torch.tensor(100 * 49.75, dtype=torch.float64))))
    system = PDCart(237.5, 49.75)
    for name, entry in doc["parameters"].items():
        p = system.tunable[name]
        assert entry["unit"] == p.unit and entry["scale"] == float(p.scale)
        assert entry["value"] == pytest.approx(entry["scale"] * math.exp(entry["theta"]), rel=1e-15)
    assert doc["parameters"]["damper.damping"]["scale"] == 0.01 and doc["parameters"]["spring.stiffness"]["scale"] == 1.0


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
        (lambda d: d["parameters"]["spring.stiffness"].update(value="abc"), "key 'parameters.spring.stiffness.value': not a number"),
        (lambda d: d["parameters"]["spring.stiffness"].update(value=None), "key 'parameters.spring.stiffness.value': not a number"),
        (lambda d: d["parameters"]["spring.stiffness"].update(theta=True), "key 'parameters.spring.stiffness.theta': not a number"),
        (lambda d: d["parameters"]["spring.stiffness"].update(theta=800.0, value=None),
         "key 'parameters.spring.stiffness.theta': 800.0 gives the value .* must be finite and > 0"),
        (lambda d: d["parameters"]["damper.damping"].pop("value") and d["parameters"]["damper.damping"].update(theta=-800.0),
         "key 'parameters.damper.damping.theta': -800.0 gives the value scale \\* exp\\(theta\\) = 0.0, which must be finite"),
        (lambda d: d["parameters"]["damper.damping"].update(scale=1.0), "key 'parameters.damper.damping.scale': 1.0, but"),
        (lambda d: d["parameters"]["damper.damping"].update(unit="N"), "key 'parameters.damper.damping.unit': 'N', but"),
        (lambda d: d.update(parameters=[]), "missing key 'parameters'"),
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


def test_non_finite_numbers_are_written_as_null_and_the_file_is_strict_json(tmp_path):
    path = tmp_path / "tuned_params.json"
    doc = save_tuned_params(path, PDCart(), cost=float("inf"), scenarios=2,
                            extra={"starts": [{"objective": float("nan"), "worst_cost": float("inf")}, {"objective": 1.5}]})
    strict = json.loads(path.read_text(), parse_constant=lambda token: pytest.fail(f"non-standard JSON token {token}"))
    assert strict["cost"] is None and strict["starts"] == [{"objective": None, "worst_cost": None}, {"objective": 1.5}]
    assert doc == strict
    load_tuned_params(path, PDCart(1.0, 1.0))


def test_a_failed_save_leaves_the_previous_run_loadable(tmp_path):
    """The document is serialised before anything is written: a value JSON cannot hold fails the
    save and the previous pair (JSON and weights file) stays valid."""
    path = tmp_path / "tuned_params.json"
    first = learned_cart_system(1)
    save_tuned_params(path, first, 1.0, 3)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(TypeError):
        save_tuned_params(path, learned_cart_system(2), 1.0, 3, extra={"bad": object()})
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    other = learned_cart_system(3)
    load_tuned_params(path, other)
    assert all(torch.equal(a.theta, b.theta) for a, b in zip(first.tunable.values(), other.tunable.values()))


def test_the_weights_file_is_named_by_its_content_so_a_crash_between_the_files_keeps_the_old_pair(tmp_path, monkeypatch):
    from torchvm import io as tio
    path = tmp_path / "tuned_params.json"
    first = learned_cart_system(1)
    save_tuned_params(path, first, 1.0, 3)
    real = tio.write_atomic

    def crash_at_the_json(target, data):
        if Path(target) == path:
            raise KeyboardInterrupt  # killed after the new weights file, before the new JSON
        real(target, data)

    monkeypatch.setattr(tio, "write_atomic", crash_at_the_json)
    with pytest.raises(KeyboardInterrupt):
        save_tuned_params(path, learned_cart_system(2), 1.0, 3)
    monkeypatch.undo()
    assert len(list(tmp_path.glob("tuned_params.weights.*.npz"))) == 2  # the new file beside the old one
    other = learned_cart_system(3)
    load_tuned_params(path, other)  # the old pair is intact
    assert all(torch.equal(a.theta, b.theta) for a, b in zip(first.tunable.values(), other.tunable.values()))
    second = learned_cart_system(2)
    save_tuned_params(path, second, 1.0, 3)  # a completed save removes the files no JSON records
    assert len(list(tmp_path.glob("tuned_params.weights.*.npz"))) == 1
    load_tuned_params(path, other)
    assert all(torch.equal(a.theta, b.theta) for a, b in zip(second.tunable.values(), other.tunable.values()))


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_tuned_params(tmp_path / "nope.json", PDCart())
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        load_tuned_params(bad, PDCart())
