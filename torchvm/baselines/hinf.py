"""True H-infinity norm of the linear PD cart closed loop (a python-control system), and its minimiser.

State ``x = (q, q')``, input ``w = (w1, w2, w3)`` with ``n_q = a1 w1``, ``n_q' = a2 w2``, ``d = a3 w3``,
output ``y = (c1 q, c2 u)``, ``u = -k (q + n_q) - b (q' + n_q')``, ``m q'' = u + d``:

    A = [[0, 1], [-k/m, -b/m]]           B = [[0, 0, 0], [-a1 k/m, -a2 b/m, a3/m]]
    C = [[c1, 0], [-c2 k, -c2 b]]        D = [[0, 0, 0], [-c2 a1 k, -c2 a2 b, 0]]
"""

from __future__ import annotations

from collections.abc import Sequence

import control
import numpy as np
from scipy.optimize import minimize, minimize_scalar

__all__ = ["pd_cart_state_space", "hinf_norm", "pd_cart_hinf", "pd_cart_hinf_optimum", "pd_cart_hinf_landscape"]

#: Paper weights: ``W_w`` diagonal on ``(n_q, n_q', d)`` and ``W_y`` diagonal on ``(q, u)``.
INPUT_WEIGHTS = (0.01, 0.1, 5.0)
OUTPUT_WEIGHTS = (100.0, 1.0)


def pd_cart_state_space(
    k: float,
    b: float,
    mass: float = 1.0,
    input_weights: Sequence[float] = INPUT_WEIGHTS,
    output_weights: Sequence[float] = OUTPUT_WEIGHTS,
) -> control.StateSpace:
    """The closed loop ``w -> y`` for gains ``k`` [N/m], ``b`` [N s/m] (2 states, 3 inputs, 2 outputs)."""
    if not (k > 0 and b > 0 and mass > 0):
        raise ValueError(f"pd_cart_state_space: k, b and mass must be > 0, got k={k}, b={b}, mass={mass}")
    a1, a2, a3 = input_weights
    c1, c2 = output_weights
    m = mass
    A = [[0.0, 1.0], [-k / m, -b / m]]
    B = [[0.0, 0.0, 0.0], [-a1 * k / m, -a2 * b / m, a3 / m]]
    C = [[c1, 0.0], [-c2 * k, -c2 * b]]
    D = [[0.0, 0.0, 0.0], [-c2 * a1 * k, -c2 * a2 * b, 0.0]]
    return control.ss(A, B, C, D)


def _sigma_max(abcd: tuple[np.ndarray, ...], omega: np.ndarray) -> np.ndarray:
    """Largest singular value of ``G(j omega) = C (j omega I - A)^-1 B + D`` for each frequency,
    shape ``omega.shape`` (one batched solve; the tests check it against python-control's
    frequency response)."""
    A, B, C, D = abcd
    omega = np.atleast_1d(omega)
    M = 1j * omega[:, None, None] * np.eye(A.shape[0]) - A
    G = C @ np.linalg.solve(M, np.broadcast_to(B, (len(omega), *B.shape))) + D  # (K, n_y, n_w)
    return np.linalg.svd(G, compute_uv=False)[:, 0]


def hinf_norm(sys: control.StateSpace, grid: int = 600) -> float:
    """H-infinity norm ``sup_omega sigma_max(G(j omega))`` of a stable continuous-time system.

    The frequency response is evaluated on a log grid spanning the poles, together with
    ``omega = 0`` and ``omega = inf`` (``||D||``); the best grid point is refined by bounded scalar
    maximisation in ``ln omega``.

    python-control's own ``system_norm(p=inf)`` (Hamiltonian bisection, no slycot) is not used:
    it needs a square ``D`` and, for the PD cart near its optimum, where the gain curve is flat
    and ``gamma`` is close to ``||D||``, its Hamiltonian is ill-conditioned and it returns
    values below the DC gain.

    Returns:
        The norm, or ``inf`` if ``A`` has an eigenvalue with non-negative real part.
    """
    abcd = tuple(np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    A, D = abcd[0], abcd[3]
    poles = np.linalg.eigvals(A)
    if np.any(poles.real >= 0):
        return float("inf")
    mags = np.abs(poles)
    lo, hi = 1e-4 * mags.min(), 1e4 * mags.max()
    omega = np.geomspace(lo, hi, grid)
    sig = _sigma_max(abcd, omega)
    i = int(np.argmax(sig))
    best = max(float(sig[i]), float(_sigma_max(abcd, np.array([0.0]))[0]), float(np.linalg.norm(D, 2)))
    a, b = np.log(omega[max(i - 1, 0)]), np.log(omega[min(i + 1, grid - 1)])
    res = minimize_scalar(
        lambda lw: -float(_sigma_max(abcd, np.array([np.exp(lw)]))[0]),
        bounds=(a, b),
        method="bounded",
        options={"xatol": 1e-12},
    )
    return max(best, -float(res.fun))


def pd_cart_hinf(k: float, b: float, mass: float = 1.0) -> float:
    """True H-infinity norm (the L2 gain) of the PD cart closed loop."""
    return hinf_norm(pd_cart_state_space(k, b, mass))


def pd_cart_hinf_optimum(
    mass: float = 1.0, starts: Sequence[tuple[float, float]] = ((237.68, 50.0), (100.0, 20.0), (500.0, 100.0))
) -> tuple[float, float, float]:
    """Minimiser of the true H-infinity norm over ``(k, b) > 0``: returns ``(norm, k, b)``.

    Nelder-Mead in ``(ln k, ln b)`` from several starts (the norm is non-smooth at the optimum).
    """
    best = None
    for k0, b0 in starts:
        res = minimize(
            lambda p: pd_cart_hinf(float(np.exp(p[0])), float(np.exp(p[1])), mass),
            np.log([k0, b0]),
            method="Nelder-Mead",
            options={"xatol": 1e-9, "fatol": 1e-12, "maxiter": 4000},
        )
        if best is None or res.fun < best.fun:
            best = res
    k, b = np.exp(best.x)
    return float(best.fun), float(k), float(b)


def pd_cart_hinf_landscape(ks: Sequence[float], bs: Sequence[float], mass: float = 1.0) -> np.ndarray:
    """True H-infinity norm on a grid, shape ``(len(ks), len(bs))``."""
    return np.array([[pd_cart_hinf(float(k), float(b), mass) for b in bs] for k in ks])
