"""The op table and scalar programs of the fast path against PyTorch: folding with IEEE semantics
on special values, typed constants, zero products kept exact, NaN guards kept, the new scalar rules
(nn.Linear, relu, clamp, softplus, mean, amax, atan2, sign, linalg_solve) and dense loops, each
checked against eager PyTorch on the same inputs, non-finite ones included."""

import math

import numpy as np
import pytest
import torch
from torch.fx.experimental.proxy_tensor import make_fx

from torchvm.codegen.expr import Node, Program, TooLarge, topological
from torchvm.codegen.lower import lower
from torchvm.codegen.ops import OPS
from torchvm.codegen.rows import compile_rows

SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 0.5, 2.5, -3.0, 1e308, -1e-310, 20.0, 40.0]
PARAMS = {"pow": [(e,) for e in (1.0, 0.0, 2.0, 3.0, 0.5, -0.5, -1.0, -2.0, 1.5, -0.3)],
          "softplus": [(1.0, 20.0), (2.0, 5.0)],
          "nan_to_num": [(0.0, float(np.finfo(np.float64).max), -float(np.finfo(np.float64).max)), (1.5, 3.0, -4.0)]}


def same(a: float, b: float) -> bool:
    """Equal as IEEE doubles up to rounding (NaN equals NaN; infinities and the sign of a zero exactly)."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if a == 0 or b == 0 or math.isinf(a) or math.isinf(b):
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    return math.isclose(a, b, rel_tol=1e-13, abs_tol=1e-300)  # libm and ATen may differ in the last bits


def eager(op, args, params):
    tensors = [torch.tensor(a, dtype=torch.float64) for a in args]
    if op.name == "clamp":
        return float(torch.clamp(tensors[0], args[1], args[2]))
    if op.name == "nan_to_num":
        return float(torch.nan_to_num(tensors[0], *params))
    return float(op.torch(*tensors, *params))


@pytest.mark.parametrize("name", [n for n, op in OPS.items() if op.torch is not None and op.result == "v" and n != "where"])
def test_folding_equals_pytorch_on_special_values(name):
    """Constant folding gives what PyTorch computes in float64: 1/0 = inf, NaN through maximum,
    relu(-0) = -0, sign(NaN) = 0, pow's special exponents, ..."""
    op = OPS[name]
    n = len(op.arg_kinds(3 if name == "clamp" else 2 if len(op.args) == 2 else 1))
    cases = [(x,) for x in SPECIAL] if n == 1 else [(x, y) for x in SPECIAL for y in SPECIAL[:9]]
    if name == "clamp":
        cases = [(x, lo, hi) for x in SPECIAL for lo, hi in ((-1.0, 1.0), (0.0, math.inf), (-math.inf, -0.5))]
    bad = []
    for params in PARAMS.get(name, [()]):
        for args in cases:
            folded = Program().apply(name, *args, params=params)
            want = eager(op, args, params)
            if not same(folded, want):
                bad.append((args, params, folded, want))
    assert not bad, bad[:5]


def test_constants_are_typed_and_keyed_by_their_bits():
    p = Program()
    assert p.key(True) != p.key(1.0) and p.key(False) != p.key(0.0) and p.key(0.0) != p.key(-0.0)
    assert p.key(math.nan) == p.key(math.nan)
    x = p.input("x")
    with pytest.raises(TypeError, match="mask operand"):
        p.apply("where", 1.0, x, x)
    with pytest.raises(TypeError, match="value operand"):
        p.apply("add", x, True)
    c = p.apply("lt", x, 0.5)
    assert c.kind == "m" and p.apply("where", c, x, 2.0).kind == "v"
    assert p.apply("add", x, 0.0) is x and p.apply("mul", x, 1.0) is x and p.apply("lt", x, x) is False


