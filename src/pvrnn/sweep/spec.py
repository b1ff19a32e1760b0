"""The sweep file: its settings (explicit and a grid), included files, figures and findings.

[`load_sweep`][pvrnn.sweep.spec.load_sweep] reads and checks a sweep file
(TOML, the format of [docs/sweeps.md](../sweeps.md))
into a frozen [`SweepSpec`][pvrnn.sweep.spec.SweepSpec]; nothing is written. Every problem is one
[`ConfigError`][pvrnn.errors.ConfigError] naming the file, the key and the value. Override
keys are checked by the one grammar of [`pvrnn.config.parse_key`][pvrnn.config.parse_key]; figure kinds
by the registry ``pvrnn.sweep.figures.KINDS``; findings by
[`pvrnn.sweep.verdict.finding_from_table`][pvrnn.sweep.verdict.finding_from_table].
"""

from __future__ import annotations

import itertools
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from ..config import PROFILES, ConfigError, parse_key, split_override
from .figures import KINDS
from .names import check_name, grid_name, grid_stems, short_value
from .verdict import Finding, applicable_findings, finding_from_table

__all__ = ["Setting", "FigureSpec", "SweepSpec", "parse_sets", "load_sweep"]

_TOP_KEYS = {"title", "description", "include", "base", "setting", "grid", "figure", "finding"}
_BASE_KEYS = {"full", "profile", "config", "data", "set"}
_SETTING_KEYS = {"name", "label", "set"}
_FIGURE_KEYS = {"name", "kind", "title", "settings", "labels"}


@dataclass(frozen=True)
class Setting:
    """One setting: a name (its run directory), a label for figures, its overrides.

    ``overrides`` are ``(dotted key, value)`` pairs applied in order; values are
    TOML values (numbers, strings, booleans, lists, tables).
    """

    name: str
    overrides: tuple[tuple[str, Any], ...] = ()
    label: str = ""

    @property
    def display(self) -> str:
        return self.label or self.name

    def describe(self) -> str:
        """The overrides as ``key=value`` text (``baseline`` when there are none)."""
        if not self.overrides:
            return "baseline"
        return ", ".join(f"{k}={json.dumps(v)}" for k, v in self.overrides)


