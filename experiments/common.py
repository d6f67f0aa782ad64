"""Small helpers shared by the example scripts: trajectories under given inputs, atomic files."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Callable

import torch
from torchdiffeq import odeint

from torchvm.closed_loop import ClosedLoop
from torchvm.io import save_figure  # noqa: F401 - the examples' figure writer
from torchvm.io import write_atomic


@torch.no_grad()
def trajectory(
    cl: ClosedLoop,
    ts: torch.Tensor,
    w: Callable[[torch.Tensor], torch.Tensor] | None = None,
    batch: int = 1,
    rtol: float = 1e-7,
    atol: float = 1e-9,
) -> tuple[torch.Tensor, torch.Tensor]:
    """States (K, B, n_x) and outputs (K, B, n_y) at times ``ts`` (K,) for inputs ``w(t)`` (B, n_w),
    integrated by dopri5."""
    f = (lambda t: None) if w is None else w
    xs = odeint(lambda t, x: cl.dynamics(t, x, f(t))[0], cl.initial_state(batch), ts, method="dopri5", rtol=rtol, atol=atol)
    ys = torch.stack([cl.dynamics(t, x, f(t))[1] for t, x in zip(ts, xs)])
    return xs, ys


def machine() -> str:
    """The CPU model and core count of this machine (for result tables)."""
    try:
        model = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.machine()
    return f"{model}, {os.cpu_count()} cores"


def run_example(main: Callable, doc: str) -> None:
    """Command line of the example scripts: ``--quick`` and ``--out DIR``, one torch thread."""
    import argparse

    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short run (what the tests execute)")
    p.add_argument("--out", type=Path, default=Path("outputs/examples"), help="folder for the figures")
    a = p.parse_args()
    torch.set_num_threads(1)
    main(a.quick, a.out)


def open_results(out: Path, quick: bool) -> tuple[Path, dict]:
    """An experiment's ``OUT/results.json`` (``OUT`` created) and what it holds so far (``{}`` in the
    quick mode, which never builds on a full run's results). Single-threaded float64, as every
    experiment runs."""
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    return path, (json.loads(path.read_text()) if path.exists() and not quick else {})


def save_results(path: Path, results: dict) -> None:
    """``results`` written to ``path`` as JSON, atomically (no NaN)."""
    write_atomic(path, (json.dumps(results, indent=2, allow_nan=False) + "\n").encode())


def write_table(out: Path, text: str) -> None:
    """An experiment's Markdown table written to ``OUT/table.md`` (atomically) and printed."""
    write_atomic(out / "table.md", text.encode())
    print(text)
