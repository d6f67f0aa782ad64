"""The fast path on systems users write themselves (tests/user_systems.py, and random ones drawn
from the op table): never silently wrong — a changed setting is traced again, NaN guards and
divisions by zero behave as in eager PyTorch, a float32 system says why it runs eagerly — and
fast equals eager on values, gradients, non-finite patterns and divergence."""

from dataclasses import replace

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import Tensor, nn

import torchvm.fast.rollout as fast_rollout
from torchvm import Integrator, Metric
from torchvm.components import STIFFNESS_SCALE, PositiveParameter
from torchvm.fast.kernel import Kernel
from torchvm.rollout import DivergenceError, final_state, rollout_costs
from torchvm.signals import Sines, sine_bank
from user_systems import MLPCart, Oscillator

L2 = Metric()
INTEG = Integrator(dt=5e-3, horizon=0.4)


def costs(system, signals, integrator, fast=True):
    return rollout_costs(system, signals, L2, replace(integrator, fast=fast)).detach()


def signals(n=3, seed=0):
    return sine_bank(n, 1, 0.5, 20.0, torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("mutation", ["list attribute", "tensor attribute replaced", "tensor attribute in place",
                                      "nested module setting"])
def test_a_setting_changed_after_a_first_rollout_is_traced_again(mutation):
    """The kernel is keyed on everything the traced code reads, not only on buffers and scalar
    settings (before: the second rollout reused the stale kernel, 49 % off)."""
    system, sig = Oscillator(k=40.0, b=3.0, limit=2.0), signals()
    before = costs(system, sig, INTEG)
    if mutation == "list attribute":
        system.targets[0] = 0.3
    elif mutation == "tensor attribute replaced":
        system.gain = torch.tensor(3.0)
    elif mutation == "tensor attribute in place":
        system.gain.mul_(3.0)
    else:
        system.saturation.settings["limit"] = 0.5
    after = costs(system, sig, INTEG)
    torch.testing.assert_close(after, costs(system, sig, INTEG, fast=False), rtol=1e-12, atol=0)
    assert not torch.allclose(before, after, rtol=1e-3)


class Guarded(nn.Module):
    """A 1-DOF loop as users write one: ``extra(q)`` enters the force and the second output."""

    n_w, n_y, channels, uses_input_rate = 1, 2, {"d": slice(0, 1)}, False

    def __init__(self, extra):
        super().__init__()
        self.extra = extra
        self.stiffness = PositiveParameter(30.0, scale=STIFFNESS_SCALE)

    @property
    def tunable(self):
        return {"k": self.stiffness}

    def initial_state(self, batch: int) -> Tensor:
        return torch.tensor([0.05, -1.0]).expand(batch, 2).clone()

    def dynamics(self, t, x, w):
        q, qd = x.unbind(-1)
        e = self.extra(q)
        u = -self.stiffness.value * q - 2.0 * qd + torch.atan(e)
        return torch.stack([qd, u + w[:, 0]], -1), torch.stack([q, torch.atan(e)], -1)


def nan_guard(q):
    v = torch.sqrt(q - 10.0)  # NaN everywhere here
    return torch.where(torch.isnan(v), torch.zeros_like(v), v)


def over_zero(q):
    return 1.0 / (q * 0.0)  # +inf or -inf with the sign of q (q changes sign in these rollouts)


@pytest.mark.parametrize("extra", [nan_guard, over_zero], ids=["nan guard", "1 over q times 0"])
def test_nan_guards_and_divisions_by_zero_run_on_the_fast_path_as_eagerly(extra, capsys):
    """Before: the guard folded to `x == x` = True and the rollout diverged with 'non-finite
    state' where eager is finite; `1 / (q * 0)` raised ZeroDivisionError while tracing."""
    system, sig = Guarded(extra), signals(4, 1)
    final = [final_state(system, sig, L2, replace(INTEG, fast=f)) for f in (True, False)]
    assert "does not apply" not in capsys.readouterr().err
    assert torch.isfinite(final[1]).all()
    torch.testing.assert_close(final[0], final[1], rtol=1e-12, atol=1e-15)
    g = [torch.autograd.grad(z.sum(), system.stiffness.theta)[0] for z in final]
    torch.testing.assert_close(g[0], g[1], rtol=1e-10, atol=0, equal_nan=True)


def test_a_float32_system_says_once_why_it_runs_eagerly(capsys):
    system = Oscillator(dtype=torch.float32)
    sig = sine_bank(2, 1, dtype=torch.float32)
    for _ in range(2):
        rollout_costs(system, sig, L2, INTEG)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "fast path does not apply" in line]
    assert len(lines) == 1, err
    assert "parameter 'stiffness.theta' is float32" in lines[0] and "float64" in lines[0]


