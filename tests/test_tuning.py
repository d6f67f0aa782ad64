import json
import math

import pytest
import torch

import torchvm.tuning as tuning
from torchvm.metrics import Metric
from torchvm.rollout import DivergenceError, Integrator, rollout_costs
from torchvm.signals import Sines, random_sine_parameters, sine_bank, sines_from_parameters
from torchvm.systems import PDCart
from user_systems import ScalarLoop
from torchvm.tuning import (
    AdversarySettings,
    TunerSettings,
    find_worst_signal,
    soft_limit_penalty,
    tune,
    worst_case,
)

SHORT = Integrator(dt=4e-3, horizon=0.4)
TINY = Integrator(dt=4e-3, horizon=0.2)  # for the tuner runs


def bank(n=4, seed=0):
    return sine_bank(n, 3, 0.5, 100.0, torch.Generator().manual_seed(seed))


def thetas(system):
    return [p.theta for p in system.tunable.values()]


# ----------------------------------------------------------------------------- gradients


def test_rollout_gradient_matches_central_differences():
    system, sig, metric = PDCart(120.0, 20.0), bank(), Metric()

    def f():
        return rollout_costs(system, sig, metric, SHORT).sum()

    f().backward()
    grads = [p.grad.clone() for p in thetas(system)]
    h = 1e-5
    for p, g in zip(thetas(system), grads):
        with torch.no_grad():
            p += h
            up = f().item()
            p -= 2 * h
            down = f().item()
            p += h
        assert g.item() == pytest.approx((up - down) / (2 * h), rel=1e-6, abs=1e-9)


def test_linf_rollout_gradient_matches_central_differences():
    system, sig = PDCart(120.0, 20.0), bank()
    metric = Metric(l2_inputs=(), l2_outputs=(), linf_inputs=None, linf_outputs=None, tau=0.01)

    def f():
        return rollout_costs(system, sig, metric, SHORT).sum()

    f().backward()
    p = system.tunable["spring.stiffness"].theta
    g = p.grad.item()
    h = 1e-5
    with torch.no_grad():
        p += h
        up = f().item()
        p -= 2 * h
        down = f().item()
        p += h
    assert g == pytest.approx((up - down) / (2 * h), rel=1e-5, abs=1e-8)


def test_signal_parameter_gradient_matches_central_differences():
    system = PDCart(120.0, 20.0)
    omega = random_sine_parameters(2, 3, 50.0, torch.Generator().manual_seed(3)).requires_grad_(True)
    cost = rollout_costs(system, sines_from_parameters(omega), Metric(), SHORT).sum()
    (g,) = torch.autograd.grad(cost, omega)
    h = 1e-6
    for idx in [(0, 0), (1, 2)]:
        e = torch.zeros_like(omega)
        e[idx] = h
        with torch.no_grad():
            up = rollout_costs(system, sines_from_parameters(omega + e), Metric(), SHORT).sum()
            down = rollout_costs(system, sines_from_parameters(omega - e), Metric(), SHORT).sum()
        assert g[idx].item() == pytest.approx(((up - down) / (2 * h)).item(), rel=1e-5, abs=1e-8)


def test_adjoint_gradient_matches_backprop():
    sig = bank()
    grads = {}
    for adjoint in (False, True):
        system = PDCart(120.0, 20.0)
        integ = Integrator(dt=4e-3, horizon=0.4, adjoint=adjoint)
        rollout_costs(system, sig, Metric(), integ).max().backward()
        grads[adjoint] = torch.stack([p.grad for p in thetas(system)])
    torch.testing.assert_close(grads[True], grads[False], rtol=1e-5, atol=1e-9)


def test_adaptive_solver_agrees_with_rk4():
    system, sig = PDCart(120.0, 20.0), bank()
    rk4 = rollout_costs(system, sig, Metric(), Integrator(dt=1e-3, horizon=0.4))
    dopri = rollout_costs(system, sig, Metric(), Integrator(method="dopri5", horizon=0.4, rtol=1e-8, atol=1e-10))
    torch.testing.assert_close(dopri, rk4, rtol=1e-6, atol=0)


