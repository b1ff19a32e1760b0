"""The native CPU kernels (the recurrence, the free energy's per-step terms, the test
phase's inference iterations, normal draws): built on first use, cached, optional.

``recurrence.cc``, ``columns.cc``, ``terms.cc``, ``inference.cc`` and ``normal.cc`` (beside this file, with their shared
``kernel.h``) are compiled with the system's C++ compiler
(``$CXX``, else ``g++``, else ``c++``) against the XLA FFI headers that ship with
jaxlib, into a cache directory (``$PVRNN_NATIVE_CACHE``, else
``$XDG_CACHE_HOME/pvrnn``, else ``~/.cache/pvrnn``), and registered with JAX as
the custom calls ``pvrnn_leaky_forward`` / ``pvrnn_leaky_backward``,
``pvrnn_terms_forward`` / ``pvrnn_terms_backward`` / ``pvrnn_terms_backward_sums``,
``pvrnn_learning_pass`` (learning's recurrence and the terms' reverse pass inside the recurrence's),
``pvrnn_window_inference`` and ``pvrnn_normal``. It is built
for the machine it runs on (``-march=native``).

The cache:

- a library's name encodes the sources, the compiler, the flags, jaxlib, the FFI
  headers' contents and the CPU — not where jaxlib is installed, so a new virtual
  environment with the same jaxlib reuses it;
- a build writes the library and a digest of its bytes beside it; a library whose
  digest does not match (zero bytes, truncated, garbage, another machine's) is built
  again, never loaded;
- concurrent processes build once: the build holds a file lock;
- libraries that have not been used for `PRUNE_AFTER_DAYS` days are removed
  after a build.

Nothing here may break the package: without a compiler, or when the build or the
loading fails, `available` returns False (once, with a warning naming the
reason) and [`pvrnn.recurrence`][pvrnn.recurrence] runs its ``lax.scan`` loops instead. Loading
changes nothing process-wide beyond registering the custom calls.
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
import warnings
from pathlib import Path

from ..files import bytes_digest

__all__ = [
    "FORWARD",
    "BACKWARD",
    "NORMAL",
    "TERMS_FORWARD",
    "TERMS_BACKWARD",
    "TERMS_BACKWARD_SUMS",
    "LEARNING_PASS",
    "WINDOW_INFERENCE",
    "PRUNE_AFTER_DAYS",
    "cache_dir",
    "available",
    "selected_by_default",
    "status",
    "library_path",
    "set_threads",
    "threads",
    "parallel_calls",
    "vector_kind",
]

FORWARD = "pvrnn_leaky_forward"
BACKWARD = "pvrnn_leaky_backward"
NORMAL = "pvrnn_normal"
TERMS_FORWARD = "pvrnn_terms_forward"
TERMS_BACKWARD = "pvrnn_terms_backward"
TERMS_BACKWARD_SUMS = "pvrnn_terms_backward_sums"
LEARNING_PASS = "pvrnn_learning_pass"
WINDOW_INFERENCE = "pvrnn_window_inference"
#: Cached libraries unused for this many days are removed after a new build.
PRUNE_AFTER_DAYS = 30

_SOURCES = [
    Path(__file__).with_name(name) for name in ("recurrence.cc", "columns.cc", "terms.cc", "inference.cc", "normal.cc")
]
_HEADERS = [Path(__file__).with_name("kernel.h")]
# -w: the FFI headers warn. avoid-fma-max-bits=0: every multiply-add that GCC can fuse
# is fused, whatever -march=native's tuning; some tunings (Zen 2 and 3) otherwise
# leave a loop's multiply-add chains of vectors up to 256 bits unfused, and the numbers
# would then depend on the machine.
_FLAGS = [
    "-O3",
    "-march=native",
    "--param=avoid-fma-max-bits=0",
    "-std=c++17",
    "-shared",
    "-fPIC",
    "-fno-math-errno",
    "-pthread",
    "-w",
]
_PREFIX = "pvrnn_recurrence_"
_ELF = b"\x7fELF"
_lock = threading.Lock()
_state: dict = {}


def cache_dir() -> Path:
    """Where built libraries are kept: ``$PVRNN_NATIVE_CACHE``, ``$XDG_CACHE_HOME/pvrnn`` or ``~/.cache/pvrnn``."""
    if os.environ.get("PVRNN_NATIVE_CACHE"):
        return Path(os.environ["PVRNN_NATIVE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "pvrnn"


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "g++", "c++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpu_signature() -> str:
    """What -march=native depends on: the CPU's model and feature flags."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [l for l in text.splitlines() if l.startswith(("model name", "flags", "Features", "CPU part"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return platform.processor() or platform.machine()


