"""Small helpers shared by the example scripts: trajectories under given inputs, atomic files."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

import torch
from torchdiffeq import odeint

from torchvm.closed_loop import ClosedLoop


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


def save_figure(fig, path: str | Path) -> Path:
    """Write a matplotlib figure atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=path.suffix, dir=path.parent)
    os.close(fd)
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)
    return path


def run_example(main: Callable, doc: str) -> None:
    """Command line of the example scripts: ``--quick`` and ``--out DIR``, one torch thread."""
    import argparse

    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short run (what the tests execute)")
    p.add_argument("--out", type=Path, default=Path("outputs/examples"), help="folder for the figures")
    a = p.parse_args()
    torch.set_num_threads(1)
    main(a.quick, a.out)
