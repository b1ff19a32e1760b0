"""Sweeps: many complete runs of the experiment, one per setting, on Ray or one after another.

The supplementary experiments of Idei et al. 2022 (Fig. S4–S9) change one thing of
the baseline — the latent units of the association area, the executive area, one
level's meta-prior, the deterministic units, the timescales — and repeat the whole
experiment (10 networks learned, the test phase, the analysis) for each value. A
*sweep file* (TOML) names a base configuration and the settings; every setting
becomes one run directory ``OUT/<name>/`` made by [`pvrnn.pipeline.reproduce`][pvrnn.pipeline.reproduce],
exactly as ``pvrnn reproduce`` makes it, its networks learned at once (vectorised).

A sweep file::

    title = "Fig. S4"
    include = ["other.toml"]            # optional: settings and figures of other sweep files

    [base]                              # every key optional
    full = true                         # start from the paper's scale (else the small default)
    profile = "../fast.toml"            # a config file giving the scale; left out by --full
    config = "model.toml"               # a config file always applied
    data = "../data/recordings"         # a directory of recordings (else synthetic data)
    set = { "test.trials" = 8 }         # overrides for every setting

    [[setting]]                         # an explicit setting ...
    name = "association_z1"
    label = "1"                         # optional, for figure axes
    set = { "model.association.z_units" = 1 }

    [grid]                              # ... and/or a grid: the cartesian product
    "model.association.z_units" = [1, 2, 3]
    "model.executive_z_units" = [0, 1]

    [[figure]]                          # optional; default: one of each kind over all settings
    name = "S4a"
    kind = "attenuation"                # attenuation | development | learning
    title = "Fig. S4a"
    settings = ["association_z1", "baseline"]
    labels = ["1", "3"]

Paths are relative to the sweep file. Override keys are the config's dotted keys;
list-valued fields take an index: ``model.sensory[*].meta_prior`` (every sensory
area), ``model.sensory[0].d_units``, ``model.sensory[exteroception].d_units``, and
``model.areas[*].d_units`` (the association area and every sensory area).

A configuration is built like ``pvrnn reproduce`` builds it:
``pipeline.default_config(full, data)``, then the profile file, then the config file,
then ``base.set``, the setting's ``set``, and last the command line's ``--set``.

Storage rule: every setting writes its run directory straight into ``OUT/<name>/``,
so ``OUT`` must be on storage that every node of a Ray cluster sees under the same
absolute path (a shared file system). Each task checks this before it starts and
fails with a clear line when it cannot see ``OUT``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import os
import re
import signal
import socket
import threading
import time
import tomllib
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from .config import (
    ConfigError,
    ExperimentConfig,
    config_from_json,
    config_to_json,
    from_dict,
    load_config,
    parse_override,
    to_dict,
)
from .files import json_digest, text_digest, write_text

__all__ = [
    "STATE_FILE",
    "TASK_FILE",
    "TOKEN_FILE",
    "FIGURE_KINDS",
    "Setting",
    "FigureSpec",
    "SweepSpec",
    "parse_sets",
    "load_sweep",
    "base_config",
    "setting_config",
    "config_digest",
    "plan",
    "run_setting",
    "SweepOutcome",
    "run_sweep",
    "sweep_summary",
]

#: File of the sweep's state in ``OUT``.
STATE_FILE = "sweep.json"
#: Marker a task writes into its run directory when it starts (host, pid, time).
TASK_FILE = "sweep_task.json"
#: Token file in ``OUT``; a task reads it to check that it sees the same directory.
TOKEN_FILE = ".sweep-token"
#: Names in ``OUT`` that are the sweep's own, not settings'.
_RESERVED = {"figures", "sweep_report"}
FIGURE_KINDS = ("attenuation", "development", "learning")
_DEFAULT_TITLES = {
    "attenuation": "Attenuation level per setting (cf. Idei et al. 2022, Fig. S4, S9)",
    "development": "Sensory posterior response and prior sigma over learning (cf. Fig. S5–S7)",
    "learning": "Prediction error and free energy on the training data (cf. Fig. S8)",
}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=-]*$")
_TOP_KEYS = {"title", "description", "include", "base", "setting", "grid", "figure"}
_BASE_KEYS = {"full", "profile", "config", "data", "set"}
_SETTING_KEYS = {"name", "label", "set"}
_FIGURE_KEYS = {"name", "kind", "title", "settings", "labels"}


# ------------------------------------------------------------------ the spec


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
    """One sweep figure: its file stem, kind, title, settings and their axis labels."""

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
      config: config file always applied (absolute path).
      data: directory of recordings (absolute path), or None for synthetic data.
      base_overrides: overrides applied to every setting, before its own.
      settings: the settings, in file order (explicit settings first, then the grid).
      figures: the sweep figures.
    """

    path: Path
    title: str = ""
    description: str = ""
    full: bool = False
    profile: Path | None = None
    config: Path | None = None
    data: Path | None = None
    base_overrides: tuple[tuple[str, Any], ...] = ()
    settings: tuple[Setting, ...] = ()
    figures: tuple[FigureSpec, ...] = ()

    def setting(self, name: str) -> Setting:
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
                pairs.extend(_flatten(parse_override(text)))
            except ConfigError as err:
                _fail(where, str(err))
    else:
        _fail(where, f'expected a table of KEY = VALUE or a list of "KEY=VALUE" strings, got {value!r}')
    for key, _ in pairs:
        _parse_key(key, where)
    return tuple(pairs)


