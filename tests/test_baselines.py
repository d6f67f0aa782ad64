import numpy as np
import pytest

from torchvm.baselines import hinf_norm, pd_cart_hinf, pd_cart_hinf_landscape, pd_cart_hinf_optimum, pd_cart_state_space


def sweep_norm(k, b):
    """Dense frequency sweep of sigma_max(G(j w)) including w = 0 and w = inf."""
    sys = pd_cart_state_space(k, b)
    w = np.concatenate([[0.0], np.geomspace(1e-3, 1e6, 20001)])
    G = np.moveaxis(np.asarray(sys(1j * w)), -1, 0)
    return max(np.linalg.svd(G, compute_uv=False)[:, 0].max(), np.linalg.norm(np.asarray(sys.D), 2))


@pytest.mark.parametrize(("k", "b"), [(237.68, 50.0), (232.8, 50.24), (100.0, 5.0), (50.0, 5.0), (10.0, 300.0)])
def test_norm_matches_dense_sweep(k, b):
    ours, sweep = pd_cart_hinf(k, b), sweep_norm(k, b)
    assert sweep - 1e-9 <= ours <= sweep * (1 + 1e-6)  # refined peak: never below the sweep


def test_limits_of_the_gain_curve():
    k, b = 240.0, 50.0
    n = pd_cart_hinf(k, b)
    dc = np.linalg.svd(np.array([[-1.0, -10 * b / k, 500 / k], [0.0, 0.0, -5.0]]), compute_uv=False)[0]
    feedthrough = np.hypot(0.01 * k, 0.1 * b)  # ||D||
    assert n >= dc - 1e-12 and n >= feedthrough - 1e-12


def test_agrees_with_python_control_bisection_where_well_conditioned():
    import control

    sys = pd_cart_state_space(100.0, 5.0)  # resonant peak well above ||D||
    square = control.ss(sys.A, np.hstack([sys.B]), np.vstack([sys.C, np.zeros((1, 2))]), np.vstack([sys.D, np.zeros((1, 3))]))
    assert hinf_norm(sys) == pytest.approx(control.system_norm(square, p="inf", tol=1e-10), rel=1e-6)


def test_unstable_is_infinite():
    import control

    assert hinf_norm(control.ss([[1.0]], [[1.0]], [[1.0]], [[0.0]])) == float("inf")


def test_optimum_near_paper_table_one():
    cost, k, b = pd_cart_hinf_optimum(starts=((237.68, 50.0),))
    # paper Table I: 5.5362 at k = 237.68, b = 50.0 (that value is ||D|| there; the sup over
    # frequencies at the paper's point is 5.5509, see the mid-frequency peak)
    assert cost == pytest.approx(5.5368, abs=2e-4)
    assert k == pytest.approx(232.8, rel=2e-3) and b == pytest.approx(50.24, rel=2e-3)
    assert cost <= pd_cart_hinf(237.68, 50.0)
    assert pd_cart_hinf(237.68, 50.0) == pytest.approx(5.5509, abs=1e-4)
    grid = pd_cart_hinf_landscape(np.geomspace(0.9 * k, 1.1 * k, 3), np.geomspace(0.9 * b, 1.1 * b, 3))
    assert grid.min() >= cost - 1e-9
