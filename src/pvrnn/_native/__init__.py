"""The native CPU kernels (the recurrence, normal draws): built on first use, cached,
optional.

``recurrence.cc`` and ``normal.cc`` (beside this file) are compiled with the system's C++ compiler
(``$CXX``, else ``g++``, else ``c++``) against the XLA FFI headers that ship with
jaxlib, into a cache directory (``$PVRNN_NATIVE_CACHE``, else
``$XDG_CACHE_HOME/pvrnn``, else ``~/.cache/pvrnn``), and registered with JAX as
the custom calls ``pvrnn_leaky_forward`` / ``pvrnn_leaky_backward`` / ``pvrnn_normal``. It is built
for the machine it runs on (``-march=native``); the cache name encodes the source,
the compiler, jaxlib and the CPU, so a change of any of them builds anew.

Nothing here may break the package: without a compiler, or when the build or the
loading fails, `available` returns False (once, with a warning naming the
reason) and [`pvrnn.recurrence`][pvrnn.recurrence] runs its ``lax.scan`` loops instead.
"""

from __future__ import annotations

import ctypes
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

from ..files import bytes_digest

__all__ = ["FORWARD", "BACKWARD", "NORMAL", "cache_dir", "available", "status", "cpu_devices", "tune_xla"]

FORWARD = "pvrnn_leaky_forward"
BACKWARD = "pvrnn_leaky_backward"
NORMAL = "pvrnn_normal"

_SOURCES = [Path(__file__).with_name(name) for name in ("recurrence.cc", "normal.cc")]
_FLAGS = ["-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno", "-w"]  # -w: the FFI headers warn
_lock = threading.Lock()
_state: dict = {}


def cache_dir() -> Path:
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


def _library_path(cxx: str, include: str) -> Path:
    import jaxlib

    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=60).stdout
    parts = (
        *(src.read_bytes() for src in _SOURCES),
        version.encode(),
        " ".join(_FLAGS).encode(),
        include.encode(),
        jaxlib.__version__.encode(),
        platform.machine().encode(),
        _cpu_signature().encode(),
    )
    # each part ends in a NUL, so that no two lists of parts hash alike
    digest = bytes_digest(b"".join(part + b"\0" for part in parts), length=20)
    return cache_dir() / f"pvrnn_recurrence_{digest}.so"


def _build(cxx: str, include: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    # Compile into a temporary name and rename: concurrent processes never load a
    # half-written library.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        cmd = [cxx, *_FLAGS, f"-I{include}", *map(str, _SOURCES), "-o", tmp]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> None:
    import jax

    if os.environ.get("PVRNN_NATIVE", "1") == "0":
        raise RuntimeError("disabled by PVRNN_NATIVE=0")
    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found ($CXX, g++, c++)")
    include = jax.ffi.include_dir()
    target = _library_path(cxx, include)
    if not target.exists():
        _build(cxx, include, target)
    lib = ctypes.CDLL(str(target))
    jax.ffi.register_ffi_target(FORWARD, jax.ffi.pycapsule(lib.PvrnnLeakyForward), platform="cpu")
    jax.ffi.register_ffi_target(BACKWARD, jax.ffi.pycapsule(lib.PvrnnLeakyBackward), platform="cpu")
    jax.ffi.register_ffi_target(NORMAL, jax.ffi.pycapsule(lib.PvrnnNormal), platform="cpu")
    _state["library"] = target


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
                    f"jax.random (slower): {_state['error']}",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return _state["ok"]


def status() -> str:
    """One line: where the library is, or why it is not used."""
    if not available():
        return f"native kernel unavailable: {_state.get('error')}"
    return f"native kernel {_state['library']}"


#: XLA CPU options this package sets before JAX starts its CPU backend (only for the
#: jaxlib releases they were measured with; unknown flags abort XLA). Not fusing the
#: many tiny matrix products of a pass into YNNPACK calls saves about 15 % of a
#: learning epoch's work at the paper's sizes; results agree to float32 rounding.
_XLA_FLAGS = {"0.10": ("--xla_cpu_experimental_ynn_fusion_type=",)}


def cpu_devices() -> int:
    """How many CPU devices JAX's CPU backend is asked for: ``PVRNN_CPU_DEVICES``, by
    default one per core (at least 2, at most 8).

    XLA runs one program on few threads when its operations are as small as the
    test phase's; with several devices the closed loop runs a share of the networks
    on each ([`pvrnn.closed_loop`][pvrnn.closed_loop]), in parallel.
    """
    text = os.environ.get("PVRNN_CPU_DEVICES", "").strip()
    if text:
        if not text.isdigit() or int(text) < 1:
            raise ValueError(f"PVRNN_CPU_DEVICES: expected a whole number >= 1, got {text!r}")
        return int(text)
    return max(2, min(os.cpu_count() or 1, 8))


def tune_xla() -> list[str]:
    """Add `_XLA_FLAGS` and the CPU device count (`cpu_devices`) to
    ``XLA_FLAGS`` if the CPU backend has not started yet, the user has not set these
    flags and ``PVRNN_XLA_FLAGS`` is not ``0``. Returns the flags added."""
    import jaxlib

    if os.environ.get("PVRNN_XLA_FLAGS", "1") == "0":
        return []
    try:
        from jax._src import xla_bridge

        if getattr(xla_bridge, "_backends", None):
            return []  # too late: the backend has read its flags
    except ImportError:
        return []
    flags = _XLA_FLAGS.get(".".join(jaxlib.__version__.split(".")[:2]), ())
    flags = (*flags, f"--xla_force_host_platform_device_count={cpu_devices()}")
    current = os.environ.get("XLA_FLAGS", "")
    added = [f for f in flags if f.split("=")[0] not in current]
    if added:
        os.environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
    return added
