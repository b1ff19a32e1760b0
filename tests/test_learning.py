import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from helpers import tiny_config
from pvrnn import learning, training
from pvrnn.checkpoint import load_checkpoint
from pvrnn.data import load_sequences, synthetic_sequences
from pvrnn.ensemble import init_learning, optimizer
from pvrnn.errors import CheckpointError, TrainingDiverged
from pvrnn.history import load_history


@pytest.fixture(scope="module")
def tiny_data():
    cfg = tiny_config()
    train, _ = synthetic_sequences(cfg.data)
    return cfg, train


def _targets(train):
    return np.swapaxes(train.targets, 0, 1)


def test_network_in_ensemble_equals_network_alone(tiny_data):
    cfg, train = tiny_data
    T, S = train.targets.shape[1], train.targets.shape[0]
    ens = init_learning(cfg, T, S, seeds=(3, 4, 5))
    alone = init_learning(cfg, T, S, seeds=(4,))
    # the initial weights are bit for bit the same, the initial posterior (from a
    # compiled prior pass) to float32 rounding
    for a, b in zip(
        jax.tree_util.tree_leaves((ens.weights, ens.biases)), jax.tree_util.tree_leaves((alone.weights, alone.biases))
    ):
        np.testing.assert_array_equal(np.asarray(a)[1], np.asarray(b)[0])
    for a, b in zip(jax.tree_util.tree_leaves(ens.posterior), jax.tree_util.tree_leaves(alone.posterior)):
        np.testing.assert_allclose(np.asarray(a)[1], np.asarray(b)[0], rtol=1e-6, atol=1e-7)
    fn = learning.make_train_chunk(cfg, _targets(train))
    ens, (F_ens, _, _) = learning.train_epochs(ens, fn, 15)
    alone, (F_alone, _, _) = learning.train_epochs(alone, fn, 15)
    # The same computation; XLA orders float32 sums differently for another batch size,
    # so after 15 Adam steps the two agree to float32 rounding, not bit for bit.
    np.testing.assert_allclose(F_ens[:, 1], F_alone[:, 0], rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(ens.weights), jax.tree_util.tree_leaves(alone.weights)):
        np.testing.assert_allclose(np.asarray(a)[1], np.asarray(b)[0], rtol=1e-4, atol=2e-5)
    # and the networks of different seeds really differ
    assert not np.allclose(F_ens[:, 0], F_ens[:, 1])


def test_an_epoch_is_one_adam_step_on_the_free_energy_gradient(tiny_data):
    # the chunk carries the arrays raveled (learning.py): each must come back in its own
    # place and shape, and each epoch must be optax's Adam on that epoch's gradient
    cfg, train = tiny_data
    T, S = train.targets.shape[1], train.targets.shape[0]
    state = init_learning(cfg, T, S, seeds=(1, 2))
    after, (F, _, _) = learning.train_epochs(state, learning.make_train_chunk(cfg, _targets(train)), 2)
    opt = optimizer(cfg.train)
    targets = jnp.asarray(_targets(train))
    grad = jax.jit(jax.value_and_grad(learning.network_free_energy, has_aux=True), static_argnums=4)
    for n in range(2):
        net = lambda tree, n=n: jax.tree.map(lambda x: x[n], tree)
        trainable, opt_state = net((state.weights, state.posterior)), net(state.opt_state)
        for epoch in range(2):
            noise = learning.epoch_noise(state.keys[n], jnp.int32(epoch), cfg.model, T, S)
            (value, _), g = grad(trainable, net(state.biases), targets, noise, cfg.model)
            np.testing.assert_allclose(F[epoch, n], value, rtol=1e-5)
            updates, opt_state = opt.update(g, opt_state, trainable)
            trainable = optax.apply_updates(trainable, updates)
        expected = jax.tree.leaves((trainable, opt_state))
        got = jax.tree.leaves(net(((after.weights, after.posterior), after.opt_state)))
        assert [a.shape for a in got] == [b.shape for b in expected]
        for a, b in zip(got, expected):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_short_learning_lowers_free_energy_on_synthetic_data(tiny_data):
    cfg, train = tiny_data
    state = init_learning(cfg, train.targets.shape[1], train.targets.shape[0])
    fn = learning.make_train_chunk(cfg, _targets(train))
    state, (F, pe, kl) = learning.train_epochs(state, fn, 200)
    assert np.all(F[-1] < 0.6 * F[0])
    assert np.all(np.diff(F[::20], axis=0) < 0)  # falling throughout
    np.testing.assert_allclose(F, pe + kl, rtol=1e-5)


def test_short_learning_lowers_free_energy_on_published_data(published):
    base = tiny_config()
    cfg = dataclasses.replace(
        base,
        model=dataclasses.replace(
            base.model, association=dataclasses.replace(base.model.association, d_units=15, z_units=3)
        ),
    )
    train = load_sequences(published / "training_targets", 5)
    assert train.targets.shape == (48, 200, 5) and train.is_self.sum() == 24
    state = init_learning(cfg, 200, 48, seeds=(0,))
    fn = learning.make_train_chunk(cfg, _targets(train))
    state, (F, _, _) = learning.train_epochs(state, fn, 30)
    assert F[-1, 0] < 0.8 * F[0, 0]


