"""End-to-end runs of train.py (subprocesses in a temporary directory)."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchvm.io import load_tuned_params
from torchvm.systems.cart import pd_cart_closed_loop

ROOT = Path(__file__).resolve().parents[1]
TRAIN = str(ROOT / "train.py")
FAST = ["integrator.horizon=0.3", "scenarios.count=4", "progress=false", "figures=false"]


def start(args, cwd):
    env = dict(os.environ, HYDRA_FULL_ERROR="0")
    return subprocess.Popen([sys.executable, TRAIN, *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def train(args, cwd, timeout=120):
    p = start(args, cwd)
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def test_default_run_end_to_end(tmp_path):
    rc, out, err = train([], tmp_path, timeout=300)
    assert rc == 0, err
    (run,) = (tmp_path / "outputs" / "pd_cart_quick").iterdir()
    doc = json.loads((run / "tuned_params.json").read_text())
    assert set(doc["parameters"]) == {"spring.stiffness", "damper.damping"}
    assert doc["parameters"]["spring.stiffness"]["unit"] == "N/m" and "theta" in doc["parameters"]["damper.damping"]
    assert doc["scenarios"] == 400 and doc["config"]["name"] == "pd_cart_quick" and doc["method"] == "sqp"
    assert doc["torchvm_version"] and doc["cost"] > 0
    rows = list(csv.DictReader((run / "history.csv").open()))
    assert rows[0]["phase"] == "controller" and rows[-1]["phase"] == "final"
    assert float(rows[-1]["worst_cost"]) < float(rows[0]["worst_cost"])
    assert (run / "cost_history.png").stat().st_size > 0 and (run / "parameters.png").stat().st_size > 0
    assert "the SQP min-max solver" in out + err  # the default run says what it is
    # ... ends with its certificate and the true H∞ norm at its point, beside the optimum
    cert = doc["certificate"]
    assert cert["converged"] and cert["measure"] <= cert["tolerance"] and doc["stop_reason"].startswith("converged")
    assert "certificate: stationarity" in out + err and "true H-inf norm at k = " in out + err
    hinf = doc["hinf"]
    assert hinf["optimum"] == pytest.approx(5.5368, abs=1e-4) and 0 <= hinf["gap"] < 0.05
    system = pd_cart_closed_loop()  # the default system is the framework-built cart
    load_tuned_params(run / "tuned_params.json", system)
    assert system.tunable["spring.stiffness"].value.item() == pytest.approx(doc["parameters"]["spring.stiffness"]["value"])


BROKEN = {
    "unknown experiment": (["experiment=nope"], "Could not find 'experiment/nope'"),
    "negative limit": (["+tuner.limits.spring.stiffness=-1.0"], "tuner.limits.spring.stiffness: must be > 0, got -1.0"),
    "zero scenarios": (["scenarios.count=0"], "scenarios.count: must be >= 1, got 0"),
    "unknown channel": (["scenarios=sum_of_sines", "+scenarios.ranges.foo=[1.0,2.0]"], "scenarios.ranges.foo: unknown channel"),
    "unknown limit name": (["+tuner.limits.z=3.0"], "tuner.limits.z: unknown parameter"),
    "bad method": (["integrator.method=rk5"], "integrator.method: unknown method 'rk5'"),
    "bad value in a sweep": (["-m", "scenarios.count=2,0"], "scenarios.count: must be >= 1, got 0"),
}


def test_broken_configs_exit_2_naming_the_field_and_leave_no_run_folder(tmp_path):
    procs = {}
    for name, (args, _) in BROKEN.items():
        cwd = tmp_path / name.replace(" ", "_")
        cwd.mkdir()
        procs[name] = (start([*FAST, *args], cwd), cwd)
    for name, (p, cwd) in procs.items():
        out, err = p.communicate(timeout=120)
        assert p.returncode == 2, f"{name}: exit {p.returncode}: {err[-2000:]}"
        assert BROKEN[name][1] in err, f"{name}: {err[-2000:]}"
        assert not list(cwd.iterdir()), f"{name}: left {list(cwd.iterdir())}"  # no outputs/ or multirun/ folder


def test_diverging_rollout_stops_naming_scenario_and_time(tmp_path):
    run = tmp_path / "run"
    # RK4 with b dt = 5 is unstable: the first rollout blows up
    rc, out, err = train([*FAST, "system=pd_cart_closed_form", f"hydra.run.dir={run}", "integrator.dt=0.05", "integrator.horizon=2.0", "metric.tau=0.05",
                           "system.b=100.0"], tmp_path)
    assert rc == 3, err
    assert "rollout diverged in scenario" in err and "at t = " in err and "at the start point" in err
    saved = torch.load(run / "checkpoint.pt", weights_only=False)
    assert saved["step"] == 0 and not (run / "tuned_params.json").exists()


def read_step(ck):
    try:
        return torch.load(ck, weights_only=False)["step"]
    except (FileNotFoundError, EOFError, RuntimeError):
        return -1


@pytest.mark.slow
def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    args = [*FAST, "system=pd_cart_closed_form", "tuner.method=adam", "tuner.lr=0.05", "tuner.steps=60",
            "tuner.checkpoint_every=5", "seed=3"]
    full_dir, killed_dir = tmp_path / "full", tmp_path / "killed"
    full = start([f"hydra.run.dir={full_dir}", *args], tmp_path)
    victim = start([f"hydra.run.dir={killed_dir}", *args], tmp_path)
    deadline = time.time() + 90
    while read_step(killed_dir / "checkpoint.pt") < 10:
        assert victim.poll() is None, "run finished before it could be killed"
        assert time.time() < deadline
        time.sleep(0.05)
    victim.send_signal(signal.SIGKILL)
    victim.communicate()
    assert not (killed_dir / "tuned_params.json").exists()
    rc, _, err = train([f"hydra.run.dir={killed_dir}", *args, "resume=true"], tmp_path)
    assert rc == 0, err
    assert full.wait(timeout=120) == 0
    a = json.loads((full_dir / "tuned_params.json").read_text())
    b = json.loads((killed_dir / "tuned_params.json").read_text())
    assert a["parameters"] == b["parameters"] and a["cost"] == b["cost"]
    drop = lambda rows: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in rows]  # noqa: E731
    ha = drop(csv.DictReader((full_dir / "history.csv").open()))
    hb = drop(csv.DictReader((killed_dir / "history.csv").open()))
    assert ha == hb and len(ha) == 61


@pytest.mark.slow
def test_multirun_sweep_on_the_joblib_launcher(tmp_path):
    """A sweep in parallel processes (hydra's joblib launcher pickles train.py's task function)."""
    sweep = tmp_path / "sweep"
    rc, _, err = train(["-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "scenarios.count=2,3", "tuner.steps=2", f"hydra.sweep.dir={sweep}",
                        "integrator.horizon=0.2", "progress=false", "figures=false"], tmp_path)
    assert rc == 0, err
    counts = sorted(json.loads((sweep / d / "tuned_params.json").read_text())["scenarios"] for d in ("0", "1"))
    assert counts == [2, 3]


def test_a_users_own_system_through_the_custom_group(tmp_path):
    """``system=custom``: the factory's own arguments only (no PD-cart keys inherited), built in
    float64 so the fast path applies (a factory using the default dtype was float32 before and ran
    eagerly without a word), and no PD-cart note."""
    env = dict(os.environ, HYDRA_FULL_ERROR="0", PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    args = [*FAST, "system=custom", "system.factory=user_systems:oscillator", "+system.params.k=30.0",
            f"hydra.run.dir={tmp_path / 'run'}", "tuner.steps=2"]
    p = subprocess.run([sys.executable, TRAIN, *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "does not apply" not in p.stderr and "H-inf optimum" not in p.stdout + p.stderr
    doc = json.loads((tmp_path / "run" / "tuned_params.json").read_text())
    assert doc["config"]["system"] == {"name": "custom", "factory": "user_systems:oscillator", "params": {"k": 30.0}}
    assert set(doc["parameters"]) == {"spring.stiffness", "damper.damping"}
    from torchvm.deploy import load_system
    from user_systems import Oscillator

    with pytest.raises(ValueError, match="'config.system.name': 'user_systems:oscillator' is a dotted path.*trust_code=True"):
        load_system(tmp_path / "run")  # a run file names code: refused without the caller's opt-in
    system, _ = load_system(tmp_path / "run", trust_code=True)  # the recorded custom group rebuilds the system
    assert isinstance(system, Oscillator) and system.tunable["spring.stiffness"].value.dtype == torch.float64


def test_a_float32_factory_says_why_the_fast_path_does_not_apply(tmp_path):
    env = dict(os.environ, HYDRA_FULL_ERROR="0", PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    args = [*FAST, "system=custom", "system.factory=user_systems:float32_oscillator", "tuner.steps=1",
            f"hydra.run.dir={tmp_path / 'run'}", "integrator.horizon=0.05"]
    p = subprocess.run([sys.executable, TRAIN, *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = [line for line in p.stderr.splitlines() if "fast path does not apply" in line]
    assert len(lines) == 1 and "'stiffness.theta' is float32" in lines[0], p.stderr[-3000:]


def test_custom_system_without_a_factory_is_a_config_error(tmp_path):
    rc, _, err = train([*FAST, "system=custom"], tmp_path)
    assert rc == 2 and "system.factory" in err, err


def test_a_truncated_checkpoint_stops_the_resume_with_a_named_error(tmp_path):
    run = tmp_path / "run"
    args = [*FAST, "system=pd_cart_closed_form", "tuner.steps=3", "tuner.checkpoint_every=1", f"hydra.run.dir={run}"]
    rc, _, err = train(args, tmp_path)
    assert rc == 0, err
    ck = run / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[: ck.stat().st_size // 2])
    rc, _, err = train([*args, "resume=true"], tmp_path)
    assert rc == 4, err
    assert f"checkpoint error: {ck}: cannot read checkpoint" in err and "Traceback" not in err, err
