import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import tiny_model
from pvrnn import model as M
from pvrnn.errors import ConfigError
from pvrnn.free_energy import free_energy, free_energy_terms
from pvrnn.recurrence import leaky_recurrence
from reference import run as reference_run


def _random_network(seed, cfg, T=12, S=3):
    key = jax.random.PRNGKey(seed)
    w = M.init_weights(key, cfg)
    b = M.init_biases(seed, cfg)
    ka, ke = jax.random.split(jax.random.fold_in(key, 9))
    post = M.Posterior(
        0.5 * jax.random.normal(ka, (S, 2, cfg.executive_z_units)),
        tuple(
            0.5 * jax.random.normal(jax.random.fold_in(ka, i), (T, S, 2, a.z_units)) for i, a in enumerate(cfg.areas)
        ),
    )
    noise = M.draw_noise(ke, cfg, T, S)
    return w, b, post, noise


def _reference_params(w, b):
    def area(aw, bias, out=None):
        p = {
            "dd": np.asarray(aw.recurrent, float),
            "dz": np.asarray(aw.latent, float),
            "top": np.asarray(aw.top_down, float),
            "prior": np.asarray(aw.prior, float),
            "bias": np.asarray(bias, float),
        }
        if out is not None:
            p["out"] = np.asarray(out, float)
        return p

    return {
        "assoc": area(w.areas[0], b[0]),
        "sensory": [area(aw, bb, o) for aw, bb, o in zip(w.areas[1:], b[1:], w.readouts)],
    }


def _bm(x):  # (T, S, ...) → (S, T, ...)
    return np.swapaxes(np.asarray(x, float), 0, 1)


@pytest.mark.parametrize("with_noise", [False, True])
def test_generate_matches_numpy_transcription(with_noise):
    cfg = tiny_model()
    w, b, post, noise = _random_network(0, cfg)
    if not with_noise:
        noise = M.zero_noise(cfg, 12, 3)
    traj = M.generate(w, b, cfg, post, noise)
    a = {"assoc": _bm(post.areas[0]), "sensory": [_bm(x) for x in post.areas[1:]]}
    eps = {"exe": _bm(noise.executive), "areas": [_bm(x) for x in noise.areas]} if with_noise else None
    ref = reference_run(_reference_params(w, b), np.asarray(post.executive, float), a, eps)
    for k in range(len(cfg.areas)):
        np.testing.assert_allclose(_bm(traj.d[k]), ref["d"][k], atol=2e-5)
        np.testing.assert_allclose(_bm(traj.prior[k].mu), ref["mu_p"][k], atol=2e-5)
        np.testing.assert_allclose(_bm(traj.prior[k].sigma), ref["sigma_p"][k], rtol=2e-5)
    for k in range(len(cfg.sensory)):
        np.testing.assert_allclose(_bm(traj.predictions[k]), ref["pred"][k], atol=2e-5)


def test_sample_over_steps_is_the_broadcast_sample_and_its_gradient():
    rng = np.random.default_rng(5)
    mu, sigma = (jnp.asarray(rng.standard_normal((7, 2)), jnp.float32) for _ in range(2))
    eps, g = (jnp.asarray(rng.standard_normal((30, 7, 2)), jnp.float32) for _ in range(2))
    sigma = jnp.exp(sigma)
    broadcast = lambda mu, sigma, eps: M.sample(M.Gaussian(mu, sigma), eps)  # broadcast over the steps
    over_steps = lambda mu, sigma, eps: M.sample_over_steps(M.Gaussian(mu, sigma), eps)
    np.testing.assert_array_equal(over_steps(mu, sigma, eps), broadcast(mu, sigma, eps))
    _, vjp_steps = jax.vjp(over_steps, mu, sigma, eps)
    _, vjp_broadcast = jax.vjp(broadcast, mu, sigma, eps)
    for a, b in zip(vjp_steps(g), vjp_broadcast(g)):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(vjp_steps(g)[1], np.sum(np.asarray(g) * np.asarray(eps), axis=0), rtol=1e-5, atol=1e-5)


def test_prior_at_first_step_is_standard_normal():
    cfg = tiny_model()
    w, b, post, noise = _random_network(1, cfg)
    traj = M.generate(w, b, cfg, post, noise)
    for p in traj.prior:
        np.testing.assert_allclose(p.mu[0], 0.0, atol=1e-7)
        np.testing.assert_allclose(p.sigma[0], 1.0, atol=1e-7)


def test_no_executive_area():
    cfg = tiny_model(executive_z_units=0)
    w, b, post, noise = _random_network(2, cfg)
    traj = M.generate(w, b, cfg, post, noise)
    assert traj.executive_posterior.mu.shape == (3, 0)
    assert np.isfinite(np.asarray(traj.d[0])).all()


