import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import tiny_config
from pvrnn import closed_loop as CL
from pvrnn import inference as I
from pvrnn.arm import ArmConfig, ArmEnvironment, forward_kinematics
from pvrnn.config import ConfigError
from pvrnn.data import synthetic_sequences
from pvrnn.ensemble import init_learning
from pvrnn.environment import sensation_vector
from pvrnn.model import prior_preactivation


@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_config(networks=1)
    train, objects = synthetic_sequences(cfg.data)
    state = init_learning(cfg, train.targets.shape[1], train.targets.shape[0])
    net = I.Network(jax.tree_util.tree_map(lambda x: x[0], state.weights), tuple(b[0] for b in state.biases))
    areas, exe = I.start_posterior(
        tuple(a[0, 0] for a in state.posterior.areas), state.posterior.executive[0], train.is_self
    )
    return cfg, train, objects, state, net, areas, exe


def _arm(test, objects, K):
    return ArmEnvironment.from_test_config(dataclasses.replace(test, trials=K), objects)


def _run(state, train, model, test, objects):
    return CL.run_trials(
        state.weights,
        state.biases,
        state.posterior,
        train.is_self,
        model,
        test,
        ArmEnvironment.from_test_config(test, objects),
        state.seeds,
    )


def test_window_bookkeeping(tiny):
    cfg, train, objects, state, net, areas, exe = tiny
    model, test = cfg.model, dataclasses.replace(cfg.test, goal="mean")
    H, K = test.window, 2
    env = _arm(test, objects, K)
    loop, arm = I.start(model, test, areas, exe, K, jax.random.PRNGKey(0)), env.reset(K)
    np.testing.assert_allclose(loop.window[0][0, 0], areas[0])  # window step 0 = the median
    for t in range(test.length):
        before = loop
        loop, arm, _ = CL.step(net, model, test, env, loop, arm)
        pos = t - int(before.start)
        # the sensation of step t went in at its position; earlier targets are untouched
        if int(loop.start) == int(before.start):
            np.testing.assert_array_equal(loop.targets[:pos], before.targets[:pos])
        else:  # the window slid: everything moved one place, nothing else changed
            np.testing.assert_array_equal(loop.targets[: H - 2], before.targets[1 : H - 1])
    # the next step's posterior starts from its prior (from the final window pass),
    # and a full window slides, carrying the state of its first step
    loop, arm = I.start(model, test, areas, exe, K, jax.random.PRNGKey(0)), env.reset(K)
    motor = model.sensory_index(ArmConfig().motor_area)
    # compiled, as a user's loop would call them (eagerly, each operation compiles on its own)
    propose, infer = (jax.jit(f, static_argnums=(1, 2)) for f in (I.propose, I.infer))
    window_pass = jax.jit(I._window_pass, static_argnums=(1,))
    for t in range(H + 3):
        loop_next, arm_next, _ = CL.step(net, model, test, env, loop, arm)
        proposal, proposed = propose(net, model, test, loop)
        _, sensed, _ = env.step(arm, proposal[motor], loop.t)
        after = infer(net, model, test, _with_targets(proposed, sensation_vector(model, sensed)))
        final = window_pass(net, model, after, after.window, after.executive, I.zero_noise(model, H, K))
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
        loop, arm = loop_next, arm_next


def _with_targets(loop, sensation):
    pos = loop.t - loop.start
    targets = jax.lax.dynamic_update_index_in_dim(loop.targets, sensation, pos, axis=0)
    return dataclasses.replace(loop, targets=targets)


def test_sampled_goal_comes_from_iteration_zeros_pass(tiny):
    """goal = "sampled": the goal is the motor prediction of a pass with the noise of
    inference iteration 0, along which the new step's posterior equals its prior;
    the inference of that step starts from that posterior."""
    cfg, train, objects, state, net, areas, exe = tiny
    model, test = cfg.model, cfg.test
    assert test.goal == "sampled"
    H, K = test.window, 2
    env = _arm(test, objects, K)
    loop, arm = I.start(model, test, areas, exe, K, jax.random.PRNGKey(3)), env.reset(K)
    motor = model.sensory_index(ArmConfig().motor_area)
    for t in range(H + 2):
        pos = t - int(loop.start)
        noise = I.iteration_noise(model, test, loop, 0)
        window = I.with_new_step_prior(net, model, loop, noise)
        traj = I._window_pass(net, model, loop, window, loop.executive, noise)
        proposal, proposed = I.propose(net, model, test, loop)
        goal = proposal[motor]
        np.testing.assert_allclose(goal, traj.predictions[motor][pos], rtol=1e-5, atol=1e-6)
        for w_proposed, w_goal in zip(proposed.window, window):  # inference starts from that pass's window
            np.testing.assert_allclose(w_proposed, w_goal, rtol=1e-5, atol=1e-6)
        mean_goal = I.propose(net, model, dataclasses.replace(test, goal="mean"), loop)[0][motor]
        assert np.abs(np.asarray(goal) - np.asarray(mean_goal)).max() > 1e-4  # the noise moves the arm
        if t > 0:  # posterior = prior at the new step, along that very pass
            for q, p in zip(traj.posterior, traj.prior):
                np.testing.assert_allclose(q.mu[pos], p.mu[pos], rtol=1e-5, atol=1e-6)
                np.testing.assert_allclose(q.sigma[pos], p.sigma[pos], rtol=1e-5, atol=1e-6)
        loop, arm, _ = CL.step(net, model, test, env, loop, arm)
        if t < H - 1:  # no inference yet: the window keeps what the goal's pass set
            for w_new, w_goal in zip(loop.window, window):
                np.testing.assert_allclose(w_new[pos], w_goal[pos], rtol=1e-5, atol=1e-6)


