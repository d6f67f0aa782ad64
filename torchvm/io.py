"""``tuned_params.json``: the tuned physical parameters of a run, saved and loaded back.

Layout::

    {
      "parameters": {name: {"value": v, "unit": "N/m", "theta": raw, "scale": s}},
      "cost": final worst-case cost,
      "scenarios": number of scenarios,
      "config": resolved run configuration,
      "torchvm_version": "..."
      ... (extra keys)
    }

``value = scale * exp(theta)``; ``theta`` is what is loaded back (``value`` is checked against it).
Values and thetas are numbers, or lists for per-axis parameters. Writes are atomic.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

__all__ = ["save_tuned_params", "load_tuned_params", "tuned_parameters", "write_atomic", "save_figure"]


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, flushed to disk,
    then ``os.replace`` (readers see the old file or the new one, never a part)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a matplotlib figure as PNG, atomically (:func:`write_atomic`); returns the path."""
    import io as _io

    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    write_atomic(path, buf.getvalue())
    return Path(path)


def _version() -> str:
    import torchvm

    return getattr(torchvm, "__version__", "unknown")


def tuned_parameters(system: nn.Module) -> dict[str, dict]:
    """``{name: {"value", "unit", "theta", "scale"}}`` for every entry of ``system.tunable``."""
    out = {}
    for name, p in system.tunable.items():
        out[name] = {
            "value": p.value.detach().cpu().tolist(),
            "unit": p.unit,
            "theta": p.theta.detach().cpu().tolist(),
            "scale": float(p.scale),
        }
    return out


def save_tuned_params(
    path: str | os.PathLike,
    system: nn.Module,
    cost: float,
    scenarios: int,
    config: Mapping | None = None,
    extra: Mapping | None = None,
) -> dict:
    """Write ``tuned_params.json`` atomically (temporary file + ``os.replace``); returns the document."""
    doc = {
        "parameters": tuned_parameters(system),
        "cost": float(cost),
        "scenarios": int(scenarios),
        "config": dict(config or {}),
        "torchvm_version": _version(),
        **dict(extra or {}),
    }
    write_atomic(path, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode("utf-8"))
    return doc


def load_tuned_params(path: str | os.PathLike, system: nn.Module) -> dict:
    """Read ``tuned_params.json`` and copy each ``theta`` into ``system.tunable`` (in place).

    Every tunable parameter of ``system`` must be in the file, and only those.

    Returns:
        The document.

    Raises:
        FileNotFoundError, ValueError: naming the file and the key at fault.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("parameters"), dict):
        raise ValueError(f"{path}: missing key 'parameters' (an object of named parameters)")
    params = doc["parameters"]
    names = list(system.tunable)
    for name in params:
        if name not in system.tunable:
            raise ValueError(f"{path}: key 'parameters.{name}': unknown parameter (system has {', '.join(names)})")
    thetas = {}
    for name in names:
        if name not in params:
            raise ValueError(f"{path}: missing key 'parameters.{name}'")
        entry = params[name]
        if not isinstance(entry, dict) or "theta" not in entry:
            raise ValueError(f"{path}: missing key 'parameters.{name}.theta'")
        p = system.tunable[name]
        try:
            theta = torch.tensor(entry["theta"], dtype=p.theta.dtype, device=p.theta.device)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: key 'parameters.{name}.theta': not a number or list of numbers ({exc})") from None
        if theta.shape != p.theta.shape:
            raise ValueError(
                f"{path}: key 'parameters.{name}.theta': shape {tuple(theta.shape)}, expected {tuple(p.theta.shape)}"
            )
        if not bool(torch.isfinite(theta).all()):
            raise ValueError(f"{path}: key 'parameters.{name}.theta': not finite ({entry['theta']})")
        if "value" in entry:
            value = torch.as_tensor(entry["value"], dtype=theta.dtype)
            expected = p.scale.cpu() * torch.exp(theta.cpu())
            if value.shape != expected.shape or not torch.allclose(value, expected, rtol=1e-9, atol=0.0):
                raise ValueError(
                    f"{path}: key 'parameters.{name}.value': {entry['value']} disagrees with "
                    f"scale * exp(theta) = {expected.tolist()}"
                )
        thetas[name] = theta
    with torch.no_grad():
        for name, theta in thetas.items():
            system.tunable[name].theta.copy_(theta)
    return doc

