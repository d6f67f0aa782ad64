"""System identification (issue 20): the regressor and log-Cholesky against Pinocchio, the log
format and its errors, the actuator in closed form against a fine integration, stage 1 on exact
data, the gradients of the simulation error against finite differences for every kind of
parameter, the plant folder (Pinocchio loads its URDF), the CLI."""

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchvm.identify import (
    FitSettings,
    IdentificationError,
    Log,
    LogError,
    Plant,
    RefineSettings,
    consistency,
    from_log_cholesky,
    identify,
    load_plant,
    nominal_plant,
    to_log_cholesky,
)
from torchvm.identify.actuator import applied_torque
from torchvm.identify.fit import Samples, consistent_fit, identifiability, plant_vector, regression
from torchvm.identify.refine import simulation_residual, windows_of
from torchvm.rigid import bundled_urdf, load_robot, rnea
from torchvm.rigid.dynamics import BodyInertias
from torchvm.rigid.regressor import dynamic_parameters, torque_regressor
from pinocchio_ref import PinRef
from urdf_factory import write_random_urdf

ROOT = Path(__file__).resolve().parents[1]
INSTRUMENT = BodyInertias(torch.tensor(0.3), torch.tensor([0.1095, 0.0, 0.042]), 0.01 * torch.eye(3))


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


@pytest.fixture(scope="module")
def nominal(panda):
    return nominal_plant(panda, INSTRUMENT, "link8")


def perturbed(nominal: Plant) -> Plant:
    """A plant the nominal model is wrong about: two links, the payload, friction, armature."""
    arm = nominal.arm.clone()
    arm[2] *= 1.15
    arm[4, 1:4] += 0.02 * arm[4, 0]
    return replace(nominal, arm=arm, payload=nominal.payload * 1.5, viscous=torch.full((7,), 0.1),
                   coulomb=torch.full((7,), 0.3), armature=torch.full((7,), 0.05))


# ------------------------------------------------------------------------- regressor, inertia


@pytest.mark.parametrize("seed", [3, 11])
def test_the_regressor_is_pinocchios_and_reproduces_rnea(tmp_path, panda, seed):
    import pinocchio as pin

    for path in (bundled_urdf("panda"), write_random_urdf(tmp_path, seed, 7)):
        robot = panda if path == bundled_urdf("panda") else load_robot(path)
        g = torch.Generator().manual_seed(seed)
        q, qd, qdd = (torch.randn(4, robot.nq, generator=g) for _ in range(3))
        Y = torque_regressor(robot, q, qd, qdd)
        torch.testing.assert_close(Y @ dynamic_parameters(robot).reshape(-1), rnea(robot, q, qd, qdd), rtol=0, atol=1e-11)
        ref = PinRef(path, joint_order=robot.joint_names)  # Pinocchio's joint order and continuous joints mapped
        columns = np.concatenate([10 * (ref.model.getJointId(name) - 1) + np.arange(10) for name in robot.joint_names])
        for b in range(2):
            reference = pin.computeJointTorqueRegressor(ref.model, ref.data, ref._to_pin_q(q[b].numpy()),
                                                        ref._to_pin_v(qd[b].numpy()), ref._to_pin_v(qdd[b].numpy()))
            np.testing.assert_allclose(Y[b].numpy(), reference[np.ix_(ref._p, columns)], rtol=0, atol=1e-11)


def test_log_cholesky_is_pinocchios_and_round_trips():
    import pinocchio as pin

    theta = torch.randn(6, 10, generator=torch.Generator().manual_seed(2))
    pi = from_log_cholesky(theta)
    for k in range(6):
        reference = pin.Inertia.FromLogCholeskyParameters(pin.LogCholeskyParameters(theta[k].numpy())).toDynamicParameters()
        np.testing.assert_allclose(pi[k].numpy(), reference, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(to_log_cholesky(pi), theta, rtol=0, atol=1e-8)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-4.0, 4.0), min_size=10, max_size=10))
def test_every_log_cholesky_point_is_a_physical_body(values):
    report = consistency(from_log_cholesky(torch.tensor(values, dtype=torch.float64)))
    assert float(report["mass"]) > 0 and float(report["min_eig"]) > 0
    assert float(report["triangle"].min()) >= -1e-12 * max(1.0, float(from_log_cholesky(torch.tensor(values))[4:].abs().max()))


