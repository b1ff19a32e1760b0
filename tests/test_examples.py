"""The shipped examples run end to end (at tiny sizes)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

from pvrnn.arm import SET_POSTURE
from pvrnn.results import load_results

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses resolve their annotations through it
    spec.loader.exec_module(module)
    return module


def test_interoception_example_learns_and_tests_a_third_sense(tmp_path):
    ex = _load("interoception")
    tiny = (
        "train.networks=2",
        "train.epochs=30",
        "train.checkpoint_every=10",
        "data.self_count=2",
        "data.length=30",
        "data.test_count=2",
        "test.length=30",
        "test.switch_step=15",
        "test.window=4",
        "test.iterations=3",
        "test.trials=2",
    )
    results, config = ex.learn_and_test(tmp_path / "run", tiny, progress=False)
    assert [a.name for a in config.model.sensory] == ["proprioception", "exteroception", "interoception"]
    N, T, K = 2, 30, 2
    env = results.environment
    assert isinstance(env, ex.EffortRecord) and env.effort.shape == (N, T, K, 1)
    # the effort is that of the movement the PID made, and the network sensed it
    rest = np.broadcast_to(np.asarray(SET_POSTURE, np.float32), (N, 1, K, 3))  # before step 0
    before = np.concatenate([rest, np.asarray(env.joints)[:, :-1]], axis=1)
    np.testing.assert_allclose(env.effort, ex.effort(before, np.asarray(env.joints)), atol=1e-5)
    np.testing.assert_array_equal(results.records.sensation[..., 5:], env.effort)
    intero = config.model.sensory_index("interoception")
    assert results.records.proposal[intero].shape == (N, T, K, 1)
    assert np.isfinite(np.asarray(results.records.prediction_error[intero])).all()
    loaded, _, meta = load_results(tmp_path / "run" / "test_results.npz")
    np.testing.assert_array_equal(loaded.environment.effort, env.effort)
    responses = ex.context_responses(results, config)
    assert set(responses) == {"association", "proprioception", "exteroception", "interoception"}
