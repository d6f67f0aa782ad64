"""The examples of experiments/ in quick mode: their key numbers as assertions."""

import pytest
import torch


@pytest.mark.slow
def test_virtual_cart_trends(tmp_path):
    from experiments import virtual_cart

    runs = virtual_cart.main(quick=True, out=tmp_path)
    light, heavy, rough = runs
    assert (tmp_path / "virtual_cart.png").is_file()
    # steady speed ≈ driving force / cart friction, independent of the cart mass
    for r in runs:
        assert abs(r["final"] - r["predicted"]) <= 0.05 * r["predicted"], r
    assert abs(light["final"] - heavy["final"]) <= 0.01 * light["final"]
    # a heavier cart accelerates more slowly; more friction gives a lower top speed
    assert heavy["rise"] > 1.3 * light["rise"]
    assert rough["peak"] < 0.6 * light["peak"]


@pytest.mark.slow
def test_reaching_static_force_is_bounded_by_sigma(tmp_path):
    from experiments import reaching_obstacle as ro

    out = ro.main(quick=True, out=tmp_path)
    assert out["tanh"]["final"] <= ro.SIGMA_SPRING * (1 + 1e-3)
    assert out["tanh"]["final"] >= 0.95 * ro.SIGMA_SPRING  # it does press on the wall
    assert out["linear"]["final"] > 5 * ro.SIGMA_SPRING


@pytest.mark.slow
def test_laparoscopy_null_space_and_rcm_force(tmp_path):
    from experiments import laparoscopy_examples as lap

    out = lap.main(quick=True, out=tmp_path)
    ns = out["null_space"]
    assert ns["travel"] > 0.1  # the arm really moves in its null space
    assert ns["max_tip"] < 1e-3 and ns["max_rcm"] < 1e-3
    lin, sat = out["linear"], out["tanh"]
    # 5 N: both designs alike; 10 N: the saturating springs give way more at the RCM
    assert abs(float(sat["max_rcm"][0] - lin["max_rcm"][0])) < 0.1 * float(lin["max_rcm"][0])
    assert float(sat["max_rcm"][1]) > 1.1 * float(lin["max_rcm"][1])
    # the tip error stays small in every case
    assert float(torch.cat((lin["max_tip"], sat["max_tip"])).max()) < 5e-3
