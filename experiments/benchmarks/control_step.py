"""Benchmark (not a test): latency of one control step of a deployed controller.

    python -m experiments.benchmarks.control_step [--steps 100000] [--eager-steps 2000] [--out FILE]

:class:`torchvm.deploy.ControllerRuntime.step` on a single measured state, for the laparoscopy
controller (virtual instrument, 3-DOF virtual structure) and the reaching controller of paper
Sec. IV.A (tanh spring and damper on the flange, no virtual structure), compiled (the default)
and eager, one thread. The states follow a slow sinusoid around the start pose so every step
sees a new input. Prints median and 99th-percentile latency in µs (goal: p99 < 1 ms).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]

from experiments.benchmarks.report import emit

from experiments.common import machine


def controllers():
    from experiments.reaching_obstacle import reaching_loop

    from torchvm.systems.laparoscopy import laparoscopy_system

    lap = laparoscopy_system()
    reach, _, _ = reaching_loop(saturating=True)
    # the reaching controller starts 0.25 m from its target: its tanh spring stores 1.2 J
    return {"laparoscopy (virtual instrument)": (lap.controller, lap.qc0, lap.q0, 1.0),
            "reaching (tanh spring + damper)": (reach.controller, None, reach.q0, 5.0)}


def latencies(runtime, q0: np.ndarray, steps: int) -> np.ndarray:
    runtime.reset(q0, np.zeros_like(q0))
    out = np.empty(steps)
    for k in range(steps):
        phase = 1e-3 * k
        q, qd = q0 + 1e-3 * np.sin(phase), 1e-3 * np.cos(phase) * np.ones_like(q0)
        tic = time.perf_counter()
        runtime.step(q, qd)
        out[k] = time.perf_counter() - tic
    return out * 1e6


def main(argv=None) -> str:
    from torchvm.deploy import ControllerRuntime

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--eager-steps", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    lines = [f"Control step latency [µs], one state, one thread, {machine()}", "",
             "| controller | path | steps | median | p99 | max |", "|---|---|---:|---:|---:|---:|"]
    for name, (controller, qc0, q0, energy) in controllers().items():
        q0 = q0.numpy()
        for compiled, steps in ((True, args.steps), (False, args.eager_steps)):
            runtime = ControllerRuntime(controller, "simulator", qc0=qc0, compiled=compiled, max_energy=energy)
            t = latencies(runtime, q0, steps)
            lines.append(f"| {name} | {'compiled' if compiled else 'eager'} | {steps} | {np.median(t):.1f} | "
                         f"{np.percentile(t, 99):.1f} | {t.max():.1f} |")
            print(lines[-1], flush=True)
    return emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