# ---------------------------------------------------------------------------- divergence


def Unstable():
    """x' = 5 a x + w: only excited scenarios leave the origin (and grow like exp(5 t))."""
    return ScalarLoop(1.0, lambda a, x, w, c: a * 5 * x + w)


def test_divergence_names_scenario_and_time():
    amp = torch.tensor([[[0.0]], [[0.0]], [[1.0]]], dtype=torch.float64)
    f = torch.ones(3, 1, dtype=torch.float64)
    sig = Sines(amp, f, torch.zeros_like(f))
    with pytest.raises(DivergenceError, match=r"scenario 2 at t = [0-9.]+ s") as info:
        rollout_costs(Unstable(), sig, Metric(), Integrator(dt=1e-3, horizon=5.0, bound=100.0))
    # |x| ~ exp(5 t) / 25 reaches 100 near t = ln(2500) / 5 = 1.56 s
    assert info.value.scenario == 2 and 1.3 < info.value.time < 1.8


def test_non_finite_state_is_divergence():
    nan_system = ScalarLoop(1.0, lambda a, x, w, c: x * float("nan") + w)
    sig = bank(2)
    sig = Sines(sig.amplitude[:, :, :1], sig.frequency, sig.phase)
    with pytest.raises(DivergenceError, match="non-finite"):
        rollout_costs(nan_system, sig, Metric(), SHORT)


# -------------------------------------------------------------------------- tuner pieces


def test_soft_limit_penalty_and_worst_case():
    system = PDCart(200.0, 10.0)
    pen = soft_limit_penalty(system.tunable, {"spring.stiffness": 100.0, "damper.damping": 20.0}, 3.0)
    assert pen.item() == pytest.approx(3.0 * math.log(200 / 100) ** 2)  # b = 10 is under its limit
    c = torch.tensor([1.0, 2.0, 1.5], dtype=torch.float64)
    assert worst_case(c).item() == 2.0
    smooth = worst_case(c, "logsumexp", 0.01).item()
    assert 2.0 <= smooth < 2.0 + 0.01 * math.log(3) + 1e-12


def test_settings_validation_names_fields():
    with pytest.raises(ValueError, match="tuner.limits.spring.stiffness: must be a finite number > 0"):
        TunerSettings(limits={"spring.stiffness": -1.0})
    with pytest.raises(ValueError, match="tuner.adversary: required"):
        TunerSettings(kind="adversarial")
    with pytest.raises(ValueError, match="tuner.adversary.restarts"):
        AdversarySettings(candidates=2, restarts=3)
    with pytest.raises(ValueError, match="tuner.limits.x: unknown parameter"):
        tune(PDCart(), bank(), Metric(), SHORT, TunerSettings(steps=1, limits={"x": 1.0}), progress=False)


def test_sampled_tuner_reduces_worst_case():
    system = PDCart(50.0, 5.0)
    res = tune(system, bank(), Metric(), TINY, TunerSettings(method="adam", lr=0.1, steps=8), progress=False)
    first = res.history[0]["worst_cost"]
    assert res.cost < first
    assert [r["phase"] for r in res.history] == ["controller"] * 8 + ["final"]
    assert res.history[-1]["spring.stiffness"] == pytest.approx(system.tunable["spring.stiffness"].value.item())


def test_logsumexp_tuner_reduces_the_smooth_worst_case():
    """Each step lowers T·logsumexp(L/T) (a broken or sign-flipped update would not), and the
    smooth maximum brackets the hard one: max ≤ T·lse ≤ max + T ln B."""
    temperature = 0.05
    res = tune(PDCart(), bank(), Metric(), TINY, TunerSettings(method="adam", lr=0.1, steps=6, max="logsumexp",
                                                             temperature=temperature),
               progress=False)
    losses = [r["loss"] for r in res.history if r["phase"] == "controller"]
    worst = [r["worst_cost"] for r in res.history if r["phase"] == "controller"]
    assert all(b < a for a, b in zip(losses, losses[1:])), losses
    assert worst[-1] < 0.95 * worst[0]
    for loss, hard in zip(losses, worst):
        assert hard <= loss <= hard + temperature * math.log(4) + 1e-12


