"""The environment interface and the arm as its built-in implementation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import tiny_config, tiny_model
from pvrnn import closed_loop as CL
from pvrnn.arm import PID, ArmEnvironment, ArmRecord, forward_kinematics, pid_track
from pvrnn.config import AreaConfig, ConfigError
from pvrnn.data import synthetic_sequences
from pvrnn.ensemble import init_learning
from pvrnn.environment import Environment, check_environment, sensation_vector
from pvrnn.results import load_results, save_results


@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_config(networks=2)
    train, objects = synthetic_sequences(cfg.data)
    return cfg, train, objects, init_learning(cfg, train.targets.shape[1], train.targets.shape[0])


def test_arm_is_an_environment_and_steps_like_the_pid(tiny):
    cfg, _, objects, _ = tiny
    env = ArmEnvironment.from_test_config(cfg.test, objects)
    assert isinstance(env, Environment) and env.action_area == "proprioception" and env.trials == 2
    state = env.reset(2)
    goal = jnp.array([[0.1, -0.2, 0.3], [0.5, 0.5, -0.5]])
    after, sensed, rec = env.step(state, goal, jnp.int32(cfg.test.switch_step))  # external context
    np.testing.assert_allclose(after.joints, pid_track(state.joints, goal, PID()), atol=1e-7)
    np.testing.assert_allclose(rec.hand, forward_kinematics(after.joints), atol=1e-6)
    np.testing.assert_array_equal(sensed["exteroception"], objects[:, cfg.test.switch_step])
    _, sensed_self, _ = env.step(state, goal, jnp.int32(0))  # self-produced: the hand
    np.testing.assert_allclose(sensed_self["exteroception"], rec.hand, atol=1e-6)


def test_sensation_vector_checks_areas_and_shapes():
    model = tiny_model()
    ok = {"proprioception": jnp.zeros((2, 3)), "exteroception": jnp.ones((2, 2))}
    np.testing.assert_array_equal(sensation_vector(model, ok), np.concatenate([np.zeros((2, 3)), np.ones((2, 2))], -1))
    with pytest.raises(ConfigError, match="missing \\['exteroception'\\]"):
        sensation_vector(model, {"proprioception": jnp.zeros((2, 3))})
    with pytest.raises(ConfigError, match="unknown \\['smell'\\]"):
        sensation_vector(model, {**ok, "smell": jnp.zeros((2, 1))})
    with pytest.raises(ConfigError, match="'exteroception' sensed shape \\(2, 3\\), expected \\(trials, 2\\)"):
        sensation_vector(model, {**ok, "exteroception": jnp.zeros((2, 3))})


def test_the_arm_alone_cannot_drive_a_model_with_another_sense(tiny):
    cfg, train, objects, _ = tiny
    model = dataclasses.replace(cfg.model, sensory=cfg.model.sensory + (AreaConfig("interoception", 3, 1, dim=1),))
    config = dataclasses.replace(cfg, model=model)
    state = init_learning(config, train.targets.shape[1], train.targets.shape[0])
    env = ArmEnvironment.from_test_config(config.test, objects)
    with pytest.raises(ConfigError, match="ArmEnvironment: senses .*missing \\['interoception'\\]"):
        CL.run_trials(state.weights, state.biases, state.posterior, train.is_self, model, config.test, env, state.seeds)
    with pytest.raises(ConfigError, match="action_area 'joints' is not a sensory area"):
        check_environment(dataclasses.replace(env, motor_area="joints"), model)
    with pytest.raises(ConfigError, match="lacks reset, step"):
        check_environment(type("NoEnv", (), {"action_area": "proprioception"})(), model)


def test_results_keep_the_environment_record_apart(tiny, tmp_path):
    cfg, train, objects, state = tiny
    env = ArmEnvironment.from_test_config(cfg.test, objects)
    results = CL.run_trials(
        state.weights, state.biases, state.posterior, train.is_self, cfg.model, cfg.test, env, state.seeds
    )
    N, T, K = 2, cfg.test.length, 2
    assert isinstance(results.environment, ArmRecord)
    assert results.environment.joints.shape == (N, T, K, 3) and results.records.free_energy.shape == (N, T, K)
    # the network sensed what the arm recorded
    np.testing.assert_array_equal(results.records.sensation[..., :3], results.environment.joints)
    save_results(tmp_path / "r.npz", results, cfg, {"seeds": list(state.seeds)})
    loaded, config, meta = load_results(tmp_path / "r.npz")
    assert isinstance(loaded.environment, ArmRecord) and config == cfg
    for a, b in zip(jax.tree_util.tree_leaves(results), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), b)
    arrays = np.load(tmp_path / "r.npz")
    assert {"environment.joints", "proposal.proprioception", "posterior_mu.association"} <= set(arrays.files)
