"""Safe, atomic files: pytrees of arrays in ``.npz`` (no pickle) with JSON metadata.

A file holds named arrays (pytree paths such as ``weights.areas[0].recurrent``) and
one JSON document under the key ``__meta__``. Writes go to a temporary file in the
same directory, are flushed to disk and renamed over the target, so a killed run
never leaves a half-written file; a kill can leave only a hidden temporary
(``.NAME.XXXX.tmp``), which :func:`remove_temporaries` clears. Files get the mode
the process's umask allows, like any file the user creates.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterable

import jax
import numpy as np

from .errors import CheckpointError, OutputError, os_error_line

META_KEY = "__meta__"
#: The temporary files of :func:`atomic_write`: hidden, the target's name, a random part.
TEMPORARY = re.compile(r"^\..+\.[^.]+\.tmp$")


def _umask() -> int:
    # os.umask can only be read by setting it; set it straight back.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def flatten(tree: Any, prefix: str) -> dict[str, np.ndarray]:
    """Named leaves of a pytree: ``{prefix + path: array}``."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {prefix + jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def unflatten(template: Any, arrays: dict[str, np.ndarray], prefix: str, source: str) -> Any:
    """Fill ``template``'s structure from named arrays, checking names and shapes."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for path, leaf in leaves:
        name = prefix + jax.tree_util.keystr(path)
        if name not in arrays:
            raise CheckpointError(f"{source}: no array {name!r}; the file was written for another "
                                  "architecture or by another program")
        value = arrays[name]
        expected = tuple(np.shape(leaf))
        if value.shape != expected:
            raise CheckpointError(f"{source}: {name} has shape {value.shape}, the config expects {expected} "
                                  "(checkpoint from another architecture?)")
        out.append(value)
    return jax.tree_util.tree_unflatten(treedef, out)


def atomic_write(path: str | Path, write: Any, suffix: str = "") -> Path:
    """Call ``write(fileobj)`` on a temporary file, then rename it to ``path``.

    An OS error (disk full, read-only directory, no permission) becomes an
    :class:`OutputError` with one line naming ``path``; the temporary is removed.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or ".tmp", dir=path.parent)
        # mkstemp creates 0600; results are meant to be shared like any file the user writes
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        err.filename, err.filename2 = str(path), None
        raise OutputError(os_error_line(err, "cannot write")) from None
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_arrays(path: str | Path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Atomically write named arrays plus a JSON ``meta`` dict to an ``.npz`` file."""
    payload = dict(arrays)
    payload[META_KEY] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
    return atomic_write(path, lambda f: np.savez(f, **payload))


def load_arrays(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Read an ``.npz`` file written by :func:`save_arrays` (never unpickles)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as err:  # zipfile/format errors of a truncated file
        raise CheckpointError(f"{path}: not a readable pvrnn file ({type(err).__name__}: {err})") from None
    if META_KEY not in arrays:
        raise CheckpointError(f"{path}: no metadata; not written by pvrnn")
    try:
        meta = json.loads(arrays.pop(META_KEY).tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path}: the metadata ({META_KEY}) is not valid JSON ({err}); "
                              "the file was edited or damaged") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: the metadata ({META_KEY}) is a JSON {type(meta).__name__}, "
                              "expected an object")
    return arrays, meta


def first_non_finite(arrays: dict[str, np.ndarray]) -> tuple[str, int, list[int]] | None:
    """The first floating-point array holding NaN or ±inf: (name, count, networks).

    ``networks`` lists the indices along the leading axis that hold the bad values
    (every array of a learning state has the network axis first). None when all are
    finite.
    """
    for name in sorted(arrays):
        a = np.asarray(arrays[name])
        if not np.issubdtype(a.dtype, np.floating):
            continue
        bad = ~np.isfinite(a)
        if bad.any():
            nets = np.nonzero(bad.reshape(a.shape[0], -1).any(1))[0].tolist() if a.ndim else []
            return name, int(bad.sum()), nets
    return None


def remove_temporaries(directories: Iterable[str | Path]) -> list[Path]:
    """Delete the temporaries a killed :func:`atomic_write` left in ``directories``.

    Only call this while holding the directory's lock (:mod:`pvrnn.runlock`): a
    live writer's temporary looks the same. Returns what was removed.
    """
    removed = []
    for d in directories:
        d = Path(d)
        if not d.is_dir():
            continue
        for p in d.iterdir():
            if TEMPORARY.match(p.name) and p.is_file():
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def ensure_writable(directory: str | Path, nbytes: int = 1 << 16, what: str = "the output") -> None:
    """Check, before long work, that ``directory`` takes a file of about ``nbytes``.

    Writes and deletes a temporary of that size (capped at 256 MiB), so a full disk,
    a read-only directory or missing permission are found in a second, not after a
    test phase of an hour. Raises :class:`OutputError` with one line.
    """
    directory = Path(directory)
    nbytes = int(min(max(nbytes, 4096), 256 << 20))
    try:
        directory.mkdir(parents=True, exist_ok=True)
        st = os.statvfs(directory)
        free = st.f_bavail * st.f_frsize
        if free < nbytes:
            raise OutputError(f"cannot write {what} in {directory}: about {_size(nbytes)} needed, "
                              f"{_size(free)} free on that file system")
        block = b"\0" * min(nbytes, 1 << 20)
        fd, probe = tempfile.mkstemp(prefix=".pvrnn-write-probe.", suffix=".tmp", dir=directory)
        try:
            with os.fdopen(fd, "wb") as f:
                left = nbytes
                while left > 0:
                    f.write(block[:left])
                    left -= len(block)
                f.flush()
                os.fsync(f.fileno())
        finally:
            Path(probe).unlink(missing_ok=True)
    except OutputError as err:
        raise OutputError(f"{err}; nothing was computed") from None
    except OSError as err:
        err.filename, err.filename2 = str(directory), None
        raise OutputError(os_error_line(err, f"cannot write {what} in") + "; nothing was computed") from None


def _size(n: int) -> str:
    return f"{n / 2**20:.1f} MiB" if n >= 1 << 20 else f"{n / 1024:.0f} KiB"


def refuse_overwriting(out: str | Path, inputs: Iterable[str | Path] = (), what: str = "--out") -> Path:
    """Refuse an output path that would replace an input or a run's own files.

    Protected: every path in ``inputs`` (and, for an input that is a run directory,
    its files), and in any run directory the output lies in: ``config.json``,
    ``history.npz``, ``stages.json`` and everything under ``checkpoints/``.
    Returns ``out`` as a Path.
    """
    out = Path(out)
    target = out.resolve()
    protected: dict[Path, str] = {}
    for item in inputs:
        p = Path(item).resolve()
        protected[p] = "an input of this command"
        if p.is_dir():
            for name in ("config.json", "history.npz", "stages.json"):
                protected[p / name] = "a file of the input run"
    parent = target.parent
    if parent.name == "checkpoints":
        raise OutputError(f"{what} {out}: lies in a run's checkpoints/ directory; choose a path outside it")
    if (parent / "config.json").is_file() or (parent / "checkpoints").is_dir():  # the output lies in a run
        for name in ("config.json", "history.npz", "stages.json"):
            protected[parent / name] = "a file of the run directory"
    for p, why in protected.items():
        same = p == target or (p.exists() and target.exists() and os.path.samefile(p, target))
        if same:
            raise OutputError(f"{what} {out}: is {why} and would be overwritten; choose another path")
    return out


def write_text(path: str | Path, text: str) -> Path:
    """Atomically write a text file."""
    return atomic_write(path, lambda f: f.write(text.encode()))