def test_worst_signal_search_approaches_the_true_gain_and_keeps_controller_fixed():
    """The ascent climbs from its random start towards the true H∞ norm of the linear loop (the
    L2 gain over any finite horizon is below it); a search that does not climb stays far below."""
    from torchvm.baselines import pd_cart_hinf

    k, b = 100.0, 10.0
    gain = pd_cart_hinf(k, b)
    horizon = Integrator(dt=4e-3, horizon=2.0)
    system = PDCart(k, b)
    before = [p.detach().clone() for p in thetas(system)]

    def search(lr):
        s = AdversarySettings(iterations=25, lr=lr, candidates=1, restarts=1, frequency_max=50.0)
        return find_worst_signal(system, Metric(), horizon, s, torch.Generator().manual_seed(5))

    start = random_sine_parameters(1, 3, 50.0, torch.Generator().manual_seed(5))
    with torch.no_grad():
        initial = rollout_costs(system, sines_from_parameters(start), Metric(), horizon).item()
    omega, found = search(lr=0.5)
    assert found <= gain * (1 + 1e-6)
    assert found > 0.85 * gain and found > 1.2 * initial, (initial, found, gain)
    assert 0.01 <= omega[0, 0] <= 50.0
    _, stuck = search(lr=1e-6)  # the same search without climbing fails the check above
    assert not stuck > 0.85 * gain
    assert all(torch.equal(a, p) for a, p in zip(before, thetas(system)))
    assert all(p.requires_grad for p in thetas(system))


ADV = TunerSettings(
    kind="adversarial",
    method="adam",
    lr=0.1,
    steps=2,
    checkpoint_every=2,
    adversary=AdversarySettings(rounds=2, iterations=2, lr=1.0, candidates=4, restarts=2, frequency_max=100.0),
)
SAMPLED = TunerSettings(method="adam", lr=0.1, steps=7, checkpoint_every=2)


def test_adversarial_tuner_grows_scenario_set_deterministically():
    runs = []
    for _ in range(2):
        system = PDCart(50.0, 5.0)
        res = tune(system, bank(3), Metric(), TINY, ADV, seed=4, progress=False)
        runs.append((res, [p.detach().clone() for p in thetas(system)]))
    (res, th), (res2, th2) = runs
    assert res.signals.batch == 3 + sum(r["phase"] == "adversary" for r in res.history) - ("stopped" in res.stop_reason)
    assert res.signals.batch > 3
    assert all(torch.equal(a, b) for a, b in zip(th, th2)) and res.cost == res2.cost


def test_adversarial_tuner_stops_when_worst_case_stops_growing():
    settings = TunerSettings(
        kind="adversarial", method="adam", lr=1e-6, steps=1,
        adversary=AdversarySettings(rounds=5, iterations=1, candidates=1, restarts=1, tol=1e6, patience=2),
    )
    res = tune(PDCart(), bank(3), Metric(), TINY, settings, progress=False)
    # the first search without growth still adds its signal; the second one stops the run
    assert "stopped growing in round 1" in res.stop_reason and res.signals.batch == 4
    assert [r["phase"] for r in res.history].count("adversary") == 2


# ------------------------------------------------------------------ checkpoint and resume


class Interrupt(Exception):
    pass


