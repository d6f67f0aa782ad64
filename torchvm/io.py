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

``value = scale * exp(theta)``; ``theta`` is what is loaded back (``value``, ``scale`` and ``unit``
are checked against the system's). Values and thetas are numbers, or lists for per-axis
parameters. The file is written as strict JSON: a number that is not finite (a diverged start's
objective, an unbounded limit) is written as ``null``. (A ``NaN`` or ``Infinity`` token that another
writer left is read, and refused where the load uses it: a theta must be finite.)

**Network weights** (:class:`~torchvm.components.WeightParameter` entries of learned elements) are
not in ``parameters``: they go to a NumPy ``.npz`` beside the JSON (one float64 array per entry,
loaded without pickle), named by its content, ``<stem>.weights.<first 16 hex digits of its
SHA-256>.npz``, and the JSON records it::

    "weights": {"file": "tuned_params.weights.0123456789abcdef.npz", "sha256": "...", "format": "npz",
                "parameters": {name: {"shape": [...], "norm": ‖θ‖₂, "label": "..."}}}

Loading reads the file's bytes once, checks their SHA-256 against ``weights.sha256`` and refuses a
mismatch (:class:`~torchvm.errors.WeightFileError`) before parsing them.

**Saving never loses the previous run.** The whole document is serialised before anything is
written (a value JSON cannot hold fails there, with nothing touched); the new weights file gets a
new name, so it never replaces the one the old JSON records; the JSON is then replaced atomically;
only then are the weights files no JSON records any more removed. A crash at any point leaves the
old pair or the new pair valid.

**Loading never runs code and never half-loads.** A file is read once (:func:`read_run`); every key
the load uses is checked for its type, shape and value first, naming the file and the key
(:class:`~torchvm.errors.RunFileError`); only then are the thetas copied into the system.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .components.weights import is_weight
from .errors import RunFileError, WeightFileError

__all__ = ["save_tuned_params", "load_tuned_params", "load_parameters", "read_run", "run_file", "tuned_parameters",
           "weights_path", "finite_or_null", "write_atomic", "save_figure"]

#: The name of a run's parameter file inside its folder.
RUN_FILE = "tuned_params.json"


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
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    write_atomic(path, buf.getvalue())
    return Path(path)


def _version() -> str:
    import torchvm

    return getattr(torchvm, "__version__", "unknown")


def finite_or_null(value: Any) -> Any:
    """``value`` with every float that is not finite replaced by ``None`` (JSON ``null``), through
    mappings, lists and tuples (the module docstring's convention for non-finite numbers)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_null(v) for v in value]
    return value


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


def _weights_stem(path: Path) -> str:
    return f"{path.stem}.weights"


def save_tuned_params(
    path: str | os.PathLike,
    system: nn.Module,
    cost: float,
    scenarios: int,
    config: Mapping | None = None,
    extra: Mapping | None = None,
) -> dict:
    """Write ``tuned_params.json`` (and, for a system with weight tensors, its weights file) so that
    the previous pair stays valid until the new one is complete (module docstring); returns the
    document as written (non-finite numbers as ``None``).

    Raises ``TypeError``/``ValueError`` for a value JSON cannot hold, before anything is written."""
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
    blob = None
    if weights:
        buffer = io.BytesIO()
        np.savez(buffer, **{name: p.theta.detach().cpu().to(torch.float64).numpy() for name, p in weights.items()})
        blob = buffer.getvalue()
        digest = hashlib.sha256(blob).hexdigest()
        doc["weights"] = {"file": f"{_weights_stem(path)}.{digest[:16]}.npz", "sha256": digest, "format": "npz",
                          "parameters": {name: {"shape": list(p.theta.shape), "norm": float(p.theta.detach().norm()),
                                                "label": p.name} for name, p in weights.items()}}
    doc = finite_or_null(doc)
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"  # fails here, before any write
    if blob is not None:
        write_atomic(path.with_name(doc["weights"]["file"]), blob)
    write_atomic(path, text.encode("utf-8"))
    keep = doc["weights"]["file"] if blob is not None else None
    for stale in path.parent.glob(f"{_weights_stem(path)}*.npz"):
        if stale.name != keep:
            stale.unlink(missing_ok=True)
    return doc


def run_file(path: str | os.PathLike) -> Path:
    """The ``tuned_params.json`` of ``path`` (a run folder or the file itself); raises
    ``FileNotFoundError`` naming it."""
    path = Path(path)
    file = path / RUN_FILE if path.is_dir() else path
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no such file (a run folder or its {RUN_FILE})")
    return file


def read_run(path: str | os.PathLike) -> tuple[Path, dict]:
    """Read a run file once: ``(file, document)``, the document a JSON object whose
    ``parameters`` is an object (module docstring). Raises ``FileNotFoundError`` or
    :class:`~torchvm.errors.RunFileError`, naming the file (and the key)."""
    file = run_file(path)
    try:
        data = file.read_bytes()
    except OSError as exc:
        raise RunFileError(f"{file}: cannot read the file ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RunFileError(f"{file}: not UTF-8 text (byte {exc.start}: {data[exc.start:exc.start + 1]!r})") from None
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, ValueError, RecursionError) as exc:
        raise RunFileError(f"{file}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise RunFileError(f"{file}: expected a JSON object, got {type(doc).__name__}")
    if not isinstance(doc.get("parameters"), dict):
        raise RunFileError(f"{file}: missing key 'parameters' (an object of named parameters)")
    return file, doc


def weights_path(path: str | os.PathLike) -> Path | None:
    """The weights file a ``tuned_params.json`` records (``None`` if it records none)."""
    file, doc = read_run(path)
    entry = doc.get("weights")
    return file.with_name(entry["file"]) if isinstance(entry, dict) and isinstance(entry.get("file"), str) else None


# --------------------------------------------------------------------------------------- loading


def _numbers(where: str, value: Any, like: Tensor) -> Tensor:
    """``value`` (a number or nested lists of numbers) as a tensor of ``like``'s dtype/device."""

    def check(v: Any) -> None:
        if isinstance(v, list):
            for e in v:
                check(e)
        elif isinstance(v, bool) or not isinstance(v, int | float):
            raise RunFileError(f"{where}: not a number or list of numbers (found {v!r:.60})")

    check(value)
    try:
        t = torch.tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError, OverflowError) as exc:
        raise RunFileError(f"{where}: not a number or a rectangular list of numbers ({exc})") from None
    return t.to(dtype=like.dtype, device=like.device)