@dataclass(frozen=True)
class FigureSpec:
    """One sweep figure: its file stem, kind (a key of ``KINDS``),
    title, settings and their axis labels."""

    name: str
    kind: str
    title: str
    settings: tuple[str, ...]
    labels: tuple[str, ...]


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file.

    Attributes:
      path: the sweep file (absolute).
      title, description: free text for the report.
      full: start from the paper's scale ([`pvrnn.pipeline.default_config`][pvrnn.pipeline.default_config]).
      profile: config file giving the scale (absolute path), left out by ``--full``.
      profile_name: the named profile the base starts from (one of
        [`PROFILES`][pvrnn.config.PROFILES]), or None for the default (``quick``, or
        ``paper`` with ``full``). ``base.profile`` names a file or a profile;
        ``--profile`` overrides both.
      config: config file always applied (absolute path).
      data: directory of recordings (absolute path), or None for synthetic data.
      base_overrides: overrides applied to every setting, before its own.
      settings: the settings, in file order (explicit settings first, then the grid).
      figures: the sweep figures.
      findings: the findings the report judges: the paper's that concern these
        settings, then the file's own ``[[finding]]`` tables.
    """

    path: Path
    title: str = ""
    description: str = ""
    full: bool = False
    profile: Path | None = None
    profile_name: str | None = None
    config: Path | None = None
    data: Path | None = None
    base_overrides: tuple[tuple[str, Any], ...] = ()
    settings: tuple[Setting, ...] = ()
    figures: tuple[FigureSpec, ...] = ()
    findings: tuple[Finding, ...] = ()

    def setting(self, name: str) -> Setting:
        """The setting called ``name``; ``KeyError`` when there is none.

        Args:
          name: the setting's name.
        """
        for s in self.settings:
            if s.name == name:
                return s
        raise KeyError(name)


def _fail(where: str, message: str) -> NoReturn:
    raise ConfigError(f"{where}: {message}")


def _flatten(table: dict, prefix: str = "") -> list[tuple[str, Any]]:
    """Nested TOML tables to dotted keys: ``{"a": {"b": 1}}`` → ``[("a.b", 1)]``.

    A TOML file may write ``set = { "model.association.z_units" = 1 }`` (a quoted key)
    or ``set = { model.association.z_units = 1 }`` (nested tables); both mean the same.
    """
    out = []
    for key, value in table.items():
        path = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict):
            out.extend(_flatten(value, path))
        else:
            out.append((path, value))
    return out


def _overrides(value: Any, where: str) -> tuple[tuple[str, Any], ...]:
    """A ``set`` entry — a table, or a list of ``"KEY=VALUE"`` strings — as pairs."""
    if isinstance(value, dict):
        pairs = _flatten(value)
    elif isinstance(value, list) and all(isinstance(v, str) for v in value):
        pairs = []
        for text in value:
            try:
                pairs.extend(_flatten(dict([split_override(text)])))
            except ConfigError as err:
                _fail(where, str(err))
    else:
        _fail(where, f'expected a table of KEY = VALUE or a list of "KEY=VALUE" strings, got {value!r}')
    for key, _ in pairs:
        parse_key(key, where)
    return tuple(pairs)


def parse_sets(texts: tuple[str, ...] | list[str], where: str = "--set") -> tuple[tuple[str, Any], ...]:
    """Command-line ``KEY=VALUE`` overrides as ``(key, value)`` pairs.

    Args:
      texts: ``KEY=VALUE`` strings.
      where: the option they came from, for error messages.
    """
    return _overrides(list(texts), where)


def _check_keys(table: Any, known: set[str], where: str) -> None:
    if not isinstance(table, dict):
        _fail(where, f"expected a table, got {table!r}")
    for key in table:
        if key not in known:
            _fail(f"{where}.{key}", f"unknown key; expected one of {sorted(known)}")


def _string(table: dict, key: str, where: str, default: str = "") -> str:
    value = table.get(key, default)
    if not isinstance(value, str):
        _fail(f"{where}.{key}", f"expected a string, got {value!r}")
    return value


def _grid(table: Any, where: str) -> list[Setting]:
    """The cartesian product of a ``[grid]`` table, in key order (the last key fastest)."""
    if not isinstance(table, dict):
        _fail(where, f"expected a table of KEY = [values], got {table!r}")
    axes = _flatten(table)
    if not axes:
        _fail(where, "the grid is empty; give KEY = [value, ...] entries")
    for key, values in axes:
        parse_key(key, f"{where}.{key}")
        if not isinstance(values, list) or not values:
            _fail(f"{where}.{key}", f"expected a non-empty list of values, got {values!r}")
    stems = grid_stems([k for k, _ in axes])
    out = []
    for combo in itertools.product(*(values for _, values in axes)):
        name = grid_name(stems, combo, f"{where}: the setting of {dict(zip((k for k, _ in axes), combo))}")
        label = ", ".join(short_value(v) for v in combo)
        out.append(Setting(name, tuple((k, v) for (k, _), v in zip(axes, combo)), label))
    return out


def _path(value: Any, where: str, root: Path, kind: str) -> Path:
    if not isinstance(value, str) or not value:
        _fail(where, f"expected a path (string), got {value!r}")
    try:
        path = (root / value).resolve()
    except (OSError, RuntimeError) as err:  # RuntimeError: a symbolic link loop (Python < 3.13)
        _fail(where, f"cannot resolve {root / value} ({err})")
    if kind == "file" and not path.is_file():
        _fail(where, f"no such file: {path}")
    if kind == "dir" and not path.is_dir():
        _fail(where, f"no such directory: {path}")
    return path


def _read(path: Path) -> dict:
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read sweep file ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{path}: not a UTF-8 text file (byte {err.object[err.start]:#04x} at offset {err.start}); "
            "a sweep file is TOML"
        ) from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not a valid TOML file: {err}") from None
    _check_keys(doc, _TOP_KEYS, str(path))
    return doc


def _add(settings: list[Setting], new: list[Setting], where: Path) -> None:
    """Append ``new`` to ``settings``; a name already there must be the same setting."""
    for s in new:
        twin = next((t for t in settings if t.name == s.name), None)
        if twin is None:
            settings.append(s)
        elif twin.overrides != s.overrides:  # the same name in two files must be the same setting
            _fail(
                f"{where}: setting {s.name!r}",
                f"defined differently in another included file ({twin.describe()} vs {s.describe()})",
            )


def _own_settings(path: Path, doc: dict) -> list[Setting]:
    """The ``[[setting]]`` tables and the ``[grid]`` of one file, names unique."""
    own: list[Setting] = []
    tables = doc.get("setting", [])
    if not isinstance(tables, list):
        _fail(f"{path}: setting", "expected [[setting]] tables")
    for i, table in enumerate(tables):
        where = f"{path}: setting[{i}]"
        _check_keys(table, _SETTING_KEYS, where)
        if "name" not in table:
            _fail(where, "every setting needs a name (its run directory)")
        name = check_name(table["name"], f"{where}.name")
        own.append(Setting(name, _overrides(table.get("set", {}), f"{where}.set"), _string(table, "label", where)))
    if "grid" in doc:
        own.extend(_grid(doc["grid"], f"{path}: grid"))
    names = [s.name for s in own]
    for name in names:
        if names.count(name) > 1:
            _fail(f"{path}", f"the setting name {name!r} appears {names.count(name)} times; names must be unique")
    return own


def _tables(path: Path, doc: dict, key: str) -> list[tuple[Path, int, Any]]:
    raw = doc.get(key, [])
    if not isinstance(raw, list):
        _fail(f"{path}: {key}", f"expected [[{key}]] tables")
    return [(path, i, t) for i, t in enumerate(raw)]


def _collect(path: Path, doc: dict, seen: tuple[Path, ...]) -> tuple[list[Setting], list, list]:
    """Settings, raw figure tables and raw finding tables of one file and its includes (depth first)."""
    settings: list[Setting] = []
    figures: list[tuple[Path, int, Any]] = []
    findings: list[tuple[Path, int, Any]] = []
    includes = doc.get("include", [])
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        _fail(f"{path}: include", f"expected a list of sweep file paths, got {includes!r}")
    for i, inc in enumerate(includes):
        inc_path = _path(inc, f"{path}: include[{i}]", path.parent, "file")
        if inc_path in seen:
            _fail(f"{path}: include[{i}]", f"{inc_path} includes itself")
        inc_settings, inc_figures, inc_findings = _collect(inc_path, _read(inc_path), seen + (inc_path,))
        _add(settings, inc_settings, inc_path)
        figures.extend(inc_figures)
        findings.extend(inc_findings)
    _add(settings, _own_settings(path, doc), path)
    return settings, figures + _tables(path, doc, "figure"), findings + _tables(path, doc, "finding")


def _figure(path: Path, i: int, table: Any, settings: dict[str, Setting]) -> FigureSpec:
    where = f"{path}: figure[{i}]"
    _check_keys(table, _FIGURE_KEYS, where)
    name = check_name(table.get("name"), f"{where}.name")
    kind = table.get("kind")
    if kind not in KINDS:
        _fail(f"{where}.kind", f"expected one of {list(KINDS)}, got {kind!r}")
    names = table.get("settings", list(settings))
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        _fail(f"{where}.settings", f"expected a non-empty list of setting names, got {names!r}")
    for n in names:
        if n not in settings:
            _fail(f"{where}.settings", f"no setting named {n!r}; have {list(settings)}")
    labels = table.get("labels", [settings[n].display for n in names])
    if not isinstance(labels, list) or len(labels) != len(names) or not all(isinstance(x, str) for x in labels):
        _fail(f"{where}.labels", f"expected {len(names)} strings, one per setting, got {labels!r}")
    return FigureSpec(name, kind, _string(table, "title", where, name), tuple(names), tuple(labels))


def _figures(path: Path, raw: list, settings: list[Setting]) -> tuple[FigureSpec, ...]:
    """The checked figures; without any, one of each kind over all settings."""
    by_name = {s.name: s for s in settings}
    figures = [_figure(p, i, t, by_name) for p, i, t in raw]
    if not figures:
        labels = tuple(s.display for s in settings)
        figures = [FigureSpec(k, k, kind.title, tuple(by_name), labels) for k, kind in KINDS.items()]
    names = [f.name for f in figures]
    for n in names:
        if names.count(n) > 1:
            _fail(str(path), f"the figure name {n!r} appears {names.count(n)} times; names must be unique")
    return tuple(figures)


def _findings(path: Path, raw: list, settings: list[Setting]) -> tuple[Finding, ...]:
    names = [s.name for s in settings]
    own = [finding_from_table(t, f"{p}: finding[{i}]", names) for p, i, t in raw]
    seen = [f.name for f in own]
    for n in seen:
        if seen.count(n) > 1:
            _fail(str(path), f"the finding name {n!r} appears {seen.count(n)} times; names must be unique")
    return applicable_findings(names, own)


def _base_paths(base: dict, path: Path, full: bool, data: str | Path | None, named: bool = False) -> tuple:
    """The base's profile, config and data paths (absolute; None where not given);
    ``named``: the base's or the command line's profile is a name, not a file."""
    root = path.parent
    skip = full or named or "profile" not in base
    profile = None if skip else _path(base["profile"], f"{path}: base.profile", root, "file")
    config = _path(base["config"], f"{path}: base.config", root, "file") if "config" in base else None
    if data is not None:
        return profile, config, _path(str(data), "--data", Path.cwd(), "dir")
    return profile, config, (_path(base["data"], f"{path}: base.data", root, "dir") if "data" in base else None)


def _profile_name(base: dict, path: Path, full: bool, profile: str | None) -> str | None:
    """The named profile of the base: the command line's ``--profile``, else
    ``base.profile`` when it is a profile's name (not a file), else None."""
    if profile is not None:
        if profile not in PROFILES:
            _fail("--profile", f"expected one of {', '.join(PROFILES)}, got {profile!r}")
        if full and profile != "paper":
            _fail("--full", f"is the 'paper' profile; leave it out to use the profile {profile!r}")
        return profile
    named = base.get("profile")
    if full or not isinstance(named, str) or named not in PROFILES:
        return None  # --full leaves the base's profile out, as it leaves out a profile file
    return named


