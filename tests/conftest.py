"""Fixtures shared by the tests; plain helper functions live in helpers.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helpers import PUBLISHED


@pytest.fixture(scope="session", autouse=True)
def xla_compilation_cache(request: pytest.FixtureRequest) -> None:
    """One persistent XLA compilation cache for the suite, in pytest's cache directory.

    Many tests compile the same programs (a tiny network's learning, its test phase);
    with the cache a repeated compilation is a read, within a run of the suite and in
    the next one (CI's second suite, on Python 3.13 with the same jaxlib, reuses the
    first's). It caches XLA's compiled code only: every test still traces, and runs,
    its program. Measured on four test files (learning, inference, step by step, model)
    on the 2-core machine: 157 s without, 143 s with an empty cache, 75 s with a full one.
    ``--cache-clear`` empties it; ``-p no:cacheprovider`` runs without it.
    """
    cache = getattr(request.config, "cache", None)
    if cache is None:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", str(cache.mkdir("jax-compilation")))
    # every program, also those that compile in milliseconds: eager operations compile
    # hundreds of them, each a read from the cache in the next suite. Five test files
    # (model, inference, learning, window inference, environment), 2 workers: kept from
    # 0.3 s of compilation up, 179 s with an empty cache and 64 s with a full one (134
    # files, 7 MB); every program kept, 168 s and 51 s (886 files, 11 MB)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


@pytest.fixture(scope="session")
def published() -> Path:
    if not (PUBLISHED / "training_targets").is_dir():
        pytest.skip(f"published data not found at {PUBLISHED}")
    return PUBLISHED


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
