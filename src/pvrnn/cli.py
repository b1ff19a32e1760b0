"""The ``pvrnn`` command: a thin layer over [`pvrnn.experiment`][pvrnn.experiment],
[`pvrnn.pipeline`][pvrnn.pipeline] and friends.

``data synth``, ``train``, ``test`` and ``reproduce`` take ``--config FILE`` (TOML or
JSON) and repeated ``--set KEY=VALUE`` overrides (e.g. ``--set model.association.z_units=5``);
``sweep`` takes ``--set`` (its settings come from the sweep file); ``forward``,
``analyze`` and ``report`` work from what a checkpoint or run directory records. The
library reports its stages through `logging` (logger ``pvrnn``); the commands
print those lines to stderr unless ``--quiet``.
"""

from __future__ import annotations

import _thread
import functools
import logging
import os
import signal
import sys
import threading
from pathlib import Path

import click

from .analysis import FORMULAS
from .config import PROFILES, DataConfig, ExperimentConfig, load_config
from .data import SequenceSet
from .errors import ConfigError, Interrupted, OutputError, PvrnnError, os_error_line
from .learning import PASS_MODES
from .parallel import use_threads

__all__ = ["main"]


class _SignalExit(SystemExit):
    """The end of a command stopped by a signal: exit status 128 + its number (130 for Ctrl-C)."""


def _stop_at_once(signum, frame) -> None:
    """A second signal while an interrupted command settles: end the process now (every write is atomic)."""
    os._exit(128 + signum)


