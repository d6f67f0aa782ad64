"""Benchmark (not a test): the laparoscopy tuning step against an earlier commit, alternated.

    flock LOCKFILE python -m experiments.benchmarks.baseline_step [--baseline 56209c2] [--counts 7 50] [--out FILE]

The baseline commit is checked out into a temporary git worktree. Two worker processes, one per tree
(each with its own kernel cache), build the same loop — the laparoscopy loop of
``experiments/benchmarks/tuning_step.py`` (RK4, dt = 2 ms, T = 5 s; 7 scenarios of Table III, or
``count`` random ones with one RCM each) — compile it and take one step; then the parent asks them
for steps in turn (this tree, the baseline, this tree, ...), so a change of machine load hits both
alike. One step = rollout of every scenario + gradient of the worst cost (adjoint) + Adam update,
as the tuner takes it. Reported: the minimum and the median of the steps of each, wall clock and
CPU time of the worker (the CPU time does not count the time the worker waited for a core).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from experiments.benchmarks.report import emit
from experiments.common import machine

ROOT = Path(__file__).resolve().parents[2]

#: The worker: the same code runs against either tree (it uses only what both have).
WORKER = r"""
import json, sys, time
import torch
torch.set_default_dtype(torch.float64)
torch.set_num_threads(1)
from torchvm import Integrator, Metric
from torchvm.rollout import rollout_costs
from experiments.benchmarks.tuning_step import build  # the same loop in both trees (56209c2 has it too)
system, signals = build("laparoscopy", int(sys.argv[1]), "cpu")
integrator = Integrator(method="rk4", dt=2e-3, horizon=5.0, fast=True, gradient="adjoint")
opt = torch.optim.Adam([p.theta for p in system.tunable.values()], lr=1e-6)
for line in sys.stdin:
    wall, cpu = time.perf_counter(), time.process_time()
    loss = rollout_costs(system, signals, Metric(), integrator).max()
    opt.zero_grad()
    loss.backward()
    opt.step()
    print(json.dumps([time.perf_counter() - wall, time.process_time() - cpu]), flush=True)
"""


class Worker:
    """A worker process on one tree: ``step()`` returns ``(wall, cpu)`` seconds of one step."""

    def __init__(self, tree: Path, count: int, cache: str):
        env = dict(os.environ, PYTHONPATH=str(tree), TORCHVM_CACHE=cache)
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER, str(count)], cwd=tree, env=env, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)

    def step(self) -> tuple[float, float]:
        self.proc.stdin.write("step\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the worker stopped (exit status {self.proc.wait()})")
        return tuple(json.loads(line))

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def compare(baseline: Path, count: int, rounds: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="torchvm-cache-") as c1, tempfile.TemporaryDirectory(prefix="torchvm-cache-") as c2:
        workers = {"this tree": Worker(ROOT, count, c1), "baseline": Worker(baseline, count, c2)}
        try:
            first = {name: w.step() for name, w in workers.items()}
            times: dict[str, list] = {name: [] for name in workers}
            for _ in range(rounds):
                for name, w in workers.items():
                    times[name].append(w.step())
        finally:
            for w in workers.values():
                w.close()
    out = {}
    for name, ts in times.items():
        wall, cpu = [t[0] for t in ts], [t[1] for t in ts]
        out[name] = {"first": first[name][0], "wall_min": min(wall), "wall_median": statistics.median(wall),
                     "cpu_min": min(cpu), "cpu_median": statistics.median(cpu)}
    return out


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="56209c2", help="the commit to compare with")
    ap.add_argument("--counts", type=int, nargs="+", default=[7, 50])
    ap.add_argument("--rounds", type=int, default=8, help="steps of each, alternated")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    lines = [f"The laparoscopy tuning step (rollout + gradient of the worst + Adam; RK4, dt = 2 ms, T = 5 s; fast path, "
             f"adjoint) of this tree ({head}) against {args.baseline}, one worker process each, steps alternated "
             f"({args.rounds} each after a first one); {machine()}, 1 thread.", "",
             "| scenarios | tree | first step [s] | steady wall min / median [s] | steady CPU min / median [s] | this tree ÷ baseline (CPU median) |",
             "|---:|---|---:|---:|---:|---:|"]
    with tempfile.TemporaryDirectory(prefix="torchvm-baseline-") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), args.baseline], cwd=ROOT, check=True,
                       capture_output=True)
        try:
            for count in args.counts:
                r = compare(tree, count, args.rounds)
                ratio = r["this tree"]["cpu_median"] / r["baseline"]["cpu_median"]
                for name, label in (("this tree", f"this tree ({head})"), ("baseline", args.baseline)):
                    t = r[name]
                    lines.append(f"| {count} | {label} | {t['first']:.2f} | {t['wall_min']:.3f} / {t['wall_median']:.3f} | "
                                 f"{t['cpu_min']:.3f} / {t['cpu_median']:.3f} | {f'{ratio:.3f}' if name == 'this tree' else ''} |")
                print(lines[-2], lines[-1], sep="\n", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
    return emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