def test_an_inconsistent_body_is_refused(nominal):
    arm = nominal.arm.clone()
    arm[3, 4] = -1.0  # a negative moment of inertia
    with pytest.raises(ValueError, match="body 'link4' is not physically consistent"):
        replace(nominal, arm=arm)


def test_the_plants_forward_and_inverse_dynamics_agree(nominal):
    plant = perturbed(nominal)
    g = torch.Generator().manual_seed(4)
    q, qd, qdd = (torch.randn(5, 7, generator=g) for _ in range(3))
    for payload in (True, False):
        tau = plant.inverse_dynamics(q, qd, qdd, payload)
        torch.testing.assert_close(plant.forward_dynamics(q, qd, tau, payload), qdd, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------------- logs


def make_log(n=7, N=400, seed=0, **kw) -> Log:
    g = np.random.default_rng(seed)
    t = np.arange(N) * 1e-3
    q = np.sin(np.outer(t, g.uniform(1, 3, n)) + g.uniform(0, 1, n))
    return Log(t, q, np.gradient(q, 1e-3, axis=0), g.normal(size=(N, n)), **kw)


def test_a_log_round_trips_and_bad_logs_are_named(tmp_path):
    log = make_log(tau_measured=np.zeros((400, 7)), payload=False, robot="panda", note="x")
    path = log.save(tmp_path / "a.npz")
    back = Log.load(path)
    for name in ("t", "q", "qd", "tau", "tau_measured"):
        np.testing.assert_array_equal(getattr(back, name), getattr(log, name))
    assert (back.payload, back.robot, back.note, back.gravity_by_robot) == (False, "panda", "x", False)
    base = make_log()
    nan_q = base.q.copy()
    nan_q[17, 2] = np.nan
    gap = base.t.copy()
    gap[200:] += 0.01
    cases = [(lambda: Log(base.t, nan_q, base.qd, base.tau), "field 'q': not finite at sample 17"),
             (lambda: Log(gap, base.q, base.qd, base.tau), "field 't': the samples must be equally spaced"),
             (lambda: Log(base.t, base.q, base.qd[:-1], base.tau), "field 'qd': shape \\(399, 7\\)"),
             (lambda: Log(base.t, base.q, base.qd, base.tau[:, :6]), "field 'tau': shape \\(400, 6\\)")]
    for build, message in cases:
        with pytest.raises(LogError, match=message):
            build()
    with pytest.raises(LogError, match="field 'q': 7 joints, but the robot model has 6"):
        base.check_robot(6)
    np.savez(tmp_path / "bad.npz", t=base.t, q=nan_q, qd=base.qd, tau=base.tau, meta=np.array("{}"))
    with pytest.raises(LogError, match=f"{tmp_path / 'bad.npz'}: field 'q': not finite"):
        Log.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "short.npz", t=base.t, q=base.q, meta=np.array("{}"))
    with pytest.raises(LogError, match="field 'qd': missing"):
        Log.load(tmp_path / "short.npz")


# ------------------------------------------------------------------------------- actuator


def test_the_closed_form_actuator_is_the_lagged_delayed_hold():
    """Against the exact piecewise integration of ``T τ̇ = u(t − d) − τ`` with held commands."""
    g = torch.Generator().manual_seed(0)
    u = torch.randn(40, 2, generator=g)
    lag, delay, h = torch.tensor([3e-3, 0.0]), torch.tensor([1.3e-3, 0.7e-3]), 1e-3
    times = torch.linspace(0.0, 0.035, 61)
    tau = applied_torque(u, h, lag, delay, times)
    for j in range(2):
        for i, t in enumerate(times.tolist()):
            y, previous, k = float(u[0, j]), float(delay[j]), 0
            expected = y
            if t >= delay[j]:
                while True:
                    target = float(u[min(k, 39), j])
                    nxt = float(delay[j]) + (k + 1) * h
                    step = lambda y, span: target + (y - target) * math.exp(-span / float(lag[j])) if lag[j] > 0 else target  # noqa: E731
                    if t < nxt:
                        expected = step(y, t - previous)
                        break
                    y, previous, k = step(y, nxt - previous), nxt, k + 1
            assert abs(float(tau[i, j]) - expected) < 1e-12, (j, t)


# -------------------------------------------------------------------------------- stage 1


