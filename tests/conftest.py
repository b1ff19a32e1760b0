from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from pvrnn.config import AreaConfig, DataConfig, ExperimentConfig, ModelConfig, TestConfig, TrainConfig

#: The authors' recordings and trained network, beside the repository (never copied in).
PUBLISHED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pvrnn_sa"


@pytest.fixture(scope="session")
def published() -> Path:
    if not (PUBLISHED / "training_targets").is_dir():
        pytest.skip(f"published data not found at {PUBLISHED}")
    return PUBLISHED


def tiny_model(**kw) -> ModelConfig:
    base = ModelConfig(
        executive_z_units=1,
        association=AreaConfig("association", d_units=5, z_units=2),
        sensory=(AreaConfig("proprioception", d_units=4, z_units=1, dim=3),
                 AreaConfig("exteroception", d_units=3, z_units=1, dim=2)),
    )
    return dataclasses.replace(base, **kw)


def tiny_config(networks: int = 2, epochs: int = 20, **train) -> ExperimentConfig:
    return ExperimentConfig(
        model=tiny_model(),
        data=DataConfig(self_count=4, length=20, test_count=2),
        train=TrainConfig(networks=networks, epochs=epochs, checkpoint_every=10, chunk=5, **train),
        test=TestConfig(length=20, switch_step=10, window=4, iterations=5),
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