def _header_bytes(include: str) -> bytes:
    """The FFI headers' contents (what the build reads from jaxlib), in a fixed order."""
    api = Path(include) / "xla" / "ffi" / "api"
    return b"".join(p.name.encode() + b"\0" + p.read_bytes() for p in sorted(api.glob("*.h")))


def library_path(cxx: str, include: str) -> Path:
    """The cache file of the library built by ``cxx`` against the FFI headers in ``include``."""
    import jaxlib

    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=60).stdout
    parts = (
        *(src.read_bytes() for src in _SOURCES + _HEADERS),
        version.encode(),
        " ".join(_FLAGS).encode(),
        _header_bytes(include),
        jaxlib.__version__.encode(),
        platform.machine().encode(),
        _cpu_signature().encode(),
    )
    # each part ends in a NUL, so that no two lists of parts hash alike
    digest = bytes_digest(b"".join(part + b"\0" for part in parts), length=20)
    return cache_dir() / f"{_PREFIX}{digest}.so"


def _digest_file(target: Path) -> Path:
    return target.with_suffix(".sha256")


def _intact(target: Path) -> bool:
    """Whether ``target`` is the library a build wrote: an ELF file whose bytes match the
    digest recorded beside it."""
    try:
        data = target.read_bytes()
        recorded = _digest_file(target).read_text().strip()
    except OSError:
        return False
    return data[:4] == _ELF and bytes_digest(data, length=64) == recorded


def _write_synced(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _build(cxx: str, include: str, target: Path) -> None:
    """Compile into a temporary file, then write the library and its digest (each
    fsynced and renamed into place): no process ever sees a half-written library."""
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent, prefix=".build-")
    os.close(fd)
    try:
        cmd = [cxx, *_FLAGS, f"-I{include}", *map(str, _SOURCES), "-o", tmp]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
        data = Path(tmp).read_bytes()
        _write_synced(target, data)
        _write_synced(_digest_file(target), bytes_digest(data, length=64).encode())
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _prune(keep: Path) -> None:
    """Remove cached libraries (and their digests) unused for PRUNE_AFTER_DAYS days."""
    cutoff = time.time() - PRUNE_AFTER_DAYS * 86400
    for old in keep.parent.glob(f"{_PREFIX}*.so"):
        try:
            if old != keep and old.stat().st_mtime < cutoff:
                old.unlink()
                _digest_file(old).unlink(missing_ok=True)
        except OSError:
            pass


def _ensure_built(cxx: str, include: str) -> Path:
    """The intact cached library, built first (under a file lock) when missing or damaged."""
    target = library_path(cxx, include)
    if _intact(target):
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target.parent / ".build.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be building the same library
        if not _intact(target):
            _build(cxx, include, target)
            _prune(target)
    return target


