"""Tests of torchvm.components: positive parameters, springs, dampers, inerters (float64)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.func import functional_call

from torchvm.components import (
    DAMPING_SCALE,
    Damper,
    EndStopDamper,
    EndStopSpring,
    Inerter,
    LinearDamper,
    LinearInerter,
    LinearSpring,
    LocalisedDamper,
    PositiveParameter,
    PowerSpring,
    Spring,
    TanhDamper,
    TanhSpring,
    log_cosh,
    log_cosh_sqrt,
    positive,
    tanh_ratio,
)

D64 = torch.float64
FAST = settings(max_examples=60, deadline=None)


def t(x) -> torch.Tensor:
    return torch.as_tensor(x, dtype=D64)


def springs() -> dict[str, Spring]:
    return {
        "linear": LinearSpring(3.0),
        "linear_axes": LinearSpring([1.0, 20.0, 300.0]),
        "tanh": TanhSpring(1000.0, 20.0),
        "tanh_soft": TanhSpring(0.5, 3.0),
        "power_1.5": PowerSpring(2.0, 1.5),
        "power_2": PowerSpring(0.7, 2),
        "power_3": PowerSpring(1.3, 3.0),
        "end_stop": EndStopSpring([-0.1, -1.0, -0.5], [0.2, 0.3, 1.0], [40.0, 3.0, 500.0]),
    }


def dampers() -> dict[str, Damper]:
    return {
        "linear": LinearDamper(30.0),
        "linear_axes": LinearDamper([0.1, 2.0, 30.0]),
        "tanh": TanhDamper(30.0, 5.0),
        "localised": LocalisedDamper(10.0, lambda z: torch.exp(-(z * z).sum(-1))),
        "localised_axes": LocalisedDamper([1.0, 2.0, 3.0], lambda z: torch.sigmoid(z[..., 0])),
        "end_stop": EndStopDamper([-0.2, -0.1, -0.25], [0.05, 0.5, 0.5], 0.1, [4.0, 0.5, 20.0]),
    }


def sample_z(seed: int = 0) -> torch.Tensor:
    """(n, 3): exact zero, tiny, around the series threshold, moderate and large displacements."""
    g = torch.Generator().manual_seed(seed)
    dirs = torch.nn.functional.normalize(torch.randn(12, 3, generator=g, dtype=D64), dim=-1)
    radii = t([0.0, 1e-300, 1e-12, 1e-6, 1e-5, 3e-5, 1e-3, 0.05, 0.7, 3.0, 1e3, 1e6])
    z = dirs * radii[:, None]
    return torch.cat([z, torch.randn(8, 3, generator=g, dtype=D64), t([[1e-4, 0.0, 0.0], [0.0, -2.0, 0.0]])])


# ---------------------------------------------------------------- positive parameters


def test_positive_parameter_basics():
    p = PositiveParameter(1000.0, unit="N/m", name="stiffness")
    assert isinstance(p.theta, torch.nn.Parameter) and p.theta.dtype == D64
    assert torch.allclose(p.theta, t(math.log(1000.0)))
    assert torch.allclose(p.value, t(1000.0), rtol=1e-15)
    assert "scale" in dict(p.named_buffers()) and "theta" in dict(p.named_parameters())
    assert "1000" in repr(p) and "N/m" in repr(p) and "stiffness" in repr(p)
    c = PositiveParameter(30.0, scale=DAMPING_SCALE, unit="N s/m", name="damping")
    assert torch.allclose(c.theta, t(math.log(3000.0)))  # paper: c = exp(theta)/100
    assert torch.allclose(positive(c.theta, c.scale), t(30.0))
    axes = PositiveParameter([1.0, 2.0, 3.0])
    assert axes.per_axis and axes.value.shape == (3,) and axes.value.dtype == D64
    f32 = PositiveParameter(torch.tensor([2.0, 4.0], dtype=torch.float32))
    assert f32.theta.dtype == torch.float32 and f32.scale.dtype == torch.float32
    assert PositiveParameter(torch.tensor(3)).theta.dtype == D64
    assert p.to(torch.float32).value.dtype == torch.float32


def test_positive_parameter_from_theta_and_grad():
    th = t([6.91, 8.02])
    p = PositiveParameter.from_theta(th, scale=0.01, unit="N s/m", name="damping")
    assert torch.equal(p.theta.detach(), th)
    assert torch.allclose(p.value, 0.01 * torch.exp(th))
    (g,) = torch.autograd.grad(p.value.sum(), p.theta)
    assert torch.allclose(g, p.value.detach())
    with pytest.raises(ValueError, match="theta must be finite"):
        PositiveParameter.from_theta(float("nan"), name="k")
    with pytest.raises(ValueError, match="positive and finite"):
        PositiveParameter.from_theta(1e6, name="k")  # exp overflows


def test_theta_of_a_value_is_the_inverse_of_the_positive_map():
    p = PositiveParameter(30.0, scale=0.01, unit="N s/m", name="damping")
    theta = p.theta_of(12.5)
    assert theta.dtype == p.theta.dtype and float(0.01 * torch.exp(theta)) == pytest.approx(12.5, rel=1e-15)
    with pytest.raises(ValueError, match="'damping'.*-1.0"):
        p.theta_of(-1.0)


@pytest.mark.parametrize(
    "value, bad",
    [(0.0, "0.0"), (-1.0, "-1.0"), (float("nan"), "nan"), (float("inf"), "inf"), ([1.0, -2.0], "-2.0")],
)
def test_positive_parameter_rejects_bad_values(value, bad):
    with pytest.raises(ValueError, match="'stiffness'") as err:
        PositiveParameter(value, unit="N/m", name="stiffness")
    assert bad in str(err.value) and "N/m" in str(err.value)


def test_positive_parameter_rejects_bad_shape_scale_type():
    with pytest.raises(ValueError, match="shape"):
        PositiveParameter([[1.0, 2.0]], name="k")
    with pytest.raises(ValueError, match="scale"):
        PositiveParameter(1.0, scale=0.0, name="k")
    with pytest.raises(TypeError, match="bool"):
        PositiveParameter(True, name="k")
    with pytest.raises(ValueError, match="'stiffness'"):
        LinearSpring(-5.0)
    with pytest.raises(ValueError, match="'damping'"):
        TanhDamper(float("nan"), 1.0)
    with pytest.raises(ValueError, match="'saturation'"):
        TanhSpring(1.0, 0.0)
    with pytest.raises(ValueError, match="'inertance'"):
        LinearInerter(float("inf"))


def test_per_axis_size_mismatch():
    for element, call in [
        (LinearSpring([1.0, 2.0, 3.0]), lambda e: e.force(torch.zeros(4, 2, dtype=D64))),
        (LinearSpring([1.0, 2.0, 3.0]), lambda e: e.energy(torch.zeros(2, dtype=D64))),
        (LinearDamper([1.0, 2.0, 3.0]), lambda e: e.force(torch.zeros(2, dtype=D64), torch.zeros(2, dtype=D64))),
        (LinearInerter([1.0, 2.0, 3.0]), lambda e: e.force(torch.zeros(2, dtype=D64))),
    ]:
        with pytest.raises(ValueError, match="3 per-axis values.*d=2"):
            call(element)
    with pytest.raises(ValueError, match=r"\(5, 3\) and \(5, 2\)"):
        LinearDamper(1.0).force(torch.zeros(5, 3, dtype=D64), torch.zeros(5, 2, dtype=D64))


def test_isotropic_elements_reject_per_axis():
    with pytest.raises(ValueError, match="TanhSpring.*'stiffness'.*scalar"):
        TanhSpring([1.0, 2.0], 1.0)
    with pytest.raises(ValueError, match="TanhDamper.*'saturation'.*scalar"):
        TanhDamper(1.0, [1.0, 2.0])
    with pytest.raises(ValueError, match="PowerSpring.*scalar"):
        PowerSpring([1.0, 2.0], 2.0)


@pytest.mark.parametrize("p", [1.0, 0.5, -2.0, float("nan"), float("inf")])
def test_power_spring_rejects_bad_exponent(p):
    with pytest.raises(ValueError, match=f"p must be finite and > 1, got p={p!r}"):
        PowerSpring(1.0, p)


def test_power_spring_rejects_non_float_exponent():
    with pytest.raises(TypeError, match="python float"):
        PowerSpring(1.0, torch.tensor(2.0))
    with pytest.raises(TypeError, match="python float"):
        PowerSpring(1.0, True)


def test_dispatch_and_physical_parameters():
    shared = PositiveParameter(50.0, name="k_shared")
    s = TanhSpring(shared, 4.0)
    assert s.stiffness is shared
    assert set(s.parameters_physical()) == {"stiffness", "saturation"}
    assert set(PowerSpring(1.0, 2.0).parameters_physical()) == {"stiffness"}
    assert set(LocalisedDamper(1.0, lambda z: z[..., 0] * 0).parameters_physical()) == {"damping"}
    assert set(TanhDamper(1.0, 2.0).parameters_physical()) == {"damping", "saturation"}
    assert set(LinearInerter(2.0).parameters_physical()) == {"inertance"}
    assert all(isinstance(e, Spring) for e in springs().values())
    assert all(isinstance(e, Damper) for e in dampers().values())
    assert isinstance(LinearInerter(1.0), Inerter)
    assert LinearDamper(2.0).damping.scale.item() == DAMPING_SCALE
    assert abs(LinearDamper(2.0).damping.value.item() - 2.0) < 1e-14


# ---------------------------------------------------------------- springs


@pytest.mark.parametrize("name", list(springs()))
def test_spring_force_is_energy_gradient(name):
    spring = springs()[name]
    z = sample_z().requires_grad_(True)
    (grad,) = torch.autograd.grad(spring.energy(z).sum(), z)
    force = spring.force(z)
    assert force.shape == z.shape and spring.energy(z).shape == z.shape[:-1]
    assert torch.isfinite(force).all() and torch.isfinite(grad).all()
    torch.testing.assert_close(force, grad, rtol=1e-10, atol=1e-300)
    assert (spring.energy(z) >= 0).all() and spring.energy(torch.zeros(3, dtype=D64)) == 0


@pytest.mark.parametrize("name", list(springs()))
def test_spring_nan_free_at_zero(name):
    spring = springs()[name]
    z = torch.zeros(2, 3, dtype=D64, requires_grad=True)
    thetas = [p.theta for p in spring.parameters_physical().values()]
    energy = spring.energy(z)
    (dV,) = torch.autograd.grad(energy.sum(), z, create_graph=True)
    hessian = torch.stack([torch.autograd.grad(dV[:, i].sum(), z, retain_graph=True)[0] for i in range(3)], -2)
    force = spring.force(z)
    jac = torch.stack([torch.autograd.grad(force[:, i].sum(), z, create_graph=True)[0] for i in range(3)], -2)
    (djac,) = torch.autograd.grad(jac.sum(), z, retain_graph=True, allow_unused=True, materialize_grads=True)
    d_theta_V = torch.autograd.grad(energy.sum(), thetas, retain_graph=True)
    d_theta_F = torch.autograd.grad(force.sum(), thetas, allow_unused=True)
    for x in [energy, dV, hessian, force, jac, djac, *d_theta_V, *[g for g in d_theta_F if g is not None]]:
        assert torch.isfinite(x).all(), name
    assert (force == 0).all() and (energy == 0).all()
    torch.testing.assert_close(hessian, jac)
    if isinstance(spring, (LinearSpring, TanhSpring)):  # stiffness at the origin is K
        k = spring.stiffness.value.detach()
        torch.testing.assert_close(jac[0], torch.diag(k * torch.ones(3, dtype=D64)))
    else:
        assert (jac == 0).all()


def test_tanh_spring_closed_form():
    k, sigma = 1000.0, 20.0
    s = TanhSpring(k, sigma)
    e = torch.nn.functional.normalize(t([1.0, -2.0, 0.5]), dim=0)
    for a in [1e-4, 0.3, 1.0, 5.0, 40.0, 1e4]:  # a = k|z|/sigma
        z = e * a * sigma / k
        log_cosh_a = math.log1p(2 * math.sinh(a / 2) ** 2) if a < 700 else a - math.log(2.0)
        assert math.isclose(s.energy(z).item(), sigma**2 / k * log_cosh_a, rel_tol=1e-13)
        torch.testing.assert_close(s.force(z), sigma * math.tanh(a) * e, rtol=1e-13, atol=0)
    # huge argument: no overflow, V ~ sigma |z| - sigma^2/k ln 2
    z = e * 1e6
    assert math.isclose(s.energy(z).item(), sigma * 1e6 - sigma**2 / k * math.log(2.0), rel_tol=1e-15)
    torch.testing.assert_close(s.force(z), sigma * e)


def test_tanh_spring_small_z_is_linear_spring():
    tanh, lin = TanhSpring(800.0, 15.0), LinearSpring(800.0)
    gen = torch.Generator().manual_seed(1)
    dirs = torch.nn.functional.normalize(torch.randn(3, 3, generator=gen, dtype=D64), dim=-1)
    z = torch.cat([dirs * r for r in [1e-12, 1e-9, 1e-7]])  # k|z|/sigma <= 5e-6: relative gap (k|z|/sigma)^2/3
    torch.testing.assert_close(tanh.force(z), lin.force(z), rtol=1e-10, atol=0)
    torch.testing.assert_close(tanh.energy(z), lin.energy(z), rtol=1e-10, atol=0)


def test_power_and_linear_spring_closed_form():
    z = t([[1.0, 1.0, 0.0], [0.0, -3.0, 4.0]])
    r2 = (z * z).sum(-1)
    s = PowerSpring(2.0, 1.5)
    torch.testing.assert_close(s.energy(z), 2.0 * r2**1.5 / 3.0)
    torch.testing.assert_close(s.force(z), 2.0 * r2[:, None] ** 0.5 * z)
    torch.testing.assert_close(PowerSpring(1.0, 2.0).energy(z), r2**2 / 4)
    lin = LinearSpring([1.0, 2.0, 3.0])
    torch.testing.assert_close(lin.energy(z), t([0.5 * 1 + 0.5 * 2, 0.5 * 2 * 9 + 0.5 * 3 * 16]))
    torch.testing.assert_close(lin.force(z), z * t([1.0, 2.0, 3.0]))


def test_batch_shapes_and_dtype_follow_input():
    z = torch.randn(4, 5, 3, dtype=torch.float32)
    for element in springs().values():
        assert element.force(z).shape == (4, 5, 3) and element.force(z).dtype == torch.float32
        assert element.energy(z).shape == (4, 5) and element.energy(z).dtype == torch.float32
    for element in dampers().values():
        assert element.force(z, z).shape == (4, 5, 3) and element.power(z, z).shape == (4, 5)
        assert element.power(z, z).dtype == torch.float32


class _Call(torch.nn.Module):
    """Module whose forward is ``module.method`` (functional_call only substitutes into forward)."""

    def __init__(self, module: torch.nn.Module, method: str):
        super().__init__()
        self.module, self.method = module, method

    def forward(self, *x):
        return getattr(self.module, self.method)(*x)


def _functional(module: torch.nn.Module, method: str):
    """f(*inputs, *thetas) = module.method(*inputs) with the thetas substituted (for gradcheck)."""
    wrapper = _Call(module, method)
    names = [f"module.{n}.theta" for n in module.parameters_physical()]

    def f(*args):
        n_in = len(args) - len(names)
        return functional_call(wrapper, dict(zip(names, args[n_in:])), args[:n_in])

    return f


def _thetas(module) -> list[torch.Tensor]:
    return [p.theta.detach().clone().requires_grad_(True) for p in module.parameters_physical().values()]


@pytest.mark.parametrize("name", list(springs()))
def test_spring_gradcheck(name):
    spring = springs()[name]
    for method in ["force", "energy"]:
        f = _functional(spring, method)
        for z0 in [t([[0.3, -0.2, 0.1], [1.5, 0.4, -2.0]]), t([[1e-5, -2e-5, 3e-6]])]:
            z = z0.clone().requires_grad_(True)
            assert torch.autograd.gradcheck(f, (z, *_thetas(spring)))
    f = _functional(spring, "energy")
    assert torch.autograd.gradgradcheck(f, (t([[0.3, -0.2, 0.1]]).requires_grad_(True), *_thetas(spring)))


@given(
    z=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=3, max_size=3),
    k=st.floats(1e-3, 1e5),
    sigma=st.floats(1e-3, 1e4),
    scale=st.sampled_from([1.0, 1e-8, 1e-3]),
)
@FAST
def test_tanh_elements_bounded_by_saturation(z, k, sigma, scale):
    x = t(z) * scale
    bound = sigma * (1 + 1e-12)  # |F| < sigma mathematically; allow rounding
    assert torch.linalg.vector_norm(TanhSpring(k, sigma).force(x)) <= bound
    damper = TanhDamper(k, sigma)
    assert torch.linalg.vector_norm(damper.force(torch.zeros(3, dtype=D64), x)) <= bound
    assert damper.power(x, x) >= 0


# ---------------------------------------------------------------- dampers


@given(
    z=st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=3, max_size=3),
    zd=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=3, max_size=3),
)
@FAST
def test_damper_power_nonnegative(z, zd):
    z, zd = t(z), t(zd)
    for name, damper in dampers().items():
        power = damper.power(z, zd)
        assert power.shape == () and power >= 0, name
        assert torch.isfinite(power), name


@pytest.mark.parametrize("name", list(dampers()))
def test_damper_nan_free_at_zero_velocity(name):
    damper = dampers()[name]
    z = t([[0.2, -0.1, 0.4], [0.0, 0.0, 0.0]]).requires_grad_(True)
    zd = torch.zeros(2, 3, dtype=D64, requires_grad=True)
    thetas = [p.theta for p in damper.parameters_physical().values()]
    force, power = damper.force(z, zd), damper.power(z, zd)
    jac = torch.stack([torch.autograd.grad(force[:, i].sum(), zd, create_graph=True)[0] for i in range(3)], -2)
    (djac,) = torch.autograd.grad(jac.sum(), zd, retain_graph=True, allow_unused=True, materialize_grads=True)
    grads = torch.autograd.grad(power.sum(), [z, zd, *thetas], create_graph=True, allow_unused=True)
    grads_f = torch.autograd.grad(force.sum(), [z, *thetas], allow_unused=True)
    for x in [force, power, jac, djac, *grads, *grads_f]:
        assert x is None or torch.isfinite(x).all(), name
    assert (force == 0).all() and (power == 0).all()


@pytest.mark.parametrize("name", list(dampers()))
def test_damper_gradcheck(name):
    damper = dampers()[name]
    f = _functional(damper, "force")
    for zd0 in [t([[0.3, -0.2, 0.1], [1.5, 0.4, -2.0]]), t([[1e-5, -2e-5, 3e-6]])]:
        z = t([[0.1, 0.2, -0.3]]).expand_as(zd0).clone().requires_grad_(True)
        zd = zd0.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(f, (z, zd, *_thetas(damper)))


def test_damper_closed_forms():
    z = t([[0.0, 1.0, 2.0], [3.0, 0.0, 0.0]])
    zd = t([[0.5, -1.0, 2.0], [0.0, 0.0, -4.0]])
    speed = torch.linalg.vector_norm(zd, dim=-1)
    c, sigma = 30.0, 5.0
    tanh = TanhDamper(c, sigma)
    torch.testing.assert_close(tanh.power(z, zd), sigma * torch.tanh(c * speed / sigma) * speed)
    torch.testing.assert_close(tanh.force(z, zd), sigma * torch.tanh(c * speed / sigma)[:, None] * zd / speed[:, None])
    torch.testing.assert_close(LinearDamper([1.0, 2.0, 3.0]).force(z, zd), zd * t([1.0, 2.0, 3.0]))
    mu = lambda x: (x[..., 0] < 1.0).to(x.dtype)  # noqa: E731 (active only where z_0 < 1)
    loc = LocalisedDamper(c, mu)
    torch.testing.assert_close(loc.force(z, zd), t([[c], [0.0]]) * zd)
    small = t([[1e-7, 0.0, -2e-7]])
    torch.testing.assert_close(tanh.force(small, small), c * small, rtol=1e-12, atol=0)


def test_localised_damper_checks_mu():
    z, zd = torch.zeros(4, 3, dtype=D64), torch.ones(4, 3, dtype=D64)
    for value, match in [(1.5, r"\[0, 1\].*1\.5"), (-0.1, r"\[0, 1\].*-0\.1"), (float("nan"), "NaN: True")]:
        damper = LocalisedDamper(1.0, lambda x, v=value: torch.full(x.shape[:-1], v, dtype=x.dtype))
        with pytest.raises(ValueError, match=match):
            damper.force(z, zd)
        with pytest.raises(ValueError, match="mu"):
            damper.power(z, zd)
    with pytest.raises(ValueError, match=r"shape \(4,\), got \(4, 3\)"):
        LocalisedDamper(1.0, lambda x: torch.zeros_like(x)).force(z, zd)
    with pytest.raises(TypeError, match="callable"):
        LocalisedDamper(1.0, 0.5)
    edges = LocalisedDamper(1.0, lambda x: torch.tensor([0.0, 1.0, 0.0, 1.0], dtype=x.dtype))
    torch.testing.assert_close(edges.power(z, zd), t([0.0, 3.0, 0.0, 3.0]))


def test_localised_damper_module_mu_is_registered():
    class Bump(torch.nn.Module):
        def forward(self, x):
            return torch.exp(-(x * x).sum(-1))

    damper = LocalisedDamper(1.0, Bump())
    assert isinstance(damper.mu, torch.nn.Module) and "mu" in dict(damper.named_children())
    assert set(damper.parameters_physical()) == {"damping"}


# ---------------------------------------------------------------- inerters


def test_linear_inerter():
    m = LinearInerter([2.0, 3.0])
    zd = t([[1.0, -2.0], [0.5, 0.0]]).requires_grad_(True)
    torch.testing.assert_close(m.force(zd), zd * t([2.0, 3.0]))
    torch.testing.assert_close(m.energy(zd), t([0.5 * 2 + 0.5 * 3 * 4, 0.5 * 2 * 0.25]))
    (momentum,) = torch.autograd.grad(m.energy(zd).sum(), zd)
    torch.testing.assert_close(momentum, m.force(zd.detach()))
    f = _functional(m, "force")
    assert torch.autograd.gradcheck(f, (zd, *_thetas(m)))
    assert LinearInerter(4.0).energy(t([1.0, 1.0, 1.0])).item() == 6.0


# ---------------------------------------------------------------- numerical helpers


def test_series_helpers_match_direct_formulas_across_threshold():
    u = t([1e-12, 1e-6, 5e-4, 7.3e-4, 7.5e-4, 1e-3, 0.1, 2.0, 30.0])
    s = torch.sqrt(u)
    torch.testing.assert_close(tanh_ratio(u), t([math.tanh(v) / v for v in s.tolist()]), rtol=1e-15, atol=0)
    ref = t([math.log1p(2 * math.sinh(v / 2) ** 2) for v in s.tolist()])
    torch.testing.assert_close(log_cosh_sqrt(u), ref, rtol=1e-14, atol=0)
    assert tanh_ratio(t(0.0)) == 1 and log_cosh_sqrt(t(0.0)) == 0
    # derivative continuity: d/du ln cosh(sqrt u) = tanh_ratio(u) / 2
    uu = u.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(log_cosh_sqrt(uu).sum(), uu)
    torch.testing.assert_close(g, tanh_ratio(u) / 2, rtol=1e-10, atol=0)
    # second-order continuity at the series switch (u* = eps**0.2 ~ 7.4e-4): g'(u) from its Taylor series
    uu = t([7.3e-4, 7.5e-4]).requires_grad_(True)
    (dg,) = torch.autograd.grad(tanh_ratio(uu).sum(), uu)
    x = uu.detach()
    ref = -1.0 / 3 + 4.0 / 15 * x - 51.0 / 315 * x**2 + 248.0 / 2835 * x**3
    torch.testing.assert_close(dg, ref, rtol=1e-11, atol=0)


def test_log_cosh_large_arguments():
    x = t([-1e300, -800.0, -1.0, -1e-9, 0.0, 0.5, 1.0, 20.0, 710.0, 1e5, 1e300])
    y = log_cosh(x)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y[[1, 8, 9]], t([800.0, 710.0, 1e5]) - math.log(2.0), rtol=1e-15, atol=0)
    torch.testing.assert_close(y[[2, 5, 6, 7]], t([math.log(math.cosh(v)) for v in [-1.0, 0.5, 1.0, 20.0]]))
    assert y[4] == 0 and math.isclose(y[3].item(), 0.5e-18, rel_tol=1e-12)
    x32 = torch.tensor([100.0, 1e30], dtype=torch.float32, requires_grad=True)
    y32 = log_cosh(x32)
    (g32,) = torch.autograd.grad(y32.sum(), x32)
    assert torch.isfinite(y32).all() and torch.equal(g32, torch.ones(2))


# ---------------------------------------------------------------- end stops


@given(
    z=st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=3, max_size=3),
    zd=st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=3, max_size=3),
    k=st.floats(1e-2, 1e4),
    c=st.floats(1e-2, 1e3),
)
@FAST
def test_end_stop_is_one_sided_and_passive(z, zd, k, c):
    lower, upper = t([-1.0, -0.5, 0.0]), t([1.0, 0.25, 2.0])
    spring, damper = EndStopSpring(lower, upper, k), EndStopDamper(lower, upper, 0.2, c)
    z, zd = t(z), t(zd)
    inside = (z >= lower) & (z <= upper)
    above, below = (z - upper).clamp(min=0), (lower - z).clamp(min=0)
    F, V = spring.force(z), spring.energy(z)
    torch.testing.assert_close(F, k * (above - below), rtol=1e-12, atol=0)
    torch.testing.assert_close(V, 0.5 * k * (above**2 + below**2).sum(), rtol=1e-12, atol=0)
    assert (F[inside] == 0).all() and V >= 0 and (F * (z - z.clamp(lower, upper)) >= 0).all()  # pushes back in
    w = torch.minimum((above + below) / 0.2, torch.ones(3, dtype=D64))
    # atol: the products' order differs, so a subnormal ż (5e-324) may round to 0 on one side only
    torch.testing.assert_close(damper.force(z, zd), c * w * zd, rtol=1e-12, atol=1e-300)
    assert (damper.force(z, zd)[inside] == 0).all() and damper.power(z, zd) >= 0


def test_end_stop_is_continuous_at_the_boundary_and_reaches_full_damping_at_the_ramp():
    spring, damper = EndStopSpring([-1.0], [1.0], 50.0), EndStopDamper([-1.0], [1.0], 0.1, 3.0)
    for edge, side in ((1.0, 1.0), (-1.0, -1.0)):
        eps = 1e-9 * side
        assert abs(spring.force(t([edge + eps])).item()) < 1e-6 and spring.force(t([edge - eps])).item() == 0
        assert abs(damper.force(t([edge + eps]), t([1.0])).item()) < 1e-6
        torch.testing.assert_close(damper.force(t([edge + 0.1 * side]), t([2.0])), t([6.0]))
        torch.testing.assert_close(damper.force(t([edge + 0.5 * side]), t([2.0])), t([6.0]))  # saturated beyond


def test_end_stops_on_the_panda_and_their_errors():
    from torchvm.controller import end_stops
    from torchvm.rigid import load_robot

    panda = load_robot("panda")
    stops = end_stops(panda, 0.2, 30.0, 2.0)
    (coord, spring), (coord_d, damper) = stops["end_stop_spring"], stops["end_stop_damper"]
    assert coord is coord_d and coord.joints == list(range(7))
    torch.testing.assert_close(spring.lower, panda.lower.double() + 0.2)
    torch.testing.assert_close(damper.upper, panda.upper.double() - 0.2)
    wrist = end_stops(panda, 0.1, 30.0, 2.0, joints=["joint5", "joint7"], name="wrist")
    torch.testing.assert_close(wrist["wrist_spring"][1].upper, panda.upper.double()[[4, 6]] - 0.1)
    with pytest.raises(ValueError, match="joint .joint4. has limits .* more than 2 margin"):
        end_stops(panda, 1.6, 30.0, 2.0)
    with pytest.raises(ValueError, match="margin must be a finite number > 0"):
        end_stops(panda, -0.1, 30.0, 2.0)
    with pytest.raises(ValueError, match="has no joint 'elbow'"):
        end_stops(panda, 0.1, 30.0, 2.0, joints=["elbow"])
    with pytest.raises(ValueError, match="lower < upper"):
        EndStopSpring([0.0, 1.0], [1.0, 0.5], 1.0)
    with pytest.raises(ValueError, match=r"z must have shape \(\.\.\., 2\)"):
        EndStopSpring([0.0, 0.0], [1.0, 1.0], 1.0).force(t([0.5, 0.5, 0.5]))