def interrupting_rollout(after):
    calls = {"n": 0}
    real = tuning.rollout_costs

    def fake(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > after:
            raise Interrupt
        return real(*args, **kwargs)

    return fake


# rollouts: sampled 7 steps + final; adversarial per round 2 steps, then evaluate, screen, 2 ascent steps
@pytest.mark.parametrize(
    ("settings", "after"),
    [(SAMPLED, 1), (SAMPLED, 5), (ADV, 3), (ADV, 8), (ADV, 12)],
    ids=["sampled-early", "sampled-mid", "adversary-phase", "second-round", "late"],
)
def test_interrupted_run_resumes_to_identical_result(tmp_path, monkeypatch, settings, after):
    ref_system = PDCart(50.0, 5.0)
    ref = tune(ref_system, bank(3), Metric(), TINY, settings, seed=1, progress=False)

    ck = tmp_path / "checkpoint.pt"
    monkeypatch.setattr(tuning, "rollout_costs", interrupting_rollout(after))
    with pytest.raises(Interrupt):
        tune(PDCart(50.0, 5.0), bank(3), Metric(), TINY, settings, seed=1, checkpoint=ck, progress=False)
    monkeypatch.undo()
    if not ck.exists():  # interrupted before the first checkpoint: resume starts afresh
        assert after < settings.checkpoint_every
    system = PDCart(50.0, 5.0)
    res = tune(system, bank(3), Metric(), TINY, settings, seed=1, checkpoint=ck, resume=True, progress=False)
    assert all(torch.equal(a, b) for a, b in zip(thetas(system), thetas(ref_system)))
    assert res.cost == ref.cost and res.signals.batch == ref.signals.batch
    strip = lambda h: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in h]  # noqa: E731
    assert strip(res.history) == strip(ref.history)
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary files left behind


def test_resume_with_other_settings_is_refused(tmp_path):
    ck = tmp_path / "checkpoint.pt"
    tune(PDCart(), bank(3), Metric(), TINY, TunerSettings(steps=2), checkpoint=ck, fingerprint={"lr": 1}, progress=False)
    with pytest.raises(ValueError, match="differ: lr"):
        tune(PDCart(), bank(3), Metric(), TINY, TunerSettings(steps=2), checkpoint=ck, resume=True,
             fingerprint={"lr": 2}, progress=False)


def test_divergence_during_tuning_saves_last_good_state(tmp_path, monkeypatch):
    ck = tmp_path / "checkpoint.pt"
    real = tuning.rollout_costs
    calls = {"n": 0}

    def diverge_on_third(system, signals, metric, integrator):
        calls["n"] += 1
        if calls["n"] == 3:
            raise DivergenceError(1, 0.25, "|x| exceeds bound")
        return real(system, signals, metric, integrator)

    monkeypatch.setattr(tuning, "rollout_costs", diverge_on_third)
    system = PDCart(50.0, 5.0)
    with pytest.raises(DivergenceError, match=r"scenario 1 at t = 0.25 s \(controller step 2, round 0; last good state saved"):
        tune(system, bank(3), Metric(), TINY, TunerSettings(method="adam", lr=0.1, steps=5, checkpoint_every=100), checkpoint=ck,
             progress=False)
    saved = torch.load(ck, weights_only=False)
    assert saved["step"] == 2
    torch.testing.assert_close(saved["tunable"]["spring.stiffness"], system.tunable["spring.stiffness"].theta.detach())


# ------------------------------------------------------------------------------- the SQP


def test_sqp_certifies_its_point_and_reports_every_start():
    system = PDCart(50.0, 5.0)
    settings = TunerSettings(steps=60, starts=3, tolerance=1e-7)
    res = tune(system, bank(), Metric(), TINY, settings, seed=2, progress=False)
    assert res.certificate["converged"] and res.certificate["measure"] <= 1e-7
    assert res.stop_reason.startswith("converged") and "of 3" in res.stop_reason
    assert [s["start"] for s in res.starts] == [0, 1, 2]
    best = min(res.starts, key=lambda s: s["objective"])
    assert res.certificate["start"] == best["start"] and res.cost == pytest.approx(best["worst_cost"], rel=1e-12)
    rows = [r for r in res.history if r["phase"] == "controller"]
    assert {r["start"] for r in rows} == {0, 1, 2}
    assert all(k in rows[-1] for k in ("stationarity", "active", "multipliers", "radius"))
    # the tuned system holds the best start's point, and it is stationary: no small step lowers the max
    final = rollout_costs(system, bank(), Metric(), TINY).max().item()
    assert final == pytest.approx(res.cost, rel=1e-12)
    for p in thetas(system):
        for h in (1e-3, -1e-3):
            with torch.no_grad():
                p += h
                assert rollout_costs(system, bank(), Metric(), TINY).max().item() >= final - 1e-9
                p -= h


