"""The command line's help: every option explained with its default, examples that work.

* every option of every command has help text, and says its default (click's
  ``[default: …]`` or a ``(default: …)`` in the text);
* every command ends with example invocations, and each example parses: its
  options exist and take the values given (checked with click's own parser,
  without running the command);
* ``--profile`` starts each command that learns from the named profile, and the
  help states the true default of each;
* ``pvrnn data synth``'s own ``--set`` example is a key it accepts.
"""

from __future__ import annotations

import shlex

import click
import pytest
from click.testing import CliRunner

from pvrnn.cli import main
from pvrnn.config import PROFILES, load_config, profile_config


def _commands(group: click.Group = main, prefix: tuple[str, ...] = ()):
    for name, command in sorted(group.commands.items()):
        yield prefix + (name,), command
        if isinstance(command, click.Group):
            yield from _commands(command, prefix + (name,))


COMMANDS = list(_commands())


def _help(path: tuple[str, ...]) -> str:
    result = CliRunner().invoke(main, [*path, "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.parametrize("path, command", COMMANDS, ids=[" ".join(p) for p, _ in COMMANDS])
def test_every_option_has_help_and_its_default(path, command):
    text = _help(path)
    for param in command.params:
        if not isinstance(param, click.Option) or param.name == "help":
            continue
        assert param.help, f"pvrnn {' '.join(path)} {param.opts[0]}: no help text"
        # 0 is a default worth showing; None, off flags and empty repeats are not
        empty = param.default is None or param.default is False or param.default in ((), "")
        shown = param.show_default is not False and not empty
        assert shown or "default" in param.help.lower(), (
            f"pvrnn {' '.join(path)} {param.opts[0]}: the help does not say its default"
        )
    assert "Examples:" in text, f"pvrnn {' '.join(path)}: no examples at the end of its help"


def _examples(text: str) -> list[list[str]]:
    lines = text.split("Examples:", 1)[1].splitlines()
    return [shlex.split(line.split(" # ")[0])[1:] for line in lines if line.strip().startswith("pvrnn ")]


@pytest.mark.parametrize("path, command", COMMANDS, ids=[" ".join(p) for p, _ in COMMANDS])
def test_examples_parse(path, command):
    examples = _examples(_help(path))
    assert 1 <= len(examples) <= 3, f"pvrnn {' '.join(path)}: {len(examples)} examples, expected 2 or 3"
    for argv in examples:
        if "--help" in argv or "COMMAND" in argv:
            continue
        # the command the example names, found through the groups, parses its arguments
        ctx = main.make_context("pvrnn", list(argv), resilient_parsing=False)
        group: click.Command = main
        sub = argv
        while isinstance(group, click.Group):
            name, cmd, rest = group.resolve_command(ctx, list(sub))
            assert cmd is not None, f"example {argv}: no command {name}"
            try:
                ctx = cmd.make_context(name, rest, parent=ctx)
            except click.BadParameter as err:  # a directory an earlier command makes
                assert "does not exist" in str(err), f"example {argv}: {err}"
                break
            group, sub = cmd, rest
        if "--set" in argv:
            for value in (argv[i + 1] for i, a in enumerate(argv) if a == "--set"):
                load_config(overrides=[value])


def test_data_synth_accepts_its_own_example(tmp_path):
    text = _help(("data", "synth"))
    assert "--set train." not in text, "the help of data synth suggests a key it refuses"
    result = CliRunner().invoke(
        main,
        [
            "data",
            "synth",
            str(tmp_path / "d"),
            "--self-count",
            "4",
            "--length",
            "5",
            "--test-count",
            "1",
            "--set",
            "data.seed=3",
        ],
    )
    assert result.exit_code == 0, result.output
    refused = CliRunner().invoke(main, ["data", "synth", str(tmp_path / "e"), "--set", "train.epochs=1000"])
    assert refused.exit_code == 1 and "data.* keys only, e.g. --set data.seed=3" in refused.output


@pytest.mark.parametrize(
    "path, default", [(("train",), "paper"), (("reproduce",), "quick"), (("data", "synth"), "paper")]
)
def test_profile_default_is_stated(path, default):
    text = " ".join(_help(path).split())
    assert "--profile [quick|fast|paper]" in text
    option = next(p for p in dict(COMMANDS)[path].params if p.name == "profile")
    assert option.default == default and f"[default: {default}]" in text


def test_reproduce_takes_networks_and_epochs(monkeypatch, tmp_path):
    seen = {}

    def fake_run(config, run_dir, progress=True, command=None):
        seen["config"] = config
        return tmp_path / "report.html"

    monkeypatch.setattr("pvrnn.pipeline.reproduce", fake_run)
    out = tmp_path / "run"
    args = ["reproduce", "--networks", "2", "--epochs", "30", "--out", str(out), "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    config = seen["config"]
    assert (config.train.networks, config.train.epochs) == (2, 30)
    assert config.train.learning_rate == profile_config("quick").train.learning_rate
    result = CliRunner().invoke(main, ["reproduce", "--profile", "fast", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    assert seen["config"] == profile_config("fast")
    result = CliRunner().invoke(main, ["reproduce", "--full", "--profile", "fast", "--out", str(out)])
    assert result.exit_code == 2 and "--full is --profile paper" in result.output


def test_profiles_are_the_documented_ones():
    assert PROFILES == ("quick", "fast", "paper")
    from pathlib import Path

    fast_file = Path(__file__).resolve().parents[1] / "configs" / "fast.toml"
    assert load_config(fast_file) == profile_config("fast") == load_config(profile="fast")
    assert load_config() == profile_config("paper") == load_config(profile="paper")
    quick = load_config(profile="quick")
    assert (quick.data.self_count, quick.data.test_count, quick.test.trials) == (8, 4, 4)
    assert (quick.train.networks, quick.train.epochs, quick.train.learning_rate) == (10, 12_000, 0.01)
    from pvrnn.pipeline import default_config

    assert default_config() == quick and default_config(full=True) == profile_config("paper")
    with pytest.raises(Exception, match="expected one of quick, fast, paper"):
        load_config(profile="slow")


def test_trials_mismatch_suggests_the_fix():
    with pytest.raises(Exception, match=r"test\.trials=-1"):
        load_config(overrides=["test.trials=4", "data.test_count=2"])


def test_python_errors_name_python_arguments(tmp_path):
    """experiment.learn into a used directory says resume=True, not only the CLI's --resume."""
    from helpers import tiny_config
    from pvrnn import experiment
    from pvrnn.errors import CheckpointError

    config = tiny_config(networks=1, epochs=0)
    experiment.learn(config, tmp_path / "run", progress=False)
    with pytest.raises(CheckpointError, match=r"resume=True"):
        experiment.learn(config, tmp_path / "run", progress=False)
    with pytest.raises(CheckpointError, match=r"Leave out resume=True"):
        experiment.learn(config, tmp_path / "elsewhere", resume=True, progress=False)