def _load() -> None:
    import jax

    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found ($CXX, g++, c++)")
    include = jax.ffi.include_dir()
    target = _ensure_built(cxx, include)
    try:
        os.utime(target)  # the last use, for pruning
    except OSError:
        pass
    lib = ctypes.CDLL(str(target))
    jax.ffi.register_ffi_target(FORWARD, jax.ffi.pycapsule(lib.PvrnnLeakyForward), platform="cpu")
    jax.ffi.register_ffi_target(BACKWARD, jax.ffi.pycapsule(lib.PvrnnLeakyBackward), platform="cpu")
    jax.ffi.register_ffi_target(NORMAL, jax.ffi.pycapsule(lib.PvrnnNormal), platform="cpu")
    jax.ffi.register_ffi_target(TERMS_FORWARD, jax.ffi.pycapsule(lib.PvrnnTermsForward), platform="cpu")
    jax.ffi.register_ffi_target(TERMS_BACKWARD, jax.ffi.pycapsule(lib.PvrnnTermsBackward), platform="cpu")
    jax.ffi.register_ffi_target(TERMS_BACKWARD_SUMS, jax.ffi.pycapsule(lib.PvrnnTermsBackwardSums), platform="cpu")
    jax.ffi.register_ffi_target(LEARNING_PASS, jax.ffi.pycapsule(lib.PvrnnLearningPass), platform="cpu")
    jax.ffi.register_ffi_target(WINDOW_INFERENCE, jax.ffi.pycapsule(lib.PvrnnWindowInference), platform="cpu")
    lib.PvrnnSetThreads.argtypes = [ctypes.c_int]
    lib.PvrnnThreads.restype = ctypes.c_int
    lib.PvrnnParallelCalls.restype = ctypes.c_int64
    lib.PvrnnVectorKind.restype = ctypes.c_int
    _state["library"] = target
    _state["lib"] = lib


def available() -> bool:
    """Whether the native kernel is built, loaded and registered (tries once)."""
    with _lock:
        if "ok" not in _state:
            try:
                _load()
                _state["ok"] = True
            except Exception as err:  # any failure: fall back, never break the package
                _state["ok"] = False
                _state["error"] = f"{type(err).__name__}: {err}"
                warnings.warn(
                    f"pvrnn: the native recurrence kernel is unavailable, using lax.scan and "
                    f"jax.random (slower): {_state['error']}. Install a C++ compiler (g++), or "
                    f"remove {cache_dir()} if it is damaged; model.recurrence = 'scan' and "
                    f"model.noise = 'jax' choose the portable path without trying",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return _state["ok"]


def selected_by_default() -> bool:
    """Whether the ``"auto"`` choices (``model.recurrence``, ``model.noise``) take the
    kernels: JAX's default backend is the CPU, the only one they run on, and they are
    [`available`][pvrnn._native.available]. On an accelerator "auto" is then the plain JAX
    program, the ``"scan"`` and ``"jax"`` choices' own, and nothing is built."""
    import jax

    return jax.default_backend() == "cpu" and available()


def status() -> str:
    """One line: where the library is, or why it is not used."""
    if not available():
        return f"native kernel unavailable: {_state.get('error')}"
    return f"native kernel {_state['library']} ({vector_kind()} vectors)"


#: What `vector_kind` returns for each value of the library's PvrnnVectorKind.
_VECTOR_KINDS = {1: "AVX-512", 2: "AVX2-pair", 0: "generic"}


def vector_kind() -> str:
    """How the kernels hold their 16-lane vectors on this machine: ``"AVX-512"`` (one
    register), ``"AVX2-pair"`` (two 8-float registers, on AVX2 machines without
    AVX-512) or ``"generic"`` (GCC's own lowering, much slower: other machines);
    ``"unavailable"`` without the kernel."""
    return _VECTOR_KINDS[int(_state["lib"].PvrnnVectorKind())] if available() else "unavailable"


def set_threads(count: int | None) -> None:
    """Run the kernels' later calls on ``count`` threads (None or 0: one per core this
    process may run on). Any count gives the same numbers; only the speed changes.
    Without the kernel this does nothing."""
    if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 0):
        raise ValueError(f"threads: expected a whole number >= 1 (or None for every core), got {count!r}")
    if available():
        _state["lib"].PvrnnSetThreads(int(count or 0))


def threads() -> int:
    """How many threads the kernels' calls use now (1 without the kernel)."""
    return int(_state["lib"].PvrnnThreads()) if available() else 1


def parallel_calls() -> int:
    """How many kernel calls of this process have run on more than one thread."""
    return int(_state["lib"].PvrnnParallelCalls()) if available() else 0
