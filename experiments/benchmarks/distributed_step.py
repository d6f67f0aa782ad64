"""Benchmark (not a test): one tuning step on 1 and on 2 ranks (torch.distributed, gloo, CPU).

    python -m experiments.benchmarks.distributed_step [--scenarios 500] [--horizon 5] [--steps 4] [--out FILE]

The laparoscopy loop with ``--scenarios`` random scenarios, each with its own RCM (paper Sec.
VI.C), RK4 at dt = 2 ms on the fast path, one thread per rank. A step is what the tuner does:
every rank simulates its shard, the costs are gathered, the gradients summed, Adam steps
(:func:`torchvm.tuning.all_costs`, :func:`torchvm.distributed.sum_gradients`). Each rank count
runs under ``torchrun``; the median step time of rank 0 (first step excluded) is reported with
the speed-up.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

from experiments.benchmarks.report import emit

from experiments.common import machine


def worker(scenarios: int, horizon: float, steps: int, out: str) -> None:
    import torch

    from torchvm import Integrator, Metric, distributed
    from torchvm.signals import sum_of_sines
    from torchvm.system import select_scenarios
    from torchvm.systems.laparoscopy import RANGES, laparoscopy_system
    from torchvm.tuning import all_costs

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    distributed.init_from_environment()
    system = laparoscopy_system(scenario_count=scenarios, seed=0, rcm_std=0.05)
    signals = sum_of_sines(scenarios, system.n_w, system.channels, RANGES, generator=torch.Generator().manual_seed(0))
    local = select_scenarios(system, distributed.shard(scenarios)) if distributed.world()[1] > 1 else None
    thetas = [p.theta for p in system.tunable.values()]
    opt = torch.optim.Adam(thetas, lr=1e-3)
    integrator = Integrator(dt=2e-3, horizon=horizon)
    times = []
    for _ in range(steps):
        tic = time.perf_counter()
        loss = all_costs(system, signals, Metric(), integrator, local).max()
        opt.zero_grad()
        loss.backward()
        distributed.sum_gradients(thetas)
        opt.step()
        times.append(time.perf_counter() - tic)
    if distributed.is_writer():
        Path(out).write_text(json.dumps({"times": times, "theta": [float(t) for t in thetas]}))


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=int, default=500)
    ap.add_argument("--horizon", type=float, default=5.0)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.scenarios, args.horizon, args.steps, args.worker)
        return ""
    results = {}
    for n in args.ranks:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            target = f.name
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={n}", "-m",
               "experiments.benchmarks.distributed_step",
               "--scenarios", str(args.scenarios), "--horizon", str(args.horizon), "--steps", str(args.steps), "--worker", target]
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"))
        if p.returncode != 0:
            raise RuntimeError(p.stderr[-3000:])
        results[n] = json.loads(Path(target).read_text())
        os.unlink(target)
    base = statistics.median(results[args.ranks[0]]["times"][1:])
    lines = [f"Laparoscopy tuning step, {args.scenarios} scenarios (one RCM each), T = {args.horizon:g} s, RK4 dt = 2 ms, "
             f"fast path, 1 thread per rank; {machine()}", "",
             "| ranks | step [s] (median) | speed-up | same parameters as 1 rank |", "|---:|---:|---:|---|"]
    for n, r in results.items():
        t = statistics.median(r["times"][1:])
        same = max(abs(a - b) for a, b in zip(r["theta"], results[args.ranks[0]]["theta"]))
        lines.append(f"| {n} | {t:.3f} | {base / t:.2f}× | max |Δθ| = {same:.1e} |")
    return emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
