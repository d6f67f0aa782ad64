"""Rollouts on the fast path: the compiled kernel of :mod:`torchvm.fast.kernel` behind an autograd
function, with the same results, errors and gradients as the eager torchdiffeq rollout.

:func:`final_state` is what :func:`torchvm.rollout.final_state` calls when ``Integrator.fast`` is
set; it returns ``None`` where the fast path does not apply, and the caller then runs the eager
path. Why is said once per system, in one line naming the setting, parameter or buffer at fault:
an adaptive method or torchdiffeq's adjoint; a tensor that is not float64 or not on the CPU; a
system whose code cannot be traced or is too large a program; no kernel can be built here (no
compiler, an unusable kernel cache). A rollout in which a value that the compiled program's
folding assumed finite was not (``x * 0 = 0``, :mod:`torchvm.codegen.expr`) is run again eagerly,
also with one line.

Kernels are cached per system object under a digest of everything its code can read besides the
parameter values — the metric, the signal terms, the scheme, and every module's attributes, walked
deeply: settings, lists, dicts, tensors that are not parameters (their values), nested objects,
and the code, defaults and closures of the functions they hold. A system changed in any of these
is traced again; the compiled library itself is cached on disk by its source
(:func:`torchvm.codegen.build.build`), so a trace that gives the program already compiled loads it.
Module-level globals that the system's code reads are not watched.
"""

from __future__ import annotations

import hashlib
import math
import types
import weakref
from collections import OrderedDict
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from ..codegen.build import notice
from ..errors import DivergenceError
from ..metrics import Metric
from ..signals import Sines
from ..system import scenario_buffers
from .kernel import SCHEMES, Kernel, compile_kernel
from .program import Unavailable, trace_rhs

__all__ = ["final_state", "kernel_for", "kernel_inputs", "time_grid", "Unavailable", "GRADIENTS", "why_not",
           "parameter_rows", "parameter_columns"]

#: ``Integrator.gradient`` values: ``"adjoint"`` (reverse mode, stores the step states),
#: ``"forward"`` (forward sensitivities of every parameter, no storage; parameters only) and
#: ``"auto"`` (forward up to :data:`FORWARD_MAX_PARAMETERS` parameters, adjoint above).
GRADIENTS = ("auto", "adjoint", "forward")

_KERNELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_SAID: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_KEEP = 8  # kernels kept per system (one per variant of its settings)


def time_grid(horizon: float, dt: float, dtype: torch.dtype = torch.float64) -> Tensor:
    """torchdiffeq's fixed-step grid over ``[0, horizon]`` (its last step ends exactly at the horizon)."""
    t = torch.tensor([0.0, horizon], dtype=dtype)
    n = int(torch.ceil((t[-1] - t[0]) / dt + 1).item())
    grid = torch.arange(0, n, dtype=dtype) * dt + t[0]
    grid[-1] = t[-1]
    return grid


def _say_once(system: nn.Module, message: str) -> None:
    said = _SAID.setdefault(system, set())
    if message not in said:
        said.add(message)
        notice(message)


# ------------------------------------------------------------------------------ the digest
_ATOMS = frozenset({type(None), bool, int, float, complex, str, bytes, slice, torch.dtype, torch.device})
_EMPTY = frozenset({dict, OrderedDict, list, tuple, set, frozenset})


