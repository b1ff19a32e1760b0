"""pvrnn: PV-RNN and the sensory-attenuation experiment of Idei et al. (Sci. Rep. 2022).

The modules follow the paper: [`model`][pvrnn.model] (generative model),
[`free_energy`][pvrnn.free_energy], [`ensemble`][pvrnn.ensemble], [`learning`][pvrnn.learning],
[`history`][pvrnn.history], [`checkpoint`][pvrnn.checkpoint], [`arm`][pvrnn.arm],
[`environment`][pvrnn.environment], [`inference`][pvrnn.inference] (the network's side of the test
phase), [`closed_loop`][pvrnn.closed_loop] (network and environment), [`results`][pvrnn.results],
[`data`][pvrnn.data], [`analysis`][pvrnn.analysis],
[`figures`][pvrnn.figures], [`report`][pvrnn.report], [`experiment`][pvrnn.experiment],
[`pipeline`][pvrnn.pipeline], [`importer`][pvrnn.importer] (optional torch), [`files`][pvrnn.files].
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