def exact_samples(true: Plant, N=1500, seed=0) -> Samples:
    g = torch.Generator().manual_seed(seed)
    q, qd = torch.randn(N, 7, generator=g), torch.randn(N, 7, generator=g)
    qdd = 3 * torch.randn(N, 7, generator=g)
    payload = torch.arange(N) % 2 == 0
    tau = torch.where(payload[:, None], true.inverse_dynamics(q, qd, qdd, True), true.inverse_dynamics(q, qd, qdd, False))
    tau = tau + 0.02 * torch.randn(N, 7, generator=g)
    return Samples(q, qd, qdd, tau, payload, torch.full((7,), 0.02), torch.zeros(N))


@pytest.mark.slow
def test_stage_one_recovers_the_base_parameters_and_the_payload_physically(nominal):
    true = perturbed(nominal)
    reg = regression(exact_samples(true), nominal, 0.01)
    ident = identifiability(reg, 1e-6, 7)
    assert ident.rank >= 78 and ident.condition < 20  # 43 arm + 10 payload + 28 joint columns - the aliases
    fit, info = consistent_fit(reg, ident, nominal, FitSettings())
    K = ident.base
    errors = (K @ plant_vector(fit) - K @ plant_vector(true)).abs() / ident.std
    assert float(errors.max()) < 6.0  # within their standard errors
    assert abs(float(fit.payload[0]) - 0.45) < 0.005 and float(consistency(fit.arm)["min_eig"].min()) > 0
    assert not bool(ident.identifiable[70:80].logical_not().any())  # the payload alone: every parameter seen
    assert not bool(ident.identifiable[10 * 7 + 10 + 3 * 7])  # joint1's armature aliases link1's I_zz


def test_an_unexcited_joint_is_refused_by_name(nominal):
    log = make_log()
    qd = log.qd.copy()
    qd[:, 4] = 0.0
    q = log.q.copy()
    q[:, 4] = 0.1
    still = Log(log.t, q, qd, log.tau)
    with pytest.raises(IdentificationError, match="joints not excited .*joint5"):
        identify([still], nominal, refinement=None)


# ------------------------------------------------------------------------- stage 2 gradients