def _settle_device_work() -> None:
    """Wait until the device work an interrupted command dispatched has finished.

    JAX dispatches asynchronously: a Ctrl-C lands in Python while XLA still runs
    computations on its threads, and tearing the interpreter down under them crashed
    the process (a segmentation fault instead of exit status 130). Waiting on every
    live array lets those computations end first; a second Ctrl-C meanwhile ends the
    process at once.
    """
    jax = sys.modules.get("jax")
    if jax is None:  # nothing was ever dispatched
        return
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, _stop_at_once) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        for array in jax.live_arrays():
            try:
                array.block_until_ready()
            except Exception:  # noqa: BLE001 - a deleted or failed buffer has nothing left to wait for
                pass
    finally:  # a caller in the same process (a test, a notebook) keeps its own handlers
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _friendly(fn):
    """Turn the project's own errors and OS errors into one clear line and exit status 1.

    A learning run stopped by SIGINT/SIGTERM/SIGHUP (after writing its checkpoint)
    exits with 128 + the signal's number (130 for Ctrl-C, 143 for SIGTERM, 129 for
    SIGHUP); any other command stopped by Ctrl-C exits with 130 once the device work
    in flight has finished.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Interrupted as err:
            _settle_device_work()
            click.echo(str(err), err=True)
            raise _SignalExit(128 + err.signum) from None
        except PvrnnError as err:  # every error pvrnn raises on purpose (pvrnn.errors)
            raise click.ClickException(str(err)) from None
        except OSError as err:
            raise click.ClickException(os_error_line(err)) from None
        except KeyboardInterrupt:
            _settle_device_work()
            click.echo("interrupted; files written so far are complete (every write is atomic)", err=True)
            raise _SignalExit(130) from None

    return wrapper


#: Where `_Commands.make_context` keeps the arguments of the command line (``ctx.meta``).
_GIVEN_ARGUMENTS = "pvrnn.given_arguments"


class _Commands(click.Group):
    """The ``pvrnn`` group; run as a program, a command stopped by a signal ends without interpreter teardown.

    Its locks are released and its temporaries removed by then (the stack has
    unwound), and the device work has finished (`_settle_device_work`);
    destroying XLA's runtime at interpreter exit can still crash while its threads
    wind down, so the process ends with ``os._exit`` after flushing its output.
    ``CliRunner`` (tests) calls `main`, not this, and sees an ordinary
    ``SystemExit``.
    """

    def make_context(self, info_name, args, parent=None, **extra):
        """The context, with the arguments it was given kept for `_command_line` (parsing consumes them)."""
        given = list(args)
        context = super().make_context(info_name, args, parent=parent, **extra)
        context.meta[_GIVEN_ARGUMENTS] = given
        return context

    def __call__(self, *args, **kwargs):
        previous_hook = sys.unraisablehook
        sys.unraisablehook = functools.partial(_interrupt_again, previous_hook)
        try:
            return self.main(*args, **kwargs)
        except _SignalExit as end:
            for stream in (sys.stdout, sys.stderr):
                try:
                    stream.flush()
                except (OSError, ValueError):  # a closed pipe: nothing more to say
                    pass
            os._exit(end.code if isinstance(end.code, int) else 1)
        finally:
            sys.unraisablehook = previous_hook


def _interrupt_again(previous_hook, unraisable) -> None:
    """``sys.unraisablehook`` while the program runs a command: a Ctrl-C dropped is delivered again.

    A Ctrl-C that arrives while Python runs a finalizer or a garbage-collector callback
    (JAX registers one) raises its KeyboardInterrupt there, where Python reports it as
    "Exception ignored" and goes on: the command would run to its end as if nothing had
    been pressed. So the interrupt is sent to the main thread again, shortly after, from
    another thread; by then the main thread runs ordinary code, where it stops the
    command (exit status 130). Anything else goes to the previous hook.
    """
    if issubclass(unraisable.exc_type, KeyboardInterrupt):
        again = threading.Timer(0.05, _thread.interrupt_main)
        again.daemon = True  # never what keeps the process alive
        again.start()
    else:
        previous_hook(unraisable)


def _no_link_loop(**options: str | None) -> None:
    """Refuse a path option (``data_dir="--data"`` style: option name -> value) that is a loop of symbolic links.

    ``Path.resolve`` raises RuntimeError on one before Python 3.13 and returns the
    path unchanged from 3.13 on, so the loop would surface deep inside whatever touches
    the path first; ``os.stat`` raises OSError ELOOP on every version.
    """
    import errno

    for option, value in options.items():
        if value is None:
            continue
        try:
            os.stat(value)
            Path(value).resolve()
        except (RuntimeError, OSError) as err:
            if isinstance(err, OSError) and err.errno != errno.ELOOP:
                continue  # any other problem is named where the path is used
            raise OutputError(
                f"--{option.replace('_', '-')} {value}: a loop of symbolic links (it leads back to itself); "
                "give a real directory"
            ) from None


def _run_dir_of(path: Path) -> Path | None:
    """The run directory a file lies in (``config.json`` or ``checkpoints/`` beside it), if any."""
    parent = Path(path).resolve().parent
    return parent if (parent / "config.json").is_file() or (parent / "checkpoints").is_dir() else None


def _writing_into_run(out: Path, command: str):
    """Hold the lock of the run directory ``out`` lies in (a no-op outside a run)."""
    import contextlib

    from .runlock import locked

    run = _run_dir_of(out)
    return locked(run, command) if run is not None else contextlib.nullcontext()


def _config(
    config_path: str | None,
    overrides: tuple[str, ...],
    base: ExperimentConfig | None = None,
    profile: str | None = None,
) -> ExperimentConfig:
    return load_config(config_path, overrides, base=base, profile=profile)


def _option_overrides(options: dict[str, object]) -> tuple[str, ...]:
    """``--set`` overrides for the command-line options that were given: {config key: value or None}."""
    return tuple(f"{key}={value}" for key, value in options.items() if value is not None)


class _EchoHandler(logging.Handler):
    """Prints log records to the stderr of the moment (click's, so that test runners capture it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            click.echo(self.format(record), err=True)
        except Exception:  # noqa: BLE001 - logging must never stop the command
            self.handleError(record)


#: The one handler the command line puts on the package's logger.
_ECHO_HANDLER = _EchoHandler()


def _stop_reporting() -> None:
    """Take the command line's handler off the package's logger and leave its level to the root's."""
    logger = logging.getLogger("pvrnn")
    logger.removeHandler(_ECHO_HANDLER)
    logger.setLevel(logging.NOTSET)


def _report_stages(quiet: bool) -> None:
    """Print the library's INFO lines (stages, what is skipped) to stderr, or only warnings with --quiet."""
    logging.getLogger("pvrnn").setLevel(logging.WARNING if quiet else logging.INFO)


config_option = click.option(
    "--config",
    "config_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML or JSON config file; the keys it leaves out keep the --profile's values (default: none).",
)
set_option = click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override one config value after --profile and --config, e.g. --set train.epochs=1000 (repeatable).",
)


