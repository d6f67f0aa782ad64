"""A robot's log: what was measured and sent at every control period, as one ``.npz``.

:class:`Log` fields (``N`` samples, ``n`` joints, SI units, joint order of the robot model):

* ``t`` (N,) [s]: sample times, strictly increasing with a constant period (a log with a gap is
  refused: a dropped sample would read as a jump in the derivatives);
* ``q``, ``qd`` (N, n) [rad, rad/s]: measured joint positions and velocities;
* ``tau`` (N, n) [N·m]: the torque *sent* at ``t`` (held until the next sample);
* ``gravity_by_robot``: whether the robot added its own gravity compensation to ``tau`` (as
  libfranka does, ``τ_c = τ_d + τ_g``); the identification then adds the nominal model's gravity
  to ``tau`` (``tau_measured``, when the log has it, is the robot's own reading and unaffected);
* ``tau_measured`` (N, n) [N·m] or ``None``: the joint torque sensors' reading (the torque the
  actuators apply to the joints), when the robot has them;
* ``payload``: whether the tool (the payload body of :class:`~torchvm.plant.Plant`) was
  mounted: logs without it identify the arm, those with it the payload too;
* ``robot``: the name of the robot model; ``note``: free text.

``Log.save(path)`` writes the arrays with NumPy (no pickle), atomically; ``Log.load(path)`` reads
and checks them, raising :class:`LogError` (a ``ValueError``) naming the file and the field for
NaNs, gaps or unequal steps in ``t``, mismatched lengths, a wrong joint count or a missing field.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import write_atomic

__all__ = ["Log", "LogError", "LogRecorder"]

#: Largest relative deviation of a sample period from the log's period.
PERIOD_TOLERANCE = 1e-6
_ARRAYS = ("t", "q", "qd", "tau", "tau_measured")


class LogError(ValueError):
    """A log that cannot be used: the message names the file (if any) and the field."""


@dataclass(frozen=True, eq=False)
class Log:
    """A robot log (module docstring). Arrays are float64 NumPy arrays; the constructor checks
    them (:class:`LogError`)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    gravity_by_robot: bool = False
    tau_measured: np.ndarray | None = None
    payload: bool = True
    robot: str = ""
    note: str = ""
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        where = f"{self.source}: " if self.source else ""
        for name in _ARRAYS:
            value = getattr(self, name)
            if value is None:
                if name != "tau_measured":
                    raise LogError(f"{where}field {name!r}: missing")
                continue
            try:
                a = np.array(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise LogError(f"{where}field {name!r}: not an array of numbers ({exc})") from None
            object.__setattr__(self, name, a)
        t = self.t
        if t.ndim != 1 or len(t) < 3:
            raise LogError(f"{where}field 't': must be a 1-D array of at least 3 sample times, got shape {t.shape}")
        N = len(t)
        n = self.q.shape[1] if self.q.ndim == 2 else -1
        for name in _ARRAYS[1:]:
            a = getattr(self, name)
            if a is None:
                continue
            if a.ndim != 2 or a.shape[0] != N or a.shape[1] != n or n < 1:
                raise LogError(f"{where}field {name!r}: shape {a.shape}, expected ({N}, {max(n, 1)}) like 't' and 'q' "
                               "(one row per sample, one column per joint)")
        for name in _ARRAYS:
            a = getattr(self, name)
            if a is not None and not np.isfinite(a).all():
                row = int(np.argwhere(~np.isfinite(a))[0][0])
                raise LogError(f"{where}field {name!r}: not finite at sample {row} (t = {t[row] if np.isfinite(t[row]) else t[row]!r})")
        steps = np.diff(t)
        period = float(np.median(steps))
        if not period > 0:
            raise LogError(f"{where}field 't': must increase, got a median step of {period}")
        bad = np.flatnonzero(np.abs(steps - period) > PERIOD_TOLERANCE * period)
        if len(bad):
            k = int(bad[0])
            raise LogError(f"{where}field 't': the samples must be equally spaced ({period:.6g} s), but t[{k + 1}] − t[{k}] "
                           f"= {steps[k]:.6g} s (a gap or a jump in the log)")
        for name in ("gravity_by_robot", "payload"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise LogError(f"{where}field {name!r}: must be true or false, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))

    # ----------------------------------------------------------------------------------
    @property
    def period(self) -> float:
        """The sample period [s]."""
        return float((self.t[-1] - self.t[0]) / (len(self.t) - 1))

    @property
    def joints(self) -> int:
        return self.q.shape[1]

    def __len__(self) -> int:
        return len(self.t)

    def check_robot(self, joints: int, name: str | None = None) -> None:
        """Raise :class:`LogError` unless the log has ``joints`` joints (and, if both are named, is of
        robot ``name``)."""
        where = f"{self.source}: " if self.source else ""
        if self.joints != joints:
            raise LogError(f"{where}field 'q': {self.joints} joints, but the robot model has {joints}")
        if name and self.robot and self.robot != name:
            raise LogError(f"{where}field 'robot': a log of {self.robot!r}, not of {name!r}")

    def slice(self, start: int, stop: int) -> Log:
        """The samples ``start:stop``."""
        cut = lambda a: None if a is None else a[start:stop]  # noqa: E731
        return Log(self.t[start:stop], self.q[start:stop], self.qd[start:stop], self.tau[start:stop],
                   self.gravity_by_robot, cut(self.tau_measured), self.payload, self.robot, self.note, self.source)

    def save(self, path: str | Path) -> Path:
        """Write the log as ``.npz`` (atomically); returns the path."""
        path = Path(path)
        arrays = {name: getattr(self, name) for name in _ARRAYS if getattr(self, name) is not None}
        meta = {"gravity_by_robot": self.gravity_by_robot, "payload": self.payload, "robot": self.robot,
                "note": self.note, "format": "torchvm.identify.Log/1"}
        buffer = io.BytesIO()
        np.savez(buffer, meta=np.array(json.dumps(meta)), **arrays)
        write_atomic(path, buffer.getvalue())
        return path

    @classmethod
    def load(cls, path: str | Path) -> Log:
        """Read a log written by :meth:`save` (no pickle); raises ``FileNotFoundError`` or
        :class:`LogError` naming the file and the field."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such log file")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise LogError(f"{path}: not a readable .npz log ({type(exc).__name__}: {exc})") from None
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except KeyError:
            raise LogError(f"{path}: field 'meta': missing (not a torchvm log)") from None
        except (ValueError, TypeError) as exc:
            raise LogError(f"{path}: field 'meta': not JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise LogError(f"{path}: field 'meta': expected an object, got {meta!r:.60}")
        unknown = sorted(set(arrays) - set(_ARRAYS))
        if unknown:
            raise LogError(f"{path}: field {unknown[0]!r}: unknown (fields: {', '.join(_ARRAYS)})")
        for name in ("t", "q", "qd", "tau"):
            if name not in arrays:
                raise LogError(f"{path}: field {name!r}: missing")
        for key, kind in (("robot", str), ("note", str)):
            if not isinstance(meta.get(key, ""), kind):
                raise LogError(f"{path}: field {key!r}: must be a string, got {meta[key]!r:.60}")
        return cls(arrays["t"], arrays["q"], arrays["qd"], arrays["tau"], meta.get("gravity_by_robot", False),
                   arrays.get("tau_measured"), meta.get("payload", True), meta.get("robot", ""), meta.get("note", ""),
                   source=str(path))


class LogRecorder:
    """Collects samples, one per control period, into a :class:`Log` (what
    :meth:`torchvm.deploy.ControllerRuntime.start_log` and the MuJoCo replay use)."""

    def __init__(self, joints: int, period: float, gravity_by_robot: bool, payload: bool = True, robot: str = "",
                 note: str = ""):
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period: must be a finite number > 0 [s], got {period!r}")
        self.joints, self.period, self.gravity_by_robot = joints, float(period), gravity_by_robot
        self.payload, self.robot, self.note = payload, robot, note
        self._rows: list[tuple] = []

    def append(self, q, qd, tau, tau_measured=None) -> None:
        """One period: measured ``(q, q̇)``, the torque sent, and the sensed torque (or ``None``)."""
        self._rows.append((np.array(q, dtype=np.float64), np.array(qd, dtype=np.float64), np.array(tau, dtype=np.float64),
                           None if tau_measured is None else np.array(tau_measured, dtype=np.float64)))

    def __len__(self) -> int:
        return len(self._rows)

    def log(self) -> Log:
        """The samples so far as a :class:`Log` (``t = k · period``)."""
        if not self._rows:
            raise LogError("the recorder holds no samples")
        q, qd, tau, measured = (list(x) for x in zip(*self._rows))
        if any(m is None for m in measured) and not all(m is None for m in measured):
            raise LogError("field 'tau_measured': given for some samples only")
        return Log(np.arange(len(q)) * self.period, np.stack(q), np.stack(qd), np.stack(tau), self.gravity_by_robot,
                   None if measured[0] is None else np.stack(measured), self.payload, self.robot, self.note)