def _fingerprint(system: nn.Module, metric: Metric, n_terms: int, method: str) -> str:
    """A digest of everything the traced program depends on besides the parameter values: the
    atoms and structure of the object graph reachable from ``system`` in one list, hashed once,
    with the contents of tensors (other than parameters and per-scenario rows) and arrays hashed
    as bytes (see the module docstring)."""
    parameters = {id(p) for p in system.parameters()}
    rows = {id(b) for b in scenario_buffers(system).values()}
    h = hashlib.sha256()
    parts: list = [repr(metric), n_terms, method]
    seen: dict[int, int] = {}
    keep: list = []  # the objects seen stay alive until the digest is done (ids stay unique)
    atoms, empty, append = _ATOMS, _EMPTY, parts.append

    def add(obj) -> None:
        kind = type(obj)
        if kind in atoms:
            append(obj)
            return
        if kind in empty and not obj:
            append(kind.__name__)
            return
        key = id(obj)
        if key in seen:
            append(("seen", seen[key]))
            return
        seen[key] = len(seen)
        keep.append(obj)
        if isinstance(obj, Tensor):
            if key in parameters:
                append(("parameter", obj.shape, obj.dtype, obj.device))
            elif key in rows:
                append(("rows", obj.shape[1:], obj.dtype, obj.device))
            else:
                append(("tensor", obj.shape, obj.dtype, obj.device))
                data = obj.detach()
                if data.device.type != "cpu" or not data.is_contiguous() or data.dtype == torch.bfloat16:
                    data = data.cpu().contiguous().to(torch.float64 if data.dtype == torch.bfloat16 else data.dtype)
                h.update(data.numpy())
        elif isinstance(obj, Mapping):
            append((kind.__qualname__, len(obj)))
            keys = list(obj)
            keys.sort(key=None if all(type(k) is str for k in keys) else repr)
            for k in keys:
                v = obj[k]
                if type(k) in atoms and type(v) in atoms:
                    append((k, v))  # the common case, inline
                else:
                    add(k)
                    add(v)
        elif isinstance(obj, (list, tuple)):
            append((kind.__qualname__, len(obj)))
            for x in obj:
                if type(x) in atoms:
                    append(x)
                else:
                    add(x)
        elif isinstance(obj, nn.Module):
            append(("module", kind.__module__, kind.__qualname__, tuple(obj._parameters)))
            for k, v in obj.__dict__.items():
                if k == "_parameters" or (type(v) in empty and not v):
                    continue
                append(k)
                if type(v) in atoms:
                    append(v)
                else:
                    add(v)
        elif isinstance(obj, np.ndarray):
            append(("ndarray", obj.dtype.str, obj.shape))
            h.update(np.ascontiguousarray(obj).tobytes() if obj.dtype != object else repr(obj.tolist()).encode())
        elif isinstance(obj, (set, frozenset)):
            append((kind.__qualname__, sorted(repr(x) for x in obj)))
        elif isinstance(obj, types.FunctionType):
            append(("function", obj.__module__, obj.__qualname__))
            add(obj.__code__)
            add(obj.__defaults__)
            add(obj.__kwdefaults__)
            for cell in obj.__closure__ or ():
                try:
                    add(cell.cell_contents)
                except ValueError:  # an empty cell
                    append("empty cell")
        elif isinstance(obj, types.MethodType):
            append("method")
            add(obj.__func__)
            add(obj.__self__)
        elif isinstance(obj, types.CodeType):
            append(("code", obj.co_qualname, obj.co_names, obj.co_code))
            for const in obj.co_consts:
                add(const)
        elif isinstance(obj, (type, types.ModuleType, types.BuiltinFunctionType)):
            append((kind.__name__, getattr(obj, "__qualname__", getattr(obj, "__name__", ""))))
        else:
            append(("object", kind.__module__, kind.__qualname__))
            state = getattr(obj, "__dict__", None)
            if state is not None:
                add(state)
            slots = getattr(kind, "__slots__", ())
            for slot in (slots,) if isinstance(slots, str) else slots:
                add(getattr(obj, slot, None))
            if state is None and not slots:
                append(repr(obj))

    add(system)
    h.update(repr(parts).encode())
    return h.hexdigest()


def kernel_for(system: nn.Module, metric: Metric, n_terms: int, method: str, n_x: int) -> Kernel:
    """The compiled rollout of ``system`` (traced and compiled on first use; raises
    :class:`Unavailable` if the system cannot be traced or no kernel can be built)."""
    key = _fingerprint(system, metric, n_terms, method)
    cache = _KERNELS.setdefault(system, {})
    kernel = cache.get(key)
    if kernel is None:
        try:
            kernel = compile_kernel(trace_rhs(system, metric, n_terms, n_x), method)
        except Unavailable as exc:  # remembered (without its traceback): the same system is not traced again
            kernel = Unavailable(str(exc))
        while len(cache) >= _KEEP:
            cache.pop(next(iter(cache)))
        cache[key] = kernel
    if isinstance(kernel, Unavailable):
        raise kernel
    return kernel


