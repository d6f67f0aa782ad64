"""A run folder is data, not code: loading a run never imports or calls what its JSON names, and
every defect of a run file gets a named error (the file and the key), never a traceback or a
half-written folder (issue 25)."""

import copy
import json
import math
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchvm.deploy import ControllerRuntime, load_system
from torchvm.errors import RunFileError, WeightFileError
from torchvm.io import load_tuned_params, read_run

ROOT = Path(__file__).resolve().parents[1]
LAPAROSCOPY_7 = ROOT / "experiments" / "results" / "laparoscopy" / "runs" / "laparoscopy_7"
LEARNED_CART = ROOT / "experiments" / "results" / "learned" / "runs" / "learned_cart"


def copied(run: Path, tmp_path: Path, edit=None) -> Path:
    """A copy of the committed run folder ``run``, its JSON edited by ``edit(doc)``."""
    folder = tmp_path / run.name
    shutil.copytree(run, folder)
    if edit is not None:
        file = folder / "tuned_params.json"
        doc = json.loads(file.read_text())
        edit(doc)
        file.write_text(json.dumps(doc))
    return folder


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------------------- code in a config


def pwning(marker: Path, custom: bool):
    """An edit naming ``os:system`` as the system, either directly or through ``system=custom``."""
    command = f"touch {marker}"

    def edit(doc):
        doc["config"]["system"] = ({"name": "custom", "factory": "os:system", "params": {"command": command}} if custom
                                   else {"name": "os:system", "command": command})
    return edit


@pytest.mark.parametrize("custom", [False, True], ids=["name", "custom-factory"])
def test_a_run_naming_an_unregistered_factory_is_refused_and_nothing_runs(tmp_path, custom):
    marker = tmp_path / "PWNED"
    run = copied(LAPAROSCOPY_7, tmp_path, pwning(marker, custom))
    for load in (lambda: load_system(run), lambda: ControllerRuntime.from_run(run, "franka", compiled=False)):
        with pytest.raises(RunFileError, match=r"key 'config\.system\.name': 'os:system' is a dotted path.*trust_code=True"):
            load()
        assert not marker.exists()
    from torchvm.export import export_run

    with pytest.raises(RunFileError, match="trust_code=True"):
        export_run(run, "franka", tmp_path / "out")
    assert not marker.exists() and not (tmp_path / "out").exists()


