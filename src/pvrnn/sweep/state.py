"""``OUT/sweep.json``: the sweep's settings and each one's status, written by the driver only.

``settings[name]`` holds ``label``, ``overrides`` (text), ``digest`` (of its config),
``status`` (pending, running, done, failed, interrupted), ``error``, ``seconds``,
``host``, ``finished`` (Unix time). The file is written atomically
([`pvrnn.files.write_text`][pvrnn.files.write_text]); one that is not a JSON object of that shape — a
truncated file, ``[]``, bytes that are not UTF-8 — is refused with one line.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..config import ExperimentConfig
from ..errors import CheckpointError
from ..files import write_text
from .spec import Setting, SweepSpec

__all__ = ["STATE_FILE", "read_state", "SweepState", "spec_record"]

#: File of the sweep's state in ``OUT``.
STATE_FILE = "sweep.json"


def read_state(out: Path) -> dict:
    """The contents of ``out/sweep.json``, checked to be a sweep state
    ([`CheckpointError`][pvrnn.errors.CheckpointError] if not).

    Args:
      out: the sweep's output directory.
    """
    path = out / STATE_FILE
    if not path.is_file():
        raise CheckpointError(f"{out}: no {STATE_FILE}; not a sweep directory (run pvrnn sweep first)")
    advice = "move it away to start afresh (the run directories are kept and reused)"
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise CheckpointError(
            f"{path}: not a sweep state (byte {err.object[err.start]:#04x} at offset {err.start} "
            f"is not UTF-8); {advice}"
        ) from None
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: not a readable sweep state ({err}); {advice}") from None
    except OSError as err:
        raise CheckpointError(f"{path}: cannot read it ({err.strerror})") from None
    settings = doc.get("settings", {}) if isinstance(doc, dict) else None
    if not isinstance(settings, dict) or not all(isinstance(e, dict) for e in settings.values()):
        raise CheckpointError(
            f"{path}: not a sweep state (expected a JSON object with a table of settings, got "
            f"{type(doc).__name__ if not isinstance(doc, dict) else 'another settings entry'}); {advice}"
        )
    return doc


@dataclass
class SweepState:
    """The sweep state of ``OUT`` in memory; `save` writes it back."""

    path: Path
    doc: dict = field(default_factory=dict)

    @classmethod
    def load(cls, out: Path) -> SweepState:
        """The state of ``out`` (empty when there is none yet).

        Args:
          out: the sweep's output directory.
        """
        path = out / STATE_FILE
        return cls(path, read_state(out)) if path.is_file() else cls(path, {})

    @property
    def settings(self) -> dict[str, dict]:
        return self.doc.setdefault("settings", {})

    def save(self) -> None:
        self.doc["updated"] = time.time()
        write_text(self.path, json.dumps(self.doc, indent=2, sort_keys=True))

    def finished(self, name: str, digest: str, run_dir: Path) -> bool:
        """Done earlier with this very config, and its report still there.

        Args:
          name: the setting's name.
          digest: its config's digest ([`config_digest`][pvrnn.sweep.configs.config_digest]).
          run_dir: its run directory (the report must be there).
        """
        entry = self.settings.get(name, {})
        return entry.get("status") == "done" and entry.get("digest") == digest and (run_dir / "report.html").is_file()


def spec_record(spec: SweepSpec, chosen: list[tuple[Setting, ExperimentConfig]]) -> dict:
    """What ``sweep.json`` keeps of the sweep file, so that the report needs nothing else.

    Args:
      spec: the sweep.
      chosen: the settings run, each with its config.
    """
    return {
        "sweep_file": str(spec.path),
        "title": spec.title,
        "description": spec.description,
        "figures": [dataclasses.asdict(f) for f in spec.figures],
        "findings": [dataclasses.asdict(f) for f in spec.findings],
        "order": [s.name for s in spec.settings],
        "selected": [s.name for s, _ in chosen],
    }
