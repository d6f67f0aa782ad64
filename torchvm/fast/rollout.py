"""Rollouts on the fast path: the compiled kernel of :mod:`torchvm.fast.kernel` behind an autograd
function, with the same results, errors and gradients as the eager torchdiffeq rollout.

:func:`final_state` is what :func:`torchvm.rollout.final_state` calls when
``Integrator.fast`` is set; it returns ``None`` where the fast path does not apply (adaptive
or non-CPU/non-float64 rollouts, torchdiffeq's adjoint, a system that cannot be traced — the
last one is said once per system), and the caller then runs the eager path.

Kernels are cached per system object and per everything the compiled program depends on (the
buffers' values, the modules' settings, the metric, the number of signal terms, the scheme), so
a changed system is traced again; the compiled library itself is cached on disk
(:func:`torchvm.codegen.cpp.build`).
"""

from __future__ import annotations

import hashlib
import math
import sys
import weakref

import torch
from torch import Tensor, nn

from ..metrics import Metric
from ..signals import Sines
from ..system import scenario_buffers
from ..codegen.cpp import LANES
from .kernel import SCHEMES, Kernel, compile_kernel
from .program import Unavailable, trace_rhs

__all__ = ["final_state", "kernel_for", "time_grid", "Unavailable", "GRADIENTS", "parameter_rows", "parameter_columns"]

#: Gradient routes of the fast path: ``"adjoint"`` (reverse mode, stores the step states) and
#: ``"forward"`` (forward sensitivities of every parameter, no storage; parameters only).
GRADIENTS = ("adjoint", "forward")

_KERNELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_REFUSED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def time_grid(horizon: float, dt: float, dtype: torch.dtype = torch.float64) -> Tensor:
    """torchdiffeq's fixed-step grid over ``[0, horizon]`` (its last step ends exactly at the horizon)."""
    t = torch.tensor([0.0, horizon], dtype=dtype)
    n = int(torch.ceil((t[-1] - t[0]) / dt + 1).item())
    grid = torch.arange(0, n, dtype=dtype) * dt + t[0]
    grid[-1] = t[-1]
    return grid