def threads_option(default: str = "one per core this process may run on"):
    """``--threads``: the native kernels' thread count (pvrnn.parallel); ``default`` says what none gives."""
    return click.option(
        "--threads",
        type=click.IntRange(min=1),
        default=None,
        help=f"Threads the native kernels run the networks on; any count gives the same numbers (default: {default}).",
    )


def profile_option(default: str):
    """``--profile`` of a command whose config starts from the profile ``default``."""
    return click.option(
        "--profile",
        type=click.Choice(PROFILES),
        default=default,
        show_default=True,
        help="The scale the config starts from: quick (the embedded default: synthetic 8 + 8 sequences, "
        "10 networks × 12,000 epochs at 0.01), fast (configs/fast.toml: 20,000 epochs at 0.005) or "
        "paper (200,000 epochs at 0.001).",
    )


def _examples(*lines: str) -> str:
    """A command's help epilog: example invocations, kept on their own lines by click."""
    return "\b\nExamples:\n" + "\n".join(f"  {line}" for line in lines)


@click.group(
    cls=_Commands,
    context_settings={"help_option_names": ["-h", "--help"], "show_default": True},
    epilog=_examples(
        "pvrnn reproduce                                    # the embedded default, minutes",
        "pvrnn reproduce --profile fast --data ../shared/data/pvrnn_sa --out results/fast",
        "pvrnn COMMAND --help                               # each command's options",
    ),
)
@click.version_option(package_name="pvrnn")
def main() -> None:
    """PV-RNN and the sensory-attenuation experiment of Idei et al. (Sci. Rep. 2022)."""
    # warnings only, until a command that reports its stages asks for more (_report_stages);
    # undone when the command ends, so that a process calling main() keeps its own logging
    logger = logging.getLogger("pvrnn")
    if _ECHO_HANDLER not in logger.handlers:
        logger.addHandler(_ECHO_HANDLER)
    logger.setLevel(logging.WARNING)
    click.get_current_context().call_on_close(_stop_reporting)


# ---------------------------------------------------------------------- data


@main.group(epilog=_examples("pvrnn data synth data/synthetic", "pvrnn data synth --help"))
def data() -> None:
    """Data sets: write the synthetic default in the authors' layout."""


@data.command(
    "synth",
    epilog=_examples(
        "pvrnn data synth data/synthetic",
        "pvrnn data synth data/small --self-count 4 --length 100 --test-count 2",
        "pvrnn data synth data/other --set data.seed=3",
    ),
)
@click.argument("out", type=click.Path(file_okay=False))
@profile_option("paper")
@config_option
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override one data.* value, e.g. --set data.seed=3 (repeatable).",
)
@click.option(
    "--self-count",
    type=int,
    default=None,
    help="Self-produced sequences, as many externally produced (default: data.self_count of the config).",
)
@click.option("--length", type=int, default=None, help="Steps per sequence (default: data.length).")
@click.option("--test-count", type=int, default=None, help="Test object trajectories (default: data.test_count).")
@click.option("--seed", type=int, default=None, help="Seed of the synthetic data (default: data.seed).")
@_friendly
def data_synth(out: str, profile, config_path, overrides, self_count, length, test_count, seed) -> None:
    """Write synthetic sequences to OUT/training_targets and OUT/test_targets."""
    from .data import write_synthetic

    options = _option_overrides(
        {"data.self_count": self_count, "data.length": length, "data.test_count": test_count, "data.seed": seed}
    )
    cfg = _data_config(config_path, overrides + options, profile)
    train_files, test_files = write_synthetic(cfg, out)
    click.echo(
        f"wrote {len(train_files)} training sequences ({cfg.self_count} self-produced, then {cfg.self_count} "
        f"externally produced) and {len(test_files)} test trajectories of {cfg.length} steps to {out}"
    )