def test_sqp_starts_are_drawn_within_the_limits():
    from torchvm.tuning import start_points

    system = PDCart(50.0, 5.0)
    s = TunerSettings(starts=50, limits={"spring.stiffness": 400.0}, start_decades=2.0)
    X = start_points(system.tunable, s, torch.Generator().manual_seed(0))
    k, b = X[:, 0].exp(), X[:, 1].exp() * float(system.tunable["damper.damping"].scale)
    assert torch.equal(X[0], torch.stack([p.theta.detach() for p in system.tunable.values()]).double())
    assert bool(((k[1:] >= 4.0 - 1e-9) & (k[1:] <= 400.0 + 1e-9)).all())  # two decades below the limit
    assert bool(((b[1:] >= 0.5 - 1e-9) & (b[1:] <= 50.0 + 1e-9)).all())  # two decades around 5 (no limit)


def Stiff(a):
    """``ẋ = −a x + w``: the gain falls as ``a`` grows, and RK4 at dt = 0.1 s is unstable for a > 27.85."""
    return ScalarLoop(a, lambda a, x, w, c: -a * x + w)


def one_sine(n=1):
    f = torch.linspace(0.5, 1.0, n, dtype=torch.float64)[:, None]
    return Sines(torch.ones(n, 1, 1, dtype=torch.float64), f, torch.zeros_like(f))


def test_sqp_rejects_a_diverging_trial_and_goes_on():
    system = Stiff(20.0)
    integ = Integrator(dt=0.1, horizon=5.0, bound=1e3)
    res = tune(system, one_sine(), Metric(), integ, TunerSettings(steps=30, radius=1.0), progress=False)
    rows = [r for r in res.history if r["phase"] == "controller"]
    assert any(r["ratio"] == -math.inf for r in rows)  # a trial beyond the stability edge was refused
    assert math.isfinite(res.cost) and 20.0 < system.tunable["a"].value.item() < 30.0  # at the edge, not past it


def test_sqp_start_that_diverges_raises_and_saves(tmp_path):
    ck = tmp_path / "checkpoint.pt"
    integ = Integrator(dt=0.1, horizon=5.0, bound=1e3)
    with pytest.raises(DivergenceError, match=r"scenario 0 at t = [0-9.]+ s \(at the start point; last good state saved"):
        tune(Stiff(40.0), one_sine(), Metric(), integ, TunerSettings(steps=5), checkpoint=ck, progress=False)
    assert ck.exists()


def test_sqp_random_start_that_diverges_is_dropped(tmp_path):
    integ = Integrator(dt=0.1, horizon=5.0, bound=1e3)
    settings = TunerSettings(steps=20, starts=8, start_decades=2.0)  # draws up to 100 × 20 / 10: many diverge
    system = Stiff(20.0)
    res = tune(system, one_sine(), Metric(), integ, settings, progress=False)
    status = [s["status"] for s in res.starts]
    assert "diverged" in status and math.isfinite(res.cost)
    best = res.certificate["start"]
    assert res.starts[best]["status"] != "diverged" and math.isfinite(res.starts[best]["objective"])
    assert res.starts[best]["objective"] == min(s["objective"] for s in res.starts if math.isfinite(s["objective"]))
    # saved as train.py saves it (every start, the diverged ones with φ = inf): strict JSON, loadable
    from torchvm.io import load_tuned_params, save_tuned_params

    path = tmp_path / "tuned_params.json"
    save_tuned_params(path, system, res.cost, res.signals.batch, {"name": "x"},
                      extra={"certificate": res.certificate, "starts": res.starts})
    doc = json.loads(path.read_text(), parse_constant=lambda token: pytest.fail(f"non-standard JSON token {token}"))
    diverged = [s for s in doc["starts"] if s["status"] == "diverged"]
    assert diverged and all(s["objective"] is None and s["stationarity"] is None for s in diverged)
    load_tuned_params(path, Stiff(20.0))