def test_an_adaptive_method_says_why_it_runs_eagerly(capsys):
    rollout_costs(Oscillator(), signals(2), L2, Integrator(method="dopri5", horizon=0.05))
    assert "integrator.method='dopri5'" in capsys.readouterr().err


def test_an_mlp_closed_loop_runs_on_the_fast_path_with_dense_loops(capsys):
    """2 hidden layers of 64, tanh: the products are loops (a few thousand scalar operations,
    not the ~40 000 of unrolling), and fast equals eager on costs and every weight's gradient."""
    system, sig = MLPCart(), sine_bank(5, 3, generator=torch.Generator().manual_seed(0))
    integ = Integrator(dt=4e-3, horizon=0.2)
    params = list(system.parameters())
    out = []
    for fast in (True, False):
        c = rollout_costs(system, sig, L2, replace(integ, fast=fast))
        out.append((c.detach(), torch.autograd.grad((c * torch.linspace(1, 2, len(c))).sum(), params)))
    err = capsys.readouterr().err
    assert "does not apply" not in err
    torch.testing.assert_close(out[0][0], out[1][0], rtol=1e-12, atol=0)
    for g_fast, g_eager in zip(out[0][1], out[1][1]):
        torch.testing.assert_close(g_fast, g_eager, rtol=1e-9, atol=1e-12 * float(g_eager.abs().max()))
    from torchvm.fast.rollout import kernel_for

    kernel = kernel_for(system, L2, sig.amplitude.shape[1], "rk4", 2)
    computing = [n for n in kernel.rhs.program.nodes if n.op not in ("in", "elem")]
    assert sum(n.op == "gemm" for n in computing) >= 3 and len(computing) < 5000


def test_thousands_of_parameters_do_not_overflow_the_stack():
    """Per-scenario arrays sized by the parameter count live on the heap (200 001 parameters: 12.8 MB
    per array of 8 lanes, past any thread stack)."""
    system = Oscillator()
    system.spare = nn.Parameter(torch.zeros(200_000))  # carried by every rollout, read by none
    sig = signals(2)
    c = rollout_costs(system, sig, L2, Integrator(dt=0.01, horizon=0.05))
    grads = torch.autograd.grad(c.sum(), [system.stiffness.theta, system.spare])
    e = rollout_costs(system, sig, L2, Integrator(dt=0.01, horizon=0.05, fast=False))
    torch.testing.assert_close(c, e, rtol=1e-12, atol=0)
    assert float(grads[1].abs().max()) == 0.0 and float(grads[0].abs()) > 0


# ------------------------------------------------------------------------------ random systems
UNARY = ["neg", "exp", "log", "sqrt", "rsqrt", "sin", "cos", "tan", "tanh", "sinh", "cosh", "log1p", "expm1", "atan", "asin",
         "acos", "abs", "sign", "sigmoid", "relu", "softplus", "nan_to_num", "pow"]
BINARY = ["add", "sub", "mul", "div", "max", "min", "atan2"]
CONSTANTS = [0.0, -0.0, 1.0, -1.0, 0.5, 2.0, -3.0, 10.0, 1e-3, 40.0, -25.0]


def expressions(depth: int, top: bool = False):
    """Random expressions over the leaves and constants (``top``: not a leaf itself)."""
    leaf = st.one_of(st.sampled_from(["q", "v", "w", "k", "c"]), st.sampled_from(CONSTANTS))
    if depth == 0:
        return leaf
    sub = expressions(depth - 1)
    unary = st.tuples(st.sampled_from(UNARY), sub, st.sampled_from([2.0, 3.0, 0.5, -1.0, 1.5, -0.5, 0.0]))
    binary = st.tuples(st.sampled_from(BINARY), sub, sub)
    return st.one_of(
        *([] if top else [leaf]),
        unary, unary, binary, binary,
        st.tuples(st.just("where"), st.sampled_from(["lt", "le", "eq"]), sub, sub, sub, sub),
        st.tuples(st.just("guard"), sub),  # where(isnan(x), 0, x)
        st.tuples(st.just("clamp"), sub, st.sampled_from([(-1.0, 1.0), (0.0, None), (None, 2.0)])),
    )


