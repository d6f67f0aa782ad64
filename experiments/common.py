"""Small helpers shared by the example scripts: trajectories under given inputs, atomic files."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Callable

import torch
from torchdiffeq import odeint

from torchvm.closed_loop import ClosedLoop
from torchvm.io import save_figure  # noqa: F401 - the examples' figure writer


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