def test_nan_checks_and_zero_products_are_not_folded_away():
    p = Program()
    x = p.input("x")
    assert isinstance(p.apply("eq", x, x), Node)  # x == x is False for a NaN x
    assert isinstance(p.apply("le", x, x), Node)
    assert isinstance(p.apply("sub", x, x), Node)  # inf - inf is NaN
    zero = p.apply("mul", x, 0.0)
    assert isinstance(zero, Node) and p.is_zero(zero)  # -0.0 for x < 0, NaN for x = inf
    assert isinstance(p.apply("div", 1.0, zero), Node)  # ±inf, as eager
    y = p.input("y")
    assert p.apply("add", y, zero) is y and zero.idx in p.assumed  # absorbed: assumed finite, checked at run time


def trace(fn, *sizes):
    gm = make_fx(fn, tracing_mode="fake", _allow_non_fake_inputs=True)(*(torch.zeros(1, n) for n in sizes))
    p = Program()
    ins = [np.array([[p.input((a, j)) for j in range(n)]], dtype=object) for a, n in enumerate(sizes)]
    return p, lower(gm, ins, p)


@pytest.mark.slow
def test_a_nan_guard_survives_lowering():
    def guarded(q):
        v = torch.sqrt(q - 10.0)
        return torch.where(torch.isnan(v), torch.zeros_like(v), v)

    p, out = trace(guarded, 1)
    value = np.asarray(out).ravel()[0]
    assert isinstance(value, Node) and value.op == "where" and value.args[0].kind == "m"


def test_dividing_by_a_folded_zero_is_lowered():
    p, out = trace(lambda q: 1.0 / (q * 0.0), 1)  # ZeroDivisionError before
    value = np.asarray(out).ravel()[0]
    assert value.op == "div" and p.is_zero(value.args[1])


LINEAR = torch.nn.Linear(3, 2)
with torch.no_grad():
    LINEAR.weight.copy_(torch.tensor([[0.5, -1.0, 2.0], [1.5, 0.25, -0.75]]))
    LINEAR.bias.copy_(torch.tensor([0.1, -0.2]))


def everything(x, y):
    """The scalar rules of the issue (and some old ones) in one row function."""
    lin = LINEAR.to(x.dtype)
    A = torch.stack([torch.stack([x[:, 0], y[:, 0], x[:, 1]], -1), torch.stack([y[:, 1], x[:, 2], y[:, 2]], -1),
                     torch.stack([x[:, 1] + 1, y[:, 0] * 2, x[:, 0] - y[:, 1]], -1)], -2)
    return (lin(x), torch.relu(x), torch.clamp(x, -1.0, 1.0), torch.clamp(x, min=0.5), torch.nn.functional.softplus(x),
            x.mean(-1, keepdim=True), torch.amax(torch.cat([x, y], -1), -1, keepdim=True), torch.atan2(x, y), torch.sign(x),
            torch.linalg.solve(A, y), torch.maximum(x, y), torch.minimum(x, y), torch.sigmoid(x), torch.nan_to_num(x / y),
            torch.where(torch.isnan(x), torch.zeros_like(x), x), 1.0 / (x * 0.0), torch.tanh(x).pow(3), x.norm(dim=-1, keepdim=True),
            torch.isinf(x) | (x > 0.5), torch.rsqrt(y.abs()))


def check_rows(kernel, fn, *inputs):
    with torch.no_grad():
        got, want = kernel(*inputs), fn(*inputs)
    for i, (g, w) in enumerate(zip(got, want)):
        w = w.to(torch.float64)
        assert torch.equal(torch.isnan(g), torch.isnan(w)), (i, g, w)
        assert torch.equal(torch.isinf(g), torch.isinf(w)) and torch.equal(g[torch.isinf(w)], w[torch.isinf(w)]), (i, g, w)
        finite = torch.isfinite(w)
        torch.testing.assert_close(g[finite], w[finite], rtol=1e-12, atol=1e-300, msg=f"output {i}")


