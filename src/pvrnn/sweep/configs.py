"""The config of each setting, built as ``pvrnn reproduce`` builds one, all checked before a run.

``pipeline.default_config(full, data)``, then the profile file, then the config
file, then ``base.set``, the setting's ``set``, and last the command line's
``--set``; the overrides go through the one grammar of [`pvrnn.config.set_key`][pvrnn.config.set_key].
"""

from __future__ import annotations

import os
from typing import Any

from ..config import ConfigError, ExperimentConfig, config_to_json, from_dict, load_config, set_key, to_dict
from ..files import text_digest
from .spec import Setting, SweepSpec

__all__ = ["base_config", "setting_config", "config_digest", "plan"]


def base_config(spec: SweepSpec) -> ExperimentConfig:
    """The base of every setting: default (or full) scale, data, profile and config files.

    Args:
      spec: the sweep.
    """
    from ..pipeline import default_config

    data = None if spec.data is None else str(spec.data)
    # a named profile is complete: base.full adds nothing to it
    config = default_config(full=spec.full and spec.profile_name is None, data_dir=data, profile=spec.profile_name)
    for path in (spec.profile, spec.config):
        if path is not None:
            config = load_config(path, base=config)
    return config


def setting_config(
    spec: SweepSpec, setting: Setting, cli: tuple[tuple[str, Any], ...] = (), base: ExperimentConfig | None = None
) -> ExperimentConfig:
    """The complete, validated config of one setting (base → base.set → setting → ``cli``).

    Args:
      spec: the sweep.
      setting: one of its settings.
      cli: ``(key, value)`` overrides of the command line (``--set``), applied last.
      base: the sweep's base config when already built ([`base_config`][pvrnn.sweep.configs.base_config]).
    """
    data = to_dict(base if base is not None else base_config(spec))
    where = f"{spec.path}: setting {setting.name!r}"
    for group in (spec.base_overrides, setting.overrides, cli):
        for key, value in group:
            set_key(data, key, value, where)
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
    """The digest of a setting's config (its JSON text), stored in ``sweep.json`` to tell a finished setting.

    Args:
      config: the setting's config.
    """
    return text_digest(config_to_json(config))


def plan(
    spec: SweepSpec, cli: tuple[tuple[str, Any], ...] = (), only: tuple[str, ...] = ()
) -> list[tuple[Setting, ExperimentConfig]]:
    """Every (selected) setting with its config, all checked before anything is written.

    Args:
      spec: the sweep.
      cli: ``(key, value)`` overrides of the command line, applied to every setting.
      only: the names of the settings to run; empty for all.
    """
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
