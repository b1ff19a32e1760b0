"""One setting run to its report: the task a Ray worker runs (or the ``--local`` loop calls).

The task holds the setting's run lock ([`pvrnn.runlock`][pvrnn.runlock]) for the whole setting —
data, learning, test phase and report — so that no other writer enters it between
stages. It never raises for the setting's own errors: it returns a result dict, so
that one failing setting does not stop the others; a stop by SIGINT/SIGTERM
([`Interrupted`][pvrnn.errors.Interrupted], raised by learning after its checkpoint) comes
back as ``interrupted``, not ``failed``, for the driver to stop the sweep.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from ..config import config_from_json
from ..errors import Interrupted
from ..files import write_text

__all__ = ["TASK_FILE", "TOKEN_FILE", "one_line", "run_setting"]

#: Marker a task writes into its run directory when it starts (host, pid, time, token,
#: the native kernels' thread count).
TASK_FILE = "sweep_task.json"
#: Token file in ``OUT``; a task reads it to check that it sees the same directory.
TOKEN_FILE = ".sweep-token"


def one_line(err: BaseException) -> str:
    """``Type: first line of the message`` (the error line stored in ``sweep.json``).

    Args:
      err: the error.
    """
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}".rstrip(": ")


def _check_token(run: Path, token: str, host: str) -> None:
    """The storage rule: ``OUT`` must be the same directory on every node."""
    seen = (run.parent / TOKEN_FILE).read_text().strip() if (run.parent / TOKEN_FILE).is_file() else None
    if seen != token:
        raise FileNotFoundError(
            f"{run.parent} is not the sweep's directory on host {host}; put --out on "
            "storage every node sees under the same path"
        )


def run_setting(
    name: str,
    config_json: str,
    run_dir: str,
    token: str | None = None,
    progress: bool = False,
    animation: bool = True,
    threads: int | None = None,
) -> dict:
    """Run one setting to its report in ``run_dir``.

    Args:
      name: the setting's name.
      config_json: its config as JSON.
      run_dir: its run directory.
      token: the sweep's token (in ``out``'s ``TOKEN_FILE``): checks that ``run_dir``'s parent is the
        sweep's directory on this node; None skips the check.
      progress: show progress bars.
      animation: also draw the trial's animation in the report.
      threads: the native kernels' thread count for this setting
        ([`pvrnn.parallel.set_threads`][pvrnn.parallel.set_threads]); None keeps the process's.
        A Ray task passes the CPUs it declares, so that settings sharing a node do not
        each run a thread per core.
    Returns ``{"name", "status": "done" | "failed" | "interrupted", "error": one line,
    "seconds", "host"}`` (and ``"signum"`` when interrupted).
    """
    from ..parallel import threads as threads_in_use
    from ..parallel import use_threads
    from ..pipeline import reproduce
    from ..runlock import locked

    host, t0 = socket.gethostname(), time.time()
    run = Path(run_dir)

    def result(status: str, error: str = "", **extra) -> dict:
        return {"name": name, "status": status, "error": error, "seconds": time.time() - t0, "host": host, **extra}

    try:
        if token is not None:
            _check_token(run, token, host)
        use_threads(threads)
        with locked(run, f"pvrnn sweep (setting {name})"):
            marker = {"host": host, "pid": os.getpid(), "started": t0, "token": token, "threads": threads_in_use()}
            write_text(run / TASK_FILE, json.dumps(marker))
            reproduce(config_from_json(config_json), run, progress=progress, animation=animation)
    except Interrupted as err:
        return result("interrupted", one_line(err), signum=err.signum)
    except Exception as err:  # noqa: BLE001 - reported as the setting's one-line error
        return result("failed", one_line(err))
    return result("done")