def _positive_thetas(file: Path, doc: dict, system: nn.Module, names: list[str]) -> dict[str, Tensor]:
    """The checked thetas of the positive parameters ``names`` (``parameters.<name>``)."""
    params = doc["parameters"]
    thetas = {}
    for name in names:
        key = f"{file}: key 'parameters.{name}"
        if name not in params:
            raise RunFileError(f"{file}: missing key 'parameters.{name}'")
        entry = params[name]
        if not isinstance(entry, dict) or "theta" not in entry:
            raise RunFileError(f"{file}: missing key 'parameters.{name}.theta'")
        p = system.tunable[name]
        theta = _numbers(f"{key}.theta'", entry["theta"], p.theta)
        if theta.shape != p.theta.shape:
            raise RunFileError(f"{key}.theta': shape {tuple(theta.shape)}, expected {tuple(p.theta.shape)}")
        if not bool(torch.isfinite(theta).all()):
            raise RunFileError(f"{key}.theta': not finite ({entry['theta']})")
        value = p.scale.to(torch.float64).cpu() * torch.exp(theta.to(torch.float64).cpu())
        if not bool((torch.isfinite(value) & (value > 0)).all()):
            raise RunFileError(f"{key}.theta': {entry['theta']} gives the value scale * exp(theta) = {value.tolist()}, "
                               "which must be finite and > 0 (exp overflows above theta ~ 709 and underflows to 0 "
                               "below ~ -745: the element would be infinite or vanish)")
        if "value" in entry:
            stored = _numbers(f"{key}.value'", entry["value"], value)
            if stored.shape != value.shape or not torch.allclose(stored, value, rtol=1e-9, atol=0.0):
                raise RunFileError(f"{key}.value': {entry['value']} disagrees with scale * exp(theta) = {value.tolist()}")
        if "scale" in entry:
            scale = _numbers(f"{key}.scale'", entry["scale"], value)
            if scale.shape != () or not torch.allclose(scale, p.scale.to(scale).cpu().reshape(()), rtol=1e-12, atol=0.0):
                raise RunFileError(f"{key}.scale': {entry['scale']}, but the system's {name} has scale {float(p.scale)}")
        if "unit" in entry and entry["unit"] != p.unit:
            raise RunFileError(f"{key}.unit': {entry['unit']!r}, but the system's {name} is in {p.unit!r}")
        thetas[name] = theta
    return thetas