def evaluate(e, env):
    """The eager torch value of expression ``e`` (leaves from ``env``, constants broadcast)."""
    from torchvm.codegen.ops import OPS

    if isinstance(e, str):
        return env[e]
    if isinstance(e, float):
        return torch.full_like(env["q"], e)
    head = e[0]
    if head == "where":
        _, cmp, a, b, x, y = e
        return torch.where(OPS[cmp].torch(evaluate(a, env), evaluate(b, env)), evaluate(x, env), evaluate(y, env))
    if head == "guard":
        x = evaluate(e[1], env)
        return torch.where(torch.isnan(x), torch.zeros_like(x), x)
    if head == "clamp":
        lo, hi = e[2]
        return torch.clamp(evaluate(e[1], env), lo, hi)
    if head in BINARY:
        return OPS[head].torch(evaluate(e[1], env), evaluate(e[2], env))
    x = evaluate(e[1], env)
    return torch.pow(x, e[2]) if head == "pow" else OPS[head].torch(x)


class RandomLoop(nn.Module):
    """``q̈ = -k q - c q̇ + w + gain f(q, q̇, w, k, c)``, ``y = (q, g(...))`` for random ``f``, ``g``."""

    n_w, n_y, channels, uses_input_rate = 1, 2, {"w": slice(0, 1)}, False

    def __init__(self, force, output, gain=1.0):
        super().__init__()
        self.force, self.output, self.gain = force, output, gain
        self.k = PositiveParameter(20.0)
        self.c = nn.Parameter(torch.tensor(0.7))

    @property
    def tunable(self):
        return {"k": self.k}

    def initial_state(self, batch: int) -> Tensor:
        return torch.tensor([0.05, -1.0]).expand(batch, 2).clone()

    def dynamics(self, t, x, w):
        q, v = x.unbind(-1)
        env = {"q": q, "v": v, "w": w[:, 0], "k": self.k.value.expand_as(q), "c": self.c.expand_as(q)}
        f = evaluate(self.force, env)
        return torch.stack([v, -env["k"] * q - self.c * v + w[:, 0] + self.gain * f], -1), torch.stack([q, evaluate(self.output, env)], -1)


def run(system, sig, fast):
    """``z(T)`` (the system and cost states: a NaN shows there; the aggregated L2 cost maps a NaN
    ratio to 0) and its gradients, or how the rollout diverged."""
    integ = Integrator(dt=0.02, horizon=0.3, bound=1e3, fast=fast)
    try:
        z = final_state(system, sig, L2, integ)
    except DivergenceError as exc:
        return ("diverged", exc.scenario, exc.time, exc.detail.split(" (")[0])
    finite = torch.isfinite(z)
    weights = torch.linspace(1.0, 2.0, z.numel()).reshape(z.shape)
    grads = torch.autograd.grad((z * weights)[finite].sum(), [system.k.theta, system.c]) if finite.any() else (None, None)
    return z.detach(), grads


def assert_same(a: Tensor, b: Tensor, what: str):
    assert torch.equal(torch.isnan(a), torch.isnan(b)), (what, a, b)
    assert torch.equal(torch.isinf(a), torch.isinf(b)) and torch.equal(a[torch.isinf(a)], b[torch.isinf(b)]), (what, a, b)
    fin = torch.isfinite(b)
    torch.testing.assert_close(a[fin], b[fin], rtol=1e-12, atol=1e-12 * float(b[fin].abs().max()) if fin.any() else 0.0, msg=what)


#: Outputs that often turn NaN or infinite on the way (the costs then are).
RISKY = st.tuples(st.sampled_from(["log", "sqrt", "rsqrt", "asin", "acos", "log1p", "exp", "tan"]), expressions(2), st.just(0.0))


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(force=expressions(3, top=True), output=st.one_of(RISKY, expressions(2)), gain=st.sampled_from([1.0, 500.0]))
def test_random_systems_from_the_op_table_run_on_the_fast_path_as_eagerly(force, output, gain):
    """Fast equals eager to 1e-12 on the final (system and cost) states and their gradients, with
    the same NaN and inf entries, and reports divergence in the same scenario at the same time."""
    system = RandomLoop(force, output, gain)
    amp = torch.tensor([[[0.5]], [[5.0]], [[200.0]]])
    freq = torch.tensor([[1.0], [7.0], [30.0]])
    sig = Sines(amp, freq, torch.zeros_like(freq))
    fast, eager = run(system, sig, True), run(system, sig, False)
    assert all(isinstance(k, Kernel) for k in fast_rollout._KERNELS[system].values())  # it compiled, it ran
    if eager[0] == "diverged" or fast[0] == "diverged":
        assert fast == eager
        return
    assert_same(fast[0], eager[0], "final states")
    for gf, ge, name in zip(fast[1], eager[1], ("k", "c")):
        if ge is None:
            assert gf is None
        else:
            assert_same(gf.reshape(1), ge.reshape(1), f"gradient in {name}")
