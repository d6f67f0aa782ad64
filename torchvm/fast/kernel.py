"""The compiled rollout kernel: a fixed-step Runge–Kutta integration of the augmented ODE of all
scenarios, its discrete adjoint and its forward sensitivities, in one C++ library.

The schemes are torchdiffeq's (same stages, same time grid): ``euler``, ``midpoint`` and ``rk4``
(its 3/8-rule variant). Gradients are those of the discrete rollout, as backpropagation through
torchdiffeq would give them, computed either

* in reverse mode (:meth:`Kernel.backward`): the discrete adjoint, a backward sweep over the
  stored step states that recomputes each step's stages and applies the right-hand side's
  vector–Jacobian product (generated from the scalar program, no autograd tape), or
* in forward mode (:meth:`Kernel.forward_sensitivity`): the sensitivities ``S = ∂z/∂θ`` of all
  parameters integrated alongside the state by the same scheme (no stored states).

The driver is hand-written C++ (``rollout.cpp``, next to this module); only the right-hand side
and its derivatives are generated (:mod:`torchvm.codegen.emit`). Each block of ``lanes``
scenarios (the SIMD width, :func:`torchvm.codegen.build.target`) is integrated in SIMD lanes over
the whole horizon; blocks run in parallel over OpenMP threads, with their arrays on the heap. The
system state is checked at the start of every step and at the end: a non-finite entry or one above
``bound`` marks the scenario as diverged at that step (the Python side raises
:class:`~torchvm.errors.DivergenceError`). The right-hand side also reports, per call, whether the
values its folding assumed finite were finite (:attr:`Kernel.assumed`).
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from ..codegen import ad
from ..codegen.build import BuildError, Target, build, cache_dir, target
from ..codegen.emit import Deferral, Output, Source, head, write_function
from ..codegen.expr import Unsupported, topological
from ..codegen.hoist import Hoisting, parameter_only
from ..codegen.ops import VMATH
from .program import RhsProgram, Unavailable

__all__ = ["SCHEMES", "Kernel", "compile_kernel", "kernel_source", "kernel_sources"]

#: Explicit Runge–Kutta tableaus ``(c, a, b)`` of the fixed-step schemes, as torchdiffeq forms them.
SCHEMES = {
    "euler": ((0.0,), ((),), (1.0,)),
    "midpoint": ((0.0, 0.5), ((), (0.5,)), (0.0, 1.0)),
    "rk4": ((0.0, 1 / 3, 2 / 3, 1.0), ((), (1 / 3,), (-1 / 3, 1.0), (1.0, -1.0, 1.0)), (0.125, 0.375, 0.375, 0.125)),
}

DRIVER = Path(__file__).with_name("rollout.cpp")
_SIGNATURE = ("double t_, const V* z, const V* th, const double* thu, const V* pr, const double* pru, const V* sg, "
              "const V* rc")
_ARRAYS = {"z": "z", "theta": "th", "pre": "pr", "tape": "tp", "sig": "sg", "rc": "rc", "lam": "lam", "S": "S", "gpre": "gp"}
_SCALARS = {("t", 0): "C(t_)"}
_UNIFORM = {"theta": "thu", "pre": "pru"}  # the parameters (and what they alone give), when all scenarios of a block share them


def _check_outputs(rhs: RhsProgram) -> list[Output]:
    return [Output("ok", c, v) for c, (v, _) in enumerate(rhs.checks)]


def assumption_check(rhs: RhsProgram) -> int | None:
    """The index of the kernel's check that the folding's assumptions held (``None``: none made)."""
    return len(rhs.checks) if rhs.program.assumed else None


def hoisting(rhs: RhsProgram) -> Hoisting:
    """The parameter-only part of the right-hand side (computed once per block, :mod:`torchvm.codegen.hoist`)."""
    return parameter_only(list(rhs.zdot) + [c for c, _ in rhs.checks], ("theta",))


def _sources(rhs: RhsProgram, hoist: Hoisting) -> tuple[list, list]:
    """The values whose finiteness the folding assumed: ``(parameter-only ones, the others)``."""
    p = rhs.program
    found = p.finite_sources(list(p.assumed.values()))
    return [s for s in found if s.idx in hoist.static], [s for s in found if s.idx not in hoist.static]


def _located(hoist: Hoisting) -> dict[int, tuple[str, int]]:
    return {n.idx: ("pre", k) for k, n in enumerate(hoist.frontier)}


def _write_pre(src: Source, rhs: RhsProgram, hoist: Hoisting) -> int:
    outputs = [Output("pr", k, n) for k, n in enumerate(hoist.frontier)]
    return write_function(src, "pre(const V* th, const double* thu, V* pr, M* ok, V* ws)", outputs, _ARRAYS,
                          finite="*ok", uniform=_UNIFORM, assumed=_sources(rhs, hoist)[0], prefix="p")


def _write_pre_vjp(src: Source, rhs: RhsProgram, hoist: Hoisting) -> int:
    p = rhs.program
    cotangents = [p.input(("gpre", k)) for k in range(len(hoist.frontier))]
    grads = ad.vjp(list(hoist.frontier), cotangents, rhs.inputs("theta", rhs.n_theta), p) if hoist.frontier else []
    outputs = [Output("gth", i, g, accumulate=True) for i, g in enumerate(grads)]
    return write_function(src, "pre_vjp(const V* th, const double* thu, const V* gp, V* gth, V* ws)", outputs, _ARRAYS,
                          uniform=_UNIFORM, prefix="q")


#: Operations whose values the backward sweep keeps from the stage evaluations (the tape) rather
#: than computing them again in the vector–Jacobian product: the library functions and what calls
#: them (everything else is cheaper to recompute than to store and load).
TAPED = frozenset(VMATH) | {"sigmoid", "softplus", "pow", "atan2", "sqrt", "rsqrt"}


@dataclass(frozen=True)
class Adjoint:
    """The reverse-mode pieces of a kernel: the vector–Jacobian product's values ``grads`` (of the
    state, the parameters, the signals, the parameter-only values) and the ``tape``: the costly
    values of the right-hand side that its evaluations store for the product to read."""

    grads: list
    tape: tuple


#: A library function's cost in operations, for the tape's cost model (a vector call: about 25 cycles).
CALL_COST = 25


def adjoint(rhs: RhsProgram, hoist: Hoisting, stages: int) -> Adjoint:
    p = rhs.program
    lam = [p.input(("lam", i)) for i in range(rhs.n_z)]
    wrt = rhs.inputs("z", rhs.n_z) + rhs.inputs("theta", rhs.n_theta) + rhs.inputs("sig", rhs.n_sig) + list(hoist.frontier)
    grads = ad.vjp(rhs.zdot, lam, wrt, p, stop=hoist.static)
    stop = set(_located(hoist))
    primal = {n.idx for n in topological(list(rhs.zdot) + [c for c, _ in rhs.checks], stop)}
    needed = topological(grads, stop)
    tape = sorted((n for n in needed if n.idx in primal and n.op in TAPED and n.idx not in stop), key=lambda n: n.idx)
    # the tape costs one more evaluation per step (the last stage's); it saves computing its values again
    # in each stage's product: worth it where they are many (networks), not for a few sines (mechanisms)
    costly = sum(1 for i in primal if p.nodes[i].op in TAPED)
    if stages * (CALL_COST - 2) * len(tape) <= len(primal) + CALL_COST * costly:
        tape = []
    return Adjoint(grads, tuple(tape))


def _write_rhs(src: Source, rhs: RhsProgram, hoist: Hoisting, tape: tuple = (), units: list | None = None) -> int:
    outputs = [Output("out", i, v) for i, v in enumerate(rhs.zdot)] + _check_outputs(rhs)
    outputs += [Output("tp", k, n) for k, n in enumerate(tape)]
    check = assumption_check(rhs)
    return write_function(src, f"rhs({_SIGNATURE}, V* out, M* ok, V* tp, V* ws)", outputs, _ARRAYS, _SCALARS,
                          finite=None if check is None else f"ok[{check}]", uniform=_UNIFORM, located=_located(hoist),
                          assumed=_sources(rhs, hoist)[1], units=units)


def _write_vjp(src: Source, rhs: RhsProgram, hoist: Hoisting, adj: Adjoint, defer: Deferral, units: list | None = None) -> int:
    grads = adj.grads
    nz, nt, ns = rhs.n_z, rhs.n_theta, rhs.n_sig
    outputs = [Output("gz", i, g) for i, g in enumerate(grads[:nz])]
    outputs += [Output("gth", i, g, accumulate=True) for i, g in enumerate(grads[nz : nz + nt])]
    outputs += [Output("gsg", i, g, accumulate=True) for i, g in enumerate(grads[nz + nt : nz + nt + ns])]
    outputs += [Output("gp", k, g, accumulate=True) for k, g in enumerate(grads[nz + nt + ns :])]
    located = _located(hoist) | {n.idx: ("tape", k) for k, n in enumerate(adj.tape)}
    return write_function(src, f"rhs_vjp({_SIGNATURE}, const V* tp, const V* lam, V* gz, V* gth, V* gsg, V* gp, V* df, V* ws)",
                          outputs, _ARRAYS, _SCALARS, prefix="u", uniform=_UNIFORM, located=located, defer=defer, units=units)


def _write_jvp(src: Source, rhs: RhsProgram, units: list | None = None) -> int:
    p, nz, nt = rhs.program, rhs.n_z, rhs.n_theta
    theta = rhs.inputs("theta", nt)
    outputs = [Output("out", i, v) for i, v in enumerate(rhs.zdot)] + _check_outputs(rhs)
    for j in range(nt):
        seeds = {p.input(("z", i)).idx: p.input(("S", i * nt + j)) for i in range(nz)}
        seeds[theta[j].idx] = 1.0
        outputs += [Output("Sdot", i * nt + j, d) for i, d in enumerate(ad.jvp(rhs.zdot, seeds, p))]
    check = assumption_check(rhs)
    return write_function(src, f"rhs_jvp({_SIGNATURE}, const V* S, V* out, V* Sdot, M* ok, V* ws)", outputs,
                          _ARRAYS, _SCALARS, finite=None if check is None else f"ok[{check}]", uniform=_UNIFORM, units=units)


def kernel_source(rhs: RhsProgram, method: str, sensitivity: bool, tgt: Target) -> str:
    """The C++ source of the rollout library as one translation unit (:func:`kernel_sources`)."""
    return kernel_sources(rhs, method, sensitivity, tgt, 1)[0]


def kernel_sources(rhs: RhsProgram, method: str, sensitivity: bool, tgt: Target, count: int = 2) -> list[str]:
    """The C++ source of the rollout library: the parameter-only part of the right-hand side (once
    per block) and the rest, with its vector-Jacobian products (or, with ``sensitivity``, the whole
    right-hand side with its Jacobian-vector products), then the driver; in up to ``count``
    translation units (the first with the driver; the others with parts of the long generated
    functions, balanced by size), which the build compiles in parallel."""
    c, a, b = SCHEMES[method]
    hoist = Hoisting(frozenset(), ()) if sensitivity else hoisting(rhs)
    functions = Source()
    units: list[Source] | None = [] if count > 1 else None
    adj = None if sensitivity else adjoint(rhs, hoist, len(c))
    defer = Deferral("df", ("gth", "gp"))
    parts = [_write_pre(functions, rhs, hoist), _write_rhs(functions, rhs, hoist, () if adj is None else adj.tape, units)]
    if adj is None:
        parts.append(_write_jvp(functions, rhs, units))
    else:
        parts += [_write_vjp(functions, rhs, hoist, adj, defer, units), _write_pre_vjp(functions, rhs, hoist)]
    workspace = max(parts)
    src = head(tgt.lanes, tgt.mvec_prefix)
    n_checks = len(rhs.checks) + (assumption_check(rhs) is not None)
    check = assumption_check(rhs)
    src.line(f"constexpr int NX = {rhs.n_x}, NZ = {rhs.n_z}, NP = {rhs.n_theta}, NQ = {len(hoist.frontier)}, "
             f"NT = {0 if adj is None else len(adj.tape)}, NS = {rhs.n_sig}, NR = {rhs.n_rc}, NC = {n_checks}, "
             f"NA = {-1 if check is None else check}, "
             f"NSTAGE = {len(c)}, WS = {workspace};")
    src.line(f"constexpr int ND = {len(defer.products)}, NDF = {defer.size};  // deferred outer products, one slot's vectors")
    table = lambda k: ", ".join(str(d[k]) for d in defer.products) or "0"  # noqa: E731
    src.line(f"static const int DF_T[] = {{ {', '.join('0' if d[0] == 'gth' else '1' for d in defer.products) or '0'} }};")
    for k, name in ((1, "DF_O"), (2, "DF_M"), (3, "DF_N"), (4, "DF_B")):
        src.line(f"static const int {name}[] = {{ {table(k)} }};")
    src.line(f"static const double CT[NSTAGE] = {{ {', '.join(map(repr, c))} }};")
    rows = ", ".join("{" + ", ".join(repr(float(x)) for x in (list(r) + [0.0] * (len(c) - len(r)))) + "}" for r in a)
    src.line(f"static const double A[NSTAGE][NSTAGE] = {{ {rows} }};")
    src.line(f"static const double BW[NSTAGE] = {{ {', '.join(map(repr, b))} }};")
    # the generated functions are long straight-line code: at -O1 they compile in about half the time of
    # -O2 and run within a few per cent of it (measured on the laparoscopy loops); the driver keeps -O2
    others = [[] for _ in range(count - 1)]
    weights = [len(functions.text())] + [0] * (count - 1)
    for unit in sorted(units or [], key=lambda u: -len(u.text())):  # the parts, the largest first, to the lightest unit
        k = min(range(count), key=lambda i: weights[i])
        (functions.verbatim(unit.text()) if k == 0 else others[k - 1].append(unit.text()))
        weights[k] += len(unit.text())
    src.line("#pragma GCC push_options")
    src.line('#pragma GCC optimize ("O1")')
    src.verbatim(functions.text())
    src.line("#pragma GCC pop_options")
    if sensitivity:
        src.line("#define TVM_SENSITIVITY")
    src.verbatim(DRIVER.read_text())
    sources = [src.text()]
    for texts in others:
        if texts:
            unit = head(tgt.lanes, tgt.mvec_prefix)
            unit.line('#pragma GCC optimize ("O1")')
            for text in texts:
                unit.verbatim(text)
            sources.append(unit.text())
    return sources


def _ptr(t: Tensor | None) -> ctypes.c_void_p:
    return ctypes.c_void_p(0 if t is None else t.data_ptr())


def _rows(t: Tensor, B: int, n: int) -> Tensor:
    """``t`` as a contiguous float64 ``(B, n)`` CPU array (at least one column, for the C side)."""
    if t.device.type != "cpu":
        raise ValueError(f"the compiled rollout takes CPU tensors, got one on {t.device}")
    return t.detach().to(torch.float64).reshape(B, n).contiguous() if n else torch.zeros(B, 1, dtype=torch.float64)


@dataclass
class Kernel:
    """The compiled rollout of one traced right-hand side with one scheme (see the module docstring).

    Attributes:
        assumed: the index of the check, in the ``bad`` results, that says a value the folding
            assumed finite was not (the rollout must then run eagerly); ``None`` if none was assumed.
    """

    rhs: RhsProgram
    method: str
    lib: ctypes.CDLL
    lanes: int
    sensitivity_lib: ctypes.CDLL | None = None

    @property
    def assumed(self) -> int | None:
        return assumption_check(self.rhs)

    def _common(self, grid, theta, sig, rc):
        B = theta.shape[0]
        r = self.rhs
        return B, _rows(grid, 1, grid.shape[0])[0], _rows(theta, B, r.n_theta), _rows(sig, B, r.n_sig), _rows(rc, B, r.n_rc)

    def state_storage(self, B: int, N: int) -> Tensor:
        """Storage for the step states of a rollout that will be differentiated in reverse mode."""
        blocks = math.ceil(B / self.lanes)
        return torch.empty((N + 1) * blocks * self.rhs.n_z * self.lanes, dtype=torch.float64)

    def forward(self, grid: Tensor, z0: Tensor, theta: Tensor, sig: Tensor, rc: Tensor, bound: float,
                states: Tensor | None = None, threads: int = 1):
        """Integrate; returns ``(z(T) (B, n_z), fail (B,), bad (B,))``: the step at which each
        scenario diverged (−1: never) and the first check it violated (−1: none)."""
        B, grid, theta, sig, rc = self._common(grid, theta, sig, rc)
        N = grid.shape[0] - 1
        z0 = _rows(z0, B, self.rhs.n_z)
        zT = torch.empty_like(z0)
        fail, bad = torch.empty(B, dtype=torch.int64), torch.empty(B, dtype=torch.int64)
        self.lib.tvm_forward(ctypes.c_int64(B), ctypes.c_int64(N), _ptr(grid), _ptr(z0), _ptr(theta), _ptr(sig), _ptr(rc),
                             ctypes.c_double(bound), _ptr(zT), _ptr(states), _ptr(fail), _ptr(bad), ctypes.c_int(threads))
        return zT, fail, bad

    def backward(self, grid: Tensor, states: Tensor, theta: Tensor, sig: Tensor, rc: Tensor, lamT: Tensor,
                 threads: int = 1):
        """The discrete adjoint: ``(∂L/∂z0 (B, n_z), ∂L/∂θ (B, P), ∂L/∂sig (B, n_sig))`` per scenario
        for ``lamT = ∂L/∂z(T)``."""
        B, grid, theta, sig, rc = self._common(grid, theta, sig, rc)
        N = grid.shape[0] - 1
        lamT = _rows(lamT, B, self.rhs.n_z)
        lam0 = torch.empty_like(lamT)
        gth = torch.empty(B, max(self.rhs.n_theta, 1), dtype=torch.float64)
        gsg = torch.empty(B, self.rhs.n_sig, dtype=torch.float64)
        self.lib.tvm_backward(ctypes.c_int64(B), ctypes.c_int64(N), _ptr(grid), _ptr(states), _ptr(theta), _ptr(sig),
                              _ptr(rc), _ptr(lamT), _ptr(lam0), _ptr(gth), _ptr(gsg), ctypes.c_int(threads))
        return lam0, gth[:, : self.rhs.n_theta], gsg

    def forward_sensitivity(self, grid: Tensor, z0: Tensor, theta: Tensor, sig: Tensor, rc: Tensor, bound: float,
                            threads: int = 1):
        """Integrate with the sensitivities; returns ``(z(T), ∂z(T)/∂θ (B, n_z, P), fail, bad)``.

        Raises :class:`~torchvm.fast.program.Unavailable` if the sensitivity kernel cannot be
        built (too large a program for its many parameters, or no compiler)."""
        if self.sensitivity_lib is None:
            self.sensitivity_lib = _build(self.rhs, self.method, True, "forward sensitivities")
        B, grid, theta, sig, rc = self._common(grid, theta, sig, rc)
        N = grid.shape[0] - 1
        z0 = _rows(z0, B, self.rhs.n_z)
        zT = torch.empty_like(z0)
        ST = torch.empty(B, self.rhs.n_z, self.rhs.n_theta, dtype=torch.float64)
        fail, bad = torch.empty(B, dtype=torch.int64), torch.empty(B, dtype=torch.int64)
        self.sensitivity_lib.tvm_forward_sensitivity(
            ctypes.c_int64(B), ctypes.c_int64(N), _ptr(grid), _ptr(z0), _ptr(theta), _ptr(sig), _ptr(rc),
            ctypes.c_double(bound), _ptr(zT), _ptr(ST), _ptr(fail), _ptr(bad), ctypes.c_int(threads))
        return zT, ST, fail, bad


def _build(rhs: RhsProgram, method: str, sensitivity: bool, what: str) -> ctypes.CDLL:
    try:
        tgt = target()
        source = kernel_sources(rhs, method, sensitivity, tgt)
        announce = (f"compiling the fast path ({what}) of a {rhs.n_z}-state closed loop, {rhs.program.operations} scalar "
                    f"operations — once; cached in {cache_dir()}")
        return build(source, announce)
    except (BuildError, Unsupported) as exc:
        raise Unavailable(str(exc)) from exc


def compile_kernel(rhs: RhsProgram, method: str) -> Kernel:
    """Build (or load from the cache) the rollout library of ``rhs`` with scheme ``method``;
    raises :class:`~torchvm.fast.program.Unavailable` where it cannot be built."""
    if method not in SCHEMES:
        raise ValueError(f"the fast path integrates with {', '.join(SCHEMES)}, not {method!r}")
    lib = _build(rhs, method, False, f"{method} rollout and its adjoint")
    return Kernel(rhs, method, lib, target().lanes)