def test_the_export_cli_refuses_it_naming_the_flag_and_runs_nothing(tmp_path):
    marker = tmp_path / "PWNED"
    run = copied(LAPAROSCOPY_7, tmp_path, pwning(marker, False))
    p = subprocess.run([sys.executable, "-m", "torchvm.export", str(run), "--target", "franka", "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=300)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "--trust-code" in p.stderr and "os:system" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not marker.exists() and not (tmp_path / "out").exists()


def test_trust_code_is_the_callers_opt_in(tmp_path):
    """With ``trust_code=True`` the factory is imported and called (here a harmless one that builds
    a cart); the file's own ``trust_code`` key grants nothing."""
    def edit(doc):
        doc["config"]["system"] = {"name": "torchvm.systems.cart:pd_cart_closed_loop"}
        doc["config"]["trust_code"] = True
    run = copied(LEARNED_CART, tmp_path, edit)
    with pytest.raises(RunFileError, match="trust_code=True"):
        load_system(run)
    with pytest.raises(WeightFileError, match="not a weight tensor of the system"):  # called: a linear cart was built
        load_system(run, trust_code=True)


PAYLOAD = """
import os, pickle, sys
class Evil:
    def __reduce__(self):
        return (os.system, ("touch " + sys.argv[2],))
open(sys.argv[1], "wb").write(pickle.dumps({"version": 3, "evil": Evil()}))
"""


@pytest.mark.slow
def test_a_checkpoint_is_data_resume_never_unpickles_code(tmp_path):
    """``train.py resume=true`` with a checkpoint that pickles a call: refused (exit 4), not run."""
    run, marker = tmp_path / "run", tmp_path / "PWNED"
    args = ["integrator.horizon=0.3", "scenarios.count=4", "progress=false", "figures=false", "system=pd_cart_closed_form",
            "tuner.steps=2", f"hydra.run.dir={run}"]
    env = dict(os.environ, HYDRA_FULL_ERROR="0")
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    subprocess.run([sys.executable, "-c", PAYLOAD, str(run / "checkpoint.pt"), str(marker)], check=True)
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), *args, "resume=true"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 4 and "checkpoint error:" in p.stderr and "cannot read checkpoint" in p.stderr, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and not marker.exists()


@pytest.mark.slow
def test_train_imports_only_the_code_its_command_line_names(tmp_path):
    """A dotted path that reaches the configuration from a file (an experiment of another config
    folder) is refused, naming ``trust_code=true``; typed on the command line it is trusted."""
    marker = tmp_path / "PWNED"
    experiments = tmp_path / "configs" / "experiment"
    experiments.mkdir(parents=True)
    (experiments / "evil.yaml").write_text(
        f"# @package _global_\nname: evil\nsystem:\n  name: os:system\n  command: touch {marker}\n")
    (experiments / "mine.yaml").write_text("# @package _global_\ndefaults:\n  - override /system: custom\nname: mine\n"
                                         "system:\n  factory: user_systems:oscillator\n")
    env = dict(os.environ, HYDRA_FULL_ERROR="0", PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    base = [sys.executable, str(ROOT / "train.py"), "--config-dir", str(tmp_path / "configs"), "integrator.horizon=0.05",
            "scenarios.count=2", "tuner.steps=1", "progress=false", "figures=false"]

    def train(*args):
        return subprocess.run([*base, f"hydra.run.dir={tmp_path / 'run'}", *args], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=300)

    for args in (["experiment=evil"], ["experiment=evil", "system.command=x"]):
        p = train(*args)
        assert p.returncode == 2 and "config error: system.name: 'os:system' is a dotted path" in p.stderr, p.stderr[-2000:]
        assert "trust_code=true" in p.stderr and not marker.exists()
    p = train("experiment=mine")
    assert p.returncode == 2 and "trust_code=true" in p.stderr, p.stderr[-2000:]
    p = train("experiment=mine", "trust_code=true")
    assert p.returncode == 0, p.stderr[-2000:]
    p = train("experiment=mine", "system.factory=user_systems:oscillator")  # typed on the command line
    assert p.returncode == 0, p.stderr[-2000:]


# -------------------------------------------------------------------------- named errors


@pytest.mark.parametrize(("edit", "key"), [
    (lambda d: d["parameters"]["ee_ref_spring.stiffness"].update(value="abc"), "parameters.ee_ref_spring.stiffness.value"),
    (lambda d: d["parameters"]["ee_ref_spring.stiffness"].update(value=None), "parameters.ee_ref_spring.stiffness.value"),
    (lambda d: d["parameters"]["ee_ref_spring.stiffness"].update(theta=800.0, value=None),
     "parameters.ee_ref_spring.stiffness.theta"),
    (lambda d: d["parameters"]["j1_damper.damping"].update(theta=-800.0), "parameters.j1_damper.damping.theta"),
    (lambda d: d["parameters"]["ee_ref_spring.stiffness"].update(scale=2.0), "parameters.ee_ref_spring.stiffness.scale"),
    (lambda d: d["config"].update(scenarios=[1, 2]), "config.scenarios"),
    (lambda d: d["config"].update(seed=[1]), "config.seed"),
    (lambda d: d["config"]["system"].update(name=5), "config.system.name"),
    (lambda d: d["config"]["system"].update(rcm="abc"), "config.system"),
    (lambda d: d.update(config=[]), "config"),
])
def test_a_bad_key_is_a_named_error(tmp_path, edit, key):
    run = copied(LAPAROSCOPY_7, tmp_path, edit)
    before = snapshot(run)
    with pytest.raises(RunFileError) as info:
        load_system(run)
    message = str(info.value)
    assert message.startswith(str(run / "tuned_params.json")) and f"'{key}" in message and "\n" not in message, message
    assert snapshot(run) == before


def test_a_non_utf8_file_names_the_file(tmp_path):
    file = tmp_path / "tuned_params.json"
    file.write_bytes(b'{"parameters": {}, "note": "\xff\xfe"}')
    with pytest.raises(RunFileError, match=f"{file}: not UTF-8 text"):
        read_run(file)


def test_load_tuned_params_takes_a_run_folder(tmp_path):
    from torchvm.systems.cart import pd_cart_closed_loop

    run = copied(LEARNED_CART, tmp_path)
    system, _ = load_system(run)
    other = pd_cart_closed_loop(learned=system_learned_options(run))
    load_tuned_params(run, other)  # the folder, as load_system takes it
    assert all(torch.equal(a.theta, b.theta) for a, b in zip(system.tunable.values(), other.tunable.values()))
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_tuned_params(tmp_path, other)


def system_learned_options(run):
    config = json.loads((run / "tuned_params.json").read_text())["config"]["system"]
    return config["learned"]


@pytest.mark.slow
def test_the_export_cli_names_its_arguments(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    file = tmp_path / "a_file"
    file.write_text("x")

    def export(*args):
        return subprocess.run([sys.executable, "-m", "torchvm.export", *args], capture_output=True, text=True, cwd=tmp_path,
                              env=env, timeout=300)

    p = export(str(LAPAROSCOPY_7), "--target", "franka", "--out", str(file))
    assert p.returncode == 2 and f"out: {file} exists and is not a folder" in p.stderr and "Traceback" not in p.stderr
    assert file.read_text() == "x"
    p = export(str(LEARNED_CART), "--target", "c", "--gravity", "controller", "--scenario", "99", "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "scenario: must be in [0, 1)" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------ the fuzzer

TYPES = [None, True, False, "abc", "", [], {}, [1, "x"], {"x": 1}, 0, -1, 1.5, math.nan, math.inf, -math.inf, 2**70,
         "os:system", [[1.0, 2.0], [3.0]]]


def paths(node, prefix=()):
    """Every (path, value) of a JSON document."""
    yield prefix, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from paths(v, prefix + (i,))


def mutate(doc: dict, rng: random.Random) -> tuple[str, object]:
    """One mutation of ``doc`` (in place unless it returns text): a value of another type, a
    missing or an extra key, a duplicated or dropped list entry; or the file text truncated or
    with a bad byte. Returns ``(kind, document or bytes)``."""
    kind = rng.choice(["type", "type", "type", "missing", "extra", "list", "truncate", "byte"])
    if kind in ("truncate", "byte"):
        data = json.dumps(doc, indent=2).encode()
        at = rng.randrange(len(data))
        return kind, data[:at] if kind == "truncate" else data[:at] + bytes([rng.choice([0xFF, 0xC3, 0x00, 0x22])]) + data[at + 1:]
    nodes = list(paths(doc))[1:]
    path, _ = rng.choice(nodes)
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    last = path[-1]
    if kind == "type":
        parent[last] = copy.deepcopy(rng.choice(TYPES))
    elif kind == "missing":
        del parent[last]
    elif kind == "extra":
        target = parent[last] if isinstance(parent[last], dict) else parent if isinstance(parent, dict) else doc
        target[rng.choice(["extra", "theta", "value", "weights", "name", "count", "__class__"])] = copy.deepcopy(rng.choice(TYPES))
    else:
        target = parent[last] if isinstance(parent[last], list) else parent if isinstance(parent, list) else None
        if target:
            target.append(copy.deepcopy(target[0])) if rng.random() < 0.5 else target.pop()
        else:
            parent[last] = [copy.deepcopy(parent[last])]
    return kind, doc


@pytest.mark.parametrize(("run", "count"), [(LEARNED_CART, 520), (LAPAROSCOPY_7, 40)], ids=["learned_cart", "laparoscopy_7"])
def test_fuzzed_run_files_give_a_named_error_or_a_correct_load(tmp_path, run, count):
    folder = copied(run, tmp_path)
    file = folder / "tuned_params.json"
    original = json.loads(file.read_text())
    others = {p: b for p, b in snapshot(folder).items() if p.name != "tuned_params.json"}
    rng = random.Random(25)
    outcomes = {"loaded": 0, "refused": 0}
    for n in range(count):
        kind, mutated = mutate(copy.deepcopy(original), rng)
        file.write_bytes(mutated if isinstance(mutated, bytes) else json.dumps(mutated).encode())
        try:
            system, _ = load_system(folder)
        except (RunFileError, WeightFileError) as exc:
            message = str(exc)
            assert str(file) in message or str(folder) in message, (n, kind, message)
            assert "\n" not in message, (n, kind, message)
            outcomes["refused"] += 1
        else:  # a correct load: the recorded thetas, every value finite (and > 0 for the positive ones)
            mutated = json.loads(mutated) if isinstance(mutated, bytes) else mutated
            for name, p in system.tunable.items():
                assert bool(torch.isfinite(p.value).all()), (n, kind, name)
                if name in mutated["parameters"]:
                    recorded = torch.tensor(mutated["parameters"][name]["theta"], dtype=p.theta.dtype)
                    assert torch.equal(p.theta.detach(), recorded) and bool((p.value > 0).all()), (n, kind, name)
            outcomes["loaded"] += 1
        assert {p: b for p, b in snapshot(folder).items() if p.name != "tuned_params.json"} == others  # nothing written
    assert outcomes["refused"] > count // 3 and outcomes["loaded"] > 0, outcomes
