"""Benchmark (not a test): the tuning step of the learned laparoscopy loop against the linear one.

    python -m experiments.benchmarks.learned_step [--quick] [--out FILE]

(On a shared machine, run it under ``flock LOCKFILE`` with one lock file for every benchmark, so that
no two benchmarks run at once.)

The learned loop has the EE-ref spring and the J1 and J4 dampers as learned elements with two hidden
layers of 32 (3 700 weights; ``experiments/learned_components.py``'s elements), the linear one the
paper's springs and dampers; both on the fast path, RK4 at dt = 2 ms, T = 5 s, the 7 scenarios of
Table III (``--count 50``: 50 random ones with one RCM each). Two steps are timed, in the same process,
alternating the two loops (so a change of machine load hits both):

- the Adam step of ``experiments/benchmarks/tuning_step.py``: rollout of every scenario + gradient of
  the worst cost (one adjoint pass) + the update;
- the SQP step: every scenario's cost and gradient ``(J (B,), G (B, P))`` (``scenario_gradients``,
  the min–max solver's evaluation; one batched adjoint pass).

The first call of each (tracing and compiling the kernels) is reported apart; the steady step is the
median of the following ones. The ratio learned ÷ linear is the figure of merit (target ≤ 3×).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from experiments.benchmarks.report import emit
from experiments.common import machine
from experiments.learned_components import LAPAROSCOPY_LEARNED
from torchvm import Integrator, Metric
from torchvm.rollout import rollout_costs, scenario_gradients, tunable_vector
from torchvm.signals import sum_of_sines
from torchvm.systems.laparoscopy import RANGES, laparoscopy_system, table3_signals

ROOT = Path(__file__).resolve().parents[2]


def build(count: int, learned: dict | None):
    options = {"learned": learned} if learned else {}
    if count == 7:
        system = laparoscopy_system(**options)
        return system, table3_signals(system.channels, system.n_w)
    system = laparoscopy_system(scenario_count=count, seed=0, rcm_std=0.05, **options)
    return system, sum_of_sines(count, system.n_w, system.channels, RANGES, generator=torch.Generator().manual_seed(0))


def steps(system, signals, integrator: Integrator):
    """The two timed steps of the module docstring, as callables."""
    thetas = [p.theta for p in system.tunable.values()]
    opt = torch.optim.Adam(thetas, lr=1e-6)  # a tiny step: the point stays where it was timed
    X = tunable_vector(system)[None]

    def adam():
        loss = rollout_costs(system, signals, Metric(), integrator).max()
        opt.zero_grad()
        loss.backward()
        opt.step()

    def sqp():
        scenario_gradients(system, signals, Metric(), integrator, X)

    return {"adam": adam, "sqp": sqp}


def timed(fn) -> float:
    tic = time.perf_counter()
    fn()
    return time.perf_counter() - tic


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a short horizon and hidden layers of 4 (a smoke test)")
    ap.add_argument("--count", type=int, default=7)
    ap.add_argument("--repeats", type=int, default=5, help="steady steps timed per loop and kind")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    hidden = [4, 4] if args.quick else [32, 32]
    horizon = 0.1 if args.quick else 5.0
    integrator = Integrator(method="rk4", dt=2e-3, horizon=horizon, fast=True)
    learned = {name: {"hidden": hidden, **o} for name, o in LAPAROSCOPY_LEARNED.items()}
    loops = {"linear": build(args.count, None), "learned": build(args.count, learned)}
    calls = {label: steps(system, signals, integrator) for label, (system, signals) in loops.items()}
    first = {(label, kind): timed(fn) for label in loops for kind, fn in calls[label].items()}
    times: dict = {key: [] for key in first}
    for _ in range(args.repeats):
        for label in loops:
            for kind, fn in calls[label].items():
                times[(label, kind)].append(timed(fn))
    steady = {key: statistics.median(v) for key, v in times.items()}
    weights = sum(p.theta.numel() for p in loops["learned"][0].tunable.values())
    lines = [f"Tuning step of the learned laparoscopy loop (EE-ref spring, J1/J4 dampers learned, hidden {hidden}; "
             f"{weights} parameters) vs the linear one (8), {args.count} scenarios, RK4 dt = 2 ms, T = {horizon:g} s, fast "
             f"path; {machine()}, 1 thread; same process, alternating; steady = median of {args.repeats}.", "",
             "| step | linear: first [s] | linear: steady [s] | learned: first [s] | learned: steady [s] | learned ÷ linear (steady) |",
             "|---|---:|---:|---:|---:|---:|"]
    for kind, label in (("adam", "Adam (rollout + gradient of the worst + update)"),
                        ("sqp", "SQP evaluation (every scenario's J and ∂J/∂θ)")):
        ratio = steady[("learned", kind)] / steady[("linear", kind)]
        lines.append(f"| {label} | {first[('linear', kind)]:.3f} | {steady[('linear', kind)]:.4f} | "
                     f"{first[('learned', kind)]:.3f} | {steady[('learned', kind)]:.4f} | {ratio:.2f}× |")
    lines.append("")
    lines.append("First calls include tracing and compiling the kernels (or loading them from the cache).")
    return emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
