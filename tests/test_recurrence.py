"""The native recurrence kernel against the lax.scan loops (float32 rounding), its
fallback, and the model's two paths."""

import dataclasses
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import NATIVE_REQUIRED, tiny_config
from pvrnn import _native, recurrence
from pvrnn import model as M
from pvrnn.errors import ConfigError
from pvrnn.free_energy import free_energy, free_energy_terms
from pvrnn.recurrence import leaky_recurrence, leaky_recurrence_lowrank

# In CI, where a compiler is present, the kernel must build: these tests then fail instead of skipping.
needs_native = pytest.mark.skipif(not _native.available() and not NATIVE_REQUIRED, reason=f"{_native.status()}")


def _problem(rng, N, T, S, D, Z=0):
    W = jnp.asarray(rng.uniform(-1, 1, size=(N, D, D)) / np.sqrt(D), jnp.float32)
    u = jnp.asarray(rng.normal(size=(N, T, S, D)) * 3, jnp.float32)
    L = jnp.asarray(rng.uniform(-1, 1, size=(N, D, Z)), jnp.float32)
    z = jnp.asarray(rng.normal(size=(N, T, S, Z)), jnp.float32)
    c = jnp.asarray(rng.normal(size=(N, D)) * 3, jnp.float32)
    h0 = jnp.asarray(rng.normal(size=(N, S, D)) * 0.3, jnp.float32)
    d0 = jnp.tanh(h0)
    keep = jnp.asarray(np.r_[np.full(D // 2, 0.75), np.full(D - D // 2, 0.5)], jnp.float32)
    ch = jnp.asarray(rng.normal(size=(N, T, S, D)), jnp.float32)
    cd = jnp.asarray(rng.normal(size=(N, T, S, D)), jnp.float32)
    return W, u, L, z, c, h0, d0, keep, 1 - keep, ch, cd


def _close(a, b, rtol=5e-6):
    """Equal to float32 rounding, relative to the array's scale."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    scale = max(np.max(np.abs(b)), 1e-30)
    assert np.max(np.abs(a - b)) <= rtol * scale, np.max(np.abs(a - b)) / scale


@needs_native
@pytest.mark.parametrize("N,T,S,D", [(3, 200, 48, 45), (2, 10, 8, 45), (1, 7, 5, 17), (2, 9, 3, 70)])
def test_native_equals_scan_values_and_gradients(rng, N, T, S, D):
    W, u, _, _, _, h0, d0, keep, gain, ch, cd = _problem(rng, N, T, S, D)

    def grads(impl):
        def f(W, u, h0, d0, ch, cd):
            hs, ds = leaky_recurrence(W, u, h0, d0, keep, gain, impl)
            return jnp.sum(hs * ch) + jnp.sum(jnp.sin(ds) * cd), (hs, ds)

        return jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1, 2, 3), has_aux=True)))(W, u, h0, d0, ch, cd)

    g_native, out_native = grads("native")
    g_scan, out_scan = grads("scan")
    for a, b in zip(out_native + g_native, out_scan + g_scan):
        _close(a, b)


@needs_native
def test_lowrank_native_equals_scan_and_skips_zero_cotangents(rng):
    N, T, S, D, Z = 2, 30, 6, 33, 5
    W, _, L, z, c, h0, d0, keep, gain, _, cd = _problem(rng, N, T, S, D, Z)

    def grads(impl):
        # only ds is used: the cotangent of hs is a symbolic zero
        def f(W, L, z, c, h0, d0):
            _, ds = leaky_recurrence_lowrank(W, L, z, c, h0, d0, keep, gain, impl)
            return jnp.sum(jnp.sin(ds) * cd[0])

        return jax.jit(jax.vmap(jax.value_and_grad(f, argnums=(0, 1, 2, 3, 4, 5))))(W, L, z, c, h0, d0)

    (v1, g1), (v2, g2) = grads("native"), grads("scan")
    _close(v1, v2)
    for a, b in zip(g1, g2):
        _close(a, b)


@pytest.mark.parametrize("impl", [pytest.param("native", marks=needs_native), "scan"])
def test_without_internal_states_ds_and_gradients_are_the_same_bits(rng, impl):
    """``internal=False`` (learning's pass: nothing reads hs) returns None for hs, and ds,
    the value and every gradient equal those of the pass that keeps hs, bit for bit; the
    native kernel then keeps only the last two steps' h_t."""
    N, T, S, D, Z = 2, 40, 6, 33, 5
    W, _, L, z, c, h0, d0, keep, gain, _, cd = _problem(rng, N, T, S, D, Z)

    def run(internal):
        def f(W, L, z, c, h0, d0):
            hs, ds = leaky_recurrence_lowrank(W, L, z, c, h0, d0, keep, gain, impl, internal=internal)
            assert (hs is None) == (not internal)
            return jnp.sum(jnp.sin(ds) * cd[0]), ds

        value_and_grad = jax.value_and_grad(f, argnums=(0, 1, 2, 3, 4, 5), has_aux=True)
        return jax.jit(jax.vmap(value_and_grad))(W, L, z, c, h0, d0)

    (v_kept, ds_kept), g_kept = run(True)
    (v_lean, ds_lean), g_lean = run(False)
    assert np.array_equal(ds_lean, ds_kept) and np.array_equal(v_lean, v_kept)
    for a, b in zip(g_lean, g_kept):
        assert np.array_equal(a, b)


def _area_weights(rng, N, sizes, latents):
    """Weights shaped like a model's areas: the first area (the association) drives every
    area, each other area only itself, and each area's latents only that area; the rest
    are exact zeros, which the kernel's products skip."""
    offsets = np.r_[0, np.cumsum(sizes)]
    D, Z = int(offsets[-1]), sum(latents)
    z_offsets = np.r_[0, np.cumsum(latents)]
    W = np.zeros((N, D, D), np.float32)
    L = np.zeros((N, D, Z), np.float32)
    for a in range(len(sizes)):
        rows = slice(offsets[a], offsets[a + 1])
        for b in {0, a}:
            cols = slice(offsets[b], offsets[b + 1])
            W[:, rows, cols] = rng.uniform(-1, 1, size=(N, sizes[a], sizes[b])) / np.sqrt(D)
        L[:, rows, z_offsets[a] : z_offsets[a + 1]] = rng.uniform(-1, 1, size=(N, sizes[a], latents[a]))
    return jnp.asarray(W), jnp.asarray(L)


@needs_native
@pytest.mark.parametrize(
    "sizes,latents",
    [((15, 15, 15), (4, 1, 1)), ((10, 20, 15), (3, 1, 1)), ((7, 33, 3, 17), (2, 0, 1, 3)), ((45,), (6,))],
)
def test_native_skips_zero_blocks_and_equals_scan(rng, sizes, latents):
    """Block-structured weights (the paper's areas; areas wider than a vector; a one-area
    network with no zero blocks) give the reference's values and gradients, the cotangents
    of both hs and ds included."""
    N, T, S = 2, 12, 8
    W, L = _area_weights(rng, N, sizes, latents)
    D, Z = L.shape[1:]
    _, _, _, z, c, h0, d0, keep, gain, ch, cd = _problem(rng, N, T, S, D, Z)

    def grads(impl):
        def f(W, L, z, c, h0, d0):
            hs, ds = leaky_recurrence_lowrank(W, L, z, c, h0, d0, keep, gain, impl)
            return jnp.sum(hs * ch[0]) + jnp.sum(jnp.sin(ds) * cd[0])

        return jax.jit(jax.vmap(jax.value_and_grad(f, argnums=(0, 1, 2, 3, 4, 5))))(W, L, z, c, h0, d0)

    (v1, g1), (v2, g2) = grads("native"), grads("scan")
    _close(v1, v2)
    for a, b in zip(g1, g2):
        _close(a, b)


@needs_native
def test_native_plans_new_weights_anew(rng):
    """The kernel keeps each batch element's plan of its weights between calls; other
    weights of the same shapes (one entry changed, a block zeroed, all of them) are
    planned again."""
    N, T, S = 2, 6, 4
    W, L = _area_weights(rng, N, (15, 15, 15), (4, 1, 1))
    D, Z = L.shape[1:]
    _, _, _, z, c, h0, d0, keep, gain, _, _ = _problem(rng, N, T, S, D, Z)
    W2, L2 = _area_weights(rng, N, (15, 15, 15), (4, 1, 1))
    run = jax.jit(jax.vmap(leaky_recurrence_lowrank, in_axes=(0, 0, 0, 0, 0, 0, None, None, None)), static_argnums=8)
    variants = [(W, L), (W2, L2), (W, L), (W.at[:, 20, 3].add(0.5), L), (W.at[:, 15:30, :15].set(0.0), L), (W, L)]
    for Wv, Lv in variants:
        got = run(Wv, Lv, z, c, h0, d0, keep, gain, "native")
        want = run(Wv, Lv, z, c, h0, d0, keep, gain, "scan")
        for a, b in zip(got, want):
            _close(a, b)


@needs_native
def test_native_tanh_is_accurate_and_keeps_nan():
    x = jnp.linspace(-12, 12, 100001, dtype=jnp.float32)
    one = jnp.ones(1)
    _, ds = leaky_recurrence(
        jnp.zeros((1, 1)),
        x.reshape(1, -1, 1),
        jnp.zeros((x.size, 1)),
        jnp.zeros((x.size, 1)),
        jnp.zeros(1),
        one,
        "native",
    )
    ref = np.tanh(np.asarray(x, np.float64))
    ulp = np.abs(np.asarray(ds).ravel() - ref) / np.spacing(np.abs(ref).astype(np.float32))
    assert np.max(ulp) <= 2.0
    special = jnp.array([np.nan, np.inf, -np.inf], jnp.float32).reshape(1, 3, 1)
    _, ds = leaky_recurrence(
        jnp.zeros((1, 1)), special, jnp.zeros((3, 1)), jnp.zeros((3, 1)), jnp.zeros(1), one, "native"
    )
    out = np.asarray(ds).ravel()
    assert np.isnan(out[0]) and out[1] == 1.0 and out[2] == -1.0


@needs_native
def test_model_paths_agree():
    cfg = tiny_config().model
    T, S = 12, 3
    key = jax.random.PRNGKey(2)
    w = M.init_weights(key, cfg)
    b = M.init_biases(1, cfg)
    post = M.initial_posterior(w, b, cfg, jax.random.fold_in(key, 1), S, T)
    noise = M.draw_noise(jax.random.fold_in(key, 2), cfg, T, S)
    targets = jnp.asarray(np.random.default_rng(0).uniform(-0.8, 0.8, size=(T, S, cfg.sensory_dim)), jnp.float32)

    def F(w, p, impl):
        traj = M.generate(w, b, cfg, p, noise, impl=impl)
        return free_energy(free_energy_terms(traj, targets, cfg), cfg), traj

    (F1, t1), g1 = jax.jit(jax.value_and_grad(lambda w, p: F(w, p, "native"), argnums=(0, 1), has_aux=True))(w, post)
    (F2, t2), g2 = jax.jit(jax.value_and_grad(lambda w, p: F(w, p, "scan"), argnums=(0, 1), has_aux=True))(w, post)
    _close(F1, F2)
    for a, b_ in zip(jax.tree_util.tree_leaves((t1, g1)), jax.tree_util.tree_leaves((t2, g2))):
        _close(a, b_, rtol=2e-5)


def test_scan_choice_and_bad_values():
    assert not recurrence.native_selected("scan")
    with pytest.raises(ConfigError, match="model.recurrence"):
        dataclasses.replace(tiny_config().model, recurrence="fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="recurrence implementation"):
        leaky_recurrence(
            jnp.zeros((2, 2)),
            jnp.zeros((3, 1, 2)),
            jnp.zeros((1, 2)),
            jnp.zeros((1, 2)),
            jnp.ones(2),
            jnp.ones(2),
            impl="fast",
        )


def test_float64_uses_scan_with_one_warning(monkeypatch):
    assert not recurrence.native_selected("custom", jnp.float64)
    monkeypatch.setattr(recurrence, "_warned", set())
    with jax.enable_x64(True):
        W, u, h0 = jnp.zeros((2, 2), jnp.float64), jnp.ones((3, 1, 2), jnp.float64), jnp.zeros((1, 2), jnp.float64)
        half = jnp.full(2, 0.5)
        with pytest.warns(RuntimeWarning, match="computes in float32, these arrays are float64"):
            leaky_recurrence(W, u, h0, h0, half, half)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the second time: no warning
            leaky_recurrence(W, u, h0, h0, half, half)


def _cpu_flags() -> set[str] | None:
    """The CPU's feature flags from /proc/cpuinfo (x86 Linux), else None."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    lines = [line for line in text.splitlines() if line.startswith("flags")]
    return set(lines[0].split(":", 1)[1].split()) if lines else None


@needs_native
def test_vectors_are_held_as_the_cpu_allows():
    # with AVX2 but no AVX-512, a 16-lane vector must be a register pair: GCC's own
    # lowering of 64-byte vectors made the kernels slower than the plain-JAX path
    flags = _cpu_flags()
    if flags is None:
        pytest.skip("no x86 CPU flags in /proc/cpuinfo")
    expected = "AVX-512" if "avx512f" in flags else "AVX2-pair" if "avx2" in flags else "generic"
    assert _native.vector_kind() == expected
    assert f"({expected} vectors)" in _native.status()


def test_missing_compiler_falls_back_with_a_warning(monkeypatch, tmp_path):
    # a fresh loader state, no compiler on the PATH, an empty cache: scan, one warning
    monkeypatch.setattr(_native, "_state", {})
    monkeypatch.setenv("PVRNN_NATIVE_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", "")
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.warns(RuntimeWarning, match="native recurrence kernel is unavailable"):
        assert not _native.available()
    assert not recurrence.native_selected("custom")
    assert "no C++ compiler" in _native.status()
    hs, ds = leaky_recurrence(
        jnp.zeros((2, 2)), jnp.ones((3, 1, 2)), jnp.zeros((1, 2)), jnp.zeros((1, 2)), jnp.full(2, 0.5), jnp.full(2, 0.5)
    )
    assert np.isfinite(np.asarray(ds)).all()


@needs_native
@pytest.mark.parametrize("shape", [(200, 48, 6), (10, 8, 6), (7,), (33, 1001)])
def test_native_normal_draws_are_jax_random_normal(shape):
    from pvrnn._native.normal import native_used, standard_normal

    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), 99))(jnp.arange(3))
    assert native_used(keys[0])
    a = np.asarray(jax.jit(jax.vmap(lambda k: standard_normal(k, shape)))(keys))
    b = np.asarray(jax.jit(jax.vmap(lambda k: jax.random.normal(k, shape)))(keys))
    # the same threefry bits and uniforms; erfinv within a few ulp of XLA's
    ulp = np.abs(a - b) / np.spacing(np.abs(b))
    assert np.max(ulp) <= 4
    assert np.mean(a == b) > 0.8


def test_noise_choice_uses_jax_random():
    from pvrnn._native import normal

    key = jax.random.PRNGKey(4)
    np.testing.assert_array_equal(normal.standard_normal(key, (5, 3), "jax"), jax.random.normal(key, (5, 3)))
    cfg = dataclasses.replace(tiny_config().model, noise="jax")
    drawn = M.draw_noise(key, cfg, 5, 3)
    sizes = [cfg.executive_z_units] + [a.z_units for a in cfg.areas]
    np.testing.assert_array_equal(drawn.executive, jax.random.normal(key, (5, 3, sum(sizes)))[..., : sizes[0]])
    with pytest.raises(ValueError, match="noise: expected one of"):
        normal.standard_normal(key, (2,), "bogus")