def test_sqp_with_the_smooth_max_reports_the_hard_max():
    temperature = 0.05
    system = PDCart()
    bounds = {"spring.stiffness": (10.0, 300.0), "damper.damping": (1.0, 30.0)}  # over 0.2 s no minimum is inside
    res = tune(system, bank(), Metric(), TINY, TunerSettings(steps=40, max="logsumexp", temperature=temperature,
                                                              bounds=bounds, tolerance=1e-8), progress=False)
    rows = [r for r in res.history if r["phase"] == "controller"]
    for r in rows:
        assert r["worst_cost"] <= r["loss"] <= r["worst_cost"] + temperature * math.log(4) + 1e-12
    costs = rollout_costs(system, bank(), Metric(), TINY)
    assert res.cost == pytest.approx(costs.max().item(), rel=1e-12)
    assert res.certificate["converged"] and res.certificate["active"] == [0]  # one smooth piece


SQP_ADV = TunerSettings(kind="adversarial", steps=4, checkpoint_every=2, starts=2,
                        adversary=AdversarySettings(rounds=2, iterations=2, lr=1.0, candidates=4, restarts=2,
                                                    frequency_max=100.0))
SQP_SAMPLED = TunerSettings(steps=6, checkpoint_every=2, starts=2, tolerance=1e-12)


def test_sqp_adversarial_rounds_warm_start_from_the_best():
    res = tune(PDCart(50.0, 5.0), bank(3), Metric(), TINY, SQP_ADV, seed=4, progress=False)
    assert res.signals.batch > 3
    later = [r for r in res.history if r["phase"] == "controller" and r["round"] > 0]
    assert later and {r["start"] for r in later} == {0}  # later rounds continue from one start
    assert "last round" in res.stop_reason


def interrupting_gradients(after):
    calls = {"n": 0}
    real = tuning.scenario_gradients

    def fake(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > after:
            raise Interrupt
        return real(*args, **kwargs)

    fake.calls = calls
    return fake


SQP_SMOOTH = TunerSettings(steps=8, checkpoint_every=1, starts=4, halve_every=2, tolerance=1e-12, max="logsumexp",
                           temperature=0.05)  # the pruned starts are not evaluated again after the resume


@pytest.mark.parametrize(("settings", "after"), [(SQP_SAMPLED, 3), (SQP_ADV, 4), (SQP_ADV, 9), (SQP_SMOOTH, 4)],
                         ids=["sampled", "first-round", "second-round", "logsumexp"])
def test_interrupted_sqp_run_resumes_to_identical_result(tmp_path, monkeypatch, settings, after):
    ref_system = PDCart(50.0, 5.0)
    ref = tune(ref_system, bank(3), Metric(), TINY, settings, seed=1, progress=False)
    ck = tmp_path / "checkpoint.pt"
    monkeypatch.setattr(tuning, "scenario_gradients", interrupting_gradients(after))
    with pytest.raises(Interrupt):
        tune(PDCart(50.0, 5.0), bank(3), Metric(), TINY, settings, seed=1, checkpoint=ck, progress=False)
    monkeypatch.undo()
    assert ck.exists()
    system = PDCart(50.0, 5.0)
    res = tune(system, bank(3), Metric(), TINY, settings, seed=1, checkpoint=ck, resume=True, progress=False)
    assert all(torch.equal(a, b) for a, b in zip(thetas(system), thetas(ref_system)))
    assert res.cost == ref.cost and res.certificate == ref.certificate and res.starts == ref.starts
    strip = lambda h: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in h]  # noqa: E731
    assert strip(res.history) == strip(ref.history)


# ------------------------------------------------------------------------ the robust loop


def offset_problem(n, seed):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(n, generator=g, dtype=torch.float64) * 0.5
    f = torch.rand(n, 1, generator=g, dtype=torch.float64) * 3 + 0.5
    # ẋ = −k x + w + c_b, y = x: per-scenario data c_b, as the laparoscopy loop has its RCMs
    system = ScalarLoop(2.0, lambda k, x, w, c: -k * x + w + c, name="k", rows=c)
    return system, Sines(torch.ones(n, 1, 1, dtype=torch.float64), f, torch.zeros_like(f))