def parse_sets(texts: tuple[str, ...] | list[str], where: str = "--set") -> tuple[tuple[str, Any], ...]:
    """Command-line ``KEY=VALUE`` overrides as ``(key, value)`` pairs."""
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


def _check_name(name: Any, where: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name) or name in _RESERVED:
        _fail(
            where, f"expected a directory name of letters, digits and . _ + = - (not {sorted(_RESERVED)}), got {name!r}"
        )
    return name


def _short_value(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (int, str)):
        return str(value)
    if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return "-".join(_short_value(v) for v in value)
    return json_digest(value, length=6)  # short: it becomes part of a directory name


def _grid_names(keys: list[str]) -> list[str]:
    """Short, unique stems of grid keys: the last dotted part, more parts when two collide.

    ``model.association.z_units`` → ``z_units``; with ``model.sensory[*].z_units``
    beside it, ``association.z_units`` and ``sensory[*].z_units`` (brackets removed).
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


def _grid(table: Any, where: str) -> list[Setting]:
    """The cartesian product of a ``[grid]`` table, in key order (the last key fastest)."""
    if not isinstance(table, dict):
        _fail(where, f"expected a table of KEY = [values], got {table!r}")
    axes = _flatten(table)
    if not axes:
        _fail(where, "the grid is empty; give KEY = [value, ...] entries")
    for key, values in axes:
        _parse_key(key, f"{where}.{key}")
        if not isinstance(values, list) or not values:
            _fail(f"{where}.{key}", f"expected a non-empty list of values, got {values!r}")
    stems = _grid_names([k for k, _ in axes])
    out = []
    for combo in itertools.product(*(values for _, values in axes)):
        name = "_".join(f"{stem}-{_short_value(v)}" for stem, v in zip(stems, combo))
        label = ", ".join(_short_value(v) for v in combo)
        out.append(Setting(name, tuple((k, v) for (k, _), v in zip(axes, combo)), label))
    return out


def _path(value: Any, where: str, root: Path, kind: str) -> Path:
    if not isinstance(value, str) or not value:
        _fail(where, f"expected a path (string), got {value!r}")
    path = (root / value).resolve()
    if kind == "file" and not path.is_file():
        _fail(where, f"no such file: {path}")
    if kind == "dir" and not path.is_dir():
        _fail(where, f"no such directory: {path}")
    return path


def _read(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read sweep file ({err.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not a valid TOML file: {err}") from None


def _settings_and_figures(path: Path, doc: dict, seen: tuple[Path, ...]) -> tuple[list[Setting], list]:
    """Settings and raw figure tables of one file and its includes (depth first)."""
    settings: list[Setting] = []
    figures: list[tuple[Path, int, dict]] = []
    includes = doc.get("include", [])
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        _fail(f"{path}: include", f"expected a list of sweep file paths, got {includes!r}")
    for i, inc in enumerate(includes):
        inc_path = _path(inc, f"{path}: include[{i}]", path.parent, "file")
        if inc_path in seen:
            _fail(f"{path}: include[{i}]", f"{inc_path} includes itself")
        inc_doc = _read(inc_path)
        _check_keys(inc_doc, _TOP_KEYS, str(inc_path))
        inc_settings, inc_figures = _settings_and_figures(inc_path, inc_doc, seen + (inc_path,))
        for s in inc_settings:
            twin = next((t for t in settings if t.name == s.name), None)
            if twin is None:
                settings.append(s)
            elif twin.overrides != s.overrides:  # the same name in two files must be the same setting
                _fail(
                    f"{inc_path}: setting {s.name!r}",
                    f"defined differently in another included file ({twin.describe()} vs {s.describe()})",
                )
        figures.extend(inc_figures)
    own: list[Setting] = []
    tables = doc.get("setting", [])
    if not isinstance(tables, list):
        _fail(f"{path}: setting", "expected [[setting]] tables")
    for i, table in enumerate(tables):
        where = f"{path}: setting[{i}]"
        _check_keys(table, _SETTING_KEYS, where)
        if "name" not in table:
            _fail(where, "every setting needs a name (its run directory)")
        name = _check_name(table["name"], f"{where}.name")
        own.append(Setting(name, _overrides(table.get("set", {}), f"{where}.set"), _string(table, "label", where)))
    if "grid" in doc:
        own.extend(_grid(doc["grid"], f"{path}: grid"))
    names = [s.name for s in own]
    for name in names:
        if names.count(name) > 1:
            _fail(f"{path}", f"the setting name {name!r} appears {names.count(name)} times; names must be unique")
    for s in own:
        twin = next((t for t in settings if t.name == s.name), None)
        if twin is None:
            settings.append(s)
        elif twin.overrides != s.overrides:
            _fail(f"{path}: setting {s.name!r}", f"an included file defines it differently ({twin.describe()})")
    raw = doc.get("figure", [])
    if not isinstance(raw, list):
        _fail(f"{path}: figure", "expected [[figure]] tables")
    figures.extend((path, i, t) for i, t in enumerate(raw))
    return settings, figures


def _figure(path: Path, i: int, table: Any, settings: dict[str, Setting]) -> FigureSpec:
    where = f"{path}: figure[{i}]"
    _check_keys(table, _FIGURE_KEYS, where)
    name = _check_name(table.get("name"), f"{where}.name")
    kind = table.get("kind")
    if kind not in FIGURE_KINDS:
        _fail(f"{where}.kind", f"expected one of {list(FIGURE_KINDS)}, got {kind!r}")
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


def load_sweep(path: str | Path, full: bool = False, data: str | Path | None = None) -> SweepSpec:
    """Read and check a sweep file; nothing is written.

    ``full`` (the command line's ``--full``) starts from the paper's scale and leaves
    out the base's ``profile``; ``data`` (``--data``, relative to the working
    directory) replaces the base's ``data``. Raises [`ConfigError`][pvrnn.errors.ConfigError] naming the
    file, key and value of the first problem.
    """
    path = Path(path).resolve()
    doc = _read(path)
    _check_keys(doc, _TOP_KEYS, str(path))
    base = doc.get("base", {})
    _check_keys(base, _BASE_KEYS, f"{path}: base")
    root = path.parent
    is_full = base.get("full", False)
    if not isinstance(is_full, bool):
        _fail(f"{path}: base.full", f"expected true/false, got {is_full!r}")
    profile = None if full or "profile" not in base else _path(base["profile"], f"{path}: base.profile", root, "file")
    config = _path(base["config"], f"{path}: base.config", root, "file") if "config" in base else None
    data_dir: Path | None
    if data is not None:
        data_dir = _path(str(data), "--data", Path.cwd(), "dir")
    else:
        data_dir = _path(base["data"], f"{path}: base.data", root, "dir") if "data" in base else None
    settings, raw_figures = _settings_and_figures(path, doc, (path,))
    if not settings:
        _fail(str(path), "no settings; give [[setting]] tables or a [grid]")
    by_name = {s.name: s for s in settings}
    figures = [_figure(p, i, t, by_name) for p, i, t in raw_figures]
    if not figures:  # one figure of each kind over all settings
        figures = [
            FigureSpec(k, k, _DEFAULT_TITLES[k], tuple(by_name), tuple(s.display for s in settings))
            for k in FIGURE_KINDS
        ]
    fig_names = [f.name for f in figures]
    for n in fig_names:
        if fig_names.count(n) > 1:
            _fail(str(path), f"the figure name {n!r} appears {fig_names.count(n)} times; names must be unique")
    return SweepSpec(
        path=path,
        title=_string(doc, "title", str(path), path.stem),
        description=_string(doc, "description", str(path)),
        full=full or is_full,
        profile=profile,
        config=config,
        data=data_dir,
        base_overrides=_overrides(base.get("set", {}), f"{path}: base.set"),
        settings=tuple(settings),
        figures=tuple(figures),
    )


# --------------------------------------------------------- configs of settings


_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\*|\d+|[A-Za-z_][A-Za-z0-9_]*)\])?$")


def _parse_key(key: str, where: str) -> list[tuple[str, str | None]]:
    """``model.sensory[*].d_units`` → ``[("model", None), ("sensory", "*"), ("d_units", None)]``."""
    parts = []
    for part in key.split("."):
        m = _PART.match(part)
        if m is None:
            _fail(where, f"bad key {key!r}: expected dotted names, a list field with [*], [index] or [name]")
        parts.append((m.group(1), m.group(2)))
    return parts


def _merge_into(target: dict, value: dict) -> None:
    for k, v in value.items():
        if isinstance(v, dict) and isinstance(target.get(k), dict):
            _merge_into(target[k], v)
        else:
            target[k] = v


def _apply_override(data: dict, key: str, value: Any, where: str) -> None:
    """Set ``key`` to ``value`` in a nested config dict (``config.to_dict`` form), in place.

    Plain dotted keys behave as ``pvrnn --set`` does (a table merges, anything else
    replaces); ``name[*]``, ``name[i]`` and ``name[area]`` select elements of a list
    field, and ``model.areas`` stands for the association and the sensory areas.
    """
    parts = _parse_key(key, where)
    nodes = [data]
    for depth, (name, index) in enumerate(parts):
        last = depth == len(parts) - 1
        nxt = []
        for node in nodes:
            if not isinstance(node, dict):
                _fail(where, f"{key}: {'.'.join(p for p, _ in parts[:depth])} is not a table")
            if name == "areas" and depth == 1 and parts[0][0] == "model" and index is not None:
                items = [node["association"], *node["sensory"]]  # the shared area structure
            elif index is not None:
                selected = node.get(name)
                if not isinstance(selected, list):
                    _fail(where, f"{key}: {name} is not a list field; [{index}] selects list elements")
                items = selected
            if index is None:
                if last:
                    if isinstance(value, dict) and isinstance(node.get(name), dict):
                        _merge_into(node[name], value)
                    else:
                        node[name] = value
                else:
                    nxt.append(node.setdefault(name, {}))  # unknown keys are caught by from_dict
                continue
            if index == "*":
                chosen = list(range(len(items)))
            elif index.isdigit():
                chosen = [int(index)]
                if chosen[0] >= len(items):
                    _fail(where, f"{key}: index {index} of a list of {len(items)}")
            else:
                chosen = [i for i, it in enumerate(items) if isinstance(it, dict) and it.get("name") == index]
                if not chosen:
                    _fail(
                        where,
                        f"{key}: no element named {index!r}; have "
                        f"{[it.get('name') for it in items if isinstance(it, dict)]}",
                    )
            if last:
                for i in chosen:
                    if isinstance(value, dict) and isinstance(items[i], dict):
                        _merge_into(items[i], value)
                    else:
                        items[i] = value
            else:
                nxt.extend(items[i] for i in chosen)
        nodes = nxt


def base_config(spec: SweepSpec) -> ExperimentConfig:
    """The base of every setting: default (or full) scale, data, profile and config files."""
    from .pipeline import default_config

    config = default_config(full=spec.full, data_dir=None if spec.data is None else str(spec.data))
    for path in (spec.profile, spec.config):
        if path is not None:
            config = load_config(path, base=config)
    return config


def setting_config(
    spec: SweepSpec, setting: Setting, cli: tuple[tuple[str, Any], ...] = (), base: ExperimentConfig | None = None
) -> ExperimentConfig:
    """The complete, validated config of one setting (base → base.set → setting → ``cli``)."""
    data = to_dict(base if base is not None else base_config(spec))
    where = f"{spec.path}: setting {setting.name!r}"
    for group in (spec.base_overrides, setting.overrides, cli):
        for key, value in group:
            _apply_override(data, key, value, where)
    # Relative data paths mean what they mean here, as for pvrnn reproduce; a Ray
    # worker runs in another working directory, so it gets them absolute.
    for key in ("source", "test_source"):
        value = data.get("data", {}).get(key)
        if isinstance(value, str) and value not in ("", "synthetic") and not os.path.isabs(value):
            data["data"][key] = os.path.abspath(value)
    try:
        config = from_dict(ExperimentConfig, data)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None
    return config


def config_digest(config: ExperimentConfig) -> str:
    """The digest of a setting's config (its JSON text), stored in ``sweep.json`` to tell a finished setting."""
    return text_digest(config_to_json(config))