def _fingerprint(system: nn.Module, metric: Metric, n_terms: int, method: str) -> str:
    """A digest of everything the traced program depends on besides the parameter values."""
    h = hashlib.sha256(repr((metric, n_terms, method)).encode())
    rows = set(scenario_buffers(system))
    for name, m in system.named_modules():
        settings = sorted((k, v) for k, v in vars(m).items() if isinstance(v, (bool, int, float, str, tuple)) and not k.startswith("_"))
        h.update(repr((name, type(m).__qualname__, settings, sorted(m._parameters), sorted(m._buffers))).encode())
    for name, p in system.named_parameters():
        h.update(repr((name, tuple(p.shape), p.dtype)).encode())
    for name, b in system.named_buffers():
        h.update(repr((name, tuple(b.shape), b.dtype)).encode())
        if name not in rows:
            h.update(b.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def kernel_for(system: nn.Module, metric: Metric, n_terms: int, method: str, n_x: int) -> Kernel:
    """The compiled rollout of ``system`` (traced and compiled on first use; raises
    :class:`Unavailable` if the system cannot be traced)."""
    key = _fingerprint(system, metric, n_terms, method)
    cache = _KERNELS.setdefault(system, {})
    kernel = cache.get(key)
    if kernel is None:
        kernel = cache[key] = compile_kernel(trace_rhs(system, metric, n_terms, n_x), method)
    return kernel


def _parameter_rows(system: nn.Module, batch: int, thetas: Tensor | None) -> Tensor:
    """``(B, P)``: every parameter of the system flattened, the same for every scenario (or the
    given per-scenario rows ``thetas``)."""
    if thetas is not None:
        return thetas
    flat = [p.reshape(-1) for p in system.parameters()]
    if not flat:
        return torch.zeros(batch, 0, dtype=torch.float64)
    return torch.cat(flat).to(torch.float64).unsqueeze(0).expand(batch, -1)


def _signal_rows(signals: Sines) -> Tensor:
    a, f, p = signals.tensors()
    return torch.cat([a.reshape(a.shape[0], -1), f, p], 1).to(torch.float64)


def _row_constants(system: nn.Module, batch: int, repeats: int) -> Tensor:
    """``(batch, n_rc)``: the per-scenario buffers, one row per scenario (tiled ``repeats`` times)."""
    rows = scenario_buffers(system)
    if not rows:
        return torch.zeros(batch, 0, dtype=torch.float64)
    table = torch.cat([b.reshape(b.shape[0], -1).to(torch.float64) for b in rows.values()], 1).repeat(repeats, 1)
    if table.shape[0] != batch:
        raise ValueError(f"the system holds per-scenario buffers for {table.shape[0] // repeats} scenarios "
                         f"({', '.join(rows)}), but the rollout has {batch // repeats}")
    return table


#: ``gradient="auto"`` takes forward sensitivities up to this many parameters, the discrete adjoint
#: above. A forward-sensitivity step costs about (1 + P) tangent evaluations, an adjoint step one
#: forward and one (≈ 3× as costly) reverse evaluation plus the stored states; measured on the
#: tuning-step benchmark (1 thread): forward 1.5–3× faster on the PD cart (P = 2), adjoint 4×
#: faster on the laparoscopy loop (P = 8).
FORWARD_MAX_PARAMETERS = 2


def gradient_route(gradient: str, parameters: int) -> str:
    """``"adjoint"`` or ``"forward"``: the route ``gradient`` ("auto", "adjoint", "forward") takes
    for a system with ``parameters`` tunable scalars."""
    if gradient == "auto":
        return "forward" if parameters <= FORWARD_MAX_PARAMETERS else "adjoint"
    return gradient


class _Rollout(torch.autograd.Function):
    """``z(T)`` of the kernel's rollout as a differentiable function of ``(z0, theta, sig)``."""

    @staticmethod
    def forward(ctx, kernel: Kernel, grid: Tensor, bound: float, gradient: str, z0: Tensor, theta: Tensor, sig: Tensor,
                rc: Tensor) -> Tensor:
        threads = torch.get_num_threads()
        needs = ctx.needs_input_grad
        differentiate = any(needs[4:7])
        ST = states = None
        if differentiate and gradient == "forward" and not (needs[4] or needs[6]):
            zT, ST, fail, bad = kernel.forward_sensitivity(grid, z0, theta, sig, rc, bound, threads)
        else:
            B, N = z0.shape[0], grid.shape[0] - 1
            states = kernel.state_storage(B, N) if differentiate else None
            zT, fail, bad = kernel.forward(grid, z0, theta, sig, rc, bound, states, threads)
        _raise_for(kernel, grid, bound, z0, theta, sig, rc, fail, bad)
        ctx.kernel, ctx.grid, ctx.threads = kernel, grid, threads
        ctx.save_for_backward(theta.detach(), sig.detach(), rc, states, ST)
        return zT.to(z0.dtype)

    @staticmethod
    def backward(ctx, gzT: Tensor):
        theta, sig, rc, states, ST = ctx.saved_tensors
        gz0 = gth = gsg = None
        if ST is not None:
            gth = torch.einsum("bzp,bz->bp", ST, gzT.to(torch.float64))
        else:
            gz0, gth, gsg = ctx.kernel.backward(ctx.grid, states, theta, sig, rc, gzT, ctx.threads)
        return None, None, None, None, gz0, gth, gsg, None


def _raise_for(kernel: Kernel, grid, bound, z0, theta, sig, rc, fail: Tensor, bad: Tensor) -> None:
    """Raise the error of the first scenario that diverged (the earliest, then the lowest index)
    or violated a check."""
    from ..rollout import DivergenceError

    diverged = (fail >= 0).nonzero().flatten()
    if len(diverged):
        steps = fail[diverged]
        b = int(diverged[steps == steps.min()][0])
        s = int(fail[b])
        one = slice(b, b + 1)
        states = kernel.state_storage(1, grid.shape[0] - 1)
        kernel.forward(grid, z0[one], theta[one], sig[one], rc[one], bound, states)
        n_x, n_z, lanes = kernel.rhs.n_x, kernel.rhs.n_z, states.numel() // ((grid.shape[0]) * kernel.rhs.n_z)
        x = states.view(grid.shape[0], n_z, lanes)[s, :n_x, 0]
        detail = "non-finite state" if not bool(torch.isfinite(x).all()) else f"|x| exceeds bound {bound:g}"
        raise DivergenceError(b, float(grid[s]), f"{detail} (x = {x.tolist()})")
    violated = (bad >= 0).nonzero().flatten()
    if len(violated):
        b = int(violated[0])
        raise ValueError(f"{kernel.rhs.checks[int(bad[b])][1]} (violated in scenario {b} during the rollout)")


def applies(system: nn.Module, integrator) -> bool:
    """Whether the fast path can run this rollout at all (before tracing)."""
    if not integrator.fast or integrator.adjoint or integrator.method not in SCHEMES:
        return False
    tensors = list(system.parameters()) + list(system.buffers())
    return all(t.device.type == "cpu" for t in tensors) and all(
        t.dtype == torch.float64 for t in tensors if t.is_floating_point())


def _kernel_or_none(system: nn.Module, signals: Sines, metric: Metric, integrator, z0: Tensor) -> Kernel | None:
    """The system's kernel, or ``None`` where the fast path does not apply (a system that cannot be
    traced is said once and then left to the eager path)."""
    if not applies(system, integrator) or signals.amplitude.dtype != torch.float64 or z0.dtype != torch.float64:
        return None
    if system in _REFUSED:
        return None
    try:
        return kernel_for(system, metric, signals.amplitude.shape[1], integrator.method, z0.shape[-1] - metric.n_states)
    except Unavailable as exc:
        _REFUSED[system] = str(exc)
        print(f"torchvm: the fast path does not apply ({exc}); using the eager path", file=sys.stderr, flush=True)
        return None


def final_state(system: nn.Module, signals: Sines, metric: Metric, integrator, z0: Tensor,
                thetas: Tensor | None = None, repeats: int = 1) -> Tensor | None:
    """``z(T)`` (B, n_z) on the fast path, differentiable in the system's parameters and the
    signals; ``None`` where the fast path does not apply (see the module docstring).

    ``thetas`` (B, P) gives every scenario its own flattened parameters (parameter sweeps, where
    the scenarios are ``repeats`` copies of the system's own)."""
    kernel = _kernel_or_none(system, signals, metric, integrator, z0)
    if kernel is None:
        return None
    B = z0.shape[0]
    grid = time_grid(integrator.horizon, integrator.dt)
    theta = _parameter_rows(system, B, thetas)
    return _Rollout.apply(kernel, grid, integrator.bound, gradient_route(integrator.gradient, theta.shape[1]), z0, theta,
                          _signal_rows(signals),
                          _row_constants(system, B, repeats))


@torch.no_grad()
def states(system: nn.Module, signals: Sines, metric: Metric, integrator, z0: Tensor) -> Tensor | None:
    """The augmented states at every point of the time grid, ``(N + 1, B, n_z)`` (no gradients);
    ``None`` where the fast path does not apply."""
    kernel = _kernel_or_none(system, signals, metric, integrator, z0)
    if kernel is None:
        return None
    B = z0.shape[0]
    grid = time_grid(integrator.horizon, integrator.dt)
    theta, sig, rc = _parameter_rows(system, B, None), _signal_rows(signals), _row_constants(system, B, 1)
    storage = kernel.state_storage(B, grid.shape[0] - 1)
    _, fail, bad = kernel.forward(grid, z0, theta, sig, rc, integrator.bound, storage, torch.get_num_threads())
    _raise_for(kernel, grid, integrator.bound, z0, theta, sig, rc, fail, bad)
    lanes = storage.numel() // (grid.shape[0] * kernel.rhs.n_z * -(-B // LANES))
    blocks = storage.view(grid.shape[0], -1, kernel.rhs.n_z, lanes)
    return blocks.permute(0, 1, 3, 2).reshape(grid.shape[0], -1, kernel.rhs.n_z)[:, :B].clone()


def parameter_columns(system: nn.Module, names) -> Tensor:
    """The columns ``(P,)`` that the flattened θ of ``system.tunable[name]`` for ``name`` in ``names``
    (in that order) occupy in a row of the kernel's parameters (:func:`parameter_rows`)."""
    offsets, offset = {}, 0
    for p in system.parameters():
        offsets[id(p)] = (offset, math.prod(p.shape))
        offset += math.prod(p.shape)
    spans = [offsets[id(system.tunable[name].theta)] for name in names]
    return torch.cat([torch.arange(start, start + n) for start, n in spans]) if spans else torch.zeros(0, dtype=torch.long)


def parameter_rows(system: nn.Module, thetas: dict[str, Tensor]) -> Tensor:
    """``(G, P)`` flattened parameters of ``G`` parameter sets: the tunable ones from ``thetas``
    (``{name: (G,) or (G, d)}``), every other parameter at its current value."""
    G = next(iter(thetas.values())).shape[0]
    rows = _parameter_rows(system, G, None).clone()
    for name, values in thetas.items():
        cols = parameter_columns(system, [name])
        rows[:, cols] = values.reshape(G, len(cols)).to(rows)
    return rows
