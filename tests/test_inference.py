import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import tiny_config
from pvrnn import inference as I
from pvrnn.arm import forward_kinematics
from pvrnn.config import ConfigError
from pvrnn.data import synthetic_sequences
from pvrnn.learning import init_learning
from pvrnn.model import prior_preactivation


@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_config(networks=1)
    train, objects = synthetic_sequences(cfg.data)
    state = init_learning(cfg, train.targets.shape[1], train.targets.shape[0])
    net = I.Network(jax.tree_util.tree_map(lambda x: x[0], state.weights),
                    tuple(b[0] for b in state.biases))
    areas, exe = I.start_posterior(tuple(a[0, 0] for a in state.posterior.areas), state.posterior.executive[0],
                                   train.is_self)
    return cfg, train, objects, state, net, areas, exe


def test_window_bookkeeping(tiny):
    cfg, train, objects, state, net, areas, exe = tiny
    model, test = cfg.model, cfg.test
    H, K = test.window, 2
    objs = jnp.swapaxes(jnp.asarray(objects[:K, :test.length]), 0, 1)
    loop = I.start(model, test, areas, exe, K, jax.random.PRNGKey(0))
    np.testing.assert_allclose(loop.window[0][0, 0], areas[0])       # window step 0 = the median
    for t in range(test.length):
        before = loop
        loop = I.step(net, model, test, loop, objs)
        pos = t - int(before.start)
        # the sensation of step t went in at its position; earlier targets are untouched
        if int(loop.start) == int(before.start):
            np.testing.assert_array_equal(loop.targets[:pos], before.targets[:pos])
        else:  # the window slid: everything moved one place, nothing else changed
            np.testing.assert_array_equal(loop.targets[:H - 2], before.targets[1:H - 1])
    # the next step's posterior starts from its prior (from the final window pass),
    # and a full window slides, carrying the state of its first step
    loop = I.start(model, test, areas, exe, K, jax.random.PRNGKey(0))
    for t in range(H + 3):
        loop_next = I.step(net, model, test, loop, objs)
        goal = I.propose(net, model, test, loop)
        joints, sensation, _ = I.arm_sensation(model, test, loop.joints, goal, loop.t, objs)
        after = I.infer(net, model, test, _with_targets(loop, sensation))
        final = I._window_pass(net, model, after, after.window, after.executive, I.zero_noise(model, H, K))
        pos = t - int(loop.start)
        full = pos == H - 1
        for k, aw in enumerate(net.weights.areas):
            expect = prior_preactivation(aw, final.d[k][pos])
            got = loop_next.window[k][H - 1 if full else pos + 1]
            np.testing.assert_allclose(got, expect, rtol=1e-5, atol=1e-6)
        if full:
            for h_c, h_f in zip(loop_next.carried.h, final.h):
                np.testing.assert_allclose(h_c, h_f[0], rtol=1e-5, atol=1e-6)
            assert int(loop_next.start) == int(loop.start) + 1
        else:
            assert int(loop_next.start) == int(loop.start)
        loop = loop_next


def _with_targets(loop, sensation):
    pos = loop.t - loop.start
    targets = jax.lax.dynamic_update_index_in_dim(loop.targets, sensation, pos, axis=0)
    return I.LoopState(loop.t, loop.start, loop.carried, loop.window, loop.executive, targets,
                       loop.joints, loop.key, loop.records)


def test_self_context_object_is_the_hand_and_arm_follows_goal(tiny):
    cfg, train, objects, state, net, *_ = tiny
    test = cfg.test
    rec = I.run_trials(state.weights, state.biases, state.posterior, train.is_self, cfg.model, test,
                       objects, state.seeds)
    s = test.switch_step
    joints = np.asarray(rec.joints)[0]
    obj = np.asarray(rec.object)[0]
    sensation = np.asarray(rec.sensation)[0]
    np.testing.assert_allclose(obj[:s], np.asarray(forward_kinematics(joints[:s].astype(np.float64))), atol=1e-5)
    np.testing.assert_allclose(obj[s:], np.swapaxes(objects[:, s:test.length], 0, 1), atol=1e-6)
    np.testing.assert_array_equal(sensation[..., :3], joints)
    np.testing.assert_array_equal(sensation[..., 3:], obj)
    goal = np.clip(np.asarray(rec.goal)[0], -0.8, 0.8)
    assert np.abs(joints - goal).max() < 1e-4      # the PID reaches its goal (≈ 4e-6 of the distance)
    for k in rec.free_energy, *rec.kl, *rec.prediction_error:
        assert np.isfinite(np.asarray(k)).all()


