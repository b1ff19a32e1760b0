"""Setting names: each one safe path component, a run directory inside the sweep directory.

A setting's name is its run directory ``OUT/<name>/``, so it must be one path
component that cannot climb out of ``OUT`` or stand for one of the sweep's own
files: letters, digits and ``. _ + = -``, beginning with a letter or digit, without
``..`` and without a line break (the whole name is matched, not its first line).
Grid settings are named from their keys and values ([`grid_name`][pvrnn.sweep.names.grid_name]); those names
obey the same rule, a value that is not a safe name part becoming a short digest.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..files import json_digest

__all__ = ["RESERVED", "check_name", "short_value", "grid_stems", "grid_name", "check_inside"]

#: Names in ``OUT`` that are the sweep's own, not settings' (compared without case).
RESERVED = frozenset(
    {"figures", "sweep_report", "sweep.json", "sweep_report.html", "sweep_report.md", "sweep_summary.json"}
)
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+=-]*")
_PART = re.compile(r"[A-Za-z0-9._+=-]+")


def _safe(text: str, pattern: re.Pattern) -> bool:
    return pattern.fullmatch(text) is not None and ".." not in text


def check_name(name: Any, where: str) -> str:
    """``name`` if it is a safe run-directory name (see the module), else [`ConfigError`][pvrnn.errors.ConfigError].

    Args:
      name: the proposed name.
      where: the sweep file's key it came from, for the error message.
    """
    if not isinstance(name, str) or not _safe(name, _NAME) or name.lower() in RESERVED:
        raise ConfigError(
            f"{where}: expected a directory name of letters, digits and . _ + = - (not beginning with . _ + = -, "
            f"without '..', not one of {sorted(RESERVED)}), got {name!r}"
        )
    return name


def short_value(value: Any) -> str:
    """A grid value as part of a setting name: numbers and safe words as they are, else a digest.

    Args:
      value: a grid value.
    """
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str) and _safe(value, _PART):
        return value
    if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return "-".join(short_value(v) for v in value)
    return json_digest(value, length=6)  # a path, a table, odd characters: short and safe


def grid_stems(keys: Sequence[str]) -> list[str]:
    """Short, unique stems of grid keys: the last dotted part, more parts when two collide.

    ``model.association.z_units`` → ``z_units``; with ``model.sensory[*].z_units``
    beside it, ``association.z_units`` and ``sensory.z_units`` (brackets removed).

    Args:
      keys: the grid's dotted config keys.
    """
    depth = [1] * len(keys)
    while True:  # lengthen only the stems that collide
        stems = [".".join(k.split(".")[-d:]) for k, d in zip(keys, depth)]
        clash = [i for i, st in enumerate(stems) if stems.count(st) > 1 and depth[i] <= keys[i].count(".")]
        if not clash:
            break
        for i in clash:
            depth[i] += 1
    return [re.sub(r"[^A-Za-z0-9._+=-]", "", s.replace("[*]", "").replace("[", ".").replace("]", "")) for s in stems]


def grid_name(stems: Sequence[str], values: Sequence[Any], where: str) -> str:
    """The checked name of one grid setting: ``stem-value`` parts joined by ``_``.

    Args:
      stems: the grid keys' stems ([`grid_stems`][pvrnn.sweep.names.grid_stems]).
      values: the setting's value of each key.
      where: the sweep file's key, for the error message.
    """
    return check_name("_".join(f"{stem}-{short_value(v)}" for stem, v in zip(stems, values)), where)


def check_inside(out: Path, names: Sequence[str]) -> None:
    """Refuse a setting whose run directory would not lie directly inside ``out`` (e.g. a
    symbolic link named like a setting that points elsewhere).

    Args:
      out: the sweep's output directory.
      names: the settings' names.
    """
    root = out.resolve()
    for name in names:
        target = (root / name).resolve()
        if target.parent != root or target.name != name:
            raise ConfigError(
                f"setting {name!r}: its run directory {root / name} would lie at {target}, outside --out {root}"
            )
