"""Benchmark (not a test): latency of the exported C99 control step beside the Python runtime's.

    python -m experiments.benchmarks.exported_step [--run RUN] [--steps 1000000] [--quick] [--out FILE]

The tuned laparoscopy controller (``RUN``, default the committed ``laparoscopy_7`` run, else the
nominal parameters) exported for the Franka target (:mod:`torchvm.export`), compiled by the system
C compiler (``cc -std=c99 -O2 -ffp-contract=off``) with its replay main, which times every call of
``tvm_step`` with the monotonic clock (``tvm_replay --bench``); beside it,
:meth:`torchvm.deploy.ControllerRuntime.step` (compiled kernel) timed with ``time.perf_counter``.
Both step through the same 10 000 inputs, cycled: a slow sinusoid around the start pose, so every
step sees a new state. One thread. Prints median, p99.9 and max in µs; the budget is the ~300 µs
that libfranka's 1 kHz torque callback leaves.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]

from experiments.common import machine
from experiments.benchmarks.report import emit

DEFAULT_RUN = ROOT / "experiments" / "results" / "laparoscopy" / "runs" / "laparoscopy_7"


def inputs(q0: np.ndarray, rows: int = 10_000) -> np.ndarray:
    """(rows, 2n + 6): q, q̇ on a slow sinusoid around ``q0``; the figure-8 reference and its rate."""
    k = np.arange(rows)[:, None]
    phase, t = 1e-3 * k, 1e-3 * k
    q = q0 + 1e-3 * np.sin(phase)
    qd = 1e-3 * np.cos(phase) * np.ones_like(q0)
    r = np.hstack([0.02 * np.sin(t), 0.01 * np.sin(2 * t), 0 * t])
    rd = np.hstack([0.02 * np.cos(t), 0.02 * np.cos(2 * t), 0 * t])
    return np.hstack([q, qd, r, rd])


def python_latencies(runtime, rows: np.ndarray, steps: int) -> np.ndarray:
    n = runtime.n_r
    runtime.reset(rows[0, :n], rows[0, n : 2 * n])
    out = np.empty(steps)
    for k in range(steps):
        x = rows[k % len(rows)]
        q, qd, r, rd = x[:n], x[n : 2 * n], x[2 * n : 2 * n + 3], x[2 * n + 3 :]
        tic = time.perf_counter()
        runtime.step(q, qd, r, rd)
        out[k] = time.perf_counter() - tic
    return out * 1e6


def main(argv=None) -> str:
    from torchvm.deploy import ControllerRuntime
    from torchvm.export import export
    from torchvm.systems.laparoscopy import laparoscopy_system

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, default=DEFAULT_RUN)
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--quick", action="store_true", help="10 000 steps")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    steps = 10_000 if args.quick else args.steps
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    if (args.run / "tuned_params.json").exists():
        runtime, label = ControllerRuntime.from_run(args.run, "franka"), args.run.name
    else:
        loop = laparoscopy_system()
        runtime, label = ControllerRuntime(loop.controller, "franka", qc0=loop.qc0), "nominal parameters"
        runtime.q0 = loop.q0.reshape(-1, 7)[0]
    rows = inputs(runtime.q0.numpy())
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        export(runtime, folder, {"run": label})
        exe = folder / "tvm_replay"
        subprocess.run([cc, "-std=c99", "-O2", "-ffp-contract=off", str(folder / "tvm_controller.c"),
                        str(folder / "replay.c"), "-I", str(folder), "-lm", "-o", str(exe)], check=True)
        np.savetxt(folder / "inputs.txt", rows, fmt="%.17g")
        done = subprocess.run([str(exe), "--bench", str(steps), str(folder / "inputs.txt")], check=True,
                              capture_output=True, text=True)
    fields = done.stdout.split()
    c = {fields[i]: float(fields[i + 1]) for i in range(0, len(fields), 2)}
    if c["faults"]:
        raise RuntimeError(f"the exported step faulted {c['faults']:.0f} times")
    t = python_latencies(runtime, rows, steps)
    lines = [f"Control step latency [µs], laparoscopy controller ({label}), Franka target, one state, one thread; "
             f"{machine()}; budget: ~300 µs per 1 kHz period (libfranka)", "",
             "| step | steps | median | p99.9 | max |", "|---|---:|---:|---:|---:|",
             f"| exported C99 (`tvm_step`, cc -O2) | {steps} | {c['median_us']:.2f} | {c['p999_us']:.2f} | {c['max_us']:.1f} |",
             f"| Python runtime (`ControllerRuntime.step`, compiled kernel) | {steps} | {np.median(t):.2f} | "
             f"{np.percentile(t, 99.9):.2f} | {t.max():.1f} |"]
    return emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
