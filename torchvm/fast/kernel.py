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

Each block of :data:`~torchvm.codegen.cpp.LANES` scenarios is integrated in SIMD lanes over the
whole horizon; blocks run in parallel over OpenMP threads. The system state is checked at the
start of every step and at the end: a non-finite entry or one above ``bound`` marks the scenario
as diverged at that step (the Python side raises :class:`~torchvm.rollout.DivergenceError`).
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..codegen import ad
from ..codegen.cpp import LANES, build, emit, prelude
from .program import RhsProgram

__all__ = ["SCHEMES", "Kernel", "compile_kernel"]

#: Explicit Runge–Kutta tableaus ``(c, a, b)`` of the fixed-step schemes, as torchdiffeq forms them.
SCHEMES = {
    "euler": ((0.0,), ((),), (1.0,)),
    "midpoint": ((0.0, 0.5), ((), (0.5,)), (0.0, 1.0)),
    "rk4": ((0.0, 1 / 3, 2 / 3, 1.0), ((), (1 / 3,), (-1 / 3, 1.0), (1.0, -1.0, 1.0)), (0.125, 0.375, 0.375, 0.125)),
}

_DRIVER = r"""
constexpr int NX = {nx}, NZ = {nz}, NP = {np_}, NS = {ns}, NR = {nr}, NC = {nc}, NSTAGE = {nstage};
static const double CT[NSTAGE] = {{ {c} }};
static const double A[NSTAGE][NSTAGE > 1 ? NSTAGE : 1] = {{ {a} }};
static const double BW[NSTAGE] = {{ {b} }};

static inline void load(const double* src, int64_t B, int64_t b0, int n, V* dst) {{
  for (int j = 0; j < n; j++)
    for (int l = 0; l < LANES; l++) {{ int64_t b = b0 + l < B ? b0 + l : B - 1; dst[j][l] = src[b * n + j]; }}
}}
static inline void store(double* dst, int64_t B, int64_t b0, int n, const V* src) {{
  for (int j = 0; j < n; j++)
    for (int l = 0; l < LANES && b0 + l < B; l++) dst[(b0 + l) * n + j] = src[j][l];
}}
static inline double stage_time(int i, double t0, double t1, double dt) {{
  return CT[i] == 1.0 ? t1 : t0 + CT[i] * dt;
}}
static inline void stage_input(int i, double dt, const V* z, V (*k)[NZ], V* y) {{
  for (int j = 0; j < NZ; j++) {{
    V acc = C(0.0);
    for (int m = 0; m < i; m++) if (A[i][m] != 0.0) acc += A[i][m] * k[m][j];
    y[j] = i ? z[j] + dt * acc : z[j];
  }}
}}
// Marks lanes whose system state is non-finite or above the bound at step s; true if all valid lanes failed.
static inline bool check(const V* z, double bound, int64_t s, int64_t B, int64_t b0, int64_t* fail) {{
  bool all = true;
  for (int l = 0; l < LANES && b0 + l < B; l++) {{
    if (fail[l] < 0)
      for (int j = 0; j < NX; j++)
        if (!(std::fabs(z[j][l]) <= bound)) {{ fail[l] = s; break; }}
    all = all && fail[l] >= 0;
  }}
  return all;
}}
static inline void finish(int64_t B, int64_t b0, const int64_t* failv, const M* okacc, int64_t* fail, int64_t* bad) {{
  for (int l = 0; l < LANES && b0 + l < B; l++) {{
    fail[b0 + l] = failv[l];
    bad[b0 + l] = -1;
    for (int c = 0; c < NC; c++) if (!okacc[c][l]) {{ bad[b0 + l] = c; break; }}
  }}
}}

extern "C" void tvm_forward(int64_t B, int64_t N, const double* grid, const double* z0, const double* th,
                            const double* sg, const double* rc, double bound, double* zT, double* states,
                            int64_t* fail, int64_t* bad, int threads) {{
  const int64_t nblk = (B + LANES - 1) / LANES;
  #pragma omp parallel for num_threads(threads) schedule(dynamic, 1)
  for (int64_t blk = 0; blk < nblk; blk++) {{
    const int64_t b0 = blk * LANES;
    V z[NZ], thv[NP > 0 ? NP : 1], sgv[NS], rcv[NR > 0 ? NR : 1], k[NSTAGE][NZ], y[NZ];
    M ok[NC > 0 ? NC : 1], okacc[NC > 0 ? NC : 1];
    int64_t failv[LANES];
    for (int l = 0; l < LANES; l++) failv[l] = -1;
    for (int c = 0; c < NC; c++) okacc[c] = MTRUE;
    load(z0, B, b0, NZ, z); load(th, B, b0, NP, thv); load(sg, B, b0, NS, sgv); load(rc, B, b0, NR, rcv);
    for (int64_t s = 0; s <= N; s++) {{
      if (states) std::memcpy(states + (s * nblk + blk) * NZ * LANES, z, sizeof(V) * NZ);
      if (check(z, bound, s, B, b0, failv) || s == N) break;
      const double t0 = grid[s], t1 = grid[s + 1], dt = t1 - t0;
      for (int i = 0; i < NSTAGE; i++) {{
        stage_input(i, dt, z, k, y);
        rhs(stage_time(i, t0, t1, dt), y, thv, sgv, rcv, k[i], ok);
        for (int c = 0; c < NC; c++) okacc[c] &= ok[c];
      }}
      for (int j = 0; j < NZ; j++) {{
        V acc = C(0.0);
        for (int i = 0; i < NSTAGE; i++) if (BW[i] != 0.0) acc += BW[i] * k[i][j];
        z[j] = z[j] + dt * acc;
      }}
    }}
    store(zT, B, b0, NZ, z);
    finish(B, b0, failv, okacc, fail, bad);
  }}
}}

extern "C" void tvm_backward(int64_t B, int64_t N, const double* grid, const double* states, const double* th,
                             const double* sg, const double* rc, const double* lamT, double* lam0, double* gth,
                             double* gsg, int threads) {{
  const int64_t nblk = (B + LANES - 1) / LANES;
  #pragma omp parallel for num_threads(threads) schedule(dynamic, 1)
  for (int64_t blk = 0; blk < nblk; blk++) {{
    const int64_t b0 = blk * LANES;
    V lam[NZ], thv[NP > 0 ? NP : 1], sgv[NS], rcv[NR > 0 ? NR : 1], Y[NSTAGE][NZ], k[NSTAGE][NZ], kbar[NSTAGE][NZ];
    V gthv[NP > 0 ? NP : 1], gsgv[NS], ybar[NZ];
    M ok[NC > 0 ? NC : 1];
    load(lamT, B, b0, NZ, lam); load(th, B, b0, NP, thv); load(sg, B, b0, NS, sgv); load(rc, B, b0, NR, rcv);
    for (int j = 0; j < NP; j++) gthv[j] = C(0.0);
    for (int j = 0; j < NS; j++) gsgv[j] = C(0.0);
    for (int64_t s = N - 1; s >= 0; s--) {{
      const V* z = reinterpret_cast<const V*>(states + (s * nblk + blk) * NZ * LANES);
      const double t0 = grid[s], t1 = grid[s + 1], dt = t1 - t0;
      for (int i = 0; i < NSTAGE; i++) {{
        stage_input(i, dt, z, k, Y[i]);
        if (i < NSTAGE - 1) rhs(stage_time(i, t0, t1, dt), Y[i], thv, sgv, rcv, k[i], ok);
      }}
      for (int i = 0; i < NSTAGE; i++) for (int j = 0; j < NZ; j++) kbar[i][j] = (dt * BW[i]) * lam[j];
      for (int i = NSTAGE - 1; i >= 0; i--) {{
        rhs_vjp(stage_time(i, t0, t1, dt), Y[i], thv, sgv, rcv, kbar[i], ybar, gthv, gsgv);
        for (int j = 0; j < NZ; j++) {{
          lam[j] += ybar[j];
          for (int m = 0; m < i; m++) if (A[i][m] != 0.0) kbar[m][j] += (dt * A[i][m]) * ybar[j];
        }}
      }}
    }}
    store(lam0, B, b0, NZ, lam); store(gth, B, b0, NP, gthv); store(gsg, B, b0, NS, gsgv);
  }}
}}
"""

