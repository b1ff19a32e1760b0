"""One writer per run directory: an exclusive lock held while a command writes into it.

The lock is ``flock`` on ``RUN/.pvrnn.lock``, a file holding the holder's PID and
command. The kernel releases a flock when its process ends, however it ends, so a
lock left behind by a killed process is stale by construction: the next writer
takes it over (and says so). A second live writer gets one line naming the
holder's PID.

Locks are re-entrant within a process (``pvrnn reproduce`` locks the run and then
calls learning and the test phase, which lock it again): flock locks belong to an
open file, so a second ``open`` + ``flock`` in the same process would block itself.

The lock file is the one file pvrnn writes in place rather than through
[`pvrnn.files.atomic_write`][pvrnn.files.atomic_write]: the lock belongs to its inode, so a renamed-over
copy would be a second, unlocked file. Its PID line is only advice for messages;
a half-written one reads as "another process".
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

from .errors import OutputError, RunLocked, os_error_line

__all__ = ["LOCK_NAME", "acquire", "release", "locked", "holds"]

#: The lock file in a run directory.
LOCK_NAME = ".pvrnn.lock"

_guard = threading.Lock()
_held: dict[Path, list] = {}  # resolved run directory -> [fd, depth]


def _holder(path: Path) -> tuple[int | None, str]:
    try:
        text = path.read_text(errors="replace").split(maxsplit=1)
    except OSError:
        return None, ""
    if not text or not text[0].isdigit():
        return None, ""
    return int(text[0]), (text[1].strip() if len(text) > 1 else "")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, belongs to someone else
        return True
    return True


def _lock_file(path: Path, run_dir: Path) -> int:
    """An open descriptor of the lock file ``path``, exclusively flock-ed; ``run_dir`` names it in messages."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as err:
            raise OutputError(os_error_line(err, "cannot lock the run directory")) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            pid, what = _holder(path)
            who = f"process {pid}" + (f" ({what})" if what else "") if pid else "another process"
            raise RunLocked(
                f"{run_dir}: in use by {who}, which holds {path.name}; wait for it to "
                "finish or stop it, or choose another directory"
            ) from None
        except OSError as err:  # a file system without flock (some network mounts)
            os.close(fd)
            err.filename = str(path)
            raise OutputError(os_error_line(err, "cannot lock the run directory")) from None
        # A releasing holder unlinks the file while it holds the lock; if that
        # happened between our open and flock, we locked a deleted file: retry.
        try:
            st, now = os.fstat(fd), os.stat(path)
            current = (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino)
        except FileNotFoundError:
            current = False
        if current:
            return fd
        os.close(fd)


def _note_stale(path: Path) -> None:
    """Say so on stderr when the lock file just taken was left by a process that has ended."""
    stale, what = _holder(path)
    if stale is not None and stale != os.getpid() and not _alive(stale):
        print(
            f"note: {path} was left by process {stale}"
            + (f" ({what})" if what else "")
            + ", which has ended; taking the run directory over",
            file=sys.stderr,
        )


def acquire(run_dir: str | Path, command: str = "pvrnn") -> Path:
    """Lock ``run_dir`` (created if missing) for this process; returns the key for [`release`][pvrnn.runlock.release].

    Raises [`RunLocked`][pvrnn.errors.RunLocked] naming the holder's PID when another process holds it.

    Args:
      run_dir: the run directory to lock.
      command: what this process is doing (e.g. ``"pvrnn train"``), written to the lock
        file for another writer's message.
    """
    run_dir = Path(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(os_error_line(err, "cannot create the run directory")) from None
    key = run_dir.resolve()
    with _guard:
        if key in _held:
            _held[key][1] += 1
            return key
        path = key / LOCK_NAME
        fd = _lock_file(path, run_dir)
        _note_stale(path)
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {command}\n".encode())
        except OSError:
            pass  # a full disk: the lock holds without the PID note; the write checks report the disk
        _held[key] = [fd, 1]
        return key


def release(key: Path) -> None:
    """Undo one [`acquire`][pvrnn.runlock.acquire]; the last one removes the lock file and unlocks.

    Args:
      key: what [`acquire`][pvrnn.runlock.acquire] returned; a key not held does nothing.
    """
    with _guard:
        entry = _held.get(key)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] > 0:
            return
        del _held[key]
        try:
            (key / LOCK_NAME).unlink(missing_ok=True)  # while still locked: see acquire's retry
        except OSError:
            pass
        os.close(entry[0])


@contextlib.contextmanager
def locked(run_dir: str | Path, command: str = "pvrnn") -> Iterator[Path]:
    """``with locked(run_dir, "pvrnn train"):`` — hold the run directory's lock inside the block.

    Args:
      run_dir: the run directory to lock ([`acquire`][pvrnn.runlock.acquire]).
      command: what this process is doing, for another writer's message.
    """
    key = acquire(run_dir, command)
    try:
        yield key
    finally:
        release(key)


def holds(run_dir: str | Path) -> bool:
    """Whether this process holds ``run_dir``'s lock.

    Args:
      run_dir: the run directory asked about.
    """
    with _guard:
        return Path(run_dir).resolve() in _held