def _load_weights(file: Path, doc: dict, names: list[str]) -> dict[str, np.ndarray]:
    """The arrays of the weights file ``doc["weights"]`` records, after checking its digest."""
    entry = doc.get("weights")
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or not isinstance(entry.get("sha256"), str):
        raise RunFileError(f"{file}: missing key 'weights' (the file and SHA-256 digest of the weight tensors "
                           f"{', '.join(names) or '(none in this system)'})")
    name = entry["file"]
    if Path(name).name != name or name in ("", ".", ".."):
        raise RunFileError(f"{file}: key 'weights.file': {name!r} must be a file name beside the JSON")
    weights = file.with_name(name)
    try:
        blob = weights.read_bytes()
    except FileNotFoundError:
        raise WeightFileError(f"{weights}: no such file (the weights recorded by {file})") from None
    except OSError as exc:
        raise WeightFileError(f"{weights}: cannot read the weights file ({exc.strerror or exc})") from None
    digest = hashlib.sha256(blob).hexdigest()
    if digest != entry["sha256"]:
        raise WeightFileError(f"{weights}: SHA-256 {digest} does not match the digest {entry['sha256']} recorded in {file} "
                              "(key 'weights.sha256'); the weights file was changed or belongs to another run: refused")
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as arrays:
            return {k: arrays[k] for k in arrays.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise WeightFileError(f"{weights}: not a readable .npz weights file ({type(exc).__name__}: {exc})") from None


def _weight_thetas(file: Path, doc: dict, system: nn.Module, names: list[str]) -> dict[str, Tensor]:
    """The checked weight tensors ``names`` of the weights file."""
    arrays = _load_weights(file, doc, names)
    for name in arrays:
        if name not in names:
            raise WeightFileError(f"{file}: the weights file has {name!r}, not a weight tensor of the system "
                                  f"(weight tensors: {', '.join(names) or 'none'})")
    thetas = {}
    for name in names:
        if name not in arrays:
            raise WeightFileError(f"{file}: the weights file lacks {name!r}")
        p = system.tunable[name]
        if arrays[name].dtype.kind != "f":
            raise WeightFileError(f"{file}: weights {name!r}: dtype {arrays[name].dtype}, expected floating point")
        theta = torch.from_numpy(np.array(arrays[name], dtype=np.float64)).to(dtype=p.theta.dtype, device=p.theta.device)
        if theta.shape != p.theta.shape:
            raise WeightFileError(f"{file}: weights {name!r}: shape {tuple(theta.shape)}, expected {tuple(p.theta.shape)}")
        if not bool(torch.isfinite(theta).all()):
            raise WeightFileError(f"{file}: weights {name!r}: not finite")
        thetas[name] = theta
    return thetas


def load_parameters(file: Path, doc: dict, system: nn.Module) -> None:
    """Copy the thetas of a run document (read by :func:`read_run` from ``file``) into
    ``system.tunable``, in place, after checking every one of them (nothing is half-loaded).

    Every tunable parameter of ``system`` must be in the document, and only those: the positive
    ones in ``parameters``, the weight tensors in the weights file (module docstring).

    Raises:
        RunFileError: a key missing, unknown, or of the wrong type, shape or value;
        WeightFileError: the weights file is missing, unreadable, or does not match its digest.
    """
    names = list(system.tunable)
    weight_names = [n for n in names if is_weight(system.tunable[n])]
    for name in doc["parameters"]:
        if name not in system.tunable or name in weight_names:
            raise RunFileError(f"{file}: key 'parameters.{name}': unknown parameter (system has {', '.join(names)})")
    thetas = _positive_thetas(file, doc, system, [n for n in names if n not in weight_names])
    if weight_names or doc.get("weights") is not None:
        thetas |= _weight_thetas(file, doc, system, weight_names)
    with torch.no_grad():
        for name, theta in thetas.items():
            system.tunable[name].theta.copy_(theta)


def load_tuned_params(path: str | os.PathLike, system: nn.Module) -> dict:
    """Read ``tuned_params.json`` (or the one in the run folder ``path``) and copy each ``theta``
    into ``system.tunable`` (in place; :func:`load_parameters`). Returns the document.

    Raises:
        FileNotFoundError: no such file;
        RunFileError: naming the file and the key at fault;
        WeightFileError: the weights file is missing, unreadable, or does not match its recorded digest.
    """
    file, doc = read_run(path)
    load_parameters(file, doc, system)
    return doc