def simulated_log(plant: Plant, N=80, seed=1) -> Log:
    """A short 1 kHz log of ``plant`` driven by smooth random commands around gravity."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(N, dtype=torch.float64) * 1e-3
    q0 = torch.tensor([0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.7])
    base = plant.inverse_dynamics(q0[None], torch.zeros(1, 7), torch.zeros(1, 7))[0]
    u = base + 2.0 * torch.sin(30 * t[:, None] + torch.rand(7, generator=g) * 6)
    q, qd = torch.zeros(N, 7), torch.zeros(N, 7)
    x, v = q0.clone(), torch.zeros(7)
    with torch.no_grad():
        for k in range(N):
            q[k], qd[k] = x, v
            tau = applied_torque(u, 1e-3, plant.lag, plant.delay, t[k : k + 1] + 0.5e-3)[0]
            v = v + 1e-3 * plant.forward_dynamics(x[None], v[None], tau[None])[0]
            x = x + 1e-3 * v
    tau_m = applied_torque(u, 1e-3, plant.lag, plant.delay, t)
    noise = lambda x, s: x + s * torch.randn(x.shape, generator=g)  # noqa: E731  the sensors' noise
    return Log(t.numpy(), noise(q, 1e-5).numpy(), noise(qd, 1e-3).numpy(), u.numpy(), tau_measured=noise(tau_m, 0.02).numpy())


def test_the_simulation_error_gradient_equals_finite_differences_for_every_kind_of_parameter(nominal):
    base = replace(perturbed(nominal), lag=torch.full((7,), 2.3e-3), delay=torch.full((7,), 1.2e-3),
                   offset=torch.full((7,), 0.05), smoothing=torch.full((7,), 0.05))
    log = simulated_log(base)
    fit = FitSettings(edge=0.01, cutoff=100.0)
    windows = windows_of([log], base, RefineSettings(window=0.008, windows=2), fit)
    theta_arm, theta_payload = to_log_cholesky(base.arm), to_log_cholesky(base.payload)
    kinds = {
        "arm": lambda x: replace(base, arm=from_log_cholesky(theta_arm.index_add(0, torch.tensor([3]), (x - theta_arm[3])[None]))),
        "payload": lambda x: replace(base, payload=from_log_cholesky(x)),
        **{name: (lambda name: lambda x: replace(base, **{name: x}))(name)
           for name in ("viscous", "coulomb", "smoothing", "offset", "armature", "lag", "delay")},
    }
    starts = {"arm": theta_arm[3], "payload": theta_payload,
              **{name: getattr(base, name) for name in ("viscous", "coulomb", "smoothing", "offset", "armature", "lag", "delay")}}
    g = torch.Generator().manual_seed(9)
    for name, make in kinds.items():
        x0 = starts[name].detach().clone()
        direction = torch.randn(x0.shape, generator=g)
        loss = lambda x: 0.5 * (simulation_residual(make(x), windows) ** 2).sum()  # noqa: E731
        x = x0.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(loss(x), x)
        analytic = float(grad @ direction)
        scale = 1e-4 * float(x0.abs().max())  # Richardson-extrapolated central differences: O(h⁴) truncation, roundoff small
        with torch.no_grad():
            d1 = (loss(x0 + scale * direction) - loss(x0 - scale * direction)) / (2 * scale)
            d2 = (loss(x0 + 2 * scale * direction) - loss(x0 - 2 * scale * direction)) / (4 * scale)
        fd = float((4 * d1 - d2) / 3)  # Richardson: O(h⁴)
        assert abs(analytic - fd) <= 1e-6 * abs(fd), (name, analytic, fd)


# ----------------------------------------------------------------------------- the folder


def test_the_plant_folder_round_trips_and_pinocchio_loads_its_urdf(tmp_path, nominal):
    import pinocchio as pin

    from torchvm.identify import save_plant

    plant = replace(perturbed(nominal), lag=torch.full((7,), 2e-3), delay=torch.full((7,), 1e-3))
    std = {"arm": torch.full((7, 10), 0.01), "payload": torch.full((10,), math.nan), "lag": torch.full((7,), 1e-4)}
    save_plant(tmp_path, plant, bundled_urdf("panda"), std)
    back, doc = load_plant(tmp_path)
    torch.testing.assert_close(back.arm, plant.arm, rtol=0, atol=1e-15)
    torch.testing.assert_close(back.payload, plant.payload, rtol=0, atol=1e-15)
    for name in ("viscous", "coulomb", "armature", "lag", "delay", "offset", "smoothing"):
        torch.testing.assert_close(getattr(back, name), getattr(plant, name), rtol=0, atol=0)
    assert doc["bodies"]["link3"]["m"]["std"] == 0.01 and doc["payload"]["m"]["std"] is None
    model = pin.buildModelFromUrdf(str(tmp_path / "robot.urdf"))
    data = model.createData()
    g = torch.Generator().manual_seed(5)
    for _ in range(3):
        q, qd, qdd = (torch.randn(7, generator=g) for _ in range(3))
        expected = rnea(plant.robot, q, qd, qdd, inertias=plant.inertias(payload=True))
        np.testing.assert_allclose(pin.rnea(model, data, q.numpy(), qd.numpy(), qdd.numpy()), expected.numpy(), rtol=1e-10,
                                   atol=1e-10)
    np.testing.assert_allclose(model.damping, plant.viscous.numpy())
    np.testing.assert_allclose(model.friction, plant.coulomb.numpy())
    bad = json.loads((tmp_path / "plant.json").read_text())
    bad["bodies"]["link2"]["I_xx"]["value"] = "x"
    (tmp_path / "plant.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="plant.json: key 'bodies.link2.I_xx.value': must be a finite number"):
        load_plant(tmp_path)


def test_the_cli_names_a_bad_log_and_an_unexcited_joint(tmp_path, capsys):
    from torchvm.identify.__main__ import main

    log = make_log()
    qd = log.qd.copy()
    qd[:, 2] = 0.0
    Log(log.t, log.q, qd, log.tau).save(tmp_path / "still.npz")
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    for args, message in (([str(tmp_path / "broken.npz")], "broken.npz: not a readable .npz log"),
                          ([str(tmp_path / "still.npz")], "joints not excited"),
                          ([str(tmp_path / "nowhere.npz")], "nowhere.npz: no such log file")):
        assert main([*args, "--robot", "panda", "--out", str(tmp_path / "o"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    p = subprocess.run([sys.executable, "-m", "torchvm.identify", str(tmp_path / "still.npz"), "--robot", "panda", "--out",
                        str(tmp_path / "o"), "--quiet"], capture_output=True, text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                       timeout=300)
    assert p.returncode == 2 and "joints not excited" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()


def test_the_excitation_cli_writes_a_feasible_design_the_tracker_plays(tmp_path, capsys, panda):
    """python -m torchvm.identify.excite: every designed trajectory inside the position limits
    (less the margin) and the velocity limits, on a grid denser than the design's; the file's
    condition number is the design's recomputed; bad arguments are one named line, exit 2."""
    from torchvm.identify.excite import Tracker, base_columns, condition_number, load_design, main

    args = ["--robot", "panda", "--out", str(tmp_path / "x"), "--iterations", "3", "--samples", "40", "--period", "3.0",
            "--velocity-limits", "2,2,2,2,2.5,2.5,2.5", "--quiet"]
    assert main(args) == 0
    doc = json.loads((tmp_path / "x" / "excitation.json").read_text())
    trajectories = load_design(tmp_path / "x" / "excitation.json")
    t = torch.linspace(0.0, 3.0, 2001, dtype=torch.float64)
    vmax = 0.6 * torch.tensor([2, 2, 2, 2, 2.5, 2.5, 2.5], dtype=torch.float64)
    for tr in trajectories:
        q, qd, _ = tr(t)
        assert bool((q >= panda.lower + 0.25 - 1e-9).all() and (q <= panda.upper - 0.25 + 1e-9).all())
        assert bool((qd.abs() <= vmax * (1 + 1e-3)).all())
        start = tr(torch.zeros((), dtype=torch.float64))
        assert float(start[1].abs().max()) < 1e-12 and float(start[2].abs().max()) < 1e-9  # starts at rest
    cond = condition_number(panda, trajectories, base_columns(panda, 0.01), 40, 0.01)
    assert math.isclose(float(cond), doc["condition"], rel_tol=1e-9) and doc["condition_at_rate"] > 1
    tracker = Tracker(panda, trajectories, approach=0.1, settle=0.05)
    assert math.isclose(tracker.duration, 2 * (0.15 + 3.0))
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="bad.json: not an excitation design"):
        load_design(tmp_path / "bad.json")
    capsys.readouterr()
    assert main(["--robot", "panda", "--out", str(tmp_path / "y"), "--velocity-limits", "1,2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--velocity-limits" in err and len(err.strip().splitlines()) == 1


def test_the_actuator_is_recovered_from_the_sensed_torque_and_a_negligible_lag_is_none():
    """fit_actuator on sensed torque generated by the closed-form actuator (other values than its
    grid's, noise added): lags and delays to 50 µs (a twentieth of a period) with standard errors that cover the
    error; for a joint without a lag, a lag under a third of a period and the sum of lag and delay
    to the delay."""
    from torchvm.identify.refine import Windows, fit_actuator

    g = torch.Generator().manual_seed(4)
    N, n, h = 4000, 3, 1e-3
    u = torch.cumsum(torch.randn(N, n, generator=g, dtype=torch.float64), 0) * 0.05  # a broadband command
    lag, delay = torch.tensor([2.7e-3, 0.0, 1.3e-3]), torch.tensor([1.1e-3, 2.2e-3, 0.4e-3])
    tau = applied_torque(u, h, lag, delay, torch.arange(N, dtype=torch.float64) * h)
    tau = tau + 0.01 * torch.randn(N, n, generator=g, dtype=torch.float64)
    empty = torch.zeros(0, n, dtype=torch.float64)
    w = Windows(u, h, True, torch.zeros(0, dtype=torch.long), 0, empty, empty, empty[None], empty[None], tau,
                torch.ones(n), torch.ones(n), torch.full((n,), 0.01))
    lag_fit, delay_fit, lag_std, delay_std = fit_actuator([w])
    assert float(lag_fit[1]) < 0.33 * h and abs(float(lag_fit[1] + delay_fit[1] - delay[1])) < 0.1 * h
    for fit, true, std in ((lag_fit, lag, lag_std), (delay_fit, delay, delay_std)):
        ok = torch.tensor([True, False, True])
        assert float((fit - true)[ok].abs().max()) < 5e-5, (fit, true)
        assert bool(((fit - true)[ok].abs() <= 5 * std[ok] + 1e-9).all()), (fit - true, std)
