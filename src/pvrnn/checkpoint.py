"""Safe, atomic files: pytrees of arrays in ``.npz`` (no pickle) with JSON metadata.

A file holds named arrays (pytree paths such as ``weights.areas[0].recurrent``) and
one JSON document under the key ``__meta__``. Writes go to a temporary file in the
same directory, are flushed to disk and renamed over the target, so a killed run
never leaves a half-written file.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

META_KEY = "__meta__"


class CheckpointError(ValueError):
    """A checkpoint or result file is missing, corrupt or does not fit the config."""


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
    """Call ``write(fileobj)`` on a temporary file, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or ".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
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
    meta = json.loads(arrays.pop(META_KEY).tobytes().decode())
    return arrays, meta


def write_text(path: str | Path, text: str) -> Path:
    """Atomically write a text file."""
    return atomic_write(path, lambda f: f.write(text.encode()))