def test_published_first_window_is_one_pass(tiny):
    """Under the published quirks the ten goals of the first window are the motor
    predictions of ONE sampled pass (the noise of step H − 1's iteration 0), along
    which every later window step's posterior equals its prior."""
    cfg, train, objects, state, net, areas, exe = tiny
    model = cfg.model
    test = dataclasses.replace(cfg.test, published_quirks=True)
    H, K = test.window, 2
    env = _arm(test, objects, K)
    loop, arm = I.start(model, test, areas, exe, K, jax.random.PRNGKey(5)), env.reset(K)
    motor = model.sensory_index(ArmConfig().motor_area)
    goals = []
    for t in range(H):
        goals.append(np.asarray(I.propose(net, model, test, loop)[0][motor]))
        if t < H - 1:
            loop, arm, _ = CL.step(net, model, test, env, loop, arm)
    noise = I.iteration_noise(model, test, loop, 0)
    traj = I._window_pass(net, model, loop, I.with_new_step_prior(net, model, loop, noise), loop.executive, noise)
    np.testing.assert_allclose(np.stack(goals), traj.predictions[motor], rtol=1e-4, atol=1e-5)
    for q, p in zip(traj.posterior, traj.prior):
        np.testing.assert_allclose(q.mu[1:], p.mu[1:], rtol=1e-5, atol=1e-6)
    # and that pass's noise is the same at every step of the first window
    early = I.start(model, test, areas, exe, K, jax.random.PRNGKey(5))
    e0 = I.iteration_noise(model, test, early, 0)
    np.testing.assert_array_equal(e0.areas[0], noise.areas[0])


def test_self_context_object_is_the_hand_and_arm_follows_goal(tiny):
    cfg, train, objects, state, net, *_ = tiny
    test = cfg.test
    results = _run(state, train, cfg.model, test, objects)
    rec, arm = results.records, results.environment
    s = test.switch_step
    joints = np.asarray(arm.joints)[0]
    obj = np.asarray(arm.object)[0]
    np.testing.assert_allclose(np.asarray(arm.hand)[0], np.asarray(forward_kinematics(arm.joints[0])), atol=1e-6)
    sensation = np.asarray(rec.sensation)[0]
    np.testing.assert_allclose(obj[:s], np.asarray(forward_kinematics(joints[:s].astype(np.float64))), atol=1e-5)
    np.testing.assert_allclose(obj[s:], np.swapaxes(objects[:, s : test.length], 0, 1), atol=1e-6)
    np.testing.assert_array_equal(sensation[..., :3], joints)
    np.testing.assert_array_equal(sensation[..., 3:], obj)
    goal = np.clip(np.asarray(rec.proposal[cfg.model.sensory_index(ArmConfig().motor_area)])[0], -0.8, 0.8)
    assert np.abs(joints - goal).max() < 1e-4  # the PID reaches its goal (≈ 4e-6 of the distance)
    for k in rec.free_energy, *rec.kl, *rec.prediction_error:
        assert np.isfinite(np.asarray(k)).all()


def test_external_to_self_direction(tiny):
    cfg, train, objects, state, *_ = tiny
    test = dataclasses.replace(cfg.test, direction="external_to_self")
    arm = _run(state, train, cfg.model, test, objects).environment
    s = test.switch_step
    obj, joints = np.asarray(arm.object)[0], np.asarray(arm.joints)[0]
    np.testing.assert_allclose(obj[:s], np.swapaxes(objects[:, :s], 0, 1), atol=1e-6)
    np.testing.assert_allclose(obj[s:], np.asarray(forward_kinematics(joints[s:].astype(np.float64))), atol=1e-5)


def test_frozen_areas_keep_their_start(tiny):
    cfg, train, objects, state, *_ = tiny
    test = dataclasses.replace(cfg.test, infer_areas=("proprioception", "exteroception"))
    rec = _run(state, train, cfg.model, test, objects).records
    exe = np.asarray(rec.executive_mu)[0]
    np.testing.assert_allclose(exe, exe[:1].repeat(exe.shape[0], 0), atol=1e-6)


