"""F of a pass as learning differentiates it (pvrnn.step_terms.pass_free_energy): on the
native path the terms' reverse pass runs once, with F's derivatives by the per-step sums
known before it, and gives the sums' values too. Value and gradient against the
reference (free_energy of the trajectory's terms) to 1e-5 relative, on the paper's model
and the shapes of tests/test_step_terms.py, and against free_energy(pass_terms(...))."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import NATIVE_REQUIRED
from pvrnn import _native, step_terms
from pvrnn import free_energy as free_energy_module
from pvrnn import model as M
from pvrnn.config import TestConfig as PhaseConfig
from pvrnn.free_energy import free_energy, free_energy_terms, window_executive_weight
from test_step_terms import CONFIGS, PAPER, _close, _network, _start, cases

needs_native = pytest.mark.skipif(not _native.available() and not NATIVE_REQUIRED, reason=f"{_native.status()}")


def _value_and_grad(config, net, start, how, mask=None, executive_weight=None):
    weights, biases, posterior, noise, targets = net

    def F(trainable):
        w, p = trainable
        if how == "pass_free_energy":
            return step_terms.pass_free_energy(w, biases, config, p, noise, targets, mask, executive_weight, start)
        if how == "pass_terms":
            terms = step_terms.pass_terms(w, biases, config, p, noise, targets, start=start)
        else:
            terms = free_energy_terms(M.generate(w, biases, config, p, noise, start=start), targets, config)
        return free_energy(terms, config, mask, executive_weight), terms

    (value, terms), grads = jax.jit(jax.value_and_grad(F, has_aux=True))((weights, posterior))
    return value, terms, grads


def _all_close(got, want):
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        _close(a, b)


@needs_native
@pytest.mark.parametrize("name,T,S", cases([(1, 5)]))
def test_pass_free_energy_equals_the_reference(name, T, S):
    config = CONFIGS[name]
    net = _network(config, T, S)
    start = M.initial_state(config, S) if S == 5 else _start(config, S)
    ours = _value_and_grad(config, net, start, "pass_free_energy")
    ref = _value_and_grad(config, net, start, "reference")
    _close(ours[0], ref[0])
    _all_close(ours[1], ref[1])
    _all_close(ours[2], ref[2])
    # and the terms' forward pass: the same sums in the same order, up to the compiler's
    # contraction of the formulas into fused multiply-adds, which differs between the passes
    lean = _value_and_grad(config, net, start, "pass_terms")
    _close(ours[0], lean[0], rtol=1e-6)
    for a, b in zip(
        jax.tree.leaves(ours[1]) + jax.tree.leaves(ours[2]), jax.tree.leaves(lean[1]) + jax.tree.leaves(lean[2])
    ):
        _close(a, b, rtol=1e-6)


@needs_native
def test_a_masked_window_with_its_executive_weight_equals_the_reference():
    config, H, K = PAPER, 10, 7
    net = _network(config, H, K)
    start = _start(config, K)
    valid = (jnp.arange(H) <= 6).astype(jnp.float32)
    exe_w = window_executive_weight(PhaseConfig(), jnp.int32(3), H) * valid
    ours = _value_and_grad(config, net, start, "pass_free_energy", valid[:, None], exe_w)
    ref = _value_and_grad(config, net, start, "reference", valid[:, None], exe_w)
    _close(ours[0], ref[0])
    _all_close(ours[2], ref[2])


@needs_native
def test_the_gradient_scales_with_the_cotangent():
    # the reverse pass runs before the cotangent is known; it is applied after
    config, T, S = PAPER, 8, 6
    weights, biases, posterior, noise, targets = _network(config, T, S)

    def F(p):
        return step_terms.pass_free_energy(weights, biases, config, p, noise, targets)[0]

    value, vjp = jax.vjp(F, posterior)
    (once,) = vjp(jnp.float32(1.0))
    (scaled,) = vjp(jnp.float32(-2.5))
    for a, b in zip(jax.tree.leaves(scaled), jax.tree.leaves(once)):
        _close(a, -2.5 * b, rtol=1e-6)
    assert float(jnp.max(jnp.abs(once.areas[0]))) > 0


@needs_native
def test_vmapped_networks_equal_each_network_alone():
    config, T, S = PAPER, 10, 6
    nets = [_network(config, T, S, seed) for seed in (0, 1, 2)]
    stack = lambda i: jax.tree.map(lambda *xs: jnp.stack(xs), *[n[i] for n in nets])

    def one(w, b, p, e):
        return jax.value_and_grad(lambda p: step_terms.pass_free_energy(w, b, config, p, e, nets[0][4])[0])(p)

    batched = jax.jit(jax.vmap(one))(stack(0), stack(1), stack(2), stack(3))
    for i, n in enumerate(nets):
        alone = jax.jit(one)(n[0], n[1], n[2], n[3])
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(alone)):
            np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b))


@needs_native
def test_the_kernels_reverse_with_sums_equals_its_jax_formulas():
    # the platforms without the kernel run the same formulas as JAX operations
    config, T, S = CONFIGS["third sensory area"], 8, 19
    weights, biases, posterior, noise, targets = _network(config, T, S)
    start = _start(config, S)
    operands, _ = step_terms._sum_operands(weights, biases, config, posterior, noise, targets, start, "custom")
    layout = (*step_terms._layout(config), True)
    g_kl = jnp.cos(jnp.arange(T * S * 4.0)).reshape(T, S, 4)
    g_pe = jnp.sin(jnp.arange(T * S * 3.0)).reshape(T, S, 3)
    native = step_terms._reverse_with_sums_native(layout, operands, g_kl, g_pe)
    jax_ops = step_terms._reverse_with_sums_equivalent(layout, operands, g_kl, g_pe)
    _all_close(native, jax_ops)
    # and its sums are the forward kernel's (up to fused multiply-adds)
    kl, pe = step_terms._sums_native(layout, *operands)
    _close(native[1], kl, rtol=1e-6)
    _close(native[2], pe, rtol=1e-6)


@needs_native
def test_a_weighting_that_is_not_linear_differentiates_the_terms(monkeypatch):
    config, T, S = PAPER, 6, 4
    net = _network(config, T, S)
    start = M.initial_state(config, S)

    def squared(terms, config, mask=None, executive_weight=None):
        return jnp.sum(jnp.stack([jnp.sum(k**2) for k in terms.kl])) + jnp.sum(terms.prediction_error[0] ** 2)

    monkeypatch.setattr(free_energy_module, "free_energy", squared)
    monkeypatch.setattr(step_terms, "free_energy", squared)
    assert not free_energy_module.weighting_is_linear(config)
    ours = _value_and_grad(config, net, start, "pass_free_energy")
    weights, biases, posterior, noise, targets = net

    def ref(trainable):
        w, p = trainable
        return squared(free_energy_terms(M.generate(w, biases, config, p, noise, start=start), targets, config), config)

    want, g_want = jax.value_and_grad(ref)((weights, posterior))
    _close(ours[0], want)
    _all_close(ours[2], g_want)


def _pass_gradients(config, net, start, fused):
    """The gradient of the slope's zero (F's share through the per-step sums) by the weights
    and the posterior: learning's fused kernel, or the terms' and the recurrence's kernels apart."""
    weights, biases, posterior, noise, targets = net
    T, S = targets.shape[:2]
    g_kl, g_pe, _ = free_energy_module.sum_coefficients(
        config, T, S, jnp.ones((T, 1)), free_energy_module.executive_weight_once(T)
    )
    layout = (*step_terms._layout(config), True)

    def zero(trainable):
        w, p = trainable
        if fused:
            loop, operands, _ = step_terms._pass_operands(w, biases, config, p, noise, targets, start)
            structure = M.loop_structure(w, config)
            return step_terms._pass_with_slope(layout, g_kl, g_pe, structure, loop, *operands)[0]
        operands, _ = step_terms._sum_operands(w, biases, config, p, noise, targets, start, "native")
        return step_terms._sums_with_slope(layout, g_kl, g_pe, *operands)[0]

    return jax.jit(jax.grad(zero))((weights, posterior))


