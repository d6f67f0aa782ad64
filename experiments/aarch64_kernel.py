"""The portable path on another architecture: a closed loop's rollout kernel built for aarch64
(Debian's ``g++-aarch64-linux-gnu``, static, 2 lanes, no libmvec) runs under ``qemu-aarch64`` and
gives this machine's costs and gradients.

    python -m experiments.aarch64_kernel [--quick] [--out FILE]

The same generated source as on this machine (the laparoscopy loop of paper Sec. VI.B, the 7
scenarios of Table III; ``--quick``: the framework PD cart) gets a small ``main`` that reads the
rollout's inputs from a file, integrates them (``tvm_forward``), runs the discrete adjoint with
``∂L/∂z(T) = 1`` (``tvm_backward``) and writes ``z(T)`` and the parameter gradients back. They are
compared with the native fast kernel (AVX, libmvec) and with the eager torchdiffeq path.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from torchvm import Integrator, Metric
from torchvm.codegen.build import Target, target
from torchvm.fast.kernel import kernel_source
from torchvm.fast.rollout import kernel_for, kernel_inputs
from torchvm.rollout import ClosedLoopODE, final_state

CROSS, QEMU = "aarch64-linux-gnu-g++", "qemu-aarch64"

HARNESS = r"""
#include <cstdio>
// Reads B, N, bound, grid, z0, th, sg, rc (float64, C order, at least one column each) from
// argv[1]; writes z(T), fail, bad, dL/dtheta, dL/dsig for dL/dz(T) = 1 to argv[2].
int main(int argc, char** argv) {
  if (argc != 3) return 2;
  FILE* f = std::fopen(argv[1], "rb");
  int64_t B, N;
  double bound;
  if (!f || std::fread(&B, 8, 1, f) != 1 || std::fread(&N, 8, 1, f) != 1 || std::fread(&bound, 8, 1, f) != 1) return 3;
  std::vector<double> grid(N + 1), z0(B * NZ), th(B * NP1), sg(B * NS), rc(B * NR1);
  for (auto* v : {&grid, &z0, &th, &sg, &rc})
    if (std::fread(v->data(), 8, v->size(), f) != v->size()) return 4;
  std::fclose(f);
  const int64_t nblk = (B + LANES - 1) / LANES;
  std::vector<double> states((N + 1) * nblk * NZ * LANES), zT(B * NZ), lamT(B * NZ, 1.0), lam0(B * NZ), gth(B * NP1), gsg(B * NS);
  std::vector<int64_t> fail(B), bad(B);
  tvm_forward(B, N, grid.data(), z0.data(), th.data(), sg.data(), rc.data(), bound, zT.data(), states.data(), fail.data(),
              bad.data(), 1);
  tvm_backward(B, N, grid.data(), states.data(), th.data(), sg.data(), rc.data(), lamT.data(), lam0.data(), gth.data(),
               gsg.data(), 1);
  FILE* g = std::fopen(argv[2], "wb");
  std::fwrite(zT.data(), 8, zT.size(), g);
  std::fwrite(fail.data(), 8, fail.size(), g);
  std::fwrite(bad.data(), 8, bad.size(), g);
  std::fwrite(gth.data(), 8, gth.size(), g);
  std::fwrite(gsg.data(), 8, gsg.size(), g);
  std::fclose(g);
  return 0;
}
"""

#: The cross target: what ``torchvm.codegen.build.target`` would probe on a generic aarch64 Debian.
AARCH64 = Target(compiler=CROSS, version="cross", arch_flags=(), lanes=2, openmp=False, mvec_prefix=None,
                 machine="aarch64", libc="glibc (static)", isa="armv8-a")


def available() -> bool:
    return shutil.which(CROSS) is not None and shutil.which(QEMU) is not None


def system_and_signals(quick: bool):
    if quick:
        from torchvm.signals import sine_bank
        from torchvm.systems.cart import pd_cart_closed_loop

        return pd_cart_closed_loop(), sine_bank(5, 3, 0.5, 100.0, torch.Generator().manual_seed(0)), Integrator(dt=4e-3, horizon=0.5)
    from torchvm.systems.laparoscopy import laparoscopy_system, table3_signals

    system = laparoscopy_system()
    return system, table3_signals(system.channels, system.n_w), Integrator(dt=2e-3, horizon=1.0)


def compare(quick: bool, workdir: Path) -> dict:
    """Costs and parameter gradients on aarch64 (qemu), natively and eagerly; seconds taken."""
    system, signals, integ = system_and_signals(quick)
    metric = Metric()
    func = ClosedLoopODE(system, signals, metric, integ.bound)
    z0 = func.initial()
    B = z0.shape[0]
    kernel = kernel_for(system, metric, signals.amplitude.shape[1], integ.method, z0.shape[-1] - metric.n_states)
    grid, theta, sig, rc = kernel_inputs(system, signals, integ, B)
    rhs = kernel.rhs

    def wide(t, n):  # the C side's layout: at least one column
        return (t.detach().reshape(B, n) if n else torch.zeros(B, 1, dtype=torch.float64)).contiguous().numpy()

    source = kernel_source(rhs, integ.method, False, AARCH64) + HARNESS
    (workdir / "kernel.cpp").write_text(source)
    tic = time.perf_counter()
    subprocess.run([CROSS, "-O2", "-std=c++17", "-static", "-fno-math-errno", "-ffp-contract=off", "-o", str(workdir / "rollout"),
                    str(workdir / "kernel.cpp")], check=True, capture_output=True, text=True)
    compile_s = time.perf_counter() - tic
    with open(workdir / "in.bin", "wb") as f:
        np.array([B, grid.shape[0] - 1], dtype=np.int64).tofile(f)
        np.array([integ.bound], dtype=np.float64).tofile(f)
        for a in (grid.numpy(), wide(z0, rhs.n_z), wide(theta, rhs.n_theta), wide(sig, rhs.n_sig), wide(rc, rhs.n_rc)):
            np.ascontiguousarray(a, dtype=np.float64).tofile(f)
    tic = time.perf_counter()
    subprocess.run([QEMU, str(workdir / "rollout"), str(workdir / "in.bin"), str(workdir / "out.bin")], check=True)
    qemu_s = time.perf_counter() - tic
    out = np.fromfile(workdir / "out.bin", dtype=np.float64)
    zT = torch.from_numpy(out[: B * rhs.n_z].reshape(B, rhs.n_z).copy())
    gth = torch.from_numpy(out[B * rhs.n_z + 2 * B : B * rhs.n_z + 2 * B + B * max(rhs.n_theta, 1)].reshape(B, -1)[:, : rhs.n_theta].copy())

    states = kernel.state_storage(B, grid.shape[0] - 1)
    with torch.no_grad():
        native_zT, _, _ = kernel.forward(grid, z0, theta, sig, rc, integ.bound, states)
    _, native_gth, _ = kernel.backward(grid, states, theta, sig, rc, torch.ones_like(native_zT))
    with torch.no_grad():
        eager = final_state(system, signals, metric, replace(integ, fast=False))
    cost = lambda z: metric.cost(z[:, -metric.n_states :])  # noqa: E731
    return {"system": "PD cart (framework)" if quick else "laparoscopy, Table III", "scenarios": B, "steps": grid.shape[0] - 1,
            "aarch64": cost(zT), "native": cost(native_zT), "eager": cost(eager), "grad_aarch64": gth, "grad_native": native_gth,
            "compile_s": compile_s, "qemu_s": qemu_s}


def relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b).abs() / b.abs().clamp_min(1e-300)).max())


def main(argv=None) -> str:
    from experiments.benchmarks.report import emit
    from experiments.common import machine

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the PD cart instead of the laparoscopy loop")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    if not available():
        raise SystemExit(f"needs {CROSS} and {QEMU} (Debian: apt-get install g++-aarch64-linux-gnu qemu-user)")
    with tempfile.TemporaryDirectory() as tmp:
        r = compare(args.quick, Path(tmp))
    native = target()
    lines = [f"The rollout kernel built for aarch64 ({CROSS} -O2 -static, 2 lanes, no libmvec) under {QEMU}, beside the "
             f"native build ({native.describe()}) and the eager path; {machine()}", "",
             "| system | scenarios | RK4 steps | max rel. cost diff aarch64 vs native | vs eager | max rel. gradient diff aarch64 vs native | cross compile [s] | qemu run [s] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|",
             f"| {r['system']} | {r['scenarios']} | {r['steps']} | {relative(r['aarch64'], r['native']):.1e} | "
             f"{relative(r['aarch64'], r['eager']):.1e} | {relative(r['grad_aarch64'], r['grad_native']):.1e} | "
             f"{r['compile_s']:.1f} | {r['qemu_s']:.1f} |", "",
             "costs (aarch64): " + ", ".join(f"{v:.12g}" for v in r["aarch64"].tolist())]
    return emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
