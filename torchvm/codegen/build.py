"""Build generated C++ into a loaded library: the compiler and its target, a private kernel cache,
one lock per kernel, and loading only what this user wrote.

**Target.** :func:`target` finds the compiler (``$CXX``, else ``g++``, ``c++`` or ``clang++`` on
``PATH``) and probes what it can build here by test compiles: the instruction set of
``-march=native`` (its predefined macros give the SIMD width: 8 doubles for AVX-512, 4 for AVX2, 2
otherwise), whether ``-fopenmp`` is accepted (if not, kernels run on one thread), and whether
glibc's libmvec links and runs with the vector math functions (if not, they run per lane). The
probe library is run in a child process, so an instruction the CPU lacks cannot take this one
down (the generic target is used instead). ``TORCHVM_TARGET=generic`` forces the portable build:
no ``-march``, 2 lanes, no libmvec. The probe result is cached per compiler and instruction set.

**Cache.** Libraries live in ``$TORCHVM_CACHE/kernels`` (default ``~/.cache/torchvm/kernels``),
created private (0700). A library is named by a digest of its source and of the whole target
(compiler version, flags, architecture, libc version, the instruction-set macros), so a library is
never loaded on a machine it was not built for. Before loading, the folder and the file must be
owned by this user and not writable by group or others; otherwise loading is refused (with the
reason). Compiles of one library are serialised across processes by a lock file, so concurrent
ranks compile it once; a compile writes a temporary file and renames it.

Every failure — no compiler, a cache that cannot be written or is not private, a library that
cannot be loaded (a ``noexec`` mount) — raises :class:`BuildError` with a one-line reason; the
callers then run the eager code and say so in one line (:func:`notice`). A library's build records
its SHA-256 beside it (``<name>.so.sha256``): a cached library that does not match it (truncated by
a crash or a full disk) or cannot be loaded is built again, once, before that. The
cache's folders are created race-free: processes starting together each create what is missing.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import platform
import shutil
import stat
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import filelock

from .ops import VMATH

__all__ = ["BuildError", "Target", "target", "cache_dir", "build", "notice"]

BASE_FLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno", "-ffp-contract=off")
#: libmvec's name prefixes (vector ABI: ISA letter, lanes) per architecture and lane count.
_MVEC = {"x86_64": {2: "_ZGVbN2v_", 4: "_ZGVdN4v_", 8: "_ZGVeN8v_"}, "aarch64": {2: "_ZGVnN2v_"}}


class BuildError(RuntimeError):
    """No library could be built or loaded here (the message says why, in one line)."""


def notice(message: str) -> None:
    """Print one line ``torchvm: message`` to stderr."""
    print(f"torchvm: {message}", file=sys.stderr, flush=True)


def cache_dir() -> Path:
    """The kernel cache folder (``$TORCHVM_CACHE/kernels``, default ``~/.cache/torchvm/kernels``)."""
    return Path(os.environ.get("TORCHVM_CACHE", Path.home() / ".cache" / "torchvm")) / "kernels"


def _check_private(path: Path, what: str) -> None:
    """Refuse ``path`` unless this user owns it and nobody else can write it (a sticky folder, such
    as ``/tmp``, may be writable: nobody else can replace what is in it)."""
    try:
        st = os.lstat(path) if what == "file" else os.stat(path)
    except OSError as exc:
        raise BuildError(f"cannot read the kernel cache {path} ({exc.strerror})") from None
    if what == "file" and not stat.S_ISREG(st.st_mode):
        raise BuildError(f"refusing to load {path}: not a regular file")
    if st.st_uid != os.geteuid() and not (what == "parent" and st.st_uid == 0):
        raise BuildError(f"refusing to load kernels from {path}: it is owned by uid {st.st_uid}, not by this user "
                         f"(uid {os.geteuid()}); set TORCHVM_CACHE to a folder of your own")
    if st.st_mode & 0o022 and not (what == "parent" and st.st_mode & stat.S_ISVTX):
        who = " and ".join(w for w, bit in (("group", 0o020), ("others", 0o002)) if st.st_mode & bit)
        raise BuildError(f"refusing to load kernels from {path}: it is writable by {who} (mode {stat.S_IMODE(st.st_mode):o}); "
                         f"run chmod go-w {path}, or set TORCHVM_CACHE to a private folder")


def _private_dir() -> Path:
    """The cache folder, created 0700 where missing, checked (see the module docstring)."""
    d = cache_dir()
    missing = []
    p = d
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    for q in reversed(missing):
        try:
            q.mkdir(mode=0o700)
        except FileExistsError:  # another process made it in the meantime: go on with the next level
            pass
        except OSError as exc:
            raise BuildError(f"cannot create the kernel cache {d} ({exc.strerror or exc}); set TORCHVM_CACHE to a writable folder") from None
    if not d.is_dir():
        raise BuildError(f"the kernel cache {d} is not a folder; set TORCHVM_CACHE")
    _check_private(d.parent, "parent")
    _check_private(d, "folder")
    if not os.access(d, os.W_OK | os.X_OK):
        raise BuildError(f"the kernel cache {d} is not writable; set TORCHVM_CACHE to a writable folder")
    return d


# ------------------------------------------------------------------------------------ target
@dataclass(frozen=True)
class Target:
    """What kernels are built with here (see the module docstring)."""

    compiler: str
    version: str
    arch_flags: tuple[str, ...]
    lanes: int
    openmp: bool
    mvec_prefix: str | None
    machine: str
    libc: str
    isa: str

    @property
    def flags(self) -> tuple[str, ...]:
        return BASE_FLAGS + self.arch_flags + (("-fopenmp",) if self.openmp else ())

    @property
    def libs(self) -> tuple[str, ...]:
        return ("-lmvec",) if self.mvec_prefix else ()

    @property
    def key(self) -> str:
        """Everything a library depends on besides its source."""
        return json.dumps(asdict(self) | {"flags": self.flags, "libs": self.libs}, sort_keys=True)

    def describe(self) -> str:
        extras = [f"{self.lanes} lanes", "OpenMP" if self.openmp else "no OpenMP", "libmvec" if self.mvec_prefix else "no libmvec"]
        return f"{Path(self.compiler).name} {' '.join(self.arch_flags) or '(generic)'}, {', '.join(extras)}"


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


def _find_compiler() -> str:
    wanted = os.environ.get("CXX")
    if wanted:
        found = shutil.which(wanted)
        if found is None:
            raise BuildError(f"no C++ compiler: CXX={wanted!r} is not an executable on PATH")
        return found
    for name in ("g++", "c++", "clang++"):
        found = shutil.which(name)
        if found:
            return found
    raise BuildError("no C++ compiler: g++ is not on PATH (install g++, or set CXX)")


def _macros(compiler: str, flags: list[str]) -> set[str] | None:
    p = _run([compiler, *flags, "-dM", "-E", "-x", "c++", os.devnull])
    if p.returncode != 0:
        return None
    return {line.strip() for line in p.stdout.splitlines() if line.startswith("#define")}


def _lanes(macros: set[str]) -> int:
    names = {m.split()[1] for m in macros if len(m.split()) > 1}
    return 8 if "__AVX512F__" in names else 4 if "__AVX2__" in names else 2


_PROBE = r"""
#define TVM_LANES {lanes}
{mvec}
#define LANES TVM_LANES
#include <cmath>
typedef double V __attribute__((vector_size(LANES * 8)));
{declarations}
extern "C" int tvm_probe(const double* x, double* out) {{
  V v;
  for (int i = 0; i < LANES; i++) v[i] = x[i];
  int k = 0;
{calls}
  int s = 0;
  #pragma omp parallel for reduction(+:s) num_threads(2)
  for (int i = 0; i < 64; i++) s += i;
  return s;
}}
"""

_RUN_PROBE = r"""
import ctypes, math, sys
lib = ctypes.CDLL(sys.argv[1])
lanes, names = int(sys.argv[2]), sys.argv[3].split(",") if sys.argv[3] else []
x = (ctypes.c_double * lanes)(*[0.05 + 0.1 * i for i in range(lanes)])
out = (ctypes.c_double * (lanes * max(len(names), 1)))()
assert lib.tvm_probe(x, out) == 2016
for k, f in enumerate(names):
    for i in range(lanes):
        ref = getattr(math, f)(x[i])
        assert abs(out[k * lanes + i] - ref) <= 1e-13 * max(1.0, abs(ref)), (f, out[k * lanes + i], ref)
