"""The free energy's terms from the native kernel (pvrnn.step_terms) against the
reference (pvrnn.free_energy.free_energy_terms of pvrnn.model.generate): values and
gradients to 1e-5 relative, on the paper's model and on other shapes of it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import NATIVE_REQUIRED, tiny_model
from pvrnn import _native, step_terms
from pvrnn import model as M
from pvrnn.config import AreaConfig, ModelConfig
from pvrnn.config import TestConfig as PhaseConfig
from pvrnn.free_energy import free_energy, free_energy_terms, window_executive_weight

needs_native = pytest.mark.skipif(not _native.available() and not NATIVE_REQUIRED, reason=f"{_native.status()}")

PAPER = ModelConfig()


def _with_area(config: ModelConfig, name: str, **changes) -> ModelConfig:
    if name == "association":
        return dataclasses.replace(config, association=dataclasses.replace(config.association, **changes))
    sensory = tuple(dataclasses.replace(a, **changes) if a.name == name else a for a in config.sensory)
    return dataclasses.replace(config, sensory=sensory)


def _all_areas(config: ModelConfig, **changes) -> ModelConfig:
    return dataclasses.replace(
        config,
        association=dataclasses.replace(config.association, **changes),
        sensory=tuple(dataclasses.replace(a, **changes) for a in config.sensory),
    )


CONFIGS = {
    "paper": PAPER,
    "no executive latents": dataclasses.replace(PAPER, executive_z_units=0),
    "5 association latents": _with_area(PAPER, "association", z_units=5),
    "one timescale": _all_areas(PAPER, tau=(2.0,)),
    "third sensory area": dataclasses.replace(
        PAPER, sensory=PAPER.sensory + (AreaConfig("interoception", d_units=15, z_units=1, dim=1),)
    ),
    "d = 10": _all_areas(PAPER, d_units=10),
    "d = 20": _all_areas(PAPER, d_units=20),
    "tiny": tiny_model(),
}


def _network(config: ModelConfig, T: int, S: int, seed: int = 0):
    key = jax.random.PRNGKey(seed)
    weights = M.init_weights(key, config)
    biases = M.init_biases(seed, config)
    posterior = M.initial_posterior(weights, biases, config, jax.random.fold_in(key, 1), S, T)
    # a posterior away from the prior, so that every KL term and its gradient is non-zero
    posterior = jax.tree.map(lambda a: a + 0.3 * jax.random.normal(jax.random.fold_in(key, a.size), a.shape), posterior)
    noise = M.draw_noise(jax.random.fold_in(key, 2), config, T, S)
    targets = 0.8 * jnp.sin(jnp.arange(T * S * config.sensory_dim, dtype=jnp.float32)).reshape(T, S, -1)
    return weights, biases, posterior, noise, targets


def _start(config: ModelConfig, S: int, seed: int = 3) -> M.State:
    ds = tuple(
        jnp.tanh(jax.random.normal(jax.random.PRNGKey(seed + i), (S, a.d_units))) for i, a in enumerate(config.areas)
    )
    return M.State(ds, ds)


def _close(a, b, rtol=1e-5):
    """Equal to ``rtol`` relative to the array's scale."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    if not a.size:
        return
    scale = max(float(np.max(np.abs(b))), 1e-30)
    assert float(np.max(np.abs(a - b))) <= rtol * scale, float(np.max(np.abs(a - b))) / scale


def _terms_and_grads(config, weights, biases, posterior, noise, targets, start, how):
    def F(trainable):
        w, p = trainable
        if how == "reference":
            terms = free_energy_terms(M.generate(w, b, config, p, noise, start=start), targets, config)
        else:
            terms = step_terms.pass_terms(w, b, config, p, noise, targets, start=start)
        return free_energy(terms, config), terms

    b = biases
    (value, terms), grads = jax.jit(jax.value_and_grad(F, has_aux=True))((weights, posterior))
    return value, terms, grads


#: (steps, sequences) on which every config is checked: 5 sequences fill part of one
#: vector of lanes, 17 one vector and one lane more.
SHAPES = [(12, 5), (9, 17)]
#: Fewer steps than the kernel's ring of three states (T = 1 and 2), checked on the
#: configs whose areas differ most: the ring's edge is the same code for every config.
EDGE_SHAPES = [(1, 5), (2, 16)]
EDGE_CONFIGS = ("paper", "no executive latents", "tiny")


def cases(edge_shapes: list[tuple[int, int]]) -> list:
    """Parameters (name, T, S): every config on SHAPES, EDGE_CONFIGS also on ``edge_shapes``
    (each case compiles its own programs, the most of this suite's time)."""
    grid = [(n, T, S) for n in CONFIGS for T, S in SHAPES]
    grid += [(n, T, S) for n in EDGE_CONFIGS for T, S in edge_shapes]
    return [pytest.param(n, T, S, id=f"{T}-{S}-{n}") for n, T, S in grid]