def special_rows(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    x, y = 3 * torch.randn(n, 3, generator=g), 3 * torch.randn(n, 3, generator=g)
    specials = torch.tensor(SPECIAL[:9])
    x[: len(specials), 0], y[: len(specials), 1] = specials, specials.flip(0)
    x[9, :], y[10, 2] = math.nan, -math.inf
    return x, y


@pytest.fixture(scope="module")
def everything_kernel():
    return compile_rows(everything, [3, 3], "the scalar-rule test function")


def test_new_scalar_rules_equal_eager_with_non_finite_inputs(everything_kernel):
    check_rows(everything_kernel, everything, *special_rows(24, 0))


def test_the_generic_build_equals_the_default_build(monkeypatch, everything_kernel):
    """The portable build (no -march, 2 lanes, no libmvec), forced, gives the default build's results."""
    from torchvm.codegen.build import target

    default = target()
    monkeypatch.setenv("TORCHVM_TARGET", "generic")
    generic = target()
    assert (generic.lanes, generic.arch_flags, generic.mvec_prefix) == (2, (), None)
    kernel = compile_rows(everything, [3, 3], "the scalar-rule test function (generic)")
    x, y = special_rows(17, 1)
    with torch.no_grad():
        for a, b in zip(kernel(x, y), everything_kernel(x, y)):
            assert torch.equal(torch.isfinite(a), torch.isfinite(b))
            torch.testing.assert_close(a[torch.isfinite(a)], b[torch.isfinite(b)], rtol=1e-13, atol=0)
    assert default != generic


def test_linear_layers_are_dense_loops_not_unrolled_scalars():
    """A tanh MLP 8-128-128-1 (about 88 000 unrolled nodes with its VJP before) lowers to a few
    thousand, its two big products as dense gemm nodes."""
    from torchvm.codegen import ad

    mlp = torch.nn.Sequential(torch.nn.Linear(8, 128), torch.nn.Tanh(), torch.nn.Linear(128, 128), torch.nn.Tanh(),
                              torch.nn.Linear(128, 1))
    names = [n for n, _ in mlp.named_parameters()]
    gm = make_fx(lambda x, *w: torch.func.functional_call(mlp, dict(zip(names, w)), (x,)), tracing_mode="fake",
                 _allow_non_fake_inputs=True)(torch.zeros(1, 8), *mlp.parameters())
    p = Program(limit=50_000)
    inputs, offset = [np.array([[p.input(("x", j)) for j in range(8)]], dtype=object)], 0
    for q in mlp.parameters():
        inputs.append(np.array([p.input(("theta", offset + i)) for i in range(q.numel())], dtype=object).reshape(q.shape))
        offset += q.numel()
    (out,) = np.asarray(lower(gm, inputs, p)).ravel()
    grads = ad.vjp([out], [1.0], [p.input(("theta", i)) for i in range(offset)], p)
    computing = [n for n in topological([out] + grads) if n.op not in ("in", "elem")]
    assert sum(n.op == "gemm" for n in computing) >= 3
    assert len(computing) < 3000, len(computing)


def test_a_program_past_its_budget_is_refused():
    p = Program(limit=100)
    x = p.input("x")
    with pytest.raises(TooLarge, match="node budget of 100"):
        for i in range(200):
            x = p.apply("sin", p.apply("add", x, float(i)))


@pytest.mark.parametrize("name", [n for n in OPS if n not in ("in", "elem", "gemm")])
def test_every_operation_has_its_parts(name):
    """One table: every operation folds, prints as C++, and (values) differentiates both ways."""
    op = OPS[name]
    assert callable(op.fold) and callable(op.c)
    if op.result == "v":
        assert callable(op.vjp) and callable(op.jvp), name


@pytest.mark.skipif(__import__("shutil").which("aarch64-linux-gnu-g++") is None or __import__("shutil").which("qemu-aarch64") is None,
                    reason="needs Debian's g++-aarch64-linux-gnu and qemu-user")
def test_a_kernel_built_for_aarch64_runs_under_qemu_with_the_same_results(tmp_path):
    """The portable path on another architecture (experiments/aarch64_kernel.py; its full run, the
    laparoscopy loop, is in experiments/results/aarch64_kernel.md)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-m", "experiments.aarch64_kernel", "--quick", "--out", str(tmp_path / "t.md")],
                       cwd=root, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    row = next(line for line in (tmp_path / "t.md").read_text().splitlines() if line.startswith("| PD cart"))
    cost_native, cost_eager, grad_native = (float(x) for x in row.split("|")[4:7])
    assert cost_native < 1e-12 and cost_eager < 1e-12 and grad_native < 1e-12, row
