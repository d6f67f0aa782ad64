"""Learned components that generalise: local stiffness and damping of elements against independent
references (a linear element's own parameter, the Hessian of a learned spring's potential, finite
differences of the penalty), soft limits on them and the tuner's validation (the kept point is the
best validated one, it stops when validation stops improving), and the config errors naming the field."""

import math

import pytest
import torch

from test_learned import learned_cart, randomised
from torchvm import Integrator, Metric
from torchvm.components import Damper, LearnedDamper, LearnedSpring, Spring
from torchvm.config import ConfigError, parse_config
from torchvm.local_limits import LocalLimits, local_matrix, local_maxima, local_rate
from torchvm.rollout import tunable_vector
from torchvm.signals import sine_bank
from torchvm.tuning import TunerSettings, all_costs, tune

INTEG = Integrator(dt=0.01, horizon=0.4)


def test_local_rates_of_linear_elements_are_their_parameters():
    from torchvm.components.dampers import LinearDamper
    from torchvm.components.springs import LinearSpring

    z, zd = torch.randn(7, 3, dtype=torch.float64), torch.randn(7, 3, dtype=torch.float64)
    spring, damper = LinearSpring(1234.5), LinearDamper(6.75)
    assert isinstance(spring, Spring) and isinstance(damper, Damper)
    torch.testing.assert_close(local_rate(spring, z, zd), torch.full((7,), 1234.5, dtype=torch.float64), rtol=1e-13, atol=0)
    torch.testing.assert_close(local_rate(damper, z, zd), torch.full((7,), 6.75, dtype=torch.float64), rtol=1e-13, atol=0)


def test_a_learned_springs_local_stiffness_is_the_hessian_of_its_potential():
    spring = randomised(LearnedSpring(300.0, 3, (8, 6), length_scale=0.05, init_scale=0.5, seed=2), 3, 0.7)
    z = 0.05 * torch.randn(6, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    K = local_matrix(spring, z, torch.zeros_like(z)).detach()
    for n in range(z.shape[0]):
        H = torch.autograd.functional.hessian(lambda x: spring.energy(x[None])[0], z[n])
        torch.testing.assert_close(K[n], H, rtol=1e-7, atol=1e-7 * float(H.abs().max()))
    rate = local_rate(spring, z, torch.zeros_like(z)).detach()
    torch.testing.assert_close(rate, torch.linalg.eigvalsh(K)[:, -1])
    assert bool((rate >= 300.0 * (1 - 1e-12)).all())  # convex network part: never below the linear part


def test_a_learned_dampers_local_damping_against_finite_differences():
    damper = randomised(LearnedDamper(2.0, 1, (6, 6), velocity_scale=0.2, seed=1), 4, 0.8)
    z, zd = torch.randn(9, 1, dtype=torch.float64), 0.3 * torch.randn(9, 1, dtype=torch.float64)
    h = 1e-6
    with torch.no_grad():
        fd = (damper.force(z, zd + h) - damper.force(z, zd - h))[:, 0] / (2 * h)
    torch.testing.assert_close(local_rate(damper, z, zd).detach(), fd, rtol=1e-6, atol=1e-8)


def test_the_penalty_gradient_matches_finite_differences():
    system, sig = learned_cart(), sine_bank(3, 3, generator=torch.Generator().manual_seed(2))
    limits = LocalLimits(system, {"spring": 50.0, "damper": 5.0}, 1.0, every=4)
    limits.refresh(system, sig, INTEG)
    X = tunable_vector(system)[None]
    P, G = limits.at(system, X)
    assert float(P) > 0
    d = torch.randn(X.shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    h = 1e-6
    fd = (limits.at(system, X + h * d)[0] - limits.at(system, X - h * d)[0]) / (2 * h)
    torch.testing.assert_close(G[0] @ d, fd[0], rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(tunable_vector(system), X[0], rtol=0, atol=0)  # left at its own parameters


def test_validation_keeps_the_best_validated_point_and_stops_when_it_stops_improving():
    system, val_system = learned_cart(), learned_cart()
    sig = sine_bank(4, 3, generator=torch.Generator().manual_seed(2))
    val = sine_bank(5, 3, generator=torch.Generator().manual_seed(9))
    settings = TunerSettings(method="sqp", steps=30, validation=5, validate_every=2, validation_patience=2, weight_decay=1e-4,
                             local_limits={"spring": 60.0, "damper": 5.0}, local_every=5)
    before = local_maxima(system, sig, INTEG, ["spring", "damper"])
    result = tune(system, sig, Metric(), INTEG, settings, progress=False, validation=(val_system, val))
    rows = [h for h in result.history if h["phase"] == "validation"]
    v = result.validation
    assert v["best"]["worst_cost"] == min(h["validation_worst"] for h in rows)
    with torch.no_grad():
        for name, p in val_system.tunable.items():
            p.theta.copy_(system.tunable[name].theta)
        kept = float(all_costs(val_system, val, Metric(), INTEG).max())
    assert math.isclose(kept, v["best"]["worst_cost"], rel_tol=1e-12)  # the system ends at the best validated point
    if v["stopped"]:
        assert rows[-1]["step"] < 30 and "validation stopped improving" in result.stop_reason
        assert sum(1 for h in rows if h["step"] > v["best"]["step"]) >= settings.validation_patience
    after = local_maxima(system, sig, INTEG, ["spring", "damper"])
    assert after["spring"] < before["spring"] and after["damper"] < before["damper"]  # the limits pull the rates down


def test_validation_and_local_limit_settings_are_checked_by_name():
    with pytest.raises(ValueError, match="tuner.validation"):
        TunerSettings(validation=-1)
    with pytest.raises(ValueError, match="tuner.validate_every"):
        TunerSettings(validate_every=0)
    with pytest.raises(ValueError, match="tuner.validation: the tuner needs"):
        tune(learned_cart(), sine_bank(2, 3), Metric(), INTEG, TunerSettings(validation=3, steps=1), progress=False)
    with pytest.raises(ValueError, match=r"tuner.local_limits.wall"):
        tune(learned_cart(), sine_bank(2, 3), Metric(), INTEG, TunerSettings(local_limits={"wall": 1.0}, steps=1), progress=False)
    import json
    from pathlib import Path

    doc = json.loads((Path(__file__).parents[1] / "experiments/results/laparoscopy/runs/laparoscopy_50/tuned_params.json").read_text())
    cfg = {**doc["config"], "tuner": {**doc["config"]["tuner"], "validation": 4, "local_limits": {"ee_ref_spring": 3000.0}}}
    parsed = parse_config(cfg)
    assert parsed.tuner.validation == 4 and dict(parsed.tuner.local_limits) == {"ee_ref_spring": 3000.0}
    with pytest.raises(ConfigError, match="tuner.validation_patience"):
        parse_config({**cfg, "tuner": {**cfg["tuner"], "validation_patience": 0}})