def plan(
    spec: SweepSpec, cli: tuple[tuple[str, Any], ...] = (), only: tuple[str, ...] = ()
) -> list[tuple[Setting, ExperimentConfig]]:
    """Every (selected) setting with its config, all checked before anything is written."""
    for n in only:
        if n not in {s.name for s in spec.settings}:
            raise ConfigError(f"--only {n}: no such setting in {spec.path}; have {[s.name for s in spec.settings]}")
    base = base_config(spec)
    out = [(s, setting_config(spec, s, cli, base)) for s in spec.settings if not only or s.name in only]
    seen: dict[str, str] = {}
    for s, c in out:
        d = config_digest(c)
        if d in seen:  # identical configs give identical runs: one of them is a mistake
            raise ConfigError(f"{spec.path}: settings {seen[d]!r} and {s.name!r} have the same config")
        seen[d] = s.name
    return out


# ---------------------------------------------------------------- one setting


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}".rstrip(": ")


def run_setting(
    name: str, config_json: str, run_dir: str, token: str | None = None, progress: bool = False, animation: bool = True
) -> dict:
    """Run one setting to its report; a Ray task (or a plain call with ``--local``).

    Never raises for the setting's own errors: returns ``{"status": "done" | "failed",
    "error": one line, "seconds", "host"}`` so that one failing setting does not stop
    the others.
    """
    from .pipeline import reproduce

    host, t0 = socket.gethostname(), time.time()
    run = Path(run_dir)
    try:
        if token is not None:  # the storage rule: OUT must be the same directory on every node
            seen = (run.parent / TOKEN_FILE).read_text().strip() if (run.parent / TOKEN_FILE).is_file() else None
            if seen != token:
                raise FileNotFoundError(
                    f"{run.parent} is not the sweep's directory on host {host}; put --out on "
                    "storage every node sees under the same path"
                )
        run.mkdir(parents=True, exist_ok=True)
        write_text(run / TASK_FILE, json.dumps({"host": host, "pid": os.getpid(), "started": t0, "token": token}))
        reproduce(config_from_json(config_json), run, progress=progress, animation=animation)
    except Exception as err:  # noqa: BLE001 - reported as the setting's one-line error
        return {"name": name, "status": "failed", "error": _one_line(err), "seconds": time.time() - t0, "host": host}
    return {"name": name, "status": "done", "error": "", "seconds": time.time() - t0, "host": host}


