"""What a sweep reads of one setting's run directory: its learning history, per sensory area.

Everything is read from the run directory's ``config.json`` and ``history.npz``
([`pvrnn.history.load_history`][pvrnn.history.load_history]), so the sweep report can be redrawn at any time.
The per-network measures (``MEASURES``) are those of the supplementary figures
(Idei et al. 2022, Fig. S4–S9), on the training data at the last recorded epoch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import analysis
from ..config import config_from_json
from ..errors import CheckpointError

__all__ = ["SettingData", "setting_data", "MEASURES", "measure"]


@dataclass(frozen=True)
class SettingData:
    """The learning measures of one setting.

    Attributes:
      epochs: (R,) recorded epochs.
      seeds: (N,) the networks' seeds (``train.seed`` + 0 .. N−1): networks of two
        settings with the same seeds pair up.
      areas: the sensory areas' names, in the config's order.
      response, sigma: posterior response / prior sigma on the training data per
        sensory area and context, ``{area: {"self"|"external": (R, N)}}``.
      prediction_error, free_energy: per sequence, mean over all sequences, (R, N).
    """

    epochs: np.ndarray
    seeds: tuple[int, ...]
    areas: tuple[str, ...]
    response: dict[str, dict[str, np.ndarray]]
    sigma: dict[str, dict[str, np.ndarray]]
    prediction_error: np.ndarray
    free_energy: np.ndarray

    def sensory_mean(self, measure: str) -> dict[str, np.ndarray]:
        """``"response"`` or ``"sigma"`` averaged over the sensory areas: {context: (R, N)}.

        Args:
          measure: ``"response"`` or ``"sigma"``.
        """
        per = getattr(self, measure)
        return {c: np.mean([per[a][c] for a in self.areas], axis=0) for c in ("self", "external")}

    @property
    def attenuation(self) -> np.ndarray:
        """(N,) attenuation level at the last epoch: sensory posterior response external − self."""
        r = self.sensory_mean("response")
        return analysis.attenuation_level(r["self"][-1], r["external"][-1])


def setting_data(run_dir: Path) -> SettingData | None:
    """The learning measures of one run directory, or None without a learning history.

    Args:
      run_dir: the setting's run directory.
    """
    from ..history import load_history

    if not (run_dir / "history.npz").is_file() or not (run_dir / "config.json").is_file():
        return None
    try:
        text = (run_dir / "config.json").read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{run_dir / 'config.json'}: cannot read it ({err})") from None
    config = config_from_json(text, run_dir / "config.json")
    history, _ = load_history(run_dir / "history.npz")
    v, is_self = history.values, history.is_self
    areas = tuple(s.name for s in config.model.sensory)

    def by_area(measure: str) -> dict[str, dict[str, np.ndarray]]:
        return {a: analysis.development_by_context(v[f"{measure}.{a}"], is_self) for a in areas}

    seeds = tuple(config.train.seed + i for i in range(np.asarray(v["free_energy"]).shape[1]))
    return SettingData(
        np.asarray(history.epochs),
        seeds,
        areas,
        by_area("posterior_response"),
        by_area("prior_sigma"),
        np.asarray(v["prediction_error"]).mean(-1),
        np.asarray(v["free_energy"]).mean(-1),
    )


def _context_difference(d: SettingData, measure: str) -> np.ndarray:
    m = d.sensory_mean(measure)
    return m["external"][-1] - m["self"][-1]


#: Per-network measures (N,) at the last recorded epoch, by name, with what they are.
MEASURES: dict[str, tuple[str, Callable[[SettingData], np.ndarray]]] = {
    "attenuation": ("attenuation level (sensory posterior response external − self)", lambda d: d.attenuation),
    "sigma_attenuation": (
        "sensory prior sigma external − self",
        lambda d: _context_difference(d, "sigma"),
    ),
    "response_self": ("sensory posterior response, self-produced", lambda d: d.sensory_mean("response")["self"][-1]),
    "response_external": (
        "sensory posterior response, externally produced",
        lambda d: d.sensory_mean("response")["external"][-1],
    ),
    "prediction_error": ("prediction error per training sequence", lambda d: d.prediction_error[-1]),
    "free_energy": ("free energy per training sequence", lambda d: d.free_energy[-1]),
}


def measure(data: SettingData, name: str) -> np.ndarray:
    """The per-network values (N,) of the measure ``name`` (a key of ``MEASURES``).

    Args:
      data: one setting's [`SettingData`][pvrnn.sweep.measures.SettingData].
      name: the measure (a key of ``MEASURES``).
    """
    return np.asarray(MEASURES[name][1](data), np.float64)