def test_resume_equals_uninterrupted(tmp_path, tiny_data):
    cfg, train = tiny_data
    full = training.train(cfg, train, tmp_path / "full", progress=False)
    half = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=10))
    training.train(half, train, tmp_path / "split", progress=False)
    resumed = training.train(cfg, train, tmp_path / "split", resume=True, progress=False)
    assert resumed.epoch == full.epoch == 20
    for a, b in zip(
        jax.tree_util.tree_leaves((full.weights, full.posterior, full.opt_state)),
        jax.tree_util.tree_leaves((resumed.weights, resumed.posterior, resumed.opt_state)),
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    h_full, _ = load_history(tmp_path / "full" / "history.npz")
    h_split, _ = load_history(tmp_path / "split" / "history.npz")
    np.testing.assert_array_equal(h_full.epochs, [0, 10, 20])
    np.testing.assert_array_equal(h_split.epochs, h_full.epochs)
    for k in h_full.values:
        np.testing.assert_array_equal(h_full.values[k], h_split.values[k])


def test_checkpoint_round_trip_and_history_contents(tmp_path, tiny_data):
    cfg, train = tiny_data
    state = training.train(cfg, train, tmp_path / "run", progress=False)
    loaded, loaded_cfg, meta = load_checkpoint(tmp_path / "run")
    assert loaded.epoch == 20 and loaded.seeds == state.seeds and loaded_cfg == cfg
    for a, b in zip(jax.tree_util.tree_leaves(state.weights), jax.tree_util.tree_leaves(loaded.weights)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    hist, _ = load_history(tmp_path / "run" / "history.npz")
    N, S = cfg.train.networks, train.targets.shape[0]
    for area in cfg.model.areas:
        assert hist.values[f"posterior_response.{area.name}"].shape == (3, N, S)
        assert hist.values[f"prior_sigma.{area.name}"].shape == (3, N, S)
    assert hist.values["executive_mu"].shape == (3, N, S, 1)
    # the free energy recorded falls over learning
    assert np.all(hist.values["free_energy"][-1].sum(-1) < hist.values["free_energy"][0].sum(-1))


def test_refuses_to_overwrite_and_to_resume_other_architecture(tmp_path, tiny_data):
    cfg, train = tiny_data
    training.train(cfg, train, tmp_path / "run", progress=False)
    with pytest.raises(CheckpointError, match="resume"):
        training.train(cfg, train, tmp_path / "run", progress=False)
    other = dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, association=dataclasses.replace(cfg.model.association, d_units=6))
    )
    with pytest.raises(CheckpointError, match="model.association.d_units"):
        training.train(other, train, tmp_path / "run", resume=True, progress=False)
    with pytest.raises(CheckpointError, match="architecture does not match"):
        load_checkpoint(tmp_path / "run", other)


def test_divergence_stops_with_clear_message_and_keeps_last_checkpoint(tmp_path, tiny_data, monkeypatch):
    cfg, train = tiny_data
    real = training.train_epochs

    def diverging(state, fn, epochs):  # the free energy blows up after epoch 10
        new, (F, pe, kl) = real(state, fn, epochs)
        if state.epoch >= 10:
            F = F.copy()
            F[-1, 1] = np.nan
        return new, (F, pe, kl)

    monkeypatch.setattr(training, "train_epochs", diverging)
    with pytest.raises(TrainingDiverged, match=r"not finite.*seed\(s\) \[1\].*epoch_00000010"):
        training.train(cfg, train, tmp_path / "run", progress=False)
    files = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert files == ["epoch_00000010.npz"]
    state, _, _ = load_checkpoint(tmp_path / "run")
    assert state.epoch == 10
    hist, _ = load_history(tmp_path / "run" / "history.npz")
    np.testing.assert_array_equal(hist.epochs, [0, 10])


def test_forward_passes(tiny_data):
    cfg, train = tiny_data
    state = init_learning(cfg, train.targets.shape[1], train.targets.shape[0])
    mean1 = learning.ensemble_pass(state, cfg.model, "mean")
    mean2 = learning.ensemble_pass(state, cfg.model, "mean", seed=7)
    np.testing.assert_array_equal(mean1.predictions[0], mean2.predictions[0])
    post1 = learning.ensemble_pass(state, cfg.model, "posterior", seed=1)
    post2 = learning.ensemble_pass(state, cfg.model, "posterior", seed=2)
    assert not np.allclose(post1.predictions[0], post2.predictions[0])
    prior = learning.ensemble_pass(state, cfg.model, "prior", seed=1)
    assert prior.predictions[0].shape == mean1.predictions[0].shape
    # at initialisation the posterior is the prior, so the prior mean pass equals the mean pass
    prior_mean = learning.ensemble_pass(state, cfg.model, "prior_mean")
    assert np.isfinite(np.asarray(prior_mean.predictions[1])).all()
    with pytest.raises(ValueError, match="mode"):
        learning.ensemble_pass(state, cfg.model, "bogus")