# ---------------------------------------------------------------- the state


@dataclass
class _SweepState:
    """``OUT/sweep.json``: the sweep's settings and each one's status.

    ``settings[name]`` holds ``label``, ``overrides`` (text), ``digest`` (of its
    config), ``status`` (pending, running, done, failed, interrupted), ``error``,
    ``seconds``, ``host``, ``finished`` (Unix time).
    """

    path: Path
    doc: dict = field(default_factory=dict)

    @classmethod
    def load(cls, out: Path) -> _SweepState:
        path = out / STATE_FILE
        if path.is_file():
            try:
                return cls(path, json.loads(path.read_text()))
            except json.JSONDecodeError as err:
                raise ConfigError(f"{path}: not a readable sweep state ({err}); move it away to start afresh") from None
        return cls(path, {})

    @property
    def settings(self) -> dict[str, dict]:
        return self.doc.setdefault("settings", {})

    def save(self) -> None:
        self.doc["updated"] = time.time()
        write_text(self.path, json.dumps(self.doc, indent=2, sort_keys=True))

    def finished(self, name: str, digest: str, run_dir: Path) -> bool:
        """Done earlier with this very config, and its report still there."""
        entry = self.settings.get(name, {})
        return entry.get("status") == "done" and entry.get("digest") == digest and (run_dir / "report.html").is_file()


