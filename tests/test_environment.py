"""The environment interface and the arm as its built-in implementation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import tiny_config, tiny_model
from pvrnn import closed_loop as CL
from pvrnn.arm import PID, ArmConfig, ArmEnvironment, ArmRecord, forward_kinematics, pid_track
from pvrnn.arm_data import synthetic_sequences
from pvrnn.config import (
    AreaConfig,
    ConfigError,
    check_field,
    config_from_json,
    config_to_json,
    load_config,
    with_overrides,
)
from pvrnn.data import load_data
from pvrnn.ensemble import init_learning
from pvrnn.environment import (
    Environment,
    EnvironmentKind,
    check_environment,
    environment_kind,
    register,
    registered_kinds,
    sensation_vector,
)
from pvrnn.experiment import build_environment
from pvrnn.files import load_arrays, save_arrays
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


# ------------------------------------------------------------------ the registry


@dataclasses.dataclass(frozen=True)
class _LoudArmConfig(ArmConfig):
    """A user's environment config: the arm's keys plus one of its own, checked."""

    loudness: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_field(self.loudness > 0, "loudness", f"expected > 0, got {self.loudness}")


def _loud_synthetic(data, config):
    """Two columns more than the arm's: a user's own synthetic data, of another width."""
    train, objects = synthetic_sequences(data)
    extra = np.full(train.targets.shape[:2] + (2,), config.loudness * 0.1, np.float32)
    return dataclasses.replace(train, targets=np.concatenate([train.targets, extra], -1)), objects


LOUD = EnvironmentKind(
    "loud arm",
    _LoudArmConfig,
    lambda env, test, model, objects: ArmEnvironment.from_test_config(test, objects, arm=env),
    synthetic=_loud_synthetic,
)


def test_a_registered_environment_is_built_from_the_config_with_its_own_keys(tiny):
    cfg, _, objects, _ = tiny
    register(LOUD, "loud_arm")
    config = with_overrides(cfg, ["environment.kind=loud_arm", "environment.loudness=2.5", "environment.kp=0.1"])
    assert isinstance(config.environment, _LoudArmConfig) and config.environment.loudness == 2.5
    assert config_from_json(config_to_json(config)) == config  # a run directory's config.json reads back
    env = build_environment(config, objects)
    assert isinstance(env, ArmEnvironment) and env.pid.kp == 0.1
    with pytest.raises(ConfigError, match=r"^environment.loudness: expected > 0, got -1.0$"):
        with_overrides(config, ["environment.loudness=-1.0"])
    with pytest.raises(ConfigError, match=r"environment.kind: unknown environment 'loud'; known: arm, loud_arm"):
        with_overrides(config, ["environment.kind=loud"])
    with pytest.raises(ConfigError, match="'arm' is built in"):
        register(LOUD, "arm")
    # its synthetic data are its own, whatever their width (a model's sensory areas must match it)
    train, test = load_data(config.data, 7, slice(3, 5), config.environment)
    assert train.targets.shape[-1] == 7 and np.allclose(train.targets[..., 5:], 0.25)
    with pytest.raises(ConfigError, match="synthetic data of environment 'loud_arm' has 7 columns, but the model"):
        load_data(config.data, 5, slice(3, 5), config.environment)


def test_environments_from_entry_points_modules_and_files(tmp_path, monkeypatch):
    """A package names its environment in the entry-point group; a config may name a module or a file."""
    (tmp_path / "user_robot.py").write_text(
        "from pvrnn.arm import ARM\nimport dataclasses\nROBOT = dataclasses.replace(ARM, name='robot')\n"
    )
    dist = tmp_path / "user_robot-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: user-robot\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[pvrnn.environments]\nrobot = user_robot:ROBOT\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert environment_kind("robot").name == "robot" and "robot" in registered_kinds()
    assert load_config(overrides=["environment.kind=robot"]).environment.kind == "robot"
    # another kind starts from its own defaults, not from the arm's keys of the base
    (tmp_path / "bare.py").write_text(
        "import dataclasses\nfrom pvrnn.arm import ARM\nfrom pvrnn.config import EnvironmentConfig\n"
        "@dataclasses.dataclass(frozen=True)\nclass Bare(EnvironmentConfig):\n    size: int = 3\n"
        "BARE = dataclasses.replace(ARM, name='bare', config=Bare)\n"
    )
    bare = load_config(overrides=[f"environment.kind={tmp_path / 'bare.py'}:BARE", "environment.size=4"])
    assert type(bare.environment).__name__ == "Bare" and bare.environment.size == 4  # type: ignore[attr-defined]
    assert environment_kind("user_robot:ROBOT").name == "robot"
    (tmp_path / "conf").mkdir()
    (tmp_path / "elsewhere.py").write_text("from pvrnn.arm import ARM as MINE\nNOT_A_KIND = 3\n")
    (tmp_path / "conf" / "c.toml").write_text('[environment]\nkind = "../elsewhere.py:MINE"\n')
    config = load_config(tmp_path / "conf" / "c.toml")  # the file is read relative to the config file
    assert config.environment.kind == f"{(tmp_path / 'elsewhere.py').resolve()}:MINE"
    with pytest.raises(ConfigError, match="expected a pvrnn.environment.EnvironmentKind, got int"):
        environment_kind(f"{tmp_path / 'elsewhere.py'}:NOT_A_KIND")
    with pytest.raises(ConfigError, match="cannot import 'no_such_module_here'"):
        environment_kind("no_such_module_here:X")


def test_a_record_type_loads_by_its_module_and_else_as_a_namespace(tiny, tmp_path):
    cfg, train, objects, state = tiny
    env = ArmEnvironment.from_test_config(cfg.test, objects)
    results = CL.run_trials(
        state.weights, state.biases, state.posterior, train.is_self, cfg.model, cfg.test, env, state.seeds
    )
    save_results(tmp_path / "r.npz", results, cfg, {})
    arrays, meta = load_arrays(tmp_path / "r.npz")
    assert meta["environment_record"]["type"] == "pvrnn.arm:ArmRecord"
    for gone in ("ArmRecord", "no_such_module:Record", "pvrnn.arm:NoSuchRecord"):  # older files, vanished types
        meta["environment_record"]["type"] = gone
        save_arrays(tmp_path / "old.npz", arrays, meta)
        loaded = load_results(tmp_path / "old.npz")[0].environment
        assert not isinstance(loaded, ArmRecord)
        np.testing.assert_array_equal(loaded.hand, results.environment.hand)
