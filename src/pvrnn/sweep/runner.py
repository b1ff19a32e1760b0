"""Running a sweep: every setting not finished yet into ``OUT/<name>/``, then the sweep report.

One driver per sweep directory: the driver holds ``OUT``'s lock
([`pvrnn.runlock`][pvrnn.runlock]) while it runs, so a second ``pvrnn sweep`` into the same
``OUT`` stops at once with one line. SIGINT and SIGTERM stop the driver promptly:
the setting that runs is recorded as ``interrupted`` (learning first finishes its
chunk and writes a checkpoint; a second signal stops at once), no further setting
starts, and the command exits with 128 + the signal's number. A rerun continues.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import ConfigError, config_to_json
from ..errors import Interrupted
from .configs import config_digest, plan
from .names import check_inside
from .progress import Progress, duration
from .spec import SweepSpec
from .state import STATE_FILE, SweepState, spec_record
from .task import one_line, run_setting

__all__ = ["SweepOptions", "SweepOutcome", "run_sweep", "sweep_summary"]


@dataclass(frozen=True)
class SweepOptions:
    """How a sweep runs.

    Attributes:
      cli: ``--set`` pairs for every setting ([`pvrnn.sweep.parse_sets`][pvrnn.sweep.spec.parse_sets]).
      local: one setting after another in this process, without Ray.
      address: None starts a local Ray sized to this machine (or uses the Ray this
        process has already started); ``"auto"`` or ``"ray://host:port"`` joins a cluster.
      cpus_per_setting, gpus_per_setting: resources each Ray task declares; None
        for GPUs means one per setting when the cluster has GPUs, else none.
      threads: the native kernels' threads per setting; None gives ``--local`` one per
        core and a Ray task as many as the CPUs it declares (rounded down, at least 1).
      only: run just these settings (the report still shows all finished ones).
      animation: write each setting's ``video_s1.gif``.
      poll_seconds, line_every: how often the Ray runner looks, and prints a line at least.
      echo: where the progress lines go.
    """

    cli: tuple[tuple[str, Any], ...] = ()
    local: bool = False
    address: str | None = None
    cpus_per_setting: float = 1.0
    gpus_per_setting: float | None = None
    threads: int | None = None
    only: tuple[str, ...] = ()
    animation: bool = True
    poll_seconds: float = 5.0
    line_every: float = 60.0
    echo: Callable[[str], None] = print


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


class _Stop(KeyboardInterrupt):
    """SIGINT or SIGTERM reached the sweep driver (a KeyboardInterrupt, so that no
    ``except Exception`` on the way swallows it)."""

    def __init__(self, signum: int):
        super().__init__(f"signal {signum}")
        self.signum = signum


@contextlib.contextmanager
def _signals_stop() -> Iterator[None]:
    """SIGINT and SIGTERM raise `_Stop` in the driver (main thread only). Learning
    installs its own handler while it runs and restores this one afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise _Stop(signum)

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _stopped(signum: int, out: Path) -> Interrupted:
    return Interrupted(
        f"sweep stopped by {signal.Signals(signum).name}; a setting that was running is marked interrupted "
        f"in {out / STATE_FILE}, none further started; run the same command again to continue",
        signum,
    )


def run_sweep(spec: SweepSpec, out: str | Path, options: SweepOptions = SweepOptions()) -> SweepOutcome:
    """Run every setting of ``spec`` not finished yet into ``out/<name>/``, then the sweep report.

    Every config is built and checked, and Ray reached, before anything is written.

    Args:
      spec: the sweep ([`load_sweep`][pvrnn.sweep.spec.load_sweep]).
      out: the sweep's output directory.
      options: how to run it ([`SweepOptions`][pvrnn.sweep.runner.SweepOptions]).
    Raises [`Interrupted`][pvrnn.errors.Interrupted] when stopped by SIGINT/SIGTERM.
    """
    chosen = plan(spec, options.cli, options.only)
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    check_inside(out, [s.name for s, _ in chosen])
    try:
        with _signals_stop():
            return _connected(spec, out, chosen, options)
    except _Stop as stop:
        raise _stopped(stop.signum, out) from None


def _connected(spec: SweepSpec, out: Path, chosen, options: SweepOptions) -> SweepOutcome:
    """Ray reached (unless ``--local``, or nothing is left to run), then the sweep."""
    from .on_ray import connect, import_ray

    ray = None if options.local else import_ray()
    earlier = SweepState.load(out) if (out / STATE_FILE).is_file() else None
    to_run = [s for s, c in chosen if earlier is None or not earlier.finished(s.name, config_digest(c), out / s.name)]
    # Ray is reached before anything is written (a cluster that cannot be reached leaves
    # no trace), and not at all when every setting is done already
    started_ray = connect(ray, options.address) if ray is not None and to_run else False
    try:
        from ..runlock import locked

        with locked(out, "pvrnn sweep"):  # one driver per sweep directory
            return _Driver(spec, out, chosen, options).run(ray)
    finally:
        if started_ray and ray is not None:
            ray.shutdown()