def _spec_record(spec: SweepSpec, chosen: list[tuple[Setting, ExperimentConfig]]) -> dict:
    return {
        "sweep_file": str(spec.path),
        "title": spec.title,
        "description": spec.description,
        "figures": [dataclasses.asdict(f) for f in spec.figures],
        "order": [s.name for s in spec.settings],
        "selected": [s.name for s, _ in chosen],
    }


# ---------------------------------------------------------------- progress


def _checkpoint_epoch(run_dir: Path) -> int:
    """Epoch of the newest checkpoint in a run directory (0 when none)."""
    best = 0
    for f in (run_dir / "checkpoints").glob("epoch_*.npz"):
        try:
            best = max(best, int(f.stem.split("_")[1]))
        except (IndexError, ValueError):
            pass
    return best


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "–"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class _Progress:
    """Counts and a learning-based ETA across settings, printed as plain lines.

    Work is measured in network-epochs (``networks × epochs`` per setting; settings
    of other sizes are not weighted further). The ETA divides the work left by the
    rate seen since this sweep started, from the checkpoints as they land; the test
    phase and report (a minute or so per setting) are not in it.
    """

    def __init__(
        self, out: Path, todo: list[tuple[Setting, ExperimentConfig]], skipped: int, echo: Callable[[str], None]
    ):
        self.out, self.echo, self.skipped = out, echo, skipped
        self.total = {s.name: c.train.networks * c.train.epochs for s, c in todo}
        self.networks = {s.name: c.train.networks for s, c in todo}
        self.epochs = {s.name: c.train.epochs for s, c in todo}
        self.status = {s.name: "pending" for s, _ in todo}
        self.start_work = {n: self._done_work(n) for n in self.status}
        self.t0 = time.time()
        self.last_line = ""

    def _done_work(self, name: str) -> int:
        if self.status.get(name) == "done":
            return self.total[name]
        return min(_checkpoint_epoch(self.out / name), self.epochs[name]) * self.networks[name]

    def line(self) -> str:
        counts = {k: sum(v == k for v in self.status.values()) for k in ("done", "running", "failed", "pending")}
        work = {n: self._done_work(n) for n in self.status}
        gained = sum(work[n] - self.start_work[n] for n in work)
        left = sum(self.total[n] - work[n] for n in work if self.status[n] in ("pending", "running"))
        elapsed = time.time() - self.t0
        eta = left / (gained / elapsed) if gained > 0 and elapsed > 0 else (0.0 if left == 0 else float("nan"))
        running = [f"{n} {self._stage(n, work[n])}" for n, v in self.status.items() if v == "running"]
        parts = [
            f"{counts['done']} done",
            f"{counts['running']} running",
            f"{counts['failed']} failed",
            f"{counts['pending']} pending",
        ]
        if self.skipped:
            parts.append(f"{self.skipped} skipped (done earlier)")
        text = ", ".join(parts)
        if running:
            text += " | " + ", ".join(running)
        return (
            f"[sweep {time.strftime('%H:%M:%S')}] {text} | elapsed {_duration(elapsed)}, learning ETA {_duration(eta)}"
        )

    def _stage(self, name: str, work: int) -> str:
        """What a running setting does: its learning epoch, else the stage after learning."""
        epoch = work // max(self.networks[name], 1)
        if epoch < self.epochs[name]:
            return f"learning {epoch}/{self.epochs[name]}"
        try:
            stages = json.loads((self.out / name / "stages.json").read_text())
        except (OSError, json.JSONDecodeError):
            stages = {}
        return "report" if "test" in stages else "test phase"

    def show(self, force: bool = False) -> None:
        text = self.line()
        core = text.split("] ", 1)[1].split(" | elapsed")[0]
        if force or core != self.last_line:
            self.echo(text)
            self.last_line = core


