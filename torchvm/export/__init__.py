"""Export a tuned controller as a self-contained C99 control step: :func:`export_run`, :func:`export`.

    python -m torchvm.export RUN --target c --gravity controller|robot --out DIR
    python -m torchvm.export RUN --target franka --out DIR

The step is printed from the same scalar program as the compiled runtime step
(:meth:`torchvm.deploy.ControllerRuntime.trace`, through the op table's C99 mode of
:mod:`torchvm.codegen`): every constant of the controller — tuned parameters, geometry, inertias,
tensor-valued weights of learned components alike — is baked into the source. Around it, a
hand-written driver (``step.c``) does what :meth:`ControllerRuntime.step` does, in the same order
and with the same arithmetic: non-finite guards, the energy bound, the effort clamp, the torque
rate limit, symplectic Euler for the virtual structure (inside the traced step), state in a
caller-owned struct, a work buffer the caller sizes with ``tvm_work_size()``, and the fault codes
of :data:`torchvm.deploy.FAULTS`.

``DIR`` receives ``tvm_controller.h``, ``tvm_controller.c``, ``replay.c`` (a ``main`` replaying a
recorded trajectory, and a ``--bench`` mode), ``CMakeLists.txt`` and ``export.json`` (what was
exported). The ``franka`` target (:data:`torchvm.deploy.TARGETS`) also writes the payload that the
run's robot carries beyond the bundled Panda as ``TVM_LOAD_*`` (for libfranka's ``setLoad``: the
robot's own gravity compensation must know it).

Refused at export time, by name (``ValueError``): a run that is not a controller (not a
``ClosedLoop``), a run whose robot the target cannot drive (another number of joints or another
kinematic chain than the Panda for ``franka``), a missing gravity setting, more than 31 joints, a
controller with a constant that is not finite (an overflowed parameter), a run naming an
unregistered factory without ``trust_code`` (:func:`torchvm.deploy.load_system`), an ``out`` that
is a file. :class:`ExportedStep` loads a compiled export through ctypes (tests, simulation).

**Writing the folder.** Every file is generated in memory first, so a failure writes nothing; the
files are then written into a staging folder beside ``out`` and renamed into it, ``export.json``
last. ``export.json`` is the export's record: it lists every file's SHA-256 (``files``), and
:class:`ExportedStep` refuses a folder whose files do not match it (a folder that a crash left
between two exports). Numbers that are not finite are ``null`` there (a joint without an effort
limit, no torque rate limit).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch

from ..codegen.emit import Source, head99, write_function
from ..deploy import FAULTS, ControllerFault, ControllerRuntime, RobotInterface, robot_interface
from ..io import finite_or_null

__all__ = ["export", "export_run", "flange_load", "build_shared", "ExportedStep"]

HERE = Path(__file__).parent
FILES = ("tvm_controller.h", "tvm_controller.c", "replay.c", "CMakeLists.txt", "export.json")


def _c(x: float) -> str:
    """A double as C (exact: repr round-trips)."""
    x = float(x)
    if math.isnan(x):
        return "NAN"
    if math.isinf(x):
        return "INFINITY" if x > 0 else "(-INFINITY)"
    return repr(x)


def _array(values) -> str:
    values = [float(v) for v in np.asarray(values, dtype=np.float64).reshape(-1)] or [0.0]
    return "{" + ", ".join(_c(v) for v in values) + "}"


def flange_load(robot, model: str = "panda", flange: str = "link8") -> dict:
    """The payload ``robot`` carries beyond the bundled ``model`` on its last body, in the frame
    of the ``flange`` link, as libfranka's ``setLoad`` takes it: ``{"mass" [kg], "com" (3,) [m],
    "inertia" (9,) column-major about the com [kg·m²]}``. Raises ``ValueError`` if ``robot`` is
    lighter than ``model`` (not a payload)."""
    from ..rigid import link_pose, load_robot

    reference = load_robot(model)
    n = robot.nq - 1

    def about_origin(r):
        m, c, ic = float(r.mass[n]), r.com[n].double(), r.inertia[n].double()
        return m, m * c, ic + m * (c.dot(c) * torch.eye(3, dtype=torch.float64) - torch.outer(c, c))

    (m1, mc1, i1), (m0, mc0, i0) = about_origin(robot), about_origin(reference)
    mass = m1 - m0
    if mass < -1e-9:
        raise ValueError(f"robot {robot.name!r}: its last body is lighter than the {model}'s ({m1} < {m0} kg): not a payload")
    if mass <= 1e-12:
        return {"mass": 0.0, "com": [0.0, 0.0, 0.0], "inertia": [0.0] * 9}
    com = (mc1 - mc0) / mass
    inertia = (i1 - i0) - mass * (com.dot(com) * torch.eye(3, dtype=torch.float64) - torch.outer(com, com))
    q0 = torch.zeros(1, robot.nq, dtype=torch.float64)
    R_b, p_b = link_pose(reference, q0, reference.body_names[n])
    R_f, p_f = link_pose(reference, q0, flange)
    R = R_b[0].T @ R_f[0]  # the flange in the body frame
    p = R_b[0].T @ (p_f[0] - p_b[0])
    com_f = R.T @ (com - p)
    inertia_f = R.T @ inertia @ R
    return {"mass": mass, "com": com_f.tolist(), "inertia": inertia_f.T.reshape(-1).tolist()}


#: Operations whose infinite constant operands are bounds (``clamp(x, 0, inf)``, a comparison with an
#: unbounded limit), not values the step computes with.
BOUNDING_OPS = frozenset({"clamp", "min", "max", "amax", "amin", "lt", "le", "eq", "nan_to_num"})


def _nonfinite_constants(runtime: ControllerRuntime, trace) -> list[str]:
    """What the step would compute with that is not finite: tunable parameters whose value is not
    finite (and, for the positive ones, > 0), and constant operands of the traced program that are
    not finite, other than bounds (:data:`BOUNDING_OPS`) and NaN-replacement parameters."""
    bad = []
    for name, p in runtime.controller.parameters_by_name().items():
        value = p.value.detach()
        ok = torch.isfinite(value).all() and (getattr(p, "scale", None) is None or (value > 0).all())
        if not bool(ok):
            bad.append(f"parameter {name} = {value.tolist()}")
    for node in trace.program.nodes:
        if node.op in BOUNDING_OPS:
            continue
        for a in node.args:
            if isinstance(a, float) and not math.isfinite(a):
                bad.append(f"a constant {a} in a {node.op} operation")
    for values in trace.outputs:
        bad += [f"an output constant {v}" for v in values if isinstance(v, float) and not math.isfinite(v)]
    return bad


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} exists and is not a folder (the export writes a folder of files)")


def _write_folder(out: Path, files: dict[str, str]) -> None:
    """Write ``files`` into ``out`` through a staging folder beside it, ``export.json`` last
    (module docstring)."""
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.export-", dir=out.parent))
    try:
        for name, text in files.items():
            with open(stage / name, "wb") as f:
                f.write(text.encode())
                f.flush()
                os.fsync(f.fileno())
        for name in sorted(files, key=lambda n: n == "export.json"):
            os.replace(stage / name, out / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def export(runtime: ControllerRuntime, out: str | Path, info: dict | None = None) -> dict[str, Path]:
    """Write the C99 control step of ``runtime`` (its interface, limits, energy bound, initial
    structure state) into the folder ``out``; returns ``{file name: path}``."""
    if runtime.n_r > 31:
        raise ValueError(f"export: at most 31 joints (the fault bit masks), the robot {runtime.robot.name!r} has {runtime.n_r}")
    out = Path(out)
    _check_out(out)
    trace = runtime.trace()
    bad = _nonfinite_constants(runtime, trace)
    if bad:
        raise ValueError(f"export: the controller of robot {runtime.robot.name!r} computes with {len(bad)} value(s) that "
                         f"are not finite ({'; '.join(bad[:3])}{'; ...' if len(bad) > 3 else ''}); refusing to print "
                         "them into C")
    interface: RobotInterface = runtime.interface
    sizes_out = [int(np.prod(s)) for s in trace.shapes_out]
    body = Source()
    workspace = write_function(body, "tvm_kernel(V* const* in, V* const* out, M* fin, V* ws)", trace.writes(),
                               {a: f"in[{a}]" for a in range(len(trace.sizes_in))}, finite="*fin", c99=True)
    src = head99()
    src.line('#include "tvm_controller.h"')
    src.line(f"#define TVM_NI_TOTAL {sum(trace.sizes_in)}")
    src.line(f"#define TVM_NO_TOTAL {sum(sizes_out)}")
    src.line(f"#define TVM_WS {workspace}")
    src.line(f"#define TVM_NI_SIZES {{{', '.join(map(str, trace.sizes_in))}}}")
    src.line(f"#define TVM_NO_SIZES {{{', '.join(map(str, sizes_out))}}}")
    src.verbatim(body.text().replace(" V* ws) {\n", " V* ws) {\n  (void)ws;\n", 1))
    src.verbatim((HERE / "step.c").read_text())
    code = src.text()
    digest = hashlib.sha256(code.encode()).hexdigest()
    info = dict(info or {})
    constants = {
        "TVM_NQ": str(runtime.n_r),
        "TVM_NC": str(runtime.n_c),
        "TVM_NREF": "3",
        "TVM_RATE_HZ": _c(runtime.rate),
        "TVM_DT": _c(runtime.dt),
        "TVM_GRAVITY_BY_ROBOT": "1" if interface.gravity == "robot" else "0",
        "TVM_MAX_ENERGY": _c(runtime.max_energy),
        "TVM_TORQUE_RATE_LIMIT": _c(interface.torque_rate_limit if interface.torque_rate_limit is not None else math.inf),
        "TVM_MAX_DTAU": _c(runtime.max_dtau),
        "TVM_EFFORT": _array(runtime.effort),
        "TVM_QC0": _array(runtime.initial_structure_state[0]),
        "TVM_QCD0": _array(runtime.initial_structure_state[1]),
        "TVM_MAGIC": f"0x{digest[:8]}u",
    }
    q0 = getattr(runtime, "q0", None)
    if q0 is not None:
        constants["TVM_Q0"] = _array(q0.numpy())
    load = None
    if interface.model is not None:
        load = flange_load(runtime.robot, interface.model)
        constants |= {"TVM_LOAD_MASS": _c(load["mass"]), "TVM_LOAD_COM": _array(load["com"]),
                      "TVM_LOAD_INERTIA": _array(load["inertia"])}
    header = ["/* Generated by torchvm.export: do not edit. */",
              f"/* run: {info.get('run', '-')}; target: {interface.name}; robot: {runtime.robot.name}; "
              f"gravity: {interface.gravity} */"]
    header += [f"#define {k} {v}" for k, v in constants.items()]
    files = {
        "tvm_controller.h": "\n".join(header) + "\n" + (HERE / "controller.h").read_text(),
        "tvm_controller.c": f"/* Generated by torchvm.export from {info.get('run', 'a controller')}: do not edit. */\n" + code,
        "replay.c": (HERE / "replay.c").read_text(),
        "CMakeLists.txt": (HERE / "CMakeLists.txt").read_text(),
    }
    manifest = {**info, "target": interface.name, "gravity": interface.gravity,
                "torque_rate_limit": interface.torque_rate_limit, "rate": runtime.rate, "robot": runtime.robot.name,
                "nq": runtime.n_r, "nc": runtime.n_c, "nref": 3, "max_energy": runtime.max_energy,
                "max_dtau": runtime.max_dtau if math.isfinite(runtime.max_dtau) else None,
                "effort": runtime.effort.tolist(), "operations": len(trace.program), "workspace": workspace,
                "faults": FAULTS, "load": load, "source_sha256": digest}
    manifest["files"] = {name: hashlib.sha256(text.encode()).hexdigest() for name, text in files.items()}
    files["export.json"] = json.dumps(finite_or_null(manifest), indent=2, allow_nan=False) + "\n"
    _write_folder(out, files)
    return {name: out / name for name in files}


def export_run(run: str | Path, target: "str | RobotInterface | None", out: str | Path, *, scenario: int = 0,
               max_energy: float = 1.0, robot: str | None = None, trust_code: bool = False) -> dict[str, Path]:
    """Export the controller of a tuned run (folder or ``tuned_params.json``) for ``target`` (a
    name in :data:`torchvm.deploy.TARGETS` or a :class:`RobotInterface`; required). ``trust_code``:
    see :func:`torchvm.deploy.load_system`."""
    interface = robot_interface(target)
    _check_out(Path(out))
    runtime = ControllerRuntime.from_run(run, interface, robot=robot, scenario=scenario, max_energy=max_energy,
                                         trust_code=trust_code,
                                         compiled=False)  # its trace is the compiled step's (the same function)
    return export(runtime, out, {"run": str(run), "scenario": scenario})


def build_shared(folder: str | Path, compiler: str | None = None) -> Path:
    """Compile an export's ``tvm_controller.c`` into ``folder/libtvm_controller.so`` with the system C
    compiler (``cc``; C99, -O2, no FMA contraction); raises ``RuntimeError`` with its output."""
    folder = Path(folder)
    cc = compiler or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    lib = folder / "libtvm_controller.so"
    cmd = [cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-ffp-contract=off", "-fPIC", "-shared",
           str(folder / "tvm_controller.c"), "-I", str(folder), "-lm", "-o", str(lib)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stdout}{done.stderr}")
    return lib


class ExportedStep:
    """An exported, compiled control step loaded through ctypes, with the runtime's interface:
    :meth:`reset`, :meth:`step` (raising :class:`~torchvm.deploy.ControllerFault` on a fault) and
    :meth:`call` (the raw fault code and torque)."""

    def __init__(self, folder: str | Path, library: str | Path | None = None):
        folder = Path(folder)
        self.manifest = json.loads((folder / "export.json").read_text())
        for name, digest in self.manifest.get("files", {}).items():
            if hashlib.sha256((folder / name).read_bytes()).hexdigest() != digest:
                raise ValueError(f"{folder / name}: does not match the SHA-256 that {folder / 'export.json'} records "
                                 "(a folder left between two exports, or an edited file): export again")
        self.n_r, self.n_c, nref = self.manifest["nq"], self.manifest["nc"], self.manifest["nref"]
        self.lib = ctypes.CDLL(str(library or build_shared(folder)))
        nc = max(self.n_c, 1)

        class State(ctypes.Structure):
            _fields_ = [("magic", ctypes.c_uint32), ("steps", ctypes.c_int64), ("qc", ctypes.c_double * nc),
                        ("qcd", ctypes.c_double * nc), ("tau", ctypes.c_double * self.n_r), ("energy", ctypes.c_double),
                        ("clamped", ctypes.c_int32), ("rate_limited", ctypes.c_int32)]

        self.state = State()
        self.n_work = int(self.lib.tvm_work_size())
        self.work = np.zeros(max(self.n_work, 1))
        dp = ctypes.POINTER(ctypes.c_double)
        self.lib.tvm_reset.argtypes = [ctypes.c_void_p, ctypes.c_int, dp, dp, dp, dp, dp, dp, ctypes.c_size_t]
        self.lib.tvm_step.argtypes = [ctypes.c_void_p, ctypes.c_int, dp, dp, dp, dp, dp, dp, ctypes.c_size_t]
        self.lib.tvm_fault_name.restype = ctypes.c_char_p
        self._tau = np.zeros(self.n_r)
        self._nref = nref

    @staticmethod
    def _ptr(x):
        if x is None:
            return None
        return np.ascontiguousarray(x, dtype=np.float64).ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def reset(self, q, qd, qc=None, qcd=None, tau=None, nq: int | None = None) -> int:
        """``tvm_reset``; raises :class:`ControllerFault` on a fault."""
        keep = [np.ascontiguousarray(x, dtype=np.float64) if x is not None else None for x in (q, qd, qc, qcd, tau)]
        code = self.lib.tvm_reset(ctypes.byref(self.state), self.n_r if nq is None else nq,
                                  *[self._ptr(x) for x in keep], self._ptr(self.work), self.n_work)
        if code:
            raise ControllerFault(self.fault_name(code), "tvm_reset refused to start")
        return code

    def call(self, q, qd, reference=None, reference_rate=None, nq: int | None = None, n_work: int | None = None):
        """``tvm_step``: ``(fault code, τ)``."""
        keep = [np.ascontiguousarray(x, dtype=np.float64) if x is not None else None for x in (q, qd, reference, reference_rate)]
        code = self.lib.tvm_step(ctypes.byref(self.state), self.n_r if nq is None else nq, *[self._ptr(x) for x in keep],
                                 self._ptr(self._tau), self._ptr(self.work), self.n_work if n_work is None else n_work)
        return code, self._tau.copy()

    def step(self, q, qd, reference=None, reference_rate=None) -> np.ndarray:
        code, tau = self.call(q, qd, reference, reference_rate)
        if code:
            raise ControllerFault(self.fault_name(code), f"tvm_step at step {self.state.steps}")
        return tau

    def fault_name(self, code: int) -> str:
        return self.lib.tvm_fault_name(code).decode()

    @property
    def structure_state(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.state.qc[: self.n_c]), np.array(self.state.qcd[: self.n_c])
