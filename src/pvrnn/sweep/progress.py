"""Progress of a sweep: counts and a learning-based ETA across settings, printed as plain lines.

Work is measured in network-epochs (``networks × epochs`` per setting; settings of
other sizes are not weighted further). The ETA divides the work left by the rate
seen since this sweep started, from the checkpoints as they land; the test phase
and report (a minute or so per setting) are not in it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

from ..config import ExperimentConfig
from .spec import Setting

__all__ = ["checkpoint_epoch", "duration", "Progress"]


def checkpoint_epoch(run_dir: Path) -> int:
    """Epoch of the newest checkpoint in a run directory (0 when none).

    Args:
      run_dir: the setting's run directory.
    """
    best = 0
    for f in (run_dir / "checkpoints").glob("epoch_*.npz"):
        try:
            best = max(best, int(f.stem.split("_")[1]))
        except (IndexError, ValueError):
            pass
    return best


def duration(seconds: float) -> str:
    """``42 s``, ``17 min``, ``2.5 h``; ``–`` when unknown.

    Args:
      seconds: the duration; NaN when unknown.
    """
    if not math.isfinite(seconds):
        return "–"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class Progress:
    """Counts and the ETA of the settings ``todo`` (see the module); `show` prints a line."""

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
        return min(checkpoint_epoch(self.out / name), self.epochs[name]) * self.networks[name]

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
        return f"[sweep {time.strftime('%H:%M:%S')}] {text} | elapsed {duration(elapsed)}, learning ETA {duration(eta)}"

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
        """Print the progress line when it says something new (elapsed time aside).

        Args:
          force: print even when nothing changed.
        """
        text = self.line()
        core = text.split("] ", 1)[1].split(" | elapsed")[0]
        if force or core != self.last_line:
            self.echo(text)
            self.last_line = core
