"""The test phase's inference in one native call (pvrnn.window_inference) against the
JAX loop of Adam steps (pvrnn.inference): the adaptive variables after the iterations
agree to 1e-5 of their scale, on the paper's model and on other shapes of it, with
the test phase's options that change the free energy or the inferred areas."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import NATIVE_REQUIRED
from pvrnn import _native, inference, window_inference
from pvrnn import free_energy as free_energy_module
from pvrnn import model as M
from pvrnn.config import ModelConfig
from pvrnn.config import TestConfig as PhaseConfig
from test_step_terms import CONFIGS

needs_native = pytest.mark.skipif(not _native.available() and not NATIVE_REQUIRED, reason=f"{_native.status()}")


def _step(model: ModelConfig, test: PhaseConfig, t: int, K: int = 3, seed: int = 0):
    """A network and the loop state of step t: a full window of random adaptive variables,
    sensations and carried state (away from any fixed point, so every gradient is non-zero)."""
    key = jax.random.PRNGKey(seed)
    net = inference.Network(M.init_weights(key, model), M.init_biases(seed, model))
    rand = lambda i, shape, scale=0.5: scale * jax.random.normal(jax.random.fold_in(key, i), shape)
    H = test.window
    state = inference.start(
        model,
        test,
        tuple(jnp.zeros((2, a.z_units)) for a in model.areas),
        jnp.zeros((2, model.executive_z_units)),
        K,
        key,
    )
    carried = M.State(
        tuple(rand(30 + i, (K, a.d_units)) for i, a in enumerate(model.areas)),
        tuple(jnp.tanh(rand(40 + i, (K, a.d_units), 1.0)) for i, a in enumerate(model.areas)),
    )
    return net, dataclasses.replace(
        state,
        t=jnp.int32(t),
        start=jnp.int32(max(t - (H - 1), 0)),
        window=tuple(rand(10 + i, (H, K, 2, a.z_units)) for i, a in enumerate(model.areas)),
        executive=rand(20, (K, 2, model.executive_z_units)),
        targets=jax.random.uniform(jax.random.fold_in(key, 21), (H, K, model.sensory_dim), minval=-0.8, maxval=0.8),
        carried=carried,
    )


def _both(model: ModelConfig, test: PhaseConfig, t: int, **kw):
    net, state = _step(model, test, t, **kw)
    n = jnp.where(state.t >= test.window - 1, test.iterations, 0)
    native = jax.jit(lambda s: inference._infer_native(net, model, test, s, n))(state)
    reference = jax.jit(lambda s: inference._infer_jax(net, model, test, s, n))(state)
    return native, reference, state


def _assert_close(native, reference):
    for got, want in zip(jax.tree.leaves(native), jax.tree.leaves(reference)):
        got, want = np.asarray(got), np.asarray(want)
        scale = max(1.0, float(np.abs(want).max(initial=0.0)))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * scale)


@needs_native
@pytest.mark.parametrize("name", list(CONFIGS))
def test_native_inference_equals_the_jax_loop(name):
    model = CONFIGS[name]
    test = PhaseConfig(iterations=20)
    native, reference, state = _both(model, test, t=test.window + 3)
    _assert_close(native, reference)
    # the iterations moved every inferred variable
    for got, before in zip(jax.tree.leaves(native), jax.tree.leaves(state.window) + [state.executive]):
        if got.size:
            assert np.abs(np.asarray(got) - np.asarray(before)).max() > 1e-3


@needs_native
@pytest.mark.parametrize(
    "changes",
    [
        {"executive_kl": "every_step"},
        {"published_quirks": True},
        {"infer_areas": ("association", "executive")},
        {"infer_areas": ("proprioception",)},
        {"sample": False},
        {"iterations": 50, "learning_rate": 0.02},
    ],
    ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()),
)
def test_native_inference_follows_the_test_options(changes):
    test = dataclasses.replace(PhaseConfig(iterations=10), **changes)
    for t in (test.window - 1, test.window + 4):  # the first full window, and a later one
        native, reference, state = _both(ModelConfig(), test, t=t)
        _assert_close(native, reference)
    if "infer_areas" in changes:
        names = set(changes["infer_areas"])
        kept = [a.name not in names for a in ModelConfig().areas] + ["executive" not in names]
        for same, got, before in zip(kept, jax.tree.leaves(native), jax.tree.leaves(state.window) + [state.executive]):
            assert np.array_equal(np.asarray(got), np.asarray(before)) == same


@needs_native
def test_no_inference_before_the_window_is_full():
    test = PhaseConfig(iterations=10)
    native, _, state = _both(ModelConfig(), test, t=test.window - 2)
    for got, before in zip(jax.tree.leaves(native), jax.tree.leaves(state.window) + [state.executive]):
        assert np.array_equal(np.asarray(got), np.asarray(before))


@needs_native
def test_networks_vmapped_equal_each_network_alone():
    model, test = ModelConfig(), PhaseConfig(iterations=5)
    pairs = [_step(model, test, t=test.window + 1, seed=s) for s in range(3)]
    n = jnp.int32(test.iterations)
    one = lambda net, state: inference._infer_native(net, model, test, state, n)
    nets, states = (jax.tree.map(lambda *x: jnp.stack(x), *parts) for parts in zip(*pairs))
    batched = jax.jit(jax.vmap(one))(nets, states)
    for i, (net, state) in enumerate(pairs):
        alone = jax.jit(one)(net, state)
        for got, want in zip(jax.tree.leaves(batched), jax.tree.leaves(alone)):
            assert np.array_equal(np.asarray(got)[i], np.asarray(want))


@needs_native
def test_new_weights_are_planned_anew():
    """The kernel keeps each network's plan of its weights between calls (the test phase
    calls it with the same weights at every step); other weights in the same place, one
    entry changed or all of them, get their own plan."""
    model, test = ModelConfig(), PhaseConfig(iterations=5)
    t = test.window + 1
    net0, state = _step(model, test, t, seed=0)
    net1, _ = _step(model, test, t, seed=1)
    scaled = dataclasses.replace(net0, weights=jax.tree.map(lambda w: 1.5 * w, net0.weights))
    leaves, tree = jax.tree.flatten(net0.weights)
    one_entry = jax.tree.unflatten(tree, [leaves[0].at[(0,) * leaves[0].ndim].add(0.5)] + leaves[1:])
    n = jnp.int32(test.iterations)
    native = jax.jit(lambda net, s: inference._infer_native(net, model, test, s, n))
    reference = jax.jit(lambda net, s: inference._infer_jax(net, model, test, s, n))
    for net in (net0, net1, net0, scaled, dataclasses.replace(net0, weights=one_entry), net0):
        _assert_close(native(net, state), reference(net, state))


def test_sum_coefficients_are_the_free_energy_weights():
    """∂F/∂(per-step sums) = mask · meta-prior / z for the KL, mask · pe_factor / dim for
    the errors, and W_C Σ_t e_t mask_t / z_C for the executive."""
    model = ModelConfig()
    mask = jnp.asarray([1.0, 1.0, 0.0])[:, None]
    exe_w = jnp.asarray([1.0, 0.0, 1.0])
    gkl, gpe, gexe = free_energy_module.sum_coefficients(model, 3, 2, mask, exe_w)
    for a, area in enumerate(model.areas):
        np.testing.assert_allclose(gkl[..., a], mask * np.ones((3, 2)) * area.meta_prior / area.z_units, rtol=1e-6)
    for k, area in enumerate(model.sensory):
        np.testing.assert_allclose(gpe[..., k], mask * np.ones((3, 2)) * model.pe_factor / area.dim, rtol=1e-6)
    expected = model.executive_meta_prior * float(jnp.sum(exe_w * mask[:, 0])) / model.executive_z_units
    np.testing.assert_allclose(gexe, np.full(2, expected), rtol=1e-6)


def test_a_weighting_that_is_not_linear_runs_the_jax_loop(monkeypatch):
    window_inference._warned.clear()
    assert free_energy_module.weighting_is_linear(ModelConfig())
    squared = lambda terms, config, mask=None, executive_weight=None: jnp.sum(
        jnp.stack([jnp.sum(k**2) for k in terms.kl])
    )
    monkeypatch.setattr(free_energy_module, "free_energy", squared)
    assert not free_energy_module.weighting_is_linear(ModelConfig())
    with pytest.warns(RuntimeWarning, match="not linear"):
        assert not window_inference.applies(ModelConfig())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once only
        assert not window_inference.applies(ModelConfig())


def test_the_scan_choice_runs_the_jax_loop():
    assert not window_inference.applies(dataclasses.replace(ModelConfig(), recurrence="scan"))


def test_float64_runs_the_jax_loop_with_one_warning(monkeypatch):
    from pvrnn import recurrence

    monkeypatch.setattr(recurrence, "_warned", set())
    model, test = ModelConfig(), PhaseConfig(iterations=3)
    with jax.enable_x64(True):
        wide = lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a
        net, state = jax.tree.map(wide, _step(model, test, t=test.window + 1))
        with pytest.warns(RuntimeWarning, match="computes in float32, these arrays are float64"):
            got = inference.infer(net, model, test, state)
        n = jnp.int32(test.iterations)
        want = inference._infer_jax(net, model, test, state, n)
        for a, b in zip(jax.tree.leaves((got.window, got.executive)), jax.tree.leaves(want)):
            assert a.dtype == jnp.float64
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
