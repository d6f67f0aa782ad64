"""Benchmark torchvm's batched rigid-body dynamics against Pinocchio on the bundled Panda.

For batch sizes N (default 1, 64, 1024, 16384) this times

- torchvm's eager ``rnea``, ``crba``, ``forward_dynamics`` on a batch of N random states
  (float64 and float32, ``torch.no_grad``, after warm-up; median of several repeats),
- the same three compiled for the Panda (:class:`torchvm.rigid.compiled.CompiledDynamics`,
  float64; the compile happens before the timing and is cached),
- Pinocchio ``rnea``, ``crba``, ``aba`` (float64 numpy, C++) called in a Python loop over the same
  states (for N > ``--pin-subset`` the loop runs over the first ``--pin-subset`` states only; the
  time per sample is reported either way; the Python call overhead is included),

and prints a markdown table of µs per sample and the ratios to Pinocchio (< 1: torchvm is faster
per sample), all measured in the same process. Pinocchio always runs in float64.

Usage::

    python -m experiments.benchmarks.dynamics [--quick] [--out FILE] [--threads T]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pinocchio as pin
import torch

ROOT = Path(__file__).resolve().parents[2]
URDF_PATH = ROOT / "torchvm" / "rigid" / "data" / "panda.urdf"

from torchvm.io import write_atomic

from experiments.common import machine


def time_per_call(fn: Callable[[], object], repeats: int, min_time: float = 0.02) -> float:
    """Median over ``repeats`` of the mean wall time (s) of one ``fn()`` call.

    Each repeat calls ``fn`` as many times as needed to last at least ``min_time`` seconds
    (the count is fixed after a calibration call). One untimed warm-up call precedes.
    """
    fn()
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-9)
    inner = max(1, int(min_time / once))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        samples.append((time.perf_counter() - t0) / inner)
    return statistics.median(samples)


def random_states(n_samples: int, lower: np.ndarray, upper: np.ndarray, seed: int = 0) -> dict[str, np.ndarray]:
    """Random Panda states (float64): q uniform in the joint limits, qd, qdd, tau standard normal.

    Returns a dict of arrays of shape (n_samples, 7).
    """
    rng = np.random.default_rng(seed)
    n = lower.shape[0]
    return {
        "q": rng.uniform(lower, upper, size=(n_samples, n)),
        "qd": rng.normal(size=(n_samples, n)),
        "qdd": rng.normal(size=(n_samples, n)),
        "tau": rng.normal(size=(n_samples, n)),
    }


def pinocchio_times(states: dict[str, np.ndarray], repeats: int) -> dict[str, float]:
    """µs per sample of Pinocchio rnea/crba/aba looped over the given states (float64)."""
    model = pin.buildModelFromUrdf(str(URDF_PATH))
    data = model.createData()
    q, qd, qdd, tau = (np.ascontiguousarray(states[k]) for k in ("q", "qd", "qdd", "tau"))
    m = q.shape[0]

    def loop_rnea() -> None:
        for i in range(m):
            pin.rnea(model, data, q[i], qd[i], qdd[i])

    def loop_crba() -> None:
        for i in range(m):
            pin.crba(model, data, q[i])

    def loop_aba() -> None:
        for i in range(m):
            pin.aba(model, data, q[i], qd[i], tau[i])

    return {
        name: time_per_call(fn, repeats) / m * 1e6
        for name, fn in (("rnea", loop_rnea), ("crba", loop_crba), ("forward_dynamics", loop_aba))
    }


def torchvm_times(states: dict[str, np.ndarray], repeats: int) -> dict[tuple[str, str], float]:
    """µs per sample of torchvm rnea/crba/forward_dynamics on the whole batch of states:
    ``{(op, variant): µs}`` for the variants eager float64, eager float32 and compiled float64."""
    from torchvm import crba, forward_dynamics, load_robot, rnea
    from torchvm.rigid.compiled import CompiledDynamics

    out = {}
    for variant, dtype in (("eager float64", torch.float64), ("eager float32", torch.float32), ("compiled float64", torch.float64)):
        model = load_robot("panda").to(dtype)
        q, qd, qdd, tau = (torch.as_tensor(states[k], dtype=dtype) for k in ("q", "qd", "qdd", "tau"))
        if variant.startswith("compiled"):
            c = CompiledDynamics(model)
            ops = {"rnea": lambda: c.rnea(q, qd, qdd), "crba": lambda: c.crba(q),
                   "forward_dynamics": lambda: c.forward_dynamics(q, qd, tau)}
        else:
            ops = {"rnea": lambda: rnea(model, q, qd, qdd), "crba": lambda: crba(model, q),
                   "forward_dynamics": lambda: forward_dynamics(model, q, qd, tau)}
        with torch.no_grad():
            for name, fn in ops.items():
                for _ in range(2):  # warm-up (compile, allocator, lazy init)
                    fn()
                out[(name, variant)] = time_per_call(fn, repeats) / q.shape[0] * 1e6
    return out


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke test: N = 1, 64 and few repeats")
    parser.add_argument("--out", type=Path, default=None, help="also write the markdown table to this file")
    parser.add_argument("--repeats", type=int, default=None, help="timing repeats (default 7, quick 3)")
    parser.add_argument("--pin-subset", type=int, default=2048, help="max states in the Pinocchio loop")
    parser.add_argument("--skip-torchvm", action="store_true", help="time Pinocchio only")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    sizes = [1, 64] if args.quick else [1, 64, 1024, 16384]
    repeats = args.repeats or (3 if args.quick else 7)
    model = pin.buildModelFromUrdf(str(URDF_PATH))
    all_states = random_states(max(sizes), model.lowerPositionLimit, model.upperPositionLimit)

    variants = ("eager float64", "eager float32", "compiled float64")
    rows = []
    for n_samples in sizes:
        states = {k: v[:n_samples] for k, v in all_states.items()}
        n_pin = min(n_samples, args.pin_subset)
        pin_us = pinocchio_times({k: v[:n_pin] for k, v in states.items()}, repeats)
        tv = {} if args.skip_torchvm else torchvm_times(states, repeats)
        for op in ("rnea", "crba", "forward_dynamics"):
            rows.append((op, n_samples, n_pin, [tv.get((op, v), float("nan")) for v in variants], pin_us[op]))
        print(f"done N={n_samples}", flush=True)

    lines = [
        "# torchvm vs Pinocchio: Panda (7 DOF) dynamics, µs per sample",
        "",
        f"- machine: {machine()}, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), pinocchio {pin.__version__}; CPU; repeats {repeats} (median)",
        "- torchvm: one batched call on N states (eager: the PyTorch functions; compiled: "
        "torchvm.rigid.compiled.CompiledDynamics, C++ generated from the same functions). Pinocchio: float64, "
        f"a Python loop of single-state calls (loop overhead included) over min(N, {args.pin_subset}) of the same "
        "states (rnea, crba, aba); time per sample = loop time / states looped.",
        "- ratio = torchvm / Pinocchio (< 1: torchvm faster per sample).",
        "",
        "| op | N | eager f64 | eager f32 | compiled f64 | pinocchio | eager f64 / pin | compiled / pin |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for op, n_samples, n_pin, (e64, e32, c64), pu in rows:
        lines.append(f"| {op} | {n_samples} | {e64:.3f} | {e32:.3f} | {c64:.3f} | {pu:.3f} | {e64 / pu:.3f} | {c64 / pu:.3f} |")
    table = "\n".join(lines) + "\n"
    print(table)
    if args.out is not None:
        write_atomic(args.out, table.encode())
    return table


if __name__ == "__main__":
    main()