# ------------------------------------------------------------------------- applicability
def why_not(system: nn.Module, integrator, signals: Sines | None = None, z0: Tensor | None = None) -> str | None:
    """Why the fast path cannot run this rollout at all (before tracing), naming the setting or
    tensor at fault; ``None`` if it can."""
    if integrator.adjoint:
        return "integrator.adjoint=true: torchdiffeq's continuous adjoint runs eagerly"
    if integrator.method not in SCHEMES:
        return f"integrator.method={integrator.method!r}: the fast path compiles {', '.join(SCHEMES)}"
    named = [("parameter", n, t) for n, t in system.named_parameters()] + [("buffer", n, t) for n, t in system.named_buffers()]
    if signals is not None:
        named += [("signal tensor", n, t) for n, t in zip(("amplitude", "frequency", "phase"), signals.tensors())]
    if z0 is not None:
        named.append(("initial state", "z0", z0))
    for kind, name, t in named:
        if t.device.type != "cpu":
            return f"{kind} {name!r} is on {t.device}: the fast path runs on the CPU"
        if t.is_floating_point() and t.dtype != torch.float64:
            return (f"{kind} {name!r} is {str(t.dtype).removeprefix('torch.')}: the fast path runs float64 systems "
                    f"(build it under torch.set_default_dtype(torch.float64), or call .double())")
    return None


def _kernel_or_none(system: nn.Module, signals: Sines, metric: Metric, integrator, z0: Tensor) -> Kernel | None:
    """The system's kernel, or ``None`` where the fast path does not apply (said once per system)."""
    reason = why_not(system, integrator, signals, z0)
    if reason is None:
        try:
            return kernel_for(system, metric, signals.amplitude.shape[1], integrator.method, z0.shape[-1] - metric.n_states)
        except Unavailable as exc:
            reason = str(exc)
    _say_once(system, f"the fast path does not apply ({reason}); using the eager path")
    return None


class _Assumed(Exception):
    """A value the compiled program assumed finite was not (the rollout runs eagerly)."""


#: ``gradient="auto"`` takes forward sensitivities up to this many parameters, the discrete adjoint
#: above. A forward-sensitivity step costs about (1 + P) tangent evaluations, an adjoint step one
#: forward and one (≈ 3× as costly) reverse evaluation plus the stored states; measured on the
#: tuning-step benchmark (1 thread): forward 1.5–3× faster on the PD cart (P = 2), adjoint 4×
#: faster on the laparoscopy loop (P = 8).
FORWARD_MAX_PARAMETERS = 2


def gradient_route(gradient: str, parameters: int) -> str:
    """``"adjoint"`` or ``"forward"``: the route ``gradient`` (one of :data:`GRADIENTS`) takes for
    a system with ``parameters`` tunable scalars."""
    if gradient == "auto":
        return "forward" if parameters <= FORWARD_MAX_PARAMETERS else "adjoint"
    return gradient


class _Rollout(torch.autograd.Function):
    """``z(T)`` of the kernel's rollout as a differentiable function of ``(z0, theta, sig)``."""

    @staticmethod
    def forward(ctx, kernel: Kernel, grid: Tensor, bound: float, gradient: str, system: nn.Module, z0: Tensor,
                theta: Tensor, sig: Tensor, rc: Tensor) -> Tensor:
        threads = torch.get_num_threads()
        needs = ctx.needs_input_grad
        differentiate = any(needs[5:8])
        ST = states = None
        if differentiate and gradient == "forward" and not (needs[5] or needs[7]):
            try:
                zT, ST, fail, bad = kernel.forward_sensitivity(grid, z0, theta, sig, rc, bound, threads)
            except Unavailable as exc:
                _say_once(system, f"no forward-sensitivity kernel ({exc}); the gradients take the adjoint route")
        if ST is None:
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
        return None, None, None, None, None, gz0, gth, gsg, None