ROBUST = TunerSettings(steps=30, checkpoint_every=2, limits={"k": 20.0},
                       robust=tuning.RobustSettings(pool=16, rounds=2, add=2))


def test_robust_loop_adds_the_worst_pool_scenarios_and_resolves_warm():
    from torchvm.system import join_scenarios, select_scenarios

    system, signals = offset_problem(3, 0)
    pool = offset_problem(16, 1)
    res = tune(system, signals, Metric(), TINY, ROBUST, pool=pool, progress=False)
    pools = [r for r in res.history if r["phase"] == "pool"]
    assert pools and res.pool_added and len(res.pool_added) <= 4
    assert res.signals.batch == 3 + len(res.pool_added)
    # each round added the worst pool scenarios above the training worst case at that point
    first = [int(i) for i in pools[0]["added"].split(";")]
    assert pools[0]["pool_violators"] >= len(first) and res.pool_added[: len(first)] == first
    # the final cost is the worst case over the training and the added scenarios
    joined = join_scenarios([system, select_scenarios(pool[0], res.pool_added)])
    costs = rollout_costs(joined, res.signals, Metric(), TINY)
    assert res.cost == pytest.approx(costs.max().item(), rel=1e-12)
    assert res.certificate is not None


def test_interrupted_robust_run_resumes_to_identical_result(tmp_path, monkeypatch):
    system, signals = offset_problem(3, 0)
    counted = interrupting_gradients(10**9)
    monkeypatch.setattr(tuning, "scenario_gradients", counted)
    ref = tune(system, signals, Metric(), TINY, ROBUST, seed=1, pool=offset_problem(16, 1), progress=False)
    calls = counted.calls["n"]
    ck = tmp_path / "checkpoint.pt"
    monkeypatch.setattr(tuning, "scenario_gradients", interrupting_gradients(calls - 1))  # in the last round
    system, signals = offset_problem(3, 0)
    with pytest.raises(Interrupt):
        tune(system, signals, Metric(), TINY, ROBUST, seed=1, checkpoint=ck, pool=offset_problem(16, 1), progress=False)
    monkeypatch.undo()
    assert torch.load(ck, weights_only=False)["pool_added"]  # interrupted after pool scenarios were added
    system, signals = offset_problem(3, 0)
    res = tune(system, signals, Metric(), TINY, ROBUST, seed=1, checkpoint=ck, resume=True, pool=offset_problem(16, 1),
               progress=False)
    assert res.pool_added == ref.pool_added and res.cost == ref.cost
    strip = lambda h: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in h]  # noqa: E731
    assert strip(res.history) == strip(ref.history)


def LagPlusFeedthrough():
    """``ẋ = −x + w_1``, ``y = x + w_2``: at 1 rad/s ``G = [(1 − j)/2, 1]``, whose gain over complex
    directions is √1.5 = 1.2247, over real ones (one phase for both channels) only 1.1441."""
    return ScalarLoop(1.0, lambda a, x, w, c: -a * x + w[:, :1], lambda x, w: x + w[:, 1:], n_w=2)


def test_adversary_with_phases_finds_the_complex_worst_direction():
    from torchvm.signals import sines_from_parameters

    omega = torch.tensor([[1.0, 0.3, -0.2, 0.5, 0.1]], dtype=torch.float64)
    sig = sines_from_parameters(omega, phases=True)
    t = torch.tensor(0.7, dtype=torch.float64)
    expected = omega[0, 1:3] * math.sin(0.7) + omega[0, 3:5] * math.cos(0.7)
    torch.testing.assert_close(sig(t)[0], expected)
    horizon = Integrator(dt=0.02, horizon=15.0)
    found = {}
    for phases in (False, True):
        s = AdversarySettings(iterations=60, lr=0.2, candidates=16, restarts=2, frequency_min=1.0, frequency_max=1.0,
                              phases=phases)
        found[phases] = find_worst_signal(LagPlusFeedthrough(), Metric(), horizon, s, torch.Generator().manual_seed(0))[1]
    assert found[False] < 1.16 and found[True] > 1.20, found  # real directions cannot reach √1.5
