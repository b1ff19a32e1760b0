"""Driving one network step by step (closed_loop.network_start + closed_loop.step)
repeats what run_trials does for that network."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import tiny_config
from pvrnn import closed_loop, experiment
from pvrnn.arm import ArmEnvironment
from pvrnn.config import ConfigError


def test_network_start_and_step_repeat_run_trials(tmp_path):
    config = tiny_config(networks=2, epochs=10)
    state = experiment.learn(config, tmp_path / "run", progress=False)
    data, objects = experiment.experiment_data(config)
    assert objects is not None
    env = ArmEnvironment.from_test_config(config.test, objects)
    together = closed_loop.run_trials(
        state.weights, state.biases, state.posterior, data.is_self, config.model, config.test, env, state.seeds
    )
    n, K = 1, objects.shape[0]
    net, loop = closed_loop.network_start(state, n, data.is_self, config.model, config.test, trials=K)
    # the helper picks network n, not the first: network 0 starts elsewhere
    _, first = closed_loop.network_start(state, 0, data.is_self, config.model, config.test, trials=K)
    assert not np.allclose(np.asarray(first.window[0][0]), np.asarray(loop.window[0][0]))
    env_state = env.reset(K)
    for _ in range(config.test.length):
        loop, env_state, _ = closed_loop.step(net, config.model, config.test, env, loop, env_state)
    for area, (a, b) in enumerate(zip(together.records.posterior_mu, loop.records.posterior_mu)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a[n]), atol=1e-4, err_msg=f"area {area}")
    free_energy = np.asarray(together.records.free_energy[n])
    np.testing.assert_allclose(np.asarray(loop.records.free_energy), free_energy, rtol=1e-4)
    with pytest.raises(ConfigError, match="networks 0 to 1"):
        closed_loop.network_start(state, 2, data.is_self, config.model, config.test, trials=K)