"""


def _probe_source(lanes: int, prefix: str | None) -> str:
    names = VMATH if prefix else ()
    decl = "\n".join(f'extern "C" V {prefix}{f}(V);' for f in names)
    calls = "\n".join(f"  {{ V r = {prefix}{f}(v); for (int i = 0; i < LANES; i++) out[k++] = r[i]; }}" for f in names)
    return _PROBE.format(lanes=lanes, mvec=f"#define TVM_MVEC_PREFIX {prefix}" if prefix else "", declarations=decl, calls=calls)


def _try_build(compiler: str, flags: list[str], libs: list[str], source: str, folder: Path) -> tuple[Path | None, str]:
    with tempfile.NamedTemporaryFile("w", suffix=".cpp", dir=folder, delete=False) as f:
        f.write(source)
    out = Path(f.name).with_suffix(".so")
    try:
        p = _run([compiler, *flags, "-o", str(out), f.name, *libs])
    finally:
        os.unlink(f.name)
    if p.returncode != 0:
        out.unlink(missing_ok=True)
        return None, (p.stderr.strip().splitlines() or ["(no output)"])[-1]
    return out, ""


def _runs(library: Path, lanes: int, names: tuple[str, ...]) -> bool:
    p = _run([sys.executable, "-S", "-c", _RUN_PROBE, str(library), str(lanes), ",".join(names)], timeout=120)
    return p.returncode == 0


def _probe(compiler: str, version: str, generic: bool, folder: Path) -> dict:
    """Test compiles of this compiler for this machine (see the module docstring)."""
    arch: list[str] = []
    macros = _macros(compiler, [])
    if macros is None:
        raise BuildError(f"the C++ compiler {compiler} does not run ({version})")
    if not generic:
        for flags in (["-march=native"], ["-mcpu=native"]):
            native = _macros(compiler, flags)
            if native is not None:
                arch, macros = flags, native
                break
    lanes = _lanes(macros) if arch else 2
    base = list(BASE_FLAGS) + arch
    library, error = _try_build(compiler, base + ["-fopenmp"], [], _probe_source(lanes, None), folder)
    openmp = library is not None
    if library is None:
        library, error = _try_build(compiler, base, [], _probe_source(lanes, None), folder)
        if library is None:
            raise BuildError(f"the C++ compiler {compiler} cannot build a shared library: {error}")
    try:
        if not _runs(library, lanes, ()):
            if arch:
                notice(f"kernels built with {' '.join(arch)} do not run here; using the generic target")
                return _probe(compiler, version, True, folder)
            raise BuildError(f"a library built by {compiler} does not run here")
    finally:
        library.unlink(missing_ok=True)
    prefix = None
    machine = platform.machine()
    candidate = None if generic else _MVEC.get(machine, {}).get(lanes)
    if candidate:
        flags = base + (["-fopenmp"] if openmp else [])
        lib, _ = _try_build(compiler, flags, ["-lmvec"], _probe_source(lanes, candidate), folder)
        if lib is not None:
            try:
                prefix = candidate if _runs(lib, lanes, VMATH) else None
            finally:
                lib.unlink(missing_ok=True)
    isa = hashlib.sha256("\n".join(sorted(macros)).encode()).hexdigest()[:16]
    return {"arch_flags": arch, "lanes": lanes, "openmp": openmp, "mvec_prefix": prefix, "isa": isa}


def _libc() -> str:
    name, version = platform.libc_ver()
    return f"{name} {version}".strip() or "unknown libc"


@functools.lru_cache(maxsize=None)
def _target(compiler_env: str | None, target_env: str | None, cache: str, path: str) -> Target:
    compiler = _find_compiler()
    p = _run([compiler, "--version"])
    if p.returncode != 0:
        raise BuildError(f"the C++ compiler {compiler} does not run: {(p.stderr.strip().splitlines() or [''])[-1]}")
    version = (p.stdout.splitlines() or ["?"])[0]
    generic = target_env == "generic"
    folder = _private_dir()
    native = _macros(compiler, [] if generic else ["-march=native"]) or set()
    ident = json.dumps([compiler, version, generic, platform.machine(), _libc(), sorted(native)])
    record = folder / f"target-{hashlib.sha256(ident.encode()).hexdigest()[:24]}.json"
    found = None
    if record.exists():
        try:
            _check_private(record, "file")
            found = json.loads(record.read_text())
        except (BuildError, ValueError, OSError):
            found = None
    if found is None:
        found = _probe(compiler, version, generic, folder)
        with tempfile.NamedTemporaryFile("w", dir=folder, delete=False, suffix=".tmp") as f:
            json.dump(found, f)
        os.replace(f.name, record)
    return Target(compiler, version, tuple(found["arch_flags"]), int(found["lanes"]), bool(found["openmp"]),
                  found["mvec_prefix"], platform.machine(), _libc(), found["isa"])


def target() -> Target:
    """The probed :class:`Target` of this machine (raises :class:`BuildError` where kernels
    cannot be built)."""
    return _target(os.environ.get("CXX"), os.environ.get("TORCHVM_TARGET"), str(cache_dir()), os.environ.get("PATH", ""))


# ------------------------------------------------------------------------------------ build
_LOADED: dict[str, ctypes.CDLL] = {}


def library_path(source: str, tgt: Target) -> Path:
    """Where the library of ``source`` for ``tgt`` is cached."""
    key = hashlib.sha256((source + "\n" + tgt.key).encode()).hexdigest()[:32]
    return cache_dir() / f"{key}.so"


def _compile_units(tgt: Target, sources: Sequence[str], folder: Path, out: Path) -> subprocess.CompletedProcess:
    """Compile ``sources`` into the library ``out``: one of them directly; several as objects
    compiled in parallel (one compiler process each), then linked."""
    if len(sources) == 1:
        src = folder / "kernel.cpp"
        src.write_text(sources[0])
        return _run([tgt.compiler, *tgt.flags, "-o", str(out), str(src), *tgt.libs])
    procs, objects = [], []
    for i, text in enumerate(sources):
        src, obj = folder / f"kernel{i}.cpp", folder / f"kernel{i}.o"
        src.write_text(text)
        objects.append(str(obj))
        procs.append(subprocess.Popen([tgt.compiler, *tgt.flags, "-c", "-o", str(obj), str(src)], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    results = [(p, *p.communicate()) for p in procs]
    for p, stdout, stderr in results:
        if p.returncode != 0:
            return subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr)
    return _run([tgt.compiler, *tgt.flags, "-o", str(out), *objects, *tgt.libs])


def _digest_path(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def _damage(path: Path) -> str | None:
    """Why the cached library ``path`` is not the one its build recorded (its SHA-256 beside it), or
    ``None``: a library truncated by a crash or a full disk is never handed to the dynamic loader
    (which can die of a bus error on a short file instead of failing)."""
    try:
        recorded = _digest_path(path).read_text().strip()
    except OSError:
        return "it has no recorded SHA-256 (an older torchvm built it, or its build was cut short)"
    try:
        actual = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        return f"it cannot be read ({exc.strerror or exc})"
    return None if actual == recorded else "it does not match the SHA-256 of its build (truncated or changed)"


def _compile(sources: Sequence[str], tgt: Target, path: Path, folder: Path, announce: str | None) -> None:
    """Compile ``sources`` (translation units) into ``path`` (a temporary file, then renamed) and
    record its SHA-256 beside it; the caller holds the lock."""
    if announce:
        notice(announce)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        out = Path(tmp) / "kernel.so"
        p = _compile_units(tgt, sources, Path(tmp), out)
        if p.returncode != 0:
            log = path.with_suffix(".log")
            log.write_text(p.stderr)
            first = next((line for line in p.stderr.splitlines() if "error" in line), p.stderr.strip()[:200])
            raise BuildError(f"{Path(tgt.compiler).name} failed on a generated kernel ({first.strip()}; full log: {log})")
        os.chmod(out, 0o700)
        digest = Path(tmp) / "kernel.sha256"
        digest.write_text(hashlib.sha256(out.read_bytes()).hexdigest() + "\n")
        os.replace(digest, _digest_path(path))
        os.replace(out, path)


def build(source: str | Sequence[str], announce: str | None = None) -> ctypes.CDLL:
    """The loaded library of ``source`` (one translation unit, or several compiled in parallel and
    linked), compiled on a cache miss (then ``announce``, if given,
    is printed as one line before compiling). A cached library that does not match the SHA-256 its
    build recorded, or that cannot be loaded, is built again, once (said in one line); one that
    this call built and that still cannot be loaded is a :class:`BuildError` (a ``noexec`` mount).
    Raises :class:`BuildError`."""
    tgt = target()
    sources = [source] if isinstance(source, str) else list(source)
    source = "\n// ---- next translation unit\n".join(sources)
    path = library_path(source, tgt)
    lib = _LOADED.get(str(path))
    if lib is not None:
        return lib
    folder = _private_dir()
    lock = filelock.FileLock(str(path.with_suffix(".lock")))
    for attempt in range(2):
        built = False
        with lock:
            damage = _damage(path) if path.exists() else None
            if damage:
                notice(f"the cached kernel {path.name} is not used: {damage}; building it again")
                path.unlink()
            if not path.exists():
                _compile(sources, tgt, path, folder, announce)
                built = True
        _check_private(path, "file")
        try:
            lib = ctypes.CDLL(str(path))
            break
        except OSError as exc:
            if built or attempt:
                raise BuildError(f"cannot load the compiled kernel {path} ({exc}); a noexec mount? set TORCHVM_CACHE") from None
            notice(f"the cached kernel {path.name} cannot be loaded ({str(exc).splitlines()[0][:120]}); building it again")
            with lock:
                path.unlink(missing_ok=True)
    _LOADED[str(path)] = lib
    return lib