_SENSITIVITY = r"""
extern "C" void tvm_forward_sensitivity(int64_t B, int64_t N, const double* grid, const double* z0, const double* th,
                                        const double* sg, const double* rc, double bound, double* zT, double* ST,
                                        int64_t* fail, int64_t* bad, int threads) {{
  const int64_t nblk = (B + LANES - 1) / LANES;
  #pragma omp parallel for num_threads(threads) schedule(dynamic, 1)
  for (int64_t blk = 0; blk < nblk; blk++) {{
    const int64_t b0 = blk * LANES;
    V z[NZ], thv[NP > 0 ? NP : 1], sgv[NS], rcv[NR > 0 ? NR : 1], k[NSTAGE][NZ], y[NZ];
    V S[NZ * NP], kS[NSTAGE][NZ * NP], yS[NZ * NP];
    M ok[NC > 0 ? NC : 1], okacc[NC > 0 ? NC : 1];
    int64_t failv[LANES];
    for (int l = 0; l < LANES; l++) failv[l] = -1;
    for (int c = 0; c < NC; c++) okacc[c] = MTRUE;
    load(z0, B, b0, NZ, z); load(th, B, b0, NP, thv); load(sg, B, b0, NS, sgv); load(rc, B, b0, NR, rcv);
    for (int j = 0; j < NZ * NP; j++) S[j] = C(0.0);
    for (int64_t s = 0; s <= N; s++) {{
      if (check(z, bound, s, B, b0, failv) || s == N) break;
      const double t0 = grid[s], t1 = grid[s + 1], dt = t1 - t0;
      for (int i = 0; i < NSTAGE; i++) {{
        stage_input(i, dt, z, k, y);
        for (int j = 0; j < NZ * NP; j++) {{
          V acc = C(0.0);
          for (int m = 0; m < i; m++) if (A[i][m] != 0.0) acc += A[i][m] * kS[m][j];
          yS[j] = i ? S[j] + dt * acc : S[j];
        }}
        rhs_jvp(stage_time(i, t0, t1, dt), y, thv, sgv, rcv, yS, k[i], kS[i], ok);
        for (int c = 0; c < NC; c++) okacc[c] &= ok[c];
      }}
      for (int j = 0; j < NZ; j++) {{
        V acc = C(0.0);
        for (int i = 0; i < NSTAGE; i++) if (BW[i] != 0.0) acc += BW[i] * k[i][j];
        z[j] = z[j] + dt * acc;
      }}
      for (int j = 0; j < NZ * NP; j++) {{
        V acc = C(0.0);
        for (int i = 0; i < NSTAGE; i++) if (BW[i] != 0.0) acc += BW[i] * kS[i][j];
        S[j] = S[j] + dt * acc;
      }}
    }}
    store(zT, B, b0, NZ, z); store(ST, B, b0, NZ * NP, S);
    finish(B, b0, failv, okacc, fail, bad);
  }}
}}
"""