def test_bad_test_input(tiny):
    cfg, train, objects, state, *_ = tiny
    run = lambda test, obj: _run(state, train, cfg.model, test, obj)
    with pytest.raises(ConfigError, match="have 10 steps, but test.length is 20"):
        run(cfg.test, objects[:, :10])
    with pytest.raises(ConfigError, match=r"expected shape \(trials, steps, 2\)"):
        run(cfg.test, objects[..., :1])
    with pytest.raises(ConfigError, match="test.trials = 5"):
        run(dataclasses.replace(cfg.test, trials=5), objects)


def test_published_network_reproduces_the_published_test_phase(published):
    """The authors' network on their 8 test trajectories, with the published code's
    test phase (``published_quirks``, sampled goal): each measure, averaged over the
    8 trials with the published formulas, is within 30 % of the authors' published
    trial 0 (Idei et al. 2022; docs/semantics.md), and the executive posterior turns
    positive within 15 steps after the switch in at least 7 of the 8 trials.

    Measured (8-trial means): response P 0.052 / 0.246, E 0.032 / 0.253; prior σ
    P 0.069 / 0.254, E 0.051 / 0.236 (self / external); executive positive 2–9 steps
    after the switch in 7 trials, 20 steps in one.
    """
    pytest.importorskip("torch")
    from pvrnn import analysis
    from pvrnn.data import load_test_objects
    from pvrnn.importer import import_published

    d = published / "trained_model"
    state, config = import_published(d / "model_00200000.pth", d / "generate_00200000.npy")
    objects = load_test_objects(published / "test_targets", 5, slice(3, 5))
    test = dataclasses.replace(config.test, published_quirks=True)
    assert test.goal == "sampled"
    rec = CL.run_trials(
        state.weights,
        state.biases,
        state.posterior,
        np.arange(48) < 24,
        config.model,
        test,
        ArmEnvironment.from_test_config(test, objects),
        state.seeds,
    ).records
    # published trial 0: (response self, response external, prior sigma self, prior sigma external)
    reference = {1: (0.054, 0.263, 0.066, 0.272), 2: (0.036, 0.293, 0.051, 0.264)}
    for k, ref in reference.items():
        mu = np.swapaxes(np.asarray(rec.posterior_mu[k])[0], 0, 1)  # (8, 200, 1)
        sigma = np.swapaxes(np.asarray(rec.prior_sigma[k])[0], 0, 1)
        got = (
            analysis.posterior_response(mu, 0, 100, "published"),
            analysis.posterior_response(mu, 100, 200, "published"),
            analysis.prior_sigma(sigma, 0, 100, "published"),
            analysis.prior_sigma(sigma, 100, 200, "published"),
        )
        means = np.array([g.mean() for g in got])
        np.testing.assert_allclose(means, ref, rtol=0.30, err_msg=f"area {k}: {np.round(means, 3)} vs {ref}")
        assert np.all(got[1] > 2.5 * got[0]) and np.all(got[3] > 2.5 * got[2])  # every trial attenuates
    exe = np.asarray(rec.executive_mu)[0, :, :, 0]  # (200, 8)
    assert np.all(exe[90:100] < 0)
    switched = (exe[100:116] > 0).any(axis=0)
    assert switched.sum() >= 7, np.argmax(exe[100:] > 0, axis=0)


@pytest.mark.parametrize("lower", [False, True])
def test_start_posterior_of_every_network_at_once_is_each_ones_own(lower):
    # run_trials takes all networks' starts in one call; each must be the median of its
    # own self-produced sequences, exactly as one network alone gets it
    rng = np.random.default_rng(7)
    N, S = 4, 9
    is_self = np.zeros(S, bool)
    is_self[[0, 2, 3, 7]] = True
    areas = tuple(jnp.asarray(rng.normal(size=(N, S, 2, z)), jnp.float32) for z in (3, 1))
    exe = jnp.asarray(rng.normal(size=(N, S, 2, 1)), jnp.float32)
    all_areas, all_exe = I.start_posterior(areas, exe, is_self, lower)
    for n in range(N):
        one_areas, one_exe = I.start_posterior(tuple(a[n] for a in areas), exe[n], is_self, lower)
        for got, own, a in zip(all_areas, one_areas, areas):
            np.testing.assert_array_equal(got[n], own)
            mine = np.asarray(a[n])[is_self]
            expected = np.sort(mine, axis=0)[(len(mine) - 1) // 2] if lower else np.median(mine, axis=0)
            np.testing.assert_allclose(own, expected, rtol=0, atol=1e-7)
        np.testing.assert_array_equal(all_exe[n], one_exe)