def _data_config(config_path: str | None, overrides: tuple[str, ...], profile: str = "paper") -> DataConfig:
    """The ``data`` section of a config file (checked whole) with ``data.*`` overrides.

    Only the data section is built from the overrides, so that the other sections'
    checks against it (e.g. ``test.length`` against ``data.length``) do not stop a
    command that writes data alone.
    """
    from .config import from_dict, parse_override, to_dict

    section = to_dict(_config(config_path, (), profile=profile).data)
    for text in overrides:
        parsed = parse_override(text)
        if set(parsed) != {"data"} or not isinstance(parsed["data"], dict):
            raise ConfigError(f"--set {text}: this command takes data.* keys only, e.g. --set data.seed=3")
        section.update(parsed["data"])
    return from_dict(DataConfig, section, "data")


# --------------------------------------------------------------------- learn


@main.command(
    epilog=_examples(
        "pvrnn train --out runs/a --networks 2 --epochs 1000",
        "pvrnn train --profile fast --data ../shared/data/pvrnn_sa --out runs/fast",
        "pvrnn train --out runs/a --epochs 2000 --resume        # continue to epoch 2,000",
    )
)
@profile_option("paper")
@config_option
@set_option
@click.option(
    "--data",
    "data_dir",
    type=click.Path(),
    default=None,
    help="Directory of target_*.txt files, or one with training_targets/ and test_targets/ (default: synthetic data).",
)
@click.option(
    "--self-count",
    type=int,
    default=None,
    help="Number of leading self-produced files (default: the authors' layout, first half).",
)
@click.option("--networks", type=int, default=None, help="Networks (seeds) learned at once (default: train.networks).")
@click.option("--epochs", type=int, default=None, help="Epochs of learning (default: train.epochs).")
@click.option("--seed", type=int, default=None, help="Seed of the first network (default: train.seed).")
@click.option("--out", "run_dir", type=click.Path(file_okay=False), required=True, help="Run directory.")
@click.option("--resume", is_flag=True, help="Continue from the newest checkpoint in --out (default: off).")
@threads_option()
@click.option("--quiet", is_flag=True, help="No progress bar (default: off).")
@_friendly
def train(
    profile, config_path, overrides, data_dir, self_count, networks, epochs, seed, run_dir, resume, threads, quiet
) -> None:
    """Learn an ensemble of networks (docs/model.md#learning), checkpointing into --out."""
    from .experiment import experiment_data, learn

    _no_link_loop(data=data_dir, out=run_dir)
    use_threads(threads)

    extra = {"data.self_count": self_count}
    if data_dir is not None:
        # stored absolute: the run's files must find the data from any working directory
        extra = {
            "data.source": _toml_str(str(Path(data_dir).resolve())),
            "data.self_count": self_count if self_count is not None else -1,
        }
    extra.update({"train.networks": networks, "train.epochs": epochs, "train.seed": seed})
    config = _config(config_path, overrides + _option_overrides(extra), profile=profile)
    if config.data.source != "synthetic":
        from .data import resolve_data_dirs

        data_dirs = {Path(config.data.source).resolve(), resolve_data_dirs(config.data.source)[0].resolve()}
        if Path(run_dir).resolve() in data_dirs:
            raise click.ClickException(
                f"--out {run_dir}: is the data directory; the run's files would mix with "
                "the data, choose another directory"
            )
    # read once: the summary and learning share the sequences
    data_set, _ = experiment_data(config)
    click.echo(_data_summary(config, data_set), err=True)
    state = learn(config, run_dir, resume=resume, progress=not quiet, data=data_set)
    click.echo(
        f"learned {state.networks} network(s) to epoch {state.epoch}; checkpoints in {Path(run_dir) / 'checkpoints'}"
    )


