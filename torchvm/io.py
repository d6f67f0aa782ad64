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

**Network weights** (:class:`~torchvm.components.WeightParameter` entries of learned elements) are
not in ``parameters``: they go to ``<stem>.weights.npz`` beside the JSON (NumPy's ``.npz``, one
float64 array per entry, loaded without pickle), written first, and the JSON records it::

    "weights": {"file": "tuned_params.weights.npz", "sha256": "...", "format": "npz",
                "parameters": {name: {"shape": [...], "norm": ‖θ‖₂, "label": "..."}}}

Loading reads the file's bytes once, checks their SHA-256 against ``weights.sha256`` and refuses a
mismatch (:class:`~torchvm.errors.WeightFileError`) before parsing them.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .components.weights import is_weight
from .errors import WeightFileError

__all__ = ["save_tuned_params", "load_tuned_params", "tuned_parameters", "weights_path", "write_atomic", "save_figure"]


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
    """``{name: {"value", "unit", "theta", "scale"}}`` for every positive entry of ``system.tunable``
    (weight tensors go to the weights file)."""
    out = {}
    for name, p in system.tunable.items():
        if is_weight(p):
            continue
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
    """Write ``tuned_params.json`` atomically (temporary file + ``os.replace``); returns the document.
    A system with weight tensors also gets its weights file, written first (module docstring)."""
    path = Path(path)
    doc = {
        "parameters": tuned_parameters(system),
        "cost": float(cost),
        "scenarios": int(scenarios),
        "config": dict(config or {}),
        "torchvm_version": _version(),
        **dict(extra or {}),
    }
    weights = {name: p for name, p in system.tunable.items() if is_weight(p)}
    if weights:
        buffer = io.BytesIO()
        np.savez(buffer, **{name: p.theta.detach().cpu().to(torch.float64).numpy() for name, p in weights.items()})
        blob = buffer.getvalue()
        file = weights_path(path)
        write_atomic(file, blob)
        doc["weights"] = {"file": file.name, "sha256": hashlib.sha256(blob).hexdigest(), "format": "npz",
                          "parameters": {name: {"shape": list(p.theta.shape), "norm": float(p.theta.detach().norm()),
                                                "label": p.name} for name, p in weights.items()}}
    write_atomic(path, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode("utf-8"))
    return doc


def weights_path(path: str | os.PathLike) -> Path:
    """The weights file beside a ``tuned_params.json``: ``<stem>.weights.npz``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.weights.npz")


def _load_weights(path: Path, doc: dict, names: list[str]) -> dict[str, np.ndarray]:
    """The arrays of the weights file ``doc["weights"]`` records, after checking its digest."""
    entry = doc.get("weights")
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or not isinstance(entry.get("sha256"), str):
        raise ValueError(f"{path}: missing key 'weights' (the file and SHA-256 digest of the weight tensors "
                         f"{', '.join(names)})")
    name = entry["file"]
    if Path(name).name != name or name in ("", ".", ".."):
        raise ValueError(f"{path}: key 'weights.file': {name!r} must be a file name beside the JSON")
    file = path.with_name(name)
    try:
        blob = file.read_bytes()
    except FileNotFoundError:
        raise WeightFileError(f"{file}: no such file (the weights recorded by {path})") from None
    except OSError as exc:
        raise WeightFileError(f"{file}: cannot read the weights file ({exc})") from None
    digest = hashlib.sha256(blob).hexdigest()
    if digest != entry["sha256"]:
        raise WeightFileError(f"{file}: SHA-256 {digest} does not match the digest {entry['sha256']} recorded in {path} "
                              "(key 'weights.sha256'); the weights file was changed or belongs to another run: refused")
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as arrays:
            return {k: arrays[k] for k in arrays.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise WeightFileError(f"{file}: not a readable .npz weights file ({type(exc).__name__}: {exc})") from None


def load_tuned_params(path: str | os.PathLike, system: nn.Module) -> dict:
    """Read ``tuned_params.json`` and copy each ``theta`` into ``system.tunable`` (in place).

    Every tunable parameter of ``system`` must be in the file, and only those: the positive ones in
    ``parameters``, the weight tensors in the weights file beside it (module docstring).

    Returns:
        The document.

    Raises:
        FileNotFoundError, ValueError: naming the file and the key at fault;
        WeightFileError: the weights file is missing, unreadable, or does not match its recorded digest.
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
    weight_names = [n for n in names if is_weight(system.tunable[n])]
    for name in params:
        if name not in system.tunable or name in weight_names:
            raise ValueError(f"{path}: key 'parameters.{name}': unknown parameter (system has {', '.join(names)})")
    thetas = {}
    if weight_names or doc.get("weights") is not None:
        arrays = _load_weights(path, doc, weight_names)
        for name in arrays:
            if name not in weight_names:
                raise WeightFileError(f"{path}: the weights file has {name!r}, not a weight tensor of the system "
                                      f"(weight tensors: {', '.join(weight_names) or 'none'})")
        for name in weight_names:
            if name not in arrays:
                raise WeightFileError(f"{path}: the weights file lacks {name!r}")
            p = system.tunable[name]
            theta = torch.from_numpy(np.array(arrays[name], dtype=np.float64)).to(dtype=p.theta.dtype, device=p.theta.device)
            if theta.shape != p.theta.shape:
                raise WeightFileError(f"{path}: weights {name!r}: shape {tuple(theta.shape)}, expected {tuple(p.theta.shape)}")
            if not bool(torch.isfinite(theta).all()):
                raise WeightFileError(f"{path}: weights {name!r}: not finite")
            thetas[name] = theta
    for name in names:
        if name in weight_names:
            continue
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

