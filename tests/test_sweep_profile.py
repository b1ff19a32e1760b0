"""Sweeps start from the named profiles too: ``base.profile`` names a profile or a
file, and ``pvrnn sweep --profile`` overrides it."""

from __future__ import annotations

from pathlib import Path

import pytest

from pvrnn.config import ConfigError, load_config, profile_config, to_dict
from pvrnn.sweep import load_sweep
from pvrnn.sweep.configs import base_config

ROOT = Path(__file__).resolve().parents[1]


def _sweep(tmp_path: Path, base: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(f'[base]\n{base}\n\n[[setting]]\nname = "a"\n')
    return path


def test_a_named_profile_in_the_base_is_that_profile(tmp_path):
    spec = load_sweep(_sweep(tmp_path, 'profile = "fast"'))
    assert spec.profile_name == "fast" and spec.profile is None
    assert to_dict(base_config(spec)) == to_dict(profile_config("fast"))


def test_the_shipped_supplement_starts_from_the_fast_profile_as_before():
    """all.toml named configs/fast.toml over the paper's scale; it now names the profile,
    which gives the same config."""
    spec = load_sweep(ROOT / "configs" / "sweeps" / "all.toml")
    before = load_config(ROOT / "configs" / "fast.toml", base=profile_config("paper"))
    assert spec.profile_name == "fast"
    assert to_dict(base_config(spec)) == to_dict(before)


def test_the_command_line_profile_wins_and_bad_names_are_refused(tmp_path):
    path = _sweep(tmp_path, 'profile = "fast"')
    assert to_dict(base_config(load_sweep(path, profile="quick"))) == to_dict(profile_config("quick"))
    with pytest.raises(ConfigError, match="--profile: expected one of quick, fast, paper"):
        load_sweep(path, profile="slow")
    with pytest.raises(ConfigError, match="--full: is the 'paper' profile"):
        load_sweep(path, full=True, profile="quick")
    # a file is still a file: a name that is no profile is looked up as a path
    with pytest.raises(ConfigError, match="base.profile"):
        load_sweep(_sweep(tmp_path, 'profile = "nonexistent.toml"'))
