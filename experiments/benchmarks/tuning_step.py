"""Benchmark (not a test): seconds per optimisation step, eager vs fast path.

    python -m experiments.benchmarks.tuning_step [--quick] [--threads 1] [--device cpu] [--out FILE]

One step = rollout of all scenarios + gradient + Adam update, exactly as the tuner does it
(RK4). Cases:

* the laparoscopy loop (paper Sec. VI.B–C) at T = 5 s, dt = 2 ms: the 7 scenarios of Table III,
  and 50 and 500 random scenarios with one RCM each (Sec. VI.C);
* the PD cart (Sec. VI.A), framework-built and hand-written, at T = 10 s, dt = 4 ms, with 7, 50
  and 500 sampled sinusoids;
* the PD cart with a learned force (``tests/user_systems.py``: an MLP 2-64-64-1, tanh; every
  weight tuned, 4 419 parameters), same horizon and signals;
* the quadruped (``torchvm.systems.quadruped``: solo12 on a floating base with four ground
  contacts, 10 parameters) at T = 1 s, dt = 0.2 ms: ``count`` pushes of 2 N·s over 50 ms in as many
  directions (``--cases quadruped --counts 20``).
* a user's own loop around a network (``tests/user_systems.py``'s ``TanhForceLoop``: a mass with an
  MLP 2-32-32-1 force, tanh, every weight tuned) at T = 5 s, dt = 10 ms (500 RK4 steps).

Every case runs in its own process (so its peak memory is its own): the fast path once with an
empty kernel cache (the first step includes tracing and compiling) and once with the cache
filled; the first and the steady-state step (median of the following ones) are reported with the
peak resident memory. The eager path is timed at a short horizon and scaled to the full one
(its cost is linear in the number of steps); that is marked "(scaled)". Ratios are to the
paper's 0.55 s (7 scenarios) and 3.93 s (50) per step, and eager ÷ fast for the steady step.
``--device cuda`` times the eager path on the GPU (the fast path is CPU-only).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments.benchmarks.report import emit
from experiments.common import machine
from torchvm.fast.rollout import GRADIENTS

ROOT = Path(__file__).resolve().parents[2]

PAPER = {7: 0.55, 50: 3.93}


def build(case: str, count: int, device: str):
    import torch

    from torchvm.signals import sine_bank, sum_of_sines

    if case == "quadruped":
        from torchvm.systems.quadruped import quadruped_pushes, quadruped_system

        system = quadruped_system(impulses=[2.0], directions=count, durations=[0.05], holes=[])
        return system.to(device), quadruped_pushes(system, count).to(device=device)
    if case == "laparoscopy":
        from torchvm.systems.laparoscopy import RANGES, laparoscopy_system, table3_signals

        if count == 7:
            system = laparoscopy_system()
            signals = table3_signals(system.channels, system.n_w)
        else:
            system = laparoscopy_system(scenario_count=count, seed=0, rcm_std=0.05)
            signals = sum_of_sines(count, system.n_w, system.channels, RANGES, generator=torch.Generator().manual_seed(0))
    elif case == "user_mlp":
        from tests.user_systems import TanhForceLoop

        system = TanhForceLoop()
        signals = sine_bank(count, 1, 0.5, 20.0, generator=torch.Generator().manual_seed(0))
    else:
        from tests.user_systems import MLPCart
        from torchvm.systems import PDCart
        from torchvm.systems.cart import pd_cart_closed_loop

        system = {"pd_cart_closed_form": PDCart, "pd_cart": pd_cart_closed_loop, "mlp_cart": MLPCart}[case](50.0, 5.0)
        signals = sine_bank(count, 3, generator=torch.Generator().manual_seed(0))
    return system.to(device), signals.to(device=device)


def worker(spec: dict) -> dict:
    """Run one case in this process; returns step times [s] and the peak memory [MB]."""
    import torch

    from torchvm import Integrator, Metric
    from torchvm.rollout import rollout_costs

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(spec["threads"])
    system, signals = build(spec["case"], spec["count"], spec["device"])
    integrator = Integrator(method="rk4", dt=spec["dt"], horizon=spec["horizon"], fast=spec["fast"], gradient=spec["gradient"])
    networks = ("mlp_cart", "user_mlp")  # every weight tuned
    thetas = list(system.parameters()) if spec["case"] in networks else [p.theta for p in system.tunable.values()]
    opt = torch.optim.Adam(thetas, lr=1e-3)
    times = []
    for _ in range(spec["steps"]):
        if spec["device"] == "cuda":
            torch.cuda.synchronize()
        tic = time.perf_counter()
        loss = rollout_costs(system, signals, Metric(), integrator).max()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if spec["device"] == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - tic)
    return {"times": times, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run(spec: dict, cache: str) -> dict:
    env = dict(os.environ, TORCHVM_CACHE=cache)
    p = subprocess.run([sys.executable, "-m", "experiments.benchmarks.tuning_step", "--worker", json.dumps(spec)],
                       capture_output=True, text=True, env=env, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"worker {spec} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short horizons, small counts (a smoke test)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--steps", type=int, default=4, help="steps per case (the first is reported apart)")
    ap.add_argument("--eager-horizon", type=float, default=0.2, help="horizon [s] of the timed eager steps")
    ap.add_argument("--gradient", default="adjoint", choices=GRADIENTS)
    ap.add_argument("--cases", nargs="+", default=["laparoscopy", "pd_cart", "pd_cart_closed_form", "mlp_cart", "user_mlp"])
    ap.add_argument("--counts", type=int, nargs="+", default=None)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return ""
    counts = args.counts or ([7, 50] if args.quick else [7, 50, 500])
    lines = [
        f"Seconds per optimisation step (rollout + gradient ({args.gradient}) + Adam), RK4; "
        f"{machine()}, {args.threads} thread(s), device {args.device}",
        "",
        "| system | scenarios | T [s] | path | first step, cold cache | first step, warm cache | steady step | peak memory [MB] | vs paper | eager ÷ fast |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    warm_cache = tempfile.mkdtemp(prefix="torchvm-bench-")
    for case in args.cases:
        horizon, dt = {"laparoscopy": (5.0, 2e-3), "quadruped": (1.0, 2e-4), "user_mlp": (5.0, 1e-2)}.get(case, (10.0, 4e-3))
        if args.quick:
            horizon = {"laparoscopy": 0.5, "quadruped": 0.05}.get(case, 1.0)
        for count in counts:
            base = dict(case=case, count=count, threads=args.threads, device=args.device, dt=dt, gradient=args.gradient)
            rows = []
            if args.device == "cpu":
                with tempfile.TemporaryDirectory(prefix="torchvm-cold-") as cold:
                    first = run({**base, "fast": True, "horizon": horizon, "steps": 1}, cold)
                warm = run({**base, "fast": True, "horizon": horizon, "steps": args.steps}, warm_cache)
                warm = run({**base, "fast": True, "horizon": horizon, "steps": args.steps}, warm_cache)  # cache filled now
                rows.append(("fast", first["times"][0], warm["times"][0], statistics.median(warm["times"][1:]), warm["peak_mb"], ""))
            short = min(args.eager_horizon, horizon)
            eager = run({**base, "fast": False, "horizon": short, "steps": max(2, args.steps // 2)}, warm_cache)
            scale = horizon / short
            note = " (scaled)" if scale != 1 else ""
            rows.append(("eager", eager["times"][0] * scale, None, statistics.median(eager["times"][1:]) * scale,
                         eager["peak_mb"], note))
            eager_steady = rows[-1][3]
            for path, cold_t, warm_t, steady, peak, note in rows:
                paper = f"{steady / PAPER[count]:.3f}× of {PAPER[count]} s" if case == "laparoscopy" and count in PAPER else "-"
                warm_s = "-" if warm_t is None else f"{warm_t:.3f}"
                ratio = f"{eager_steady / steady:.0f}×" if path == "fast" else "-"
                lines.append(f"| {case} | {count} | {horizon:g} | {path} | {cold_t:.3f}{note} | {warm_s} | {steady:.3f}{note} | "
                             f"{peak:.0f} | {paper} | {ratio} |")
            print(lines[-len(rows):][0], flush=True)
    return emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