def _inputs(rhs: RhsProgram) -> dict:
    names = {("t", 0): "C(t_)"}
    names.update({("z", i): f"z[{i}]" for i in range(rhs.n_z)})
    names.update({("theta", i): f"th[{i}]" for i in range(rhs.n_theta)})
    names.update({("sig", i): f"sg[{i}]" for i in range(rhs.n_sig)})
    names.update({("rc", i): f"rc[{i}]" for i in range(rhs.n_rc)})
    return names


_SIGNATURE = "double t_, const V* z, const V* th, const V* sg, const V* rc"


def _rhs_source(rhs: RhsProgram) -> str:
    outputs = [(f"out[{i}]", v) for i, v in enumerate(rhs.zdot)] + [(f"ok[{c}]", v) for c, (v, _) in enumerate(rhs.checks)]
    body = emit(outputs, _inputs(rhs))
    return f"static void rhs({_SIGNATURE}, V* out, M* ok) {{\n" + "\n".join(body) + "\n}\n"


def _vjp_source(rhs: RhsProgram) -> str:
    p = rhs.program
    lam = [p.input(("lam", i)) for i in range(rhs.n_z)]
    wrt = rhs.inputs("z", rhs.n_z) + rhs.inputs("theta", rhs.n_theta) + rhs.inputs("sig", rhs.n_sig)
    grads = ad.vjp(rhs.zdot, lam, wrt, p)
    nz, nt = rhs.n_z, rhs.n_theta
    outputs = [(f"gz[{i}]", g) for i, g in enumerate(grads[:nz])]
    outputs += [(f"+=gth[{i}]", g) for i, g in enumerate(grads[nz : nz + nt])]
    outputs += [(f"+=gsg[{i}]", g) for i, g in enumerate(grads[nz + nt :])]
    names = _inputs(rhs) | {("lam", i): f"lam[{i}]" for i in range(rhs.n_z)}
    body = emit(outputs, names)
    return f"static void rhs_vjp({_SIGNATURE}, const V* lam, V* gz, V* gth, V* gsg) {{\n" + "\n".join(body) + "\n}\n"