@needs_native
@pytest.mark.parametrize("name,T,S", cases([(1, 5), (2, 16)]))
def test_the_fused_reverse_pass_gives_the_kernels_apart(name, T, S):
    # learning's one kernel (the recurrence in the terms' layout, the terms' reverse inside
    # the recurrence's) sums in another order than the two passes run one after the other
    config = CONFIGS[name]
    net = _network(config, T, S)
    start = M.initial_state(config, S) if S == 5 else _start(config, S)
    fused = _pass_gradients(config, net, start, fused=True)
    apart = _pass_gradients(config, net, start, fused=False)
    _all_close(fused, apart)
    assert any(float(jnp.max(jnp.abs(g))) > 0 for g in jax.tree.leaves(fused))


@needs_native
def test_a_zero_weight_of_a_block_gets_its_gradient_and_the_zero_blocks_none():
    # the kernel skips the zeros that the model's structure leaves, not zeros of the
    # weights' values: an association weight that happens to be 0 still learns
    config, T, S = CONFIGS["paper"], 6, 16
    weights, biases, posterior, noise, targets = _network(config, T, S)
    assoc = weights.areas[0]
    zeroed = dataclasses.replace(assoc, recurrent=assoc.recurrent.at[:, 2].set(0.0))
    weights = dataclasses.replace(weights, areas=(zeroed, *weights.areas[1:]))
    net = (weights, biases, posterior, noise, targets)
    start = _start(config, S)
    fused = _pass_gradients(config, net, start, fused=True)
    apart = _pass_gradients(config, net, start, fused=False)
    _all_close(fused, apart)
    g_column = np.asarray(fused[0].areas[0].recurrent[:, 2])
    assert np.all(g_column != 0)

    # the kernel's own result: nothing outside W's and L's blocks
    layout = (*step_terms._layout(config), True)
    g_kl, g_pe, _ = free_energy_module.sum_coefficients(
        config, T, S, jnp.ones((T, 1)), free_energy_module.executive_weight_once(T)
    )
    loop, operands, _ = step_terms._pass_operands(weights, biases, config, posterior, noise, targets, start)
    structure = M.loop_structure(weights, config)
    (g_W, g_L, *_), _, _ = step_terms._pass_reverse_native(layout, structure, loop, operands, g_kl, g_pe)
    w_in, l_in = (np.asarray(x) for x in structure)
    assert np.all(np.asarray(g_W)[w_in == 0] == 0) and np.all(np.asarray(g_L)[l_in == 0] == 0)
    assert np.count_nonzero(np.asarray(g_W)[w_in == 1]) > 0.9 * np.count_nonzero(w_in)


@needs_native
def test_the_fused_reverse_pass_equals_its_jax_formulas():
    # the platforms without the kernel run the two passes' formulas as JAX operations
    config, T, S = CONFIGS["third sensory area"], 8, 19
    weights, biases, posterior, noise, targets = _network(config, T, S)
    loop, operands, _ = step_terms._pass_operands(weights, biases, config, posterior, noise, targets, _start(config, S))
    layout = (*step_terms._layout(config), True)
    g_kl = jnp.cos(jnp.arange(T * S * 4.0)).reshape(T, S, 4)
    g_pe = jnp.sin(jnp.arange(T * S * 3.0)).reshape(T, S, 3)
    structure = M.loop_structure(weights, config)
    native = step_terms._pass_reverse_native(layout, structure, loop, operands, g_kl, g_pe)
    jax_ops = step_terms._pass_reverse_equivalent(layout, structure, loop, operands, g_kl, g_pe)
    _all_close(native, jax_ops)
    assert all(float(jnp.max(jnp.abs(g))) > 0 for g in jax.tree.leaves(native[0]))
