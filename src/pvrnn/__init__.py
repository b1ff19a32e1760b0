"""pvrnn: PV-RNN and the sensory-attenuation experiment of Idei et al. (Sci. Rep. 2022).

The modules follow the paper: :mod:`~pvrnn.model` (generative model),
:mod:`~pvrnn.free_energy`, :mod:`~pvrnn.ensemble`, :mod:`~pvrnn.learning`,
:mod:`~pvrnn.history`, :mod:`~pvrnn.checkpoint`, :mod:`~pvrnn.arm`,
:mod:`~pvrnn.environment`, :mod:`~pvrnn.inference` (the network's side of the test
phase), :mod:`~pvrnn.closed_loop` (network and environment), :mod:`~pvrnn.results`,
:mod:`~pvrnn.data`, :mod:`~pvrnn.analysis`,
:mod:`~pvrnn.figures`, :mod:`~pvrnn.report`, :mod:`~pvrnn.experiment`,
:mod:`~pvrnn.pipeline`, :mod:`~pvrnn.importer` (optional torch), :mod:`~pvrnn.files`.
"""

from importlib.metadata import PackageNotFoundError, version

from . import (
    analysis,
    arm,
    checkpoint,
    closed_loop,
    data,
    ensemble,
    environment,
    experiment,
    files,
    free_energy,
    history,
    inference,
    learning,
    model,
    results,
)
from .config import (
    AreaConfig,
    ConfigError,
    DataConfig,
    ExperimentConfig,
    ModelConfig,
    TestConfig,
    TrainConfig,
    load_config,
)

try:
    __version__ = version("pvrnn")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

__all__ = [
    "AreaConfig",
    "ConfigError",
    "DataConfig",
    "ExperimentConfig",
    "ModelConfig",
    "TestConfig",
    "TrainConfig",
    "load_config",
    "analysis",
    "arm",
    "checkpoint",
    "closed_loop",
    "data",
    "ensemble",
    "environment",
    "experiment",
    "files",
    "free_energy",
    "history",
    "inference",
    "learning",
    "model",
    "results",
    "__version__",
]
