"""The shipped examples run end to end (at tiny sizes)."""

import importlib.util
import json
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
    """examples/interoception.toml through pvrnn reproduce: data, learning, test, analysis, report."""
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
        "test.compare_executive_kl=false",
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
    # the environment came from the config (the example's registry entry), and the report has its panel
    assert isinstance(config.environment, ex.EffortfulArmConfig) and config.environment.gain == ex.EFFORT_GAIN
    run = tmp_path / "run"
    summary = json.loads((run / "summary.json").read_text())
    assert "interoception" in summary["test"]["areas"] and "interoception" in summary["learning"]["areas"]
    assert summary["config"]["environment"]["kind"].endswith("interoception.py:EFFORTFUL_ARM")
    assert (run / "figures" / "fig2_trial.png").is_file() and (run / "figures" / "video_s1.gif").is_file()
    assert (run / "report.html").is_file() and "interoception" in (run / "report.md").read_text()
    panels = ex.EFFORTFUL_ARM.trial_panels(
        {k: np.asarray(v)[0, :, 0] for k, v in vars(env).items()}, config.environment, config.model
    )
    assert [p.ylabel for p in panels] == ["position", "effort"]
