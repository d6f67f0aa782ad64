"""Which fixed step keeps the laparoscopy costs accurate (not a test): RK4 at several steps
against a tight adaptive reference.

    python -m experiments.benchmarks.integrator_accuracy [--scenarios table3|random50] [--quick]

The reference is torchvm's eager rollout with torchdiffeq's dopri5 at ``rtol = 1e-10``,
``atol = 1e-12`` (its own accuracy is checked against the same run at 1e-9/1e-11); the fixed-step
rollouts run on the fast path. Both at the initial parameters (θ = 6.91) and at the paper's tuned
ones (Table II), over the tuning horizon 2π s. Prints a markdown table: step, RHS calls per
rollout, largest relative cost error over the scenarios.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch


from experiments.benchmarks.report import emit
from torchvm import Integrator, Metric
from torchvm.rollout import rollout_costs
from torchvm.systems.laparoscopy import RANGES, laparoscopy_system, table3_signals

#: Paper Table II, final column (7 scenarios): stiffnesses [N/m], dampings [N s/m, N m s/rad].
PAPER_TUNED = {"ee_ref_spring.stiffness": 3056.4, "base_vi_spring.stiffness": 1368.4, "ee_vi_spring.stiffness": 2993.7,
               "ee_ref_damper.damping": 30.1, "base_vi_damper.damping": 25.8, "ee_vi_damper.damping": 28.8,
               "j1_damper.damping": 0.421, "j4_damper.damping": 5.29}


def setup(kind: str):
    if kind == "table3":
        loop = laparoscopy_system()
        return loop, table3_signals(loop.channels, loop.n_w)
    from torchvm.signals import sum_of_sines

    loop = laparoscopy_system(scenario_count=50, seed=0, rcm_std=0.05)
    return loop, sum_of_sines(50, loop.n_w, loop.channels, RANGES, generator=torch.Generator().manual_seed(0))


def set_values(loop, values):
    with torch.no_grad():
        for name, v in values.items():
            loop.tunable[name].theta.copy_(loop.tunable[name].theta_of(v))


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", choices=["table3", "random50"], default="table3")
    ap.add_argument("--horizon", type=float, default=2 * math.pi)
    ap.add_argument("--steps", type=float, nargs="+", default=[1e-3, 2e-3, 4e-3, 5e-3, 8e-3])
    ap.add_argument("--quick", action="store_true", help="short horizon, loose reference (smoke test)")
    ap.add_argument("--out", type=Path, help="also write the table here (markdown)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    horizon = 0.2 if args.quick else args.horizon
    tolerances = [(1e-7, 1e-9)] if args.quick else [(1e-9, 1e-11), (1e-10, 1e-12)]
    loop, sig = setup(args.scenarios)
    lines = [f"Laparoscopy ({args.scenarios}), horizon {horizon:.4g} s: relative cost error vs dopri5 "
             f"(rtol {tolerances[-1][0]:g}, atol {tolerances[-1][1]:g})", "",
             "| parameters | method | step [ms] | RHS calls | max rel. cost error | time [s] |", "|---|---|---:|---:|---:|---:|"]
    for label, values in (("initial", None), ("paper tuned", PAPER_TUNED)):
        if values:
            set_values(loop, values)
        refs = []
        for rtol, atol in tolerances:
            tic = time.perf_counter()
            with torch.no_grad():
                refs.append(rollout_costs(loop, sig, Metric(), Integrator(method="dopri5", horizon=horizon, rtol=rtol, atol=atol)))
            elapsed = time.perf_counter() - tic
        ref = refs[-1]
        if len(refs) > 1:
            lines.append(f"| {label} | dopri5 1e-9 vs 1e-10 | - | - | {float(((refs[0] - ref).abs() / ref).max()):.2e} | - |")
        lines.append(f"| {label} | dopri5 (reference) | - | - | 0 | {elapsed:.1f} |")
        for dt in args.steps:
            tic = time.perf_counter()
            with torch.no_grad():
                c = rollout_costs(loop, sig, Metric(), Integrator(method="rk4", dt=dt, horizon=horizon))
            calls = 4 * math.ceil(horizon / dt)
            lines.append(f"| {label} | rk4 | {dt * 1e3:g} | {calls} | {float(((c - ref).abs() / ref).max()):.2e} | "
                         f"{time.perf_counter() - tic:.2f} |")
        print("\n".join(lines[-len(args.steps) - 2:]), file=sys.stderr, flush=True)  # progress
    return emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
