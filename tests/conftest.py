"""Fixtures shared by the tests; plain helper functions live in helpers.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helpers import PUBLISHED


@pytest.fixture(scope="session")
def published() -> Path:
    if not (PUBLISHED / "training_targets").is_dir():
        pytest.skip(f"published data not found at {PUBLISHED}")
    return PUBLISHED


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
