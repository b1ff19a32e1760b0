"""The Ray runner: start or join Ray, one task per setting, follow them to the end.

Before ``ray.init`` the address is probed ([`check_ray_address`][pvrnn.sweep.on_ray.check_ray_address]): a TCP connect
and the HTTP/2 handshake every Ray server (the GCS, the Ray client server) speaks,
each within ``PROBE_SECONDS``. So a port where nothing listens, or where
something else does (a web server), fails within seconds with one line instead of
``ray.init`` waiting for a cluster that will not answer.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import MissingDependency
from ..files import write_text
from .progress import Progress
from .state import SweepState
from .task import TASK_FILE, TOKEN_FILE, one_line, run_setting

__all__ = ["PROBE_SECONDS", "import_ray", "check_ray_address", "connect", "run_on_ray", "task_threads"]

#: Seconds each step of the address probe (connect, handshake) may take.
PROBE_SECONDS = 10.0
# The HTTP/2 client preface and an empty SETTINGS frame; a gRPC server answers with
# a frame of its own, whose header's fourth byte is its type (4: SETTINGS).
_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
_NO_CLUSTER = "start one with 'ray start --head', or leave out --address for a local Ray"


def import_ray():
    """The ``ray`` module, or one line saying how to install it."""
    try:
        import ray
    except ImportError:
        raise MissingDependency(
            "Ray is not installed: pip install 'pvrnn[ray]', or run the settings one after another with --local"
        ) from None
    return ray


def _handshake(host: str, port: int, timeout: float) -> bytes:
    with socket.create_connection((host, port), timeout=timeout) as conn:
        conn.settimeout(timeout)
        conn.sendall(_PREFACE)
        head = b""
        deadline = time.monotonic() + timeout
        while len(head) < 9 and time.monotonic() < deadline:
            chunk = conn.recv(9 - len(head))
            if not chunk:
                break
            head += chunk
        return head


def check_ray_address(address: str, what: str, timeout: float = PROBE_SECONDS) -> None:
    """Raise `ConnectionError` (one line) unless a Ray server answers at ``HOST:PORT``.

    Args:
      address: ``HOST:PORT`` (or ``ray://HOST:PORT``).
      what: the option it came from, for the message (e.g. ``"--address"``).
      timeout: seconds to wait for the answer.
    """
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        head = _handshake(host or "127.0.0.1", int(port), timeout)
    except (OSError, ValueError):
        raise ConnectionError(f"{what}: no Ray cluster answers at {address} (stopped? {_NO_CLUSTER})") from None
    if len(head) < 9 or head[3] != 0x04:
        raise ConnectionError(
            f"{what}: {address} answers, but not as a Ray cluster does (within {timeout:g} s); "
            f"is it the right port? ({_NO_CLUSTER})"
        )


def _current_cluster() -> str | None:
    """The GCS address of the cluster ``ray start`` last started on this machine, if any."""
    path = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    try:
        return path.read_text().strip() or None
    except OSError:
        return None


def connect(ray, address: str | None) -> bool:
    """Start or join Ray unless this process has already; True when started here.

    Args:
      ray: the imported ``ray`` module.
      address: the cluster to join (``"auto"``, ``HOST:PORT`` or ``ray://HOST:PORT``); None starts a local one.
    """
    if ray.is_initialized():
        return False
    if address == "auto":  # ray.init would wait minutes for a cluster that has gone; look first
        current = os.environ.get("RAY_ADDRESS") or _current_cluster()
        if current is None:
            raise ConnectionError(f"--address auto: no Ray cluster runs on this machine; {_NO_CLUSTER}")
        check_ray_address(current, "--address auto")
    elif address is not None:
        check_ray_address(address, "--address")
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address is None:
        kwargs["num_cpus"] = os.cpu_count() or 1
    if address is not None and address.startswith("ray://"):
        kwargs.pop("include_dashboard")  # not a client option
    try:  # "local": a new instance even where a cluster runs (or a stale one is on record)
        ray.init(address=address or "local", **kwargs)
    except Exception as err:  # noqa: BLE001 - a cluster that cannot be reached: one line
        raise ConnectionError(f"Ray at {address or 'a new local instance'}: {one_line(err)}") from None
    return True


def _resources(ray, cpus: float, gpus: float | None, settings: int, echo: Callable[[str], None]) -> tuple:
    """The CPUs and GPUs each task declares, fitted to the cluster, and one line about it."""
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
        f"so up to {int(total // cpus) if cpus else settings} run at once"
    )
    return cpus, gpus


def task_threads(cpus: float) -> int:
    """The native kernels' thread count of a task that declares ``cpus`` CPUs: as many
    as it declares, rounded down, at least 1. More would make the settings that share
    a node run more threads than it has cores, each slowing the others.

    Args:
      cpus: the CPUs the task declares (``--cpus-per-setting``, fitted to the cluster).
    """
    return max(1, int(cpus))


def _mark_started(out: Path, names, token: str, state: SweepState, progress: Progress) -> None:
    """A task has started when its marker with this run's token appears (a token, not a
    time: the nodes' clocks may differ)."""
    for name in names:
        if progress.status[name] != "pending":
            continue
        marker = out / name / TASK_FILE
        try:
            info = json.loads(marker.read_text()) if marker.is_file() else {}
        except (OSError, ValueError):
            info = {}
        if isinstance(info, dict) and info.get("token") == token:
            progress.status[name] = "running"
            state.settings[name].update(status="running", host=info.get("host", ""))
            state.save()


def run_on_ray(ray, out: Path, todo, state: SweepState, progress: Progress, record, options) -> None:
    """Submit one task per setting (``todo``: (setting, config JSON) pairs) and follow
    them until every one has ended; ``options`` is the sweep's
    [`SweepOptions`][pvrnn.sweep.runner.SweepOptions]. A stop cancels the unfinished tasks.

    Args:
      ray: the imported ``ray`` module, connected.
      out: the sweep's output directory.
      todo: (setting, config JSON) pairs to run.
      state: the sweep's [`SweepState`][pvrnn.sweep.state.SweepState], updated as tasks start.
      progress: the progress line, shown as tasks end.
      record: called with each task's result dict as it ends.
      options: the sweep's [`SweepOptions`][pvrnn.sweep.runner.SweepOptions].
    """
    refs: dict = {}
    try:
        cpus, gpus = _resources(ray, options.cpus_per_setting, options.gpus_per_setting, len(todo), options.echo)
        token = uuid.uuid4().hex
        write_text(out / TOKEN_FILE, token)
        task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=1)(run_setting)
        threads = options.threads or task_threads(cpus)
        refs = {
            task.remote(s.name, c, str(out / s.name), token, False, options.animation, threads): s.name for s, c in todo
        }
        last_line = 0.0
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=options.poll_seconds)
            for ref in ready:
                name = refs.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as err:  # noqa: BLE001 - a worker died (killed, out of memory): one line
                    result = {"name": name, "status": "failed", "error": one_line(err), "seconds": float("nan")}
                record(result)
            _mark_started(out, refs.values(), token, state, progress)
            force = time.time() - last_line >= options.line_every
            progress.show(force=force)
            if force:
                last_line = time.time()
    finally:
        for ref in refs:  # stopped (Ctrl-C, SIGTERM): the unfinished tasks go too; a rerun resumes them
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already ended, or the cluster has gone
                pass
