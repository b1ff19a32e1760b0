"""Shared helpers of the tests: tiny configs and the path of the authors' recordings.

Plain functions and constants, imported by test modules (``from helpers import
tiny_config``); the fixtures live in conftest.py.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path
from typing import Any

from pvrnn.config import AreaConfig, DataConfig, ExperimentConfig, ModelConfig, TestConfig, TrainConfig

#: In CI (``CI`` set) with a C++ compiler present the native kernel must build: tests that
#: need it fail there instead of skipping.
NATIVE_REQUIRED = bool(os.environ.get("CI")) and shutil.which(os.environ.get("CXX") or "g++") is not None

#: The authors' recordings and trained network, beside the repository (never copied in).
PUBLISHED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pvrnn_sa"


def tiny_model(**overrides: Any) -> ModelConfig:
    """A small hierarchy (executive z=1; association d=5, z=2; proprioception d=4, z=1,
    3 dims; exteroception d=3, z=1, 2 dims) with ``overrides`` of ModelConfig fields."""
    base = ModelConfig(
        executive_z_units=1,
        association=AreaConfig("association", d_units=5, z_units=2),
        sensory=(
            AreaConfig("proprioception", d_units=4, z_units=1, dim=3),
            AreaConfig("exteroception", d_units=3, z_units=1, dim=2),
        ),
    )
    return dataclasses.replace(base, **overrides)


def tiny_config(networks: int = 2, epochs: int = 20, **train: Any) -> ExperimentConfig:
    """:func:`tiny_model` on 4 + 4 synthetic sequences of 20 steps (2 test objects),
    ``networks`` × ``epochs`` of learning (checkpoints every 10, chunks of 5; ``train``
    overrides other TrainConfig fields) and a 20-step test phase switching at step 10."""
    return ExperimentConfig(
        model=tiny_model(),
        data=DataConfig(self_count=4, length=20, test_count=2),
        train=TrainConfig(networks=networks, epochs=epochs, checkpoint_every=10, chunk=5, **train),
        test=TestConfig(length=20, switch_step=10, window=4, iterations=5),
    )
