"""Benchmark (not a test): time per tuning step versus scenario count on the PD cart.

    python experiments/benchmarks/tuning_step.py [--horizon 10] [--steps 4] [--counts 7 50 500]

One tuning step = batched rollout of all scenarios (RK4, dt = 4 ms) + backpropagation + Adam update,
measured by the sampled tuner itself (median over steps, first step dropped). Prints a markdown table
with the ratio to the 7-scenario time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from torchvm.metrics import Metric  # noqa: E402
from torchvm.rollout import Integrator  # noqa: E402
from torchvm.signals import sine_bank  # noqa: E402
from torchvm.systems import PDCart  # noqa: E402
from torchvm.systems.cart import pd_cart_closed_loop  # noqa: E402
from torchvm.tuning import TunerSettings, tune  # noqa: E402


SYSTEMS = {"pd_cart (framework)": pd_cart_closed_loop, "pd_cart_closed_form": PDCart}


def step_time(count: int, horizon: float, steps: int, system=PDCart) -> float:
    """Median wall time [s] of one sampled tuning step with ``count`` scenarios."""
    bank = sine_bank(count, 3, generator=torch.Generator().manual_seed(0))
    res = tune(system(50.0, 5.0), bank, Metric(), Integrator(horizon=horizon), TunerSettings(steps=steps + 1),
               progress=False)
    t = [r["elapsed_s"] for r in res.history]
    return statistics.median(b - a for a, b in zip(t[1:-1], t[2:]))


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizon", type=float, default=10.0, help="simulation horizon T [s]")
    ap.add_argument("--steps", type=int, default=4, help="timed steps per count")
    ap.add_argument("--counts", type=int, nargs="+", default=[7, 50, 500])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    lines = [f"PD cart, RK4 dt = 4 ms, T = {args.horizon:g} s, {args.threads} thread(s)", "",
             f"| system | scenarios | time per step [s] | ratio vs {args.counts[0]} |", "|---|---:|---:|---:|"]
    for name, system in SYSTEMS.items():
        times = {n: step_time(n, args.horizon, args.steps, system) for n in args.counts}
        base = times[args.counts[0]]
        lines += [f"| {name} | {n} | {t:.3f} | {t / base:.2f} |" for n, t in times.items()]
    text = "\n".join(lines)
    print(text)
    return text


if __name__ == "__main__":
    main()