def _data_summary(config: ExperimentConfig, data_set: SequenceSet) -> str:
    """One line on the training sequences: how many, where from, which are self-produced and why."""
    n_self = int(data_set.is_self.sum())
    how = (
        "the authors' layout: the first half"
        if config.data.source != "synthetic" and config.data.self_count == -1
        else f"data.self_count = {n_self}"
    )
    names = list(data_set.names)
    which = f" ({names[0]} ... {names[n_self - 1]})" if n_self else ""
    return (
        f"data: {len(names)} sequences × {data_set.targets.shape[1]} steps from {data_set.source}; "
        f"self-produced: the first {n_self}{which} ({how}), then externally produced"
    )


def _toml_str(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'


# --------------------------------------------------------------------- import


@main.command(
    "import",
    epilog=_examples(
        "pvrnn import ../shared/data/pvrnn_sa/trained_model/model_00200000.pth "
        "../shared/data/pvrnn_sa/trained_model/generate_00200000.npy --out runs/published.npz",
    ),
)
@click.argument("model_pth", type=click.Path(dir_okay=False))
@click.argument("generate_npy", type=click.Path(dir_okay=False))
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Checkpoint file to write (.npz).")
@_friendly
def import_(model_pth, generate_npy, out) -> None:
    """Import the authors' trained network (needs the torch extra)."""
    from .files import refuse_overwriting
    from .importer import import_to_checkpoint

    refuse_overwriting(out, [model_pth, generate_npy])
    path = import_to_checkpoint(model_pth, generate_npy, out)
    click.echo(f"imported {model_pth} into {path}")


# --------------------------------------------------------------------- forward


@main.command(
    epilog=_examples(
        "pvrnn forward runs/a --out runs/a/mean_pass.npz",
        "pvrnn forward runs/a --mode prior --seed 1 --out runs/a/prior_pass.npz",
    )
)
@click.argument("checkpoint", type=click.Path())
@click.option(
    "--mode",
    type=click.Choice(PASS_MODES),
    default=PASS_MODES[0],
    show_default=True,
    help="mean: noise-free; posterior or prior: latents sampled from it; prior_mean: the prior's means.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the sampled latents.")
@click.option(
    "--out",
    type=click.Path(dir_okay=False),
    required=True,
    help="Output .npz: arrays (N, T, S, ...) named by area as in the test results.",
)
@_friendly
def forward(checkpoint, mode, seed, out) -> None:
    """One pass over the training sequences: noise-free, or sampled from posterior or prior."""
    from .checkpoint import load_checkpoint
    from .files import ensure_writable, refuse_overwriting, save_arrays
    from .learning import ensemble_pass
    from .model import trajectory_arrays

    refuse_overwriting(out, [checkpoint])
    state, config, meta = load_checkpoint(checkpoint)
    ensure_writable(Path(out).parent, what=str(out))
    traj = ensemble_pass(state, config.model, mode, seed)
    with _writing_into_run(Path(out), "pvrnn forward"):
        save_arrays(
            out,
            trajectory_arrays(traj, config.model),
            {"checkpoint": str(checkpoint), "mode": mode, "seed": seed, "areas": [a.name for a in config.model.areas]},
        )
    click.echo(f"wrote the {mode} pass of {state.networks} network(s) to {out}")


# ----------------------------------------------------------------------- test


@main.command(
    epilog=_examples(
        "pvrnn test runs/a --out runs/a/test_results.npz",
        "pvrnn test runs/a --set test.executive_kl=every_step --out runs/a/every_step.npz",
        "pvrnn test runs/published.npz --objects ../shared/data/pvrnn_sa/test_targets --published-quirks "
        "--out runs/published_test.npz",
    )
)
@click.argument("checkpoint", type=click.Path())
@click.option(
    "--config",
    "config_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML or JSON config file; the keys it leaves out keep the checkpoint's values (default: none).",
)
@set_option
@click.option(
    "--objects",
    type=click.Path(file_okay=False),
    default=None,
    help="Directory of test target_*.txt files (object = last two columns) (default: the checkpoint's data).",
)
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Results file (.npz).")
@click.option(
    "--published-quirks", is_flag=True, help="Reproduce the published code's test-phase quirks (default: off)."
)
@threads_option()
@click.option("--quiet", is_flag=True, help="No progress bar (default: off).")
@_friendly
def test(checkpoint, config_path, overrides, objects, out, published_quirks, threads, quiet) -> None:
    """Closed-loop test phase (docs/model.md#test-phase) of every network of CHECKPOINT (file or run directory)."""
    from .checkpoint import load_checkpoint
    from .data import load_test_objects
    from .experiment import test_columns, test_phase
    from .files import ensure_writable, refuse_overwriting
    from .results import estimated_bytes

    _no_link_loop(objects=objects, out=out)
    use_threads(threads)
    refuse_overwriting(out, [checkpoint] + ([objects] if objects else []))
    # read once: the checkpoint's config is the base of the overrides, its size that
    # of the results, and test_phase runs the networks it holds
    loaded = load_checkpoint(checkpoint)
    state, saved, _ = loaded
    extra: tuple[str, ...] = ("test.published_quirks=true",) if published_quirks else ()
    if objects is not None:  # the given trajectories replace the data's: checks such as test.length's are against them
        extra += (f"data.test_source={_toml_str(str(Path(objects).resolve()))}",)
    config = _config(config_path, overrides + extra, base=saved) if (config_path or overrides or extra) else saved
    obj = None
    if objects is not None:
        obj = load_test_objects(objects, config.model.sensory_dim, test_columns(config))
    trials = len(obj) if obj is not None else (config.test.trials if config.test.trials > 0 else config.data.test_count)
    ensure_writable(Path(out).parent, estimated_bytes(config, state.networks, trials), str(out))
    with _writing_into_run(Path(out), "pvrnn test"):
        results, config, meta = test_phase(checkpoint, config, obj, out, progress=not quiet, loaded=loaded)
    n, _, k = results.records.free_energy.shape[:3]
    click.echo(f"ran {n}×{k} trials of {config.test.length} steps; results in {out}")


# -------------------------------------------------------------- analysis etc.


@main.command(
    epilog=_examples(
        "pvrnn analyze results/reproduce",
        "pvrnn analyze results/reproduce --formula published",
    )
)
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option(
    "--formula",
    type=click.Choice(FORMULAS),
    default=FORMULAS[0],
    show_default=True,
    help="The metrics as the paper writes them, or as the published code computes them (docs/semantics.md).",
)
@_friendly
def analyze(run_dir, formula) -> None:
    """Metrics and paired t-tests of a run directory (learning history and test results)."""
    from .report import analyze_run

    summary = analyze_run(run_dir, formula=formula)
    click.echo(summary.to_markdown())


@main.command(
    epilog=_examples(
        "pvrnn report results/reproduce",
        "pvrnn report results/fast --export docs/results/fast-mine --command 'pvrnn reproduce --profile fast'",
    )
)
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option(
    "--export",
    "export_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Also copy report.md, summary.json and the PNG figures here, e.g. docs/results/NAME (default: no copy).",
)
@click.option(
    "--command",
    "run_command",
    default="",
    help="With --export: the command that made the run, for its README (default: none).",
)
@_friendly
def report(run_dir, export_dir, run_command) -> None:
    """Figures and the HTML/Markdown report of a run directory."""
    from .files import ensure_writable
    from .report import write_report
    from .runlock import locked

    if not Path(run_dir).is_dir():
        raise click.ClickException(f"{run_dir}: no such run directory")
    if export_dir is not None and Path(run_dir).resolve() in (
        Path(export_dir).resolve(),
        *Path(export_dir).resolve().parents,
    ):
        # the export is a trimmed copy (no animation, links for a docs page): it would replace the run's own report
        raise OutputError(
            f"--export {export_dir}: lies in the run directory {run_dir}, whose report it would replace; "
            "export into another directory (e.g. docs/results/NAME)"
        )
    with locked(run_dir, "pvrnn report"):
        ensure_writable(Path(run_dir) / "figures", 8 << 20, "the figures")
        html = write_report(run_dir)
    click.echo(f"report: {html}")
    if export_dir is not None:
        from .report import export_report

        click.echo(f"exported: {export_report(run_dir, export_dir, run_command)}")


@main.command(
    epilog=_examples(
        "pvrnn reproduce                                    # the quick profile on synthetic data",
        "pvrnn reproduce --networks 2 --epochs 2000 --out results/small",
        "pvrnn reproduce --profile fast --data ../shared/data/pvrnn_sa --out results/fast",
    )
)
@profile_option("quick")
@config_option
@set_option
@click.option("--full", is_flag=True, help="The same as --profile paper (default: off).")
@click.option(
    "--data",
    "data_dir",
    type=click.Path(),
    default=None,
    help="Use recordings (a directory with training_targets/ and test_targets/) (default: synthetic data).",
)
@click.option("--networks", type=int, default=None, help="Networks (seeds) learned at once (default: train.networks).")
@click.option("--epochs", type=int, default=None, help="Epochs of learning (default: train.epochs).")
@click.option(
    "--out",
    "run_dir",
    type=click.Path(file_okay=False),
    default="results/reproduce",
    show_default=True,
    help="Run directory.",
)
@threads_option()
@click.option("--quiet", is_flag=True, help="No stage lines, no progress bars (default: off).")
@_friendly
def reproduce(profile, config_path, overrides, full, data_dir, networks, epochs, run_dir, threads, quiet) -> None:
    """data → learning → test → analysis → report, each stage resumable."""
    from .pipeline import default_config
    from .pipeline import reproduce as run
    from .runlock import locked

    _no_link_loop(data=data_dir, out=run_dir)
    use_threads(threads)

    _report_stages(quiet)
    if full and profile not in ("quick", "paper"):
        raise click.UsageError(f"--full is --profile paper; leave out one of --full and --profile {profile}")
    base = default_config(data_dir=data_dir, profile="paper" if full else profile)
    extra = _option_overrides({"train.networks": networks, "train.epochs": epochs})
    config = _config(config_path, overrides + extra, base=base)
    with locked(run_dir, "pvrnn reproduce"):
        from .files import ensure_writable

        ensure_writable(Path(run_dir), 8 << 20, "the run")
        html = run(config, run_dir, progress=not quiet, command=_command_line())
    click.echo(f"done; report: {html}")


def _command_line() -> str:
    """The command line being run, as a shell would take it (for the run's provenance).

    The arguments ``pvrnn`` was given, whether from the shell or from Python
    (``main([...])``, click's test runner): not ``sys.argv``, which in a notebook or a
    test runner is that program's own.
    """
    import shlex

    given = click.get_current_context().meta.get(_GIVEN_ARGUMENTS, sys.argv[1:])
    return shlex.join(["pvrnn", *given])


# --------------------------------------------------------------------- sweeps


@main.command(
    epilog=_examples(
        "pvrnn sweep configs/sweeps/s4.toml --out results/s4",
        "pvrnn sweep configs/sweeps/s4.toml --local --only baseline --set train.epochs=2000",
        "pvrnn sweep configs/sweeps/all.toml --data ../shared/data/pvrnn_sa",
    )
)
@click.argument("sweep_file", type=click.Path(dir_okay=False))
@set_option
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Sweep directory, one run directory per setting in it (default: results/<sweep file's name>).",
)
@click.option(
    "--address",
    default=None,
    metavar="ADDR",
    help="Join a Ray cluster: 'auto' (this machine is a node) or 'ray://HOST:10001'. "
    "Default: a local Ray sized to this machine.",
)
@click.option(
    "--local", is_flag=True, help="Run the settings one after another in this process, without Ray (default: off)."
)
@click.option(
    "--full",
    is_flag=True,
    help="The paper's scale (10 networks × 200,000 epochs at learning rate 0.001): "
    "the base's profile (e.g. configs/fast.toml) is left out (default: the sweep file's base).",
)
@click.option(
    "--profile",
    type=click.Choice(PROFILES),
    default=None,
    help="Start every setting from this named profile instead of the sweep file's base.profile "
    "(default: the sweep file's base).",
)
@click.option(
    "--data",
    "data_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Directory of recordings for every setting, replacing the sweep file's base.data (default: base.data).",
)
@click.option("--only", multiple=True, metavar="NAME", help="Run only this setting (repeatable; default: all).")
@click.option(
    "--cpus-per-setting",
    type=float,
    default=1.0,
    show_default=True,
    help="CPUs each Ray task declares: how many settings share a node, and (rounded down) "
    "the native kernels' threads of each.",
)
@click.option(
    "--gpus-per-setting",
    type=float,
    default=None,
    help="GPUs each Ray task declares (default: 1 when the cluster has GPUs, else 0).",
)
@threads_option("one per core with --local, the declared CPUs on Ray")
@click.option("--no-animation", is_flag=True, help="Leave out each setting's video_s1.gif (default: off).")
@_friendly
def sweep(
    sweep_file,
    overrides,
    out_dir,
    address,
    local,
    full,
    profile,
    data_dir,
    only,
    cpus_per_setting,
    gpus_per_setting,
    threads,
    no_animation,
) -> None:
    """Run the settings of SWEEP_FILE, each a complete `pvrnn reproduce` run, on Ray or --local.

    Settings finished earlier with the same config are skipped; a setting stopped
    mid-learning continues from its checkpoint. Exit status 1 if any setting failed.
    """
    from . import sweep as sw

    if local and address:
        raise click.UsageError("--local runs without Ray; leave out --address")
    _no_link_loop(data=data_dir, out=out_dir)
    spec = sw.load_sweep(sweep_file, full=full, data=data_dir, profile=profile)
    out = Path(out_dir) if out_dir else Path("results") / Path(sweep_file).stem
    options = sw.SweepOptions(
        cli=sw.parse_sets(overrides),
        local=local,
        address=address,
        cpus_per_setting=cpus_per_setting,
        gpus_per_setting=gpus_per_setting,
        threads=threads,
        only=only,
        animation=not no_animation,
        echo=lambda m: click.echo(m, err=True),
    )
    try:
        outcome = sw.run_sweep(spec, out, options)
    except ConnectionError as err:
        raise click.ClickException(str(err)) from None
    click.echo(sw.sweep_summary(outcome))
    if not outcome.ok:
        sys.exit(1)


@main.command(
    "sweep-report",
    epilog=_examples("pvrnn sweep-report results/s4", "pvrnn sweep-report docs/results/supplement"),
)
@click.argument("out_dir", type=click.Path(file_okay=False, exists=True))
@_friendly
def sweep_report(out_dir) -> None:
    """Redraw the figures and report of a sweep directory (also while it runs)."""
    from .sweep import write_sweep_report

    click.echo(f"sweep report: {write_sweep_report(out_dir)}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