def _raise_for(kernel: Kernel, grid, bound, z0, theta, sig, rc, fail: Tensor, bad: Tensor) -> None:
    """Raise :class:`_Assumed` if a folding assumption failed in any scenario; else the error of the
    first scenario that diverged (the earliest, then the lowest index) or violated a check."""
    if kernel.assumed is not None and bool((bad == kernel.assumed).any()):
        raise _Assumed(f"scenario {int((bad == kernel.assumed).nonzero()[0])}")
    diverged = (fail >= 0).nonzero().flatten()
    if len(diverged):
        steps = fail[diverged]
        b = int(diverged[steps == steps.min()][0])
        s = int(fail[b])
        one = slice(b, b + 1)
        states = kernel.state_storage(1, grid.shape[0] - 1)
        kernel.forward(grid, z0[one], theta[one], sig[one], rc[one], bound, states)
        n_x, n_z = kernel.rhs.n_x, kernel.rhs.n_z
        x = states.view(grid.shape[0], n_z, kernel.lanes)[s, :n_x, 0]
        detail = "non-finite state" if not bool(torch.isfinite(x).all()) else f"|x| exceeds bound {bound:g}"
        raise DivergenceError(b, float(grid[s]), f"{detail} (x = {x.tolist()})")
    violated = (bad >= 0).nonzero().flatten()
    if len(violated):
        b = int(violated[0])
        raise ValueError(f"{kernel.rhs.checks[int(bad[b])][1]} (violated in scenario {b} during the rollout)")


def _assumption_failed(system: nn.Module, where: str) -> None:
    _say_once(system, f"a value the compiled program assumed finite was not ({where}); this rollout runs eagerly")


# ------------------------------------------------------------------------------- rollouts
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


def kernel_inputs(system: nn.Module, signals: Sines, integrator, batch: int, thetas: Tensor | None = None,
                  repeats: int = 1) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """What a kernel integrates besides ``z0``: the time grid ``(N + 1,)``, the parameter rows
    ``(B, P)`` (``thetas``, or the system's own), the signal rows ``(B, n_sig)`` and the
    per-scenario rows ``(B, n_rc)``."""
    return (time_grid(integrator.horizon, integrator.dt), _parameter_rows(system, batch, thetas), _signal_rows(signals),
            _row_constants(system, batch, repeats))


def final_state(system: nn.Module, signals: Sines, metric: Metric, integrator, z0: Tensor,
                thetas: Tensor | None = None, repeats: int = 1) -> Tensor | None:
    """``z(T)`` (B, n_z) on the fast path, differentiable in the system's parameters (or in
    ``thetas``) and the signals; ``None`` where the fast path does not apply (see the module
    docstring).

    ``thetas`` (B, P) gives every scenario its own flattened parameters (the order of
    ``system.parameters()``): parameter sweeps, where the scenarios are ``repeats`` copies of the
    system's own, and per-scenario parameter rows; the gradient then flows to ``thetas``. An empty
    batch is its own result (as on the eager path)."""
    if z0.shape[0] == 0:
        return z0.clone()
    kernel = _kernel_or_none(system, signals, metric, integrator, z0)
    if kernel is None:
        return None
    grid, theta, sig, rc = kernel_inputs(system, signals, integrator, z0.shape[0], thetas, repeats)
    try:
        return _Rollout.apply(kernel, grid, integrator.bound, gradient_route(integrator.gradient, theta.shape[1]), system,
                              z0, theta, sig, rc)
    except _Assumed as exc:
        _assumption_failed(system, str(exc))
        return None


@torch.no_grad()
def states(system: nn.Module, signals: Sines, metric: Metric, integrator, z0: Tensor) -> Tensor | None:
    """The augmented states at every point of the time grid, ``(N + 1, B, n_z)`` (no gradients);
    ``None`` where the fast path does not apply."""
    B = z0.shape[0]
    if B == 0:
        return z0.new_zeros(time_grid(integrator.horizon, integrator.dt).shape[0], 0, z0.shape[1])
    kernel = _kernel_or_none(system, signals, metric, integrator, z0)
    if kernel is None:
        return None
    grid, theta, sig, rc = kernel_inputs(system, signals, integrator, B)
    storage = kernel.state_storage(B, grid.shape[0] - 1)
    _, fail, bad = kernel.forward(grid, z0, theta, sig, rc, integrator.bound, storage, torch.get_num_threads())
    try:
        _raise_for(kernel, grid, integrator.bound, z0, theta, sig, rc, fail, bad)
    except _Assumed as exc:
        _assumption_failed(system, str(exc))
        return None
    blocks = storage.view(grid.shape[0], -1, kernel.rhs.n_z, kernel.lanes)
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