# ---------------------------------------------------------------- execution


@dataclass(frozen=True)
class SweepOutcome:
    """What a sweep did: names per final status, and the report's path."""

    done: tuple[str, ...]
    failed: tuple[str, ...]
    skipped: tuple[str, ...]
    report: Path | None
    errors: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failed


def _ray():
    try:
        import ray
    except ImportError:
        raise ImportError(
            "Ray is not installed: pip install 'pvrnn[ray]', or run the settings one after another with --local"
        ) from None
    return ray


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    cli: tuple[tuple[str, Any], ...] = (),
    *,
    local: bool = False,
    address: str | None = None,
    cpus_per_setting: float = 1.0,
    gpus_per_setting: float | None = None,
    only: tuple[str, ...] = (),
    animation: bool = True,
    poll_seconds: float = 5.0,
    line_every: float = 60.0,
    echo: Callable[[str], None] = print,
) -> SweepOutcome:
    """Run every setting not finished yet into ``out/<name>/``, then the sweep report.

    Args:
      spec: the sweep ([`load_sweep`][pvrnn.sweep.load_sweep]); cli: ``--set`` pairs for every setting.
      local: one setting after another in this process, without Ray.
      address: None starts a local Ray sized to this machine (or uses the Ray this
        process has already started); ``"auto"`` or ``"ray://host:port"`` joins a cluster.
      cpus_per_setting, gpus_per_setting: resources each Ray task declares; None
        for GPUs means one per setting when the cluster has GPUs, else none.
      only: run just these settings (the report still shows all finished ones).
    Every config is built and checked before anything is written.
    """
    chosen = plan(spec, cli, only)
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    with _terminate_as_interrupt():
        return _start(
            spec,
            out,
            chosen,
            local,
            address,
            cpus_per_setting,
            gpus_per_setting,
            animation,
            poll_seconds,
            line_every,
            echo,
        )