@needs_native
@pytest.mark.parametrize("name,T,S", cases(EDGE_SHAPES))
def test_native_terms_equal_the_reference(name, T, S):
    config = CONFIGS[name]
    weights, biases, posterior, noise, targets = _network(config, T, S)
    start = M.initial_state(config, S) if S == 5 else _start(config, S)
    ref = _terms_and_grads(config, weights, biases, posterior, noise, targets, start, "reference")
    fused = _terms_and_grads(config, weights, biases, posterior, noise, targets, start, "native")
    assert M.native_selected()
    _close(fused[0], ref[0])
    for a, b in zip(
        jax.tree.leaves(fused[1]) + jax.tree.leaves(fused[2]), jax.tree.leaves(ref[1]) + jax.tree.leaves(ref[2])
    ):
        _close(a, b)
    # every gradient is really there: no leaf of the reference is all zeros where ours is too by accident
    # (with one step some weights, e.g. the association's recurrence, reach no term at all)
    if T > 1:
        assert all(float(jnp.max(jnp.abs(g))) > 0 for g in jax.tree.leaves(ref[2]) if g.size)


@needs_native
def test_native_terms_vmapped_over_networks_equal_each_network_alone():
    config, T, S = PAPER, 10, 6
    nets = [_network(config, T, S, seed) for seed in (0, 1, 2)]
    stack = lambda i: jax.tree.map(lambda *xs: jnp.stack(xs), *[n[i] for n in nets])

    def one(w, b, p, e):
        return step_terms.pass_terms(w, b, config, p, e, nets[0][4]).kl

    batched = jax.jit(jax.vmap(one))(stack(0), stack(1), stack(2), stack(3))
    for i, n in enumerate(nets):
        alone = jax.jit(one)(n[0], n[1], n[2], n[3])
        for a, b in zip(batched, alone):
            np.testing.assert_array_equal(np.asarray(a[i]), np.asarray(b))


@needs_native
def test_kernel_equals_its_jax_formulas_in_values_and_vjp():
    config, T, S = CONFIGS["third sensory area"], 8, 19
    weights, biases, posterior, noise, targets = _network(config, T, S)
    z_exe, zs, _, _ = M.posterior_samples(posterior, noise)
    start = _start(config, S)
    _, ds, _, d0 = M.staggered_states(weights, biases, config, z_exe, zs, start)
    operands = (ds, d0, jnp.concatenate(start.d, -1), jnp.concatenate(posterior.areas, -1))
    matrices = step_terms.term_matrices(weights, config)
    layout = step_terms._layout(config)
    cot = (jnp.cos(jnp.arange(T * S * 4.0)).reshape(T, S, 4), jnp.sin(jnp.arange(T * S * 3.0)).reshape(T, S, 3))

    def run(native):
        def f(*ops):
            return step_terms._step_sums((*layout, native), *ops[:4], targets, *ops[4:])

        out, vjp = jax.vjp(f, *operands, *matrices)
        return out, vjp(cot)

    (kl, pe), grads = run(True)
    (kl_ref, pe_ref), grads_ref = run(False)
    _close(kl, kl_ref)
    _close(pe, pe_ref)
    for a, b in zip(grads, grads_ref):
        _close(a, b)


@needs_native
def test_test_phase_window_free_energy_uses_the_native_terms():
    # the window's F, masked and with the executive weighted per window, equals the reference's
    config, H, K = PAPER, 10, 7
    weights, biases, posterior, noise, targets = _network(config, H, K)
    start = _start(config, K)
    valid = (jnp.arange(H) <= 6).astype(jnp.float32)
    exe_w = window_executive_weight(PhaseConfig(), jnp.int32(3), H) * valid

    def F(p, how):
        if how == "reference":
            terms = free_energy_terms(M.generate(weights, biases, config, p, noise, start=start), targets, config)
        else:
            terms = step_terms.pass_terms(weights, biases, config, p, noise, targets, start=start)
        return free_energy(terms, config, mask=valid[:, None], executive_weight=exe_w)

    ref, g_ref = jax.value_and_grad(F)(posterior, "reference")
    ours, g = jax.value_and_grad(F)(posterior, "native")
    _close(ours, ref)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        _close(a, b)


def test_scan_choice_and_float64_use_the_reference_path():
    config, T, S = dataclasses.replace(tiny_model(), recurrence="scan"), 6, 3
    weights, biases, posterior, noise, targets = _network(config, T, S)
    ours = step_terms.pass_terms(weights, biases, config, posterior, noise, targets)
    ref = free_energy_terms(M.generate(weights, biases, config, posterior, noise), targets, config)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_float64_falls_back_to_the_reference_with_one_warning(monkeypatch):
    from pvrnn import recurrence

    monkeypatch.setattr(recurrence, "_warned", set())
    config, T, S = tiny_model(), 5, 2
    with jax.enable_x64(True):
        weights, biases, posterior, noise, targets = jax.tree.map(
            lambda a: a.astype(jnp.float64), _network(config, T, S)
        )
        with pytest.warns(RuntimeWarning, match="computes in float32, these arrays are float64"):
            ours = step_terms.pass_terms(weights, biases, config, posterior, noise, targets)
        ref = free_energy_terms(M.generate(weights, biases, config, posterior, noise, impl="scan"), targets, config)
        for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(ref)):
            assert a.dtype == jnp.float64
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