def load_sweep(
    path: str | Path, full: bool = False, data: str | Path | None = None, profile: str | None = None
) -> SweepSpec:
    """Read and check a sweep file; nothing is written.

    ``full`` (the command line's ``--full``) starts from the paper's scale and leaves
    out the base's ``profile``; ``data`` (``--data``, relative to the working
    directory) replaces the base's ``data``. Raises [`ConfigError`][pvrnn.errors.ConfigError] naming the
    file, key and value of the first problem.

    Args:
      path: the sweep file (TOML).
      full: the command line's ``--full``.
      data: the command line's ``--data``; None keeps the base's.
      profile: the command line's ``--profile`` (a name of
        [`PROFILES`][pvrnn.config.PROFILES]); None keeps the base's.
    """
    path = _path(str(path), "sweep file", Path.cwd(), "")
    doc = _read(path)
    base = doc.get("base", {})
    _check_keys(base, _BASE_KEYS, f"{path}: base")
    is_full = base.get("full", False)
    if not isinstance(is_full, bool):
        _fail(f"{path}: base.full", f"expected true/false, got {is_full!r}")
    profile_name = _profile_name(base, path, full, profile)
    profile_file, config, data_dir = _base_paths(base, path, full, data, named=profile_name is not None)
    settings, raw_figures, raw_findings = _collect(path, doc, (path,))
    if not settings:
        _fail(str(path), "no settings; give [[setting]] tables or a [grid]")
    return SweepSpec(
        path=path,
        title=_string(doc, "title", str(path), path.stem),
        description=_string(doc, "description", str(path)),
        full=full or is_full,
        profile=profile_file,
        profile_name=profile_name,
        config=config,
        data=data_dir,
        base_overrides=_overrides(base.get("set", {}), f"{path}: base.set"),
        settings=tuple(settings),
        figures=_figures(path, raw_figures, settings),
        findings=_findings(path, raw_findings, settings),
    )