class _Driver:
    """One sweep run: the state file, progress, and each setting's result as it comes."""

    def __init__(self, spec: SweepSpec, out: Path, chosen, options: SweepOptions):
        self.spec, self.out, self.chosen, self.options, self.echo = spec, out, chosen, options, options.echo
        self.state = SweepState.load(out)
        self.results: dict[str, dict] = {}
        self.todo: list = []

    def _prepare(self) -> list[str]:
        """Mark the settings to run as pending; returns those skipped (done earlier)."""
        self.state.doc.update(spec_record(self.spec, self.chosen))
        skipped = []
        for s, c in self.chosen:
            digest = config_digest(c)
            entry = self.state.settings.setdefault(s.name, {})
            entry.update(label=s.display, overrides=s.describe())
            if self.state.finished(s.name, digest, self.out / s.name):
                skipped.append(s.name)
                continue
            entry.update(digest=digest, status="pending", error="")
            self.todo.append((s, c))
        self.state.save()
        for n in skipped:
            self.echo(f"[sweep] {n}: done already with this config, skipped")
        return skipped

    def record(self, result: dict) -> None:
        """Store one setting's result, print it, and redraw the report after a setting done."""
        from .report import write_sweep_report

        name, status = result["name"], result["status"]
        self.results[name] = result
        self.state.settings[name].update(
            status=status,
            error=result.get("error", ""),
            seconds=result.get("seconds"),
            host=result.get("host", ""),
            finished=time.time(),
        )
        self.state.save()
        self.progress.status[name] = status
        if status == "failed":
            self.echo(f"[sweep] {name}: FAILED: {result['error']}")
        elif status == "interrupted":
            self.echo(f"[sweep] {name}: interrupted ({result['error']})")
        else:
            self.echo(
                f"[sweep] {name}: done in {duration(result.get('seconds', float('nan')))} on {result.get('host')}"
            )
        self.progress.show()
        if status == "done" and len(self.results) < len(self.todo):  # the report grows as settings finish
            try:
                write_sweep_report(self.out)
            except Exception as err:  # noqa: BLE001 - a report problem must not stop the sweep
                self.echo(f"[sweep] the sweep report could not be drawn yet: {one_line(err)}")

    def _run_local(self) -> None:
        """One setting after another; a stop ends the loop before the next one starts."""
        for i, (s, c) in enumerate(self.todo, 1):
            self.echo(f"[sweep] setting {i}/{len(self.todo)}: {s.name} ({s.describe()})")
            self.progress.status[s.name] = self.state.settings[s.name]["status"] = "running"
            self.state.save()
            result = run_setting(
                s.name,
                config_to_json(c),
                str(self.out / s.name),
                None,
                True,
                self.options.animation,
                self.options.threads,
            )
            self.record(result)
            if result["status"] == "interrupted":
                raise _Stop(result.get("signum", signal.SIGINT))

    def run(self, ray) -> SweepOutcome:
        """Run what is left, then write the sweep report."""
        from .on_ray import run_on_ray
        from .report import write_sweep_report

        skipped = self._prepare()
        self.progress = Progress(self.out, self.todo, len(skipped), self.echo)
        try:
            if self.todo and self.options.local:
                self._run_local()
            elif self.todo:
                todo = [(s, config_to_json(c)) for s, c in self.todo]
                run_on_ray(ray, self.out, todo, self.state, self.progress, self.record, self.options)
        finally:  # a stopped sweep leaves no setting marked running
            for name, entry in self.state.settings.items():
                if entry.get("status") == "running" and name not in self.results:
                    entry["status"] = "interrupted"
            self.state.save()
        failed = tuple(n for n, r in self.results.items() if r["status"] == "failed")
        return SweepOutcome(
            done=tuple(n for n, r in self.results.items() if r["status"] == "done"),
            failed=failed,
            skipped=tuple(skipped),
            report=write_sweep_report(self.out),
            errors={n: self.results[n]["error"] for n in failed},
        )


def sweep_summary(outcome: SweepOutcome) -> str:
    """One closing line: counts, the report, and which settings failed.

    Args:
      outcome: what [`run_sweep`][pvrnn.sweep.runner.run_sweep] returned.
    """
    text = (
        f"sweep: {len(outcome.done)} done, {len(outcome.skipped)} skipped (done earlier), "
        f"{len(outcome.failed)} failed; report: {outcome.report}"
    )
    if outcome.failed:
        text += "\nfailed: " + "; ".join(f"{n}: {e}" for n, e in outcome.errors.items())
    return text