def _jvp_source(rhs: RhsProgram) -> str:
    p, nz, nt = rhs.program, rhs.n_z, rhs.n_theta
    theta = rhs.inputs("theta", nt)
    outputs = [(f"out[{i}]", v) for i, v in enumerate(rhs.zdot)] + [(f"ok[{c}]", v) for c, (v, _) in enumerate(rhs.checks)]
    for j in range(nt):
        seeds = {p.input(("z", i)).idx: p.input(("S", i * nt + j)) for i in range(nz)}
        seeds[theta[j].idx] = 1.0
        outputs += [(f"Sdot[{i * nt + j}]", d) for i, d in enumerate(ad.jvp(rhs.zdot, seeds, p))]
    names = _inputs(rhs) | {("S", i): f"S[{i}]" for i in range(nz * nt)}
    body = emit(outputs, names)
    return f"static void rhs_jvp({_SIGNATURE}, const V* S, V* out, V* Sdot, M* ok) {{\n" + "\n".join(body) + "\n}\n"


def _driver(rhs: RhsProgram, method: str, template: str) -> str:
    c, a, b = SCHEMES[method]
    rows = ", ".join("{" + ", ".join(repr(float(x)) for x in (list(r) + [0.0] * (len(c) - len(r)))) + "}" for r in a)
    return template.format(nx=rhs.n_x, nz=rhs.n_z, np_=rhs.n_theta, ns=rhs.n_sig, nr=rhs.n_rc, nc=len(rhs.checks),
                           nstage=len(c), c=", ".join(map(repr, c)), a=rows, b=", ".join(map(repr, b)))


def _ptr(t: Tensor | None) -> ctypes.c_void_p:
    return ctypes.c_void_p(0 if t is None else t.data_ptr())


def _rows(t: Tensor, B: int, n: int) -> Tensor:
    """``t`` as a contiguous float64 ``(B, n)`` array (at least one column, for the C side)."""
    return t.detach().to(torch.float64).reshape(B, n).contiguous() if n else torch.zeros(B, 1, dtype=torch.float64)


@dataclass
class Kernel:
    """The compiled rollout of one traced right-hand side with one scheme (see the module docstring)."""

    rhs: RhsProgram
    method: str
    lib: ctypes.CDLL
    sensitivity_lib: ctypes.CDLL | None = None

    def _common(self, grid, theta, sig, rc):
        B = theta.shape[0]
        r = self.rhs
        return B, grid.contiguous(), _rows(theta, B, r.n_theta), _rows(sig, B, r.n_sig), _rows(rc, B, r.n_rc)

    def state_storage(self, B: int, N: int) -> Tensor:
        """Storage for the step states of a rollout that will be differentiated in reverse mode."""
        blocks = math.ceil(B / LANES)
        return torch.empty((N + 1) * blocks * self.rhs.n_z * LANES, dtype=torch.float64)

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
        """Integrate with the sensitivities; returns ``(z(T), ∂z(T)/∂θ (B, n_z, P), fail, bad)``."""
        if self.sensitivity_lib is None:
            self.sensitivity_lib = build(self.source(sensitivity=True), _announce(self, "forward sensitivities"))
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

    def source(self, sensitivity: bool = False) -> str:
        return kernel_source(self.rhs, self.method, sensitivity)


def kernel_source(rhs: RhsProgram, method: str, sensitivity: bool = False) -> str:
    """The C++ source of the rollout library (with the forward-sensitivity driver instead of the
    adjoint when ``sensitivity``)."""
    head = prelude()
    if sensitivity:
        template = _DRIVER[: _DRIVER.index('extern "C" void tvm_forward(')] + _SENSITIVITY
        return head + _rhs_source(rhs) + _jvp_source(rhs) + _driver(rhs, method, template)
    return head + _rhs_source(rhs) + _vjp_source(rhs) + _driver(rhs, method, _DRIVER)


def _announce(kernel_or_rhs, what: str) -> str:
    rhs = kernel_or_rhs.rhs if isinstance(kernel_or_rhs, Kernel) else kernel_or_rhs
    from ..codegen.cpp import cache_dir

    return (f"torchvm: compiling the fast path ({what}) of a {rhs.n_z}-state closed loop, "
            f"{len(rhs.program)} scalar operations — once; cached in {cache_dir()}")


def compile_kernel(rhs: RhsProgram, method: str) -> Kernel:
    """Build (or load from the cache) the rollout library of ``rhs`` with scheme ``method``."""
    if method not in SCHEMES:
        raise ValueError(f"the fast path integrates with {', '.join(SCHEMES)}, not {method!r}")
    lib = build(kernel_source(rhs, method), _announce(rhs, f"{method} rollout and its adjoint"))
    return Kernel(rhs, method, lib)
