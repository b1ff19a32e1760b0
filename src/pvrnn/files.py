"""Files that are never half-written, arrays without pickle, and digests.

Every file pvrnn writes goes through [`atomic_write`][pvrnn.files.atomic_write]
(or [`atomic_path`][pvrnn.files.atomic_path]
for tools that want a file name): the bytes go to a hidden temporary in the target's
directory (``.NAME.XXXX.tmp``), are flushed and fsynced, renamed over the target
with ``os.replace``, and the directory is fsynced so that the rename itself
survives a power cut. A killed process can leave only such a temporary, which
[`remove_temporaries`][pvrnn.files.remove_temporaries] clears. Files get the mode the process's umask allows,
like any file the user creates.

An ``.npz`` file of [`save_arrays`][pvrnn.files.save_arrays] holds named arrays (pytree paths such as
``weights.areas[0].recurrent``, see [`flatten`][pvrnn.files.flatten]) and one JSON document under
the key `META_KEY`; it is read back without unpickling.

Digests are sha256, cut to 16 hex characters unless said otherwise; the ones
stored in results files (checkpoint, data and config digests) must stay the same
from one version to the next, so the byte layouts hashed here must not change.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import jax
import numpy as np

from .errors import CheckpointError, OutputError, os_error_line

__all__ = [
    "META_KEY",
    "TEMPORARY",
    "DIGEST_LENGTH",
    "atomic_path",
    "atomic_write",
    "write_text",
    "save_arrays",
    "load_arrays",
    "flatten",
    "unflatten",
    "first_non_finite",
    "remove_temporaries",
    "ensure_writable",
    "refuse_overwriting",
    "bytes_digest",
    "text_digest",
    "json_digest",
    "array_digest",
    "file_digest",
]

#: The key of the JSON metadata in an ``.npz`` file of :func:`save_arrays`.
META_KEY = "__meta__"
#: The temporaries of :func:`atomic_path`: hidden, the target's name, a random part,
#: ``.tmp``, and optionally one more extension (for writers that infer the format
#: from the name, such as Pillow).
TEMPORARY = re.compile(r"^\..+\.[^.]+\.tmp(\.[A-Za-z0-9]+)?$")
#: Hex characters of a digest unless a caller asks for another length.
DIGEST_LENGTH = 16


# ------------------------------------------------------------------ atomic writes


def _umask() -> int:
    # os.umask can only be read by setting it; set it straight back.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_file(path: str | Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_directory(directory: Path) -> None:
    """Make a rename in ``directory`` durable (not every file system can fsync a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # e.g. EINVAL on file systems without directory fsync: the rename still happened
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = "") -> Iterator[Path]:
    """``with atomic_path(target) as tmp:`` — write ``tmp`` by name; on leaving, it becomes ``target``.

    ``tmp`` is a hidden temporary in ``target``'s directory, ending in ``.tmp`` plus
    ``suffix`` (e.g. ``".gif"`` for a writer that infers the format from the name).
    On a normal exit it is fsynced, renamed over ``target`` and the directory
    fsynced; on an exception it is removed and ``target`` is untouched. An OS error
    (disk full, read-only directory, no permission) becomes an [`OutputError`][pvrnn.errors.OutputError]
    with one line naming ``target``.

    Args:
      path: the target file.
      suffix: appended to the temporary's name after ``.tmp``.
    """
    path = Path(path)
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + suffix, dir=path.parent)
        # mkstemp creates 0600; results are meant to be shared like any file the user writes
        os.fchmod(fd, 0o666 & ~_umask())
        os.close(fd)
        yield Path(tmp)
        _fsync_file(tmp)
        os.replace(tmp, path)
        tmp = None
        _fsync_directory(path.parent)
    except OSError as err:
        err.filename, err.filename2 = str(path), None
        raise OutputError(os_error_line(err, "cannot write")) from None
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any], suffix: str = "") -> Path:
    """Call ``write(fileobj)`` on a binary temporary, then make it ``path``
    (see [`atomic_path`][pvrnn.files.atomic_path]).

    Args:
      path: the target file.
      write: writes the content to the binary file object it is given.
      suffix: appended to the temporary's name (see [`atomic_path`][pvrnn.files.atomic_path]).
    """
    with atomic_path(path, suffix) as tmp, open(tmp, "wb") as f:
        write(f)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    """Atomically write a UTF-8 text file.

    A path that reached Python through a non-UTF-8 locale (``LC_ALL=C``) holds its
    undecodable bytes as surrogates; they are written back as those bytes, so the
    text names the file as the file system does.

    Args:
      path: the target file.
      text: its content.
    """
    return atomic_write(path, lambda f: f.write(text.encode("utf-8", errors="surrogateescape")))