def test_prior_pass_with_zero_noise_reproduces_its_own_adaptive_variables():
    """The initial posterior is the prior's pre-activation along a prior pass: a
    posterior pass with the same latents reproduces that pass."""
    cfg = tiny_model()
    w, b, _, _ = _random_network(3, cfg)
    post = M.initial_posterior(w, b, cfg, jax.random.PRNGKey(5), 3, 12)
    exe = M.gaussian_from_adaptive(post.executive)
    zero = M.zero_noise(cfg, 12, 3)
    prior_traj, pres = M.generate_from_prior(w, b, cfg, exe, zero)
    post_traj = M.generate(w, b, cfg, M.Posterior(post.executive, pres), zero)
    for k in range(len(cfg.areas)):
        np.testing.assert_allclose(post_traj.d[k], prior_traj.d[k], atol=1e-5)
        # posterior = prior along the pass, so KL = 0
        np.testing.assert_allclose(post_traj.prior[k].mu, post_traj.posterior[k].mu, atol=1e-5)


def test_lean_reverse_pass_equals_autodiff(rng):
    T, S, D = 9, 4, 6
    W = jnp.asarray(rng.normal(size=(D, D)) * 0.4, jnp.float32)
    u = jnp.asarray(rng.normal(size=(T, S, D)), jnp.float32)
    h0 = jnp.asarray(rng.normal(size=(S, D)) * 0.1, jnp.float32)
    d0 = jnp.tanh(h0)
    keep = jnp.asarray(rng.uniform(0.4, 0.8, D), jnp.float32)
    gain = 1 - keep
    ch = jnp.asarray(rng.normal(size=(T, S, D)), jnp.float32)
    cd = jnp.asarray(rng.normal(size=(T, S, D)), jnp.float32)

    def loss(impl):
        def f(W, u, h0, d0):
            hs, ds = leaky_recurrence(W, u, h0, d0, keep, gain, impl)
            return jnp.sum(hs * ch) + jnp.sum(jnp.sin(ds) * cd)

        return f

    g1 = jax.grad(loss("custom"), argnums=(0, 1, 2, 3))(W, u, h0, d0)
    g2 = jax.grad(loss("autodiff"), argnums=(0, 1, 2, 3))(W, u, h0, d0)
    for a, b in zip(g1, g2):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_free_energy_gradient_matches_finite_differences():
    cfg = tiny_model()
    with jax.enable_x64(True):
        w, b, post, noise = _random_network(4, cfg, T=6, S=2)
        to64 = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), t)
        w, b, post, noise = to64(w), to64(b), to64(post), to64(noise)
        targets = jnp.asarray(np.random.default_rng(0).uniform(-0.8, 0.8, size=(6, 2, 5)))

        def F(w, post):
            traj = M.generate(w, b, cfg, post, noise)
            return free_energy(free_energy_terms(traj, targets, cfg), cfg)

        F = jax.jit(F)
        gw, gp = jax.grad(F, argnums=(0, 1))(w, post)
        rng = np.random.default_rng(3)
        # perturb a random entry of every leaf, weights and adaptive variables alike
        _check_finite_differences(lambda tree: F(tree, post), w, gw, rng)
        _check_finite_differences(lambda tree: F(w, tree), post, gp, rng)


def _check_finite_differences(fn, tree, grads, rng, eps=1e-6):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    for i, (leaf, grad) in enumerate(zip(leaves, jax.tree_util.tree_leaves(grads))):
        leaf = np.asarray(leaf)
        if leaf.size == 0:
            continue
        idx = tuple(rng.integers(0, s) for s in leaf.shape)
        shifted = []
        for sign in (1, -1):
            x = leaf.copy()
            x[idx] += sign * eps
            shifted.append(fn(jax.tree_util.tree_unflatten(treedef, leaves[:i] + [jnp.asarray(x)] + leaves[i + 1 :])))
        fd = (shifted[0] - shifted[1]) / (2 * eps)
        np.testing.assert_allclose(np.asarray(grad)[idx], fd, rtol=1e-5, atol=1e-7)


def test_trajectory_arrays_are_keyed_by_area_name():
    cfg = tiny_model()
    w, b, post, noise = _random_network(5, cfg, T=7, S=2)
    traj = M.generate(w, b, cfg, post, noise)
    arrays = M.trajectory_arrays(traj, cfg)
    areas = ["association", "proprioception", "exteroception"]
    per_area = ("d", "h", "posterior_mu", "posterior_sigma", "prior_mu", "prior_sigma")
    assert set(arrays) == (
        {f"{f}.{a}" for f in per_area for a in areas}
        | {"prediction.proprioception", "prediction.exteroception", "executive_mu", "executive_sigma"}
    )
    assert all(isinstance(x, np.ndarray) for x in arrays.values())
    # each name holds its own area's values
    for k, area in enumerate(areas):
        np.testing.assert_array_equal(arrays[f"d.{area}"], traj.d[k])
        np.testing.assert_array_equal(arrays[f"posterior_sigma.{area}"], traj.posterior[k].sigma)
        np.testing.assert_array_equal(arrays[f"prior_mu.{area}"], traj.prior[k].mu)
    assert arrays["prediction.exteroception"].shape == (7, 2, 2)
    assert arrays["posterior_mu.association"].shape == (7, 2, 2)
    np.testing.assert_array_equal(arrays["executive_mu"], traj.executive_posterior.mu)
    # a config of other areas does not fit the trajectory
    other = tiny_model(sensory=cfg.sensory[:1])
    with pytest.raises(ConfigError, match="3 areas"):
        M.trajectory_arrays(traj, other)