def test_external_to_self_direction(tiny):
    cfg, train, objects, state, *_ = tiny
    test = dataclasses.replace(cfg.test, direction="external_to_self")
    rec = I.run_trials(state.weights, state.biases, state.posterior, train.is_self, cfg.model, test,
                       objects, state.seeds)
    s = test.switch_step
    obj, joints = np.asarray(rec.object)[0], np.asarray(rec.joints)[0]
    np.testing.assert_allclose(obj[:s], np.swapaxes(objects[:, :s], 0, 1), atol=1e-6)
    np.testing.assert_allclose(obj[s:], np.asarray(forward_kinematics(joints[s:].astype(np.float64))), atol=1e-5)


def test_frozen_areas_keep_their_start(tiny):
    cfg, train, objects, state, *_ = tiny
    test = dataclasses.replace(cfg.test, infer_areas=("proprioception", "exteroception"))
    rec = I.run_trials(state.weights, state.biases, state.posterior, train.is_self, cfg.model, test,
                       objects, state.seeds)
    exe = np.asarray(rec.executive_mu)[0]
    np.testing.assert_allclose(exe, exe[:1].repeat(exe.shape[0], 0), atol=1e-6)


def test_bad_test_input(tiny):
    cfg, train, objects, state, *_ = tiny
    run = lambda test, obj: I.run_trials(state.weights, state.biases, state.posterior, train.is_self,
                                         cfg.model, test, obj, state.seeds)
    with pytest.raises(ConfigError, match="have 10 steps, but test.length is 20"):
        run(cfg.test, objects[:, :10])
    with pytest.raises(ConfigError, match=r"expected shape \(trials, steps, 2\)"):
        run(cfg.test, objects[..., :1])
    with pytest.raises(ConfigError, match="test.trials = 5"):
        run(dataclasses.replace(cfg.test, trials=5), objects)
    with pytest.raises(ConfigError, match="switch_step"):
        dataclasses.replace(cfg.test, switch_step=30).validate()


def test_published_network_shows_sensory_attenuation(published):
    """The authors' network on their 8 test trajectories, with the published code's
    test-phase quirks: responses and prior sigma several times higher after the switch,
    and the executive posterior changes sign soon after it.

    Published trial 0 (SPEC §9): response P 0.054→0.263, E 0.036→0.293; prior σ
    P 0.066→0.272, E 0.051→0.264; the executive flips ≈10 steps after the switch.
    Tolerances: we require the external/self ratio of every trial to exceed 2.5
    (published trial 0: 4.9–8.1; ours 3.1–13) and the sign change within 30 steps in
    every trial (the issue's criterion; ours 3–13 steps). The absolute levels are not
    asserted: ours are lower than the published trial 0 (self-context response P 0.038,
    E 0.017; after the switch P ≈ 0.14, E ≈ 0.22), a difference reported, not hidden.
    """
    pytest.importorskip("torch")
    from pvrnn import analysis
    from pvrnn.data import load_test_objects
    from pvrnn.importer import import_published
    d = published / "trained_model"
    state, config = import_published(d / "model_00200000.pth", d / "generate_00200000.npy")
    objects = load_test_objects(published / "test_targets", 5, slice(3, 5))
    test = dataclasses.replace(config.test, published_quirks=True)
    rec = I.run_trials(state.weights, state.biases, state.posterior, np.arange(48) < 24, config.model, test,
                       objects, state.seeds)
    for k in (1, 2):
        mu = np.swapaxes(np.asarray(rec.posterior_mu[k])[0], 0, 1)        # (8, 200, 1)
        sigma = np.swapaxes(np.asarray(rec.prior_sigma[k])[0], 0, 1)
        r_self, r_ext = analysis.posterior_response(mu, 0, 100), analysis.posterior_response(mu, 100, 200)
        s_self, s_ext = analysis.prior_sigma(sigma, 0, 100), analysis.prior_sigma(sigma, 100, 200)
        assert np.all(r_ext > 2.5 * r_self), (r_self, r_ext)
        assert np.all(s_ext > 2.5 * s_self), (s_self, s_ext)
    exe = np.asarray(rec.executive_mu)[0, :, :, 0]                       # (200, 8)
    assert np.all(exe[90:100] < 0)
    assert np.all((exe[100:130] > 0).any(axis=0))