@contextlib.contextmanager
def _terminate_as_interrupt():
    """SIGTERM (a batch system, ``kill``) stops the sweep as Ctrl-C does: its tasks are
    cancelled and its running settings marked interrupted. Only in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _start(
    spec: SweepSpec,
    out: Path,
    chosen,
    local: bool,
    address: str | None,
    cpus_per_setting: float,
    gpus_per_setting: float | None,
    animation: bool,
    poll_seconds: float,
    line_every: float,
    echo: Callable[[str], None],
) -> SweepOutcome:
    ray = None if local else _ray()
    earlier = _SweepState.load(out) if (out / STATE_FILE).is_file() else None
    to_run = [s for s, c in chosen if earlier is None or not earlier.finished(s.name, config_digest(c), out / s.name)]
    # Ray is reached before anything is written (a cluster that cannot be reached leaves
    # no trace), and not at all when every setting is done already
    started_ray = _connect(ray, address) if ray is not None and to_run else False
    try:
        return _run(
            spec, out, chosen, ray, local, cpus_per_setting, gpus_per_setting, animation, poll_seconds, line_every, echo
        )
    finally:
        if started_ray and ray is not None:  # the second test only tells the type checker
            ray.shutdown()


def _connect(ray, address: str | None) -> bool:
    """Start or join Ray unless this process has already; True when started here."""
    import logging

    if ray.is_initialized():
        return False
    if address not in (None, "auto") and not address.startswith("ray://"):
        _check_reachable(address, address)
    if address == "auto":  # ray.init would wait minutes for a cluster that has gone; look first
        current = os.environ.get("RAY_ADDRESS") or _current_cluster()
        if current is None:
            raise ConnectionError(
                "--address auto: no Ray cluster runs on this machine; start one with "
                "'ray start --head', or leave out --address for a local Ray"
            )
        if not current.startswith("ray://"):
            _check_reachable(current, "--address auto")
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address is None:
        kwargs["num_cpus"] = os.cpu_count() or 1
    if address is not None and address.startswith("ray://"):
        kwargs.pop("include_dashboard")  # not a client option
    try:  # "local": a new instance even where a cluster runs (or a stale one is on record)
        ray.init(address=address or "local", **kwargs)
    except Exception as err:  # noqa: BLE001 - a cluster that cannot be reached: one line
        raise ConnectionError(f"Ray at {address or 'a new local instance'}: {_one_line(err)}") from None
    return True


def _current_cluster() -> str | None:
    """The GCS address of the cluster ``ray start`` last started on this machine, if any."""
    import tempfile

    path = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    try:
        return path.read_text().strip() or None
    except OSError:
        return None


def _check_reachable(address: str, what: str, timeout: float = 5.0) -> None:
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except (OSError, ValueError):
        raise ConnectionError(
            f"{what}: no Ray cluster answers at {address} (stopped? start it with "
            "'ray start --head', or leave out --address for a local Ray)"
        ) from None


def _run(
    spec: SweepSpec,
    out: Path,
    chosen,
    ray,
    local: bool,
    cpus_per_setting: float,
    gpus_per_setting: float | None,
    animation: bool,
    poll_seconds: float,
    line_every: float,
    echo: Callable[[str], None],
) -> SweepOutcome:
    out.mkdir(parents=True, exist_ok=True)
    state = _SweepState.load(out)
    state.doc.update(_spec_record(spec, chosen))
    todo, skipped = [], []
    for s, c in chosen:
        digest = config_digest(c)
        entry = state.settings.setdefault(s.name, {})
        entry.update(label=s.display, overrides=s.describe())
        if state.finished(s.name, digest, out / s.name):
            skipped.append(s.name)
            continue
        entry.update(digest=digest, status="pending", error="")
        todo.append((s, c))
    state.save()
    for n in skipped:
        echo(f"[sweep] {n}: done already with this config, skipped")
    progress = _Progress(out, todo, len(skipped), echo)
    results: dict[str, dict] = {}
    from .sweep_report import write_sweep_report

    def record(result: dict) -> None:
        name = result["name"]
        results[name] = result
        entry = state.settings[name]
        entry.update(
            status=result["status"],
            error=result.get("error", ""),
            seconds=result.get("seconds"),
            host=result.get("host", ""),
            finished=time.time(),
        )
        state.save()
        progress.status[name] = result["status"]
        if result["status"] == "failed":
            echo(f"[sweep] {name}: FAILED: {result['error']}")
        else:
            echo(f"[sweep] {name}: done in {_duration(result.get('seconds', float('nan')))} on {result.get('host')}")
        progress.show()
        if result["status"] == "done" and len(results) < len(todo):  # the report grows as settings finish
            try:
                write_sweep_report(out)
            except Exception as err:  # noqa: BLE001 - a report problem must not stop the sweep
                echo(f"[sweep] the sweep report could not be drawn yet: {_one_line(err)}")

    try:
        if todo and local:
            for i, (s, c) in enumerate(todo, 1):
                echo(f"[sweep] setting {i}/{len(todo)}: {s.name} ({s.describe()})")
                progress.status[s.name] = state.settings[s.name]["status"] = "running"
                state.save()
                record(run_setting(s.name, config_to_json(c), str(out / s.name), progress=True, animation=animation))
        elif todo:
            _run_on_ray(
                ray,
                out,
                todo,
                state,
                progress,
                record,
                cpus_per_setting,
                gpus_per_setting,
                animation,
                poll_seconds,
                line_every,
                echo,
            )
    finally:  # a killed sweep leaves no setting marked running
        for name, entry in state.settings.items():
            if entry.get("status") == "running" and name not in results:
                entry["status"] = "interrupted"
        state.save()
    report = write_sweep_report(out)
    failed = tuple(n for n, r in results.items() if r["status"] == "failed")
    return SweepOutcome(
        done=tuple(n for n, r in results.items() if r["status"] == "done"),
        failed=failed,
        skipped=tuple(skipped),
        report=report,
        errors={n: results[n]["error"] for n in failed},
    )


def _run_on_ray(
    ray,
    out: Path,
    todo,
    state: _SweepState,
    progress: _Progress,
    record,
    cpus: float,
    gpus: float | None,
    animation: bool,
    poll_seconds: float,
    line_every: float,
    echo,
) -> None:
    """Submit one task per setting and follow them until every one has ended."""
    refs: dict = {}
    try:
        nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
        most_cpus = max((r.get("CPU", 0) for r in nodes), default=0)
        if gpus is None:
            gpus = 1.0 if any(r.get("GPU", 0) for r in nodes) else 0.0
        if cpus > most_cpus:  # a task no node can hold would wait for ever
            echo(f"[sweep] --cpus-per-setting {cpus:g} is more than any node has; using {most_cpus:g}")
            cpus = most_cpus
        total = sum(r.get("CPU", 0) for r in nodes)
        echo(
            f"[sweep] Ray: {len(nodes)} node(s), {total:g} CPUs{', GPUs' if gpus else ''}; each setting declares "
            f"{cpus:g} CPU{'s' if cpus != 1 else ''}{f' and {gpus:g} GPU' if gpus else ''}, "
            f"so up to {int(total // cpus) if cpus else len(todo)} run at once"
        )
        token = uuid.uuid4().hex
        write_text(out / TOKEN_FILE, token)
        task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=1)(run_setting)
        refs = {
            task.remote(s.name, config_to_json(c), str(out / s.name), token, False, animation): s.name for s, c in todo
        }
        last_line = 0.0
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=poll_seconds)
            for ref in ready:
                name = refs.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as err:  # noqa: BLE001 - a worker died (killed, out of memory): one line
                    result = {
                        "name": name,
                        "status": "failed",
                        "error": _one_line(err),
                        "seconds": float("nan"),
                        "host": "",
                    }
                record(result)
            for name in refs.values():  # a task has started when its marker with this run's token appears
                if progress.status[name] == "pending":
                    marker = out / name / TASK_FILE
                    try:
                        info = json.loads(marker.read_text()) if marker.is_file() else {}
                    except (OSError, json.JSONDecodeError):
                        info = {}
                    if info.get("token") == token:  # a token, not a time: the nodes' clocks may differ
                        progress.status[name] = "running"
                        state.settings[name].update(status="running", host=info.get("host", ""))
                        state.save()
            force = time.time() - last_line >= line_every
            progress.show(force=force)
            if force:
                last_line = time.time()
    finally:
        for ref in refs:  # stopped (Ctrl-C): the unfinished tasks go too; a rerun resumes them
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already ended, or the cluster has gone
                pass


def sweep_summary(outcome: SweepOutcome) -> str:
    """One closing line: counts, the report, and which settings failed."""
    text = (
        f"sweep: {len(outcome.done)} done, {len(outcome.skipped)} skipped (done earlier), "
        f"{len(outcome.failed)} failed; report: {outcome.report}"
    )
    if outcome.failed:
        text += "\nfailed: " + "; ".join(f"{n}: {e}" for n, e in outcome.errors.items())
    return text