# ------------------------------------------------------------------ arrays


def save_arrays(path: str | Path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Atomically write named arrays plus a JSON ``meta`` dict to an ``.npz`` file.

    Args:
      path: the target ``.npz`` file.
      arrays: the arrays by name.
      meta: JSON-serialisable metadata, stored alongside.
    """
    payload = dict(arrays)
    payload[META_KEY] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
    # numpy's stub reads **payload as possibly carrying allow_pickle (a bool); names here are array names
    return atomic_write(path, lambda f: np.savez(f, **payload))  # type: ignore[arg-type]


def load_arrays(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Read an ``.npz`` file written by [`save_arrays`][pvrnn.files.save_arrays] (never unpickles): (arrays, meta).

    Args:
      path: the ``.npz`` file.
    """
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
        raise CheckpointError(
            f"{path}: the metadata ({META_KEY}) is not valid JSON ({err}); the file was edited or damaged"
        ) from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: the metadata ({META_KEY}) is a JSON {type(meta).__name__}, expected an object")
    return arrays, meta


def flatten(tree: Any, prefix: str) -> dict[str, np.ndarray]:
    """Named leaves of a pytree: ``{prefix + path: array}``, e.g. ``weights.areas[0].recurrent``.

    Args:
      tree: a pytree of arrays (e.g. a learning state's weights).
      prefix: put before each leaf's path (e.g. ``"weights"``).
    """
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {prefix + jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def unflatten(template: Any, arrays: dict[str, np.ndarray], prefix: str, source: str) -> Any:
    """Fill ``template``'s structure from the named arrays of [`flatten`][pvrnn.files.flatten], checking names and
    shapes.

    ``source`` names the file in the [`CheckpointError`][pvrnn.errors.CheckpointError] raised for a missing
    array or a shape other than the template's.

    Args:
      template: a pytree of the expected structure and shapes.
      arrays: named arrays, as [`flatten`][pvrnn.files.flatten] gives them.
      prefix: the prefix they were flattened with.
      source: the file they came from, for the error message.
    """
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for path, leaf in leaves:
        name = prefix + jax.tree_util.keystr(path)
        if name not in arrays:
            raise CheckpointError(
                f"{source}: no array {name!r}; the file was written for another architecture or by another program"
            )
        value = arrays[name]
        expected = tuple(np.shape(leaf))
        if value.shape != expected:
            raise CheckpointError(
                f"{source}: {name} has shape {value.shape}, the config expects {expected} "
                "(checkpoint from another architecture?)"
            )
        out.append(value)
    return jax.tree_util.tree_unflatten(treedef, out)


def first_non_finite(arrays: dict[str, np.ndarray]) -> tuple[str, int, list[int]] | None:
    """The first floating-point array (by name) holding NaN or ±inf: (name, count, networks).

    ``networks`` lists the indices along the leading axis that hold the bad values
    (every array of a learning state has the network axis first). None when all are
    finite.

    Args:
      arrays: the arrays by name, each with the network axis first.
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


# ------------------------------------------------------------------ output directories


def remove_temporaries(directories: Iterable[str | Path]) -> list[Path]:
    """Delete the temporaries a killed [`atomic_path`][pvrnn.files.atomic_path] left in ``directories``.

    Only call this while holding the directory's lock ([`pvrnn.runlock`][pvrnn.runlock]): a
    live writer's temporary looks the same. Returns what was removed.

    Args:
      directories: the directories to clean (not recursively).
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
    test phase of an hour. Raises [`OutputError`][pvrnn.errors.OutputError] with one line.

    Args:
      directory: where the output will go (created if missing).
      nbytes: about how much will be written.
      what: names the output in the error message.
    """
    directory = Path(directory)
    nbytes = int(min(max(nbytes, 4096), 256 << 20))
    try:
        directory.mkdir(parents=True, exist_ok=True)
        st = os.statvfs(directory)
        free = st.f_bavail * st.f_frsize
        if free < nbytes:
            raise OutputError(
                f"cannot write {what} in {directory}: about {_size(nbytes)} needed, "
                f"{_size(free)} free on that file system"
            )
        block = b"\0" * min(nbytes, 1 << 20)
        fd, probe = tempfile.mkstemp(prefix=".pvrnn-write-probe.", suffix=".tmp", dir=directory)
        try:
            with os.fdopen(fd, "wb") as f:
                left = nbytes
                while left > 0:
                    f.write(block[:left])
                    left -= len(block)
                f.flush()
                os.fsync(f.fileno())  # a full disk may only show here
        finally:
            Path(probe).unlink(missing_ok=True)
    except OutputError as err:
        raise OutputError(f"{err}; nothing was computed") from None
    except OSError as err:
        err.filename, err.filename2 = str(directory), None
        raise OutputError(os_error_line(err, f"cannot write {what} in") + "; nothing was computed") from None


def _size(n: int) -> str:
    return f"{n / 2**20:.1f} MiB" if n >= 1 << 20 else f"{n / 1024:.0f} KiB"


#: The files of a run directory that no output may replace (besides checkpoints/).
_RUN_FILES = ("config.json", "history.npz", "stages.json")


def refuse_overwriting(out: str | Path, inputs: Iterable[str | Path] = (), what: str = "--out") -> Path:
    """Refuse an output path that would replace an input or a run's own files.

    Protected: every path in ``inputs`` (and, for an input that is a run directory,
    its files), and in any run directory the output lies in: ``config.json``,
    ``history.npz``, ``stages.json`` and everything under ``checkpoints/``.

    Args:
      out: the output path.
      inputs: the command's input files and directories.
      what: names the output in the error message (the option or argument).
    Returns ``out`` as a Path; raises [`OutputError`][pvrnn.errors.OutputError] naming ``what``.
    """
    out = Path(out)
    target = out.resolve()
    protected: dict[Path, str] = {}
    for item in inputs:
        p = Path(item).resolve()
        protected[p] = "an input of this command"
        if p.is_dir():
            for name in _RUN_FILES:
                protected[p / name] = "a file of the input run"
    parent = target.parent
    if parent.name == "checkpoints":
        raise OutputError(f"{what} {out}: lies in a run's checkpoints/ directory; choose a path outside it")
    if (parent / "config.json").is_file() or (parent / "checkpoints").is_dir():  # the output lies in a run
        for name in _RUN_FILES:
            protected[parent / name] = "a file of the run directory"
    for p, why in protected.items():
        same = p == target or (p.exists() and target.exists() and os.path.samefile(p, target))
        if same:
            raise OutputError(f"{what} {out}: is {why} and would be overwritten; choose another path")
    return out


# ------------------------------------------------------------------ digests


def bytes_digest(data: bytes, length: int = DIGEST_LENGTH) -> str:
    """The first ``length`` hex characters of sha256(``data``).

    Args:
      data: the bytes.
      length: how many hex characters to keep.
    """
    return hashlib.sha256(data).hexdigest()[:length]


def text_digest(text: str, length: int = DIGEST_LENGTH) -> str:
    """Digest of ``text`` as UTF-8.

    Args:
      text: the text.
      length: how many hex characters to keep.
    """
    return bytes_digest(text.encode(), length)


def json_digest(obj: Any, length: int = DIGEST_LENGTH) -> str:
    """Digest of ``obj`` as compact JSON with sorted keys (``json.dumps(obj, sort_keys=True)``).

    Args:
      obj: any JSON-serialisable value.
      length: how many hex characters to keep.
    """
    return text_digest(json.dumps(obj, sort_keys=True), length)


def array_digest(*arrays: np.ndarray, length: int = DIGEST_LENGTH) -> str:
    """Digest of the raw C-order bytes of ``arrays``, one after the other.

    The dtype is the caller's: cast first (``np.asarray(x, np.float32)``) where the
    digest must not depend on how the values were computed.

    Args:
      *arrays: the arrays, in order.
      length: how many hex characters to keep.
    """
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:length]


def file_digest(path: str | Path, length: int = DIGEST_LENGTH) -> str:
    """Digest of a file's bytes (read in blocks of 1 MiB).

    Args:
      path: the file.
      length: how many hex characters to keep.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:length]
