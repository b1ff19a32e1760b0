"""The project's error types and the one-line description of operating-system errors.

Every error the project raises on purpose derives from [`PvrnnError`][pvrnn.errors.PvrnnError], so the
command line catches one thing and prints its message as one line. The subclasses
keep the built-in bases they always had (``ValueError`` for bad input,
``RuntimeError`` for a run that cannot go on, ``ImportError`` for a missing
optional package), so code written against those keeps
working. This module imports nothing from the package: every other module may
import it.
"""

from __future__ import annotations

import errno as _errno

__all__ = [
    "PvrnnError",
    "ConfigError",
    "FieldError",
    "DataError",
    "CheckpointError",
    "OutputError",
    "RunLocked",
    "TrainingDiverged",
    "Interrupted",
    "MissingDependency",
    "os_error_line",
]


class PvrnnError(Exception):
    """Base of every error pvrnn raises on purpose; the message is one self-contained line."""


class ConfigError(PvrnnError, ValueError):
    """A configuration value or file is invalid; the message names the field."""


def _dotted(prefix: str, name: str) -> str:
    """``("model", "sensory[1].dim")`` -> ``"model.sensory[1].dim"``; an empty prefix adds nothing."""
    if not prefix:
        return name
    return f"{prefix}{name}" if name.startswith("[") else f"{prefix}.{name}"


class FieldError(ConfigError):
    """A failed check of one config field, named relative to the dataclass that checked it.

    ``section`` is where that dataclass usually sits (``"test"``); a reader that
    knows the path the values came from (``"model.sensory[1]"``) names the field by
    that path instead (`at`).
    """

    def __init__(self, section: str, field_name: str, detail: str):
        super().__init__(f"{_dotted(section, field_name)}: {detail}")
        self.field_name = field_name
        self.detail = detail

    def at(self, where: str) -> FieldError:
        """The same failure, the field named below ``where``.

        Args:
          where: the dotted path of the dataclass whose field failed, e.g.
            ``"model.sensory[1]"``; it replaces ``section``.
        """
        return FieldError(where, self.field_name, self.detail)

    def __reduce__(self):
        # Unpickles (e.g. from a Ray worker) as the plain ConfigError it reads as.
        return ConfigError, (str(self),)


class DataError(PvrnnError, ValueError):
    """A data file or directory is invalid; the message names the file and line."""


class CheckpointError(PvrnnError, ValueError):
    """A checkpoint or result file is missing, corrupt or does not fit the config."""


class OutputError(PvrnnError, ValueError):
    """An output path is unusable: it would overwrite an input, or it cannot be written."""


class RunLocked(PvrnnError, RuntimeError):
    """Another live process writes into the same run directory."""


class TrainingDiverged(PvrnnError, RuntimeError):
    """The free energy, or any array of the learning state, became NaN or infinite."""


class Interrupted(PvrnnError, RuntimeError):
    """Learning stopped on SIGINT/SIGTERM after writing a checkpoint.

    ``signum`` is the signal received; the command line exits with 128 + signum
    (130 for Ctrl-C, 143 for SIGTERM), the shell convention for a process ended by
    a signal.
    """

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum


class MissingDependency(PvrnnError, ImportError):
    """An optional package a command needs is not installed; the message says what to install."""


def os_error_line(err: OSError, action: str = "") -> str:
    """One line for an OS error: what failed, on which path, and the system's reason.

    Example: ``cannot write runs/a/history.npz: No space left on device (ENOSPC)``.

    Args:
      err: the error; its ``filename`` (and ``filename2``, for a rename) name the path.
      action: what was attempted (e.g. ``"cannot write"``), put first; empty for none.
    """
    reason = err.strerror or str(err) or type(err).__name__
    code = _errno.errorcode.get(err.errno, "") if err.errno is not None else ""
    where = err.filename if err.filename is not None else ""
    if getattr(err, "filename2", None):
        where = f"{where} -> {err.filename2}"
    head = " ".join(p for p in (action, str(where)) if p)
    msg = f"{reason} ({code})" if code else reason
    return f"{head}: {msg}" if head else msg
