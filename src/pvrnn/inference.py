"""Online inference: the network's side of the closed-loop test phase
([docs/model.md#test-phase](../model.md#test-phase)).

The weights are fixed. At every step t the network

1. *proposes* ([`propose`][pvrnn.inference.propose]): it regenerates its window and predicts every
   sensory area at step t; the environment acts on one of these predictions (the
   arm: the proprioceptive one, the PID's goal). By default (``test.goal =
   "sampled"``, as the published code) the pass is that of the step's first
   inference iteration, which samples the latents and starts the new step's
   posterior at its prior along that pass;
2. the environment acts and senses ([`pvrnn.environment`][pvrnn.environment]; the paper's arm in
   [`pvrnn.arm`][pvrnn.arm]);
3. *observes* ([`observe`][pvrnn.inference.observe]): the sensation enters the window, the window's (and
   the executive's) adaptive variables are optimised by Adam for ``iterations``
   steps on the free energy of the window ([`window_free_energy`][pvrnn.inference.window_free_energy], from
   [`pvrnn.free_energy`][pvrnn.free_energy]; optimiser state reset), the window's final
   (postdicted) values are recorded, and the next step's posterior is initialised
   from its prior; once the window is full it slides by one, the state before it
   becoming its old first step.

[`pvrnn.closed_loop`][pvrnn.closed_loop] runs this loop for every network and trial in one compiled
program; [`start`][pvrnn.inference.start], [`propose`][pvrnn.inference.propose] and [`observe`][pvrnn.inference.observe]
drive it step by step
from a notebook.

Shapes: K trials, T steps, H window, D sensations. Recorded arrays are (T, K, ...).
Postdicted values come from a posterior-mean (noise-free) pass over the window, or
from a sampled pass under ``test.published_quirks`` ([docs/semantics.md](../semantics.md)).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import window_inference
from .config import ConfigError, ModelConfig, TestConfig
from .free_energy import (
    free_energy,
    free_energy_per_step,
    free_energy_terms,
    kl_divergence,
    standard_normal_like,
    sum_coefficients,
    window_executive_weight,
)
from .model import (
    Noise,
    Posterior,
    State,
    Weights,
    draw_noise,
    generate,
    initial_state,
    prior_preactivation,
    pytree_dataclass,
    zero_noise,
)
from .step_terms import pass_terms

__all__ = [
    "Network",
    "Records",
    "LoopState",
    "start_posterior",
    "start",
    "iteration_noise",
    "with_new_step_prior",
    "propose",
    "window_free_energy",
    "infer",
    "observe",
    "TRIAL_STREAM",
    "RECORD_STREAM",
    "ADAM",
]

Array = jax.Array

#: ``fold_in`` tags that keep the test phase's key streams apart from learning's and
#: from each other: the latent noise of a network's trials (added to ``test.seed``),
#: and the sampled pass that records the window under the published quirks.
TRIAL_STREAM = 0x7E57
RECORD_STREAM = 0x5EC0


@pytree_dataclass
class Network:
    """One network's fixed parameters."""

    weights: Weights
    biases: tuple[Array, ...]


@pytree_dataclass
class Records:
    """What the network does at every step and trial, (T, K, ...).

    The environment records its own quantities (the arm: [`pvrnn.arm.ArmRecord`][pvrnn.arm.ArmRecord]).

    Attributes:
      posterior_mu, posterior_sigma, prior_mu, prior_sigma: per area (T, K, z),
        final (postdicted) values; association first.
      executive_mu, executive_sigma: (T, K, z_C) executive posterior after step t's inference.
      prediction: per sensory area (T, K, dim), postdicted.
      proposal: per sensory area (T, K, dim), the prediction of step t before it was
        sensed ([`propose`][pvrnn.inference.propose]); the environment acted on its action area's (the
        arm: the PID's goal).
      sensation: (T, K, D) what the network sensed.
      prediction_error: per sensory area (T, K), pe_factor·‖x − x̂‖²/dim.
      kl: per area (T, K), KL/z (unweighted).
      kl_executive: (T, K) executive KL/z after step t's inference.
      free_energy: (T, K): Σ prediction errors + Σ W·KL at the step (executive excluded).
    """

    posterior_mu: tuple[Array, ...]
    posterior_sigma: tuple[Array, ...]
    prior_mu: tuple[Array, ...]
    prior_sigma: tuple[Array, ...]
    executive_mu: Array
    executive_sigma: Array
    prediction: tuple[Array, ...]
    proposal: tuple[Array, ...]
    sensation: Array
    prediction_error: tuple[Array, ...]
    kl: tuple[Array, ...]
    kl_executive: Array
    free_energy: Array


@pytree_dataclass
class LoopState:
    """The network between steps of the closed loop.

    Attributes:
      t: the step to process next (int32).
      start: first step held by the window (int32).
      carried: the state before the window, per area (K, d).
      window: adaptive variables of the window, per area (H, K, 2, z).
      executive: executive adaptive variables (K, 2, z_C).
      targets: sensations of the window (H, K, D).
      key: PRNG key of the latent noise.
      records: [`Records`][pvrnn.inference.Records] of the whole trial.
    """

    t: Array
    start: Array
    carried: State
    window: tuple[Array, ...]
    executive: Array
    targets: Array
    key: Array
    records: Records


# --------------------------------------------------------------- the start


def start_posterior(
    posterior_t0: tuple[Array, ...], executive: Array, is_self: np.ndarray, lower_median: bool = False
) -> tuple[tuple[Array, ...], Array]:
    """Element-wise median over the self-produced training sequences of the learned
    adaptive variables at t = 0.

    Any leading axes (networks, say) are kept: every network's start comes from one
    compiled call instead of a few dozen small operations per network.

    Args:
      posterior_t0: per area (..., S, 2, z) learned a at t = 0.
      executive: (..., S, 2, z_C).
      is_self: (S,) bool, which training sequences are self-produced (the median is over these).
      lower_median: the published code's torch.median (lower of the two middle values).
    Returns per area (..., 2, z) and the executive (..., 2, z_C).
    """
    is_self = np.asarray(is_self, bool)
    if not is_self.any():
        raise ConfigError(
            "the test phase starts from the self-produced training posteriors, "
            "but no training sequence is labelled self-produced"
        )
    return _medians(tuple(posterior_t0), executive, jnp.asarray(np.flatnonzero(is_self)), lower_median)


@partial(jax.jit, static_argnums=3)
def _medians(posterior_t0, executive, rows, lower_median):
    """[`start_posterior`][pvrnn.inference.start_posterior]'s medians over the sequences ``rows`` (axis −3)."""

    def med(x):
        x = jnp.take(x, rows, axis=-3)
        if lower_median:
            return jnp.take(jnp.sort(x, axis=-3), (x.shape[-3] - 1) // 2, axis=-3)
        return jnp.median(x, axis=-3)

    return tuple(med(a) for a in posterior_t0), med(executive)


def _empty_records(model: ModelConfig, T: int, K: int) -> Records:
    z = lambda *s: jnp.zeros((T, K) + s)
    per_area = lambda: tuple(z(a.z_units) for a in model.areas)
    return Records(
        posterior_mu=per_area(),
        posterior_sigma=per_area(),
        prior_mu=per_area(),
        prior_sigma=per_area(),
        executive_mu=z(model.executive_z_units),
        executive_sigma=z(model.executive_z_units),
        prediction=tuple(z(a.dim) for a in model.sensory),
        proposal=tuple(z(a.dim) for a in model.sensory),
        sensation=z(model.sensory_dim),
        prediction_error=tuple(z() for _ in model.sensory),
        kl=tuple(z() for _ in model.areas),
        kl_executive=z(),
        free_energy=z(),
    )


def start(
    model: ModelConfig,
    test: TestConfig,
    start_areas: tuple[Array, ...],
    start_executive: Array,
    trials: int,
    key: Array,
) -> LoopState:
    """The loop before step 0: window position 0 holds the start posterior of every
    area (``start_areas`` per area (2, z), [`start_posterior`][pvrnn.inference.start_posterior]), the executive
    ``start_executive`` (2, z_C); ``trials`` K.

    Args:
      model: the model section.
      test: the test section (the window H).
      start_areas: per area (2, z), the start posterior's adaptive variables.
      start_executive: (2, z_C), the executive's.
      trials: K, the trials run side by side.
      key: the PRNG key of the latent noise.
    """
    H, K = test.window, trials
    window = []
    for a, area in zip(start_areas, model.areas):
        w = jnp.zeros((H, K, 2, area.z_units))
        window.append(w.at[0].set(jnp.broadcast_to(a, (K, 2, area.z_units))))
    return LoopState(
        t=jnp.int32(0),
        start=jnp.int32(0),
        carried=initial_state(model, K),
        window=tuple(window),
        executive=jnp.broadcast_to(start_executive, (K, 2, model.executive_z_units)),
        targets=jnp.zeros((H, K, model.sensory_dim)),
        key=key,
        records=_empty_records(model, test.length, K),
    )


# --------------------------------------------------------- one step, pieces


def _trials(state: LoopState) -> int:
    return state.targets.shape[1]


def _window_pass(net: Network, model: ModelConfig, state: LoopState, window, executive, noise: Noise):
    return generate(net.weights, net.biases, model, Posterior(executive, window), noise, start=state.carried)


def _step_key(test: TestConfig, state: LoopState) -> Array:
    """Key of the latent noise of step t's inference iterations.

    Under the published quirks the first window is generated by one pass (the
    published code's first regression): its steps share the key of step H − 1, whose
    iteration 0 is that pass.
    """
    t = state.t
    if test.published_quirks:
        t = jnp.where(t < test.window, test.window - 1, t)
    return jax.random.fold_in(state.key, t)


def iteration_noise(model: ModelConfig, test: TestConfig, state: LoopState, iteration: Array | int) -> Noise:
    """ε of one inference iteration of step ``state.t`` over the window, (H, K, ·);
    zero when ``test.sample`` is off.

    Args:
      model: the model section (the latent sizes).
      test: the test section (``window``, ``sample``, the noise keys).
      state: the loop state of step ``state.t``.
      iteration: which inference iteration of the step.
    """
    H, K = test.window, _trials(state)
    if not test.sample:
        return zero_noise(model, H, K)
    return draw_noise(jax.random.fold_in(_step_key(test, state), iteration), model, H, K)


def with_new_step_prior(net: Network, model: ModelConfig, state: LoopState, noise: Noise) -> tuple[Array, ...]:
    """The window with the new step's adaptive variables set to its prior
    pre-activation along a pass with ``noise`` (step 0 keeps the start posterior).

    The prior of step t depends only on the steps before it, so one pass gives it;
    a second pass with the same ``noise`` then continues that same trajectory
    through step t.

    Args:
      net: the network.
      model: the model section.
      state: the loop state of step ``state.t``.
      noise: the pass's ε, (H, K, ·).
    """
    pos = state.t - state.start
    traj = _window_pass(net, model, state, state.window, state.executive, noise)
    out = []
    for aw, win, d in zip(net.weights.areas, state.window, traj.d):
        d_prev = jax.lax.dynamic_index_in_dim(d, jnp.maximum(pos - 1, 0), axis=0, keepdims=False)
        new = jnp.where(state.t == 0, win[pos], prior_preactivation(aw, d_prev))
        out.append(jax.lax.dynamic_update_index_in_dim(win, new, pos, axis=0))
    return tuple(out)


def propose(
    net: Network, model: ModelConfig, test: TestConfig, state: LoopState
) -> tuple[tuple[Array, ...], LoopState]:
    """The network's prediction of every sensory area at step ``state.t``, per area (K, dim).

    ``test.goal = "sampled"``: the predictions of the first inference iteration's
    pass of step t (its noise; the new step's posterior set to its prior along that
    pass, which the returned state keeps as the start of step t's inference);
    ``"mean"``: a noise-free pass over the window as it stands (state unchanged).

    Args:
      net: the network.
      model: the model section.
      test: the test section (``goal``, the window).
      state: the loop state before step ``state.t``.
    Returns (the predictions, the state to give [`observe`][pvrnn.inference.observe]).
    """
    H, K = test.window, _trials(state)
    if test.goal == "mean":
        traj = _window_pass(net, model, state, state.window, state.executive, zero_noise(model, H, K))
    else:
        noise = iteration_noise(model, test, state, 0)
        state = dataclasses.replace(state, window=with_new_step_prior(net, model, state, noise))
        traj = _window_pass(net, model, state, state.window, state.executive, noise)
    pos = state.t - state.start
    return tuple(x[pos] for x in traj.predictions), state


def _inferred_mask(model: ModelConfig, test: TestConfig) -> tuple[tuple[float, ...], float]:
    names = set(test.infer_areas) if test.infer_areas else {a.name for a in model.areas} | {"executive"}
    return tuple(float(a.name in names) for a in model.areas), float("executive" in names)


def _valid_steps(test: TestConfig, state: LoopState) -> Array:
    """(H,) which window positions hold steps up to the current one."""
    return jnp.arange(test.window) <= state.t - state.start


def window_free_energy(
    net: Network, model: ModelConfig, test: TestConfig, state: LoopState, window, executive, noise: Noise
) -> Array:
    """F ([`pvrnn.free_energy.free_energy`][pvrnn.free_energy.free_energy]) over the window's valid steps (steps ≤ t),
    the executive KL weighted by
    [`pvrnn.free_energy.window_executive_weight`][pvrnn.free_energy.window_executive_weight].

    Args:
      net: the network.
      model: the model section.
      test: the test section (the window, the executive KL's weighting).
      state: the loop state (its step, targets and the state before the window).
      window: per area (H, K, 2, z) adaptive variables of the window (those being inferred).
      executive: (K, 2, z_C) executive adaptive variables.
      noise: the pass's ε, (H, K, ·).
    """
    terms = pass_terms(
        net.weights, net.biases, model, Posterior(executive, window), noise, state.targets, start=state.carried
    )
    mask, exe_w = _window_weighting(test, state)
    return free_energy(terms, model, mask=mask, executive_weight=exe_w)


def _window_weighting(test: TestConfig, state: LoopState) -> tuple[Array, Array]:
    """``free_energy``'s mask (H, 1) and executive weight (H,) over the window: its valid
    steps, the executive KL per [`window_executive_weight`][pvrnn.free_energy.window_executive_weight]."""
    valid = _valid_steps(test, state).astype(jnp.float32)
    return valid[:, None], window_executive_weight(test, state.start, test.window) * valid


#: Adam's settings of the inference besides ``test.learning_rate`` (optax.adam's
#: defaults); the native path ([`pvrnn.window_inference`][pvrnn.window_inference]) applies the same.
ADAM = {"b1": 0.9, "b2": 0.999, "eps": 1e-8}


def infer(net: Network, model: ModelConfig, test: TestConfig, state: LoopState) -> LoopState:
    """``test.iterations`` Adam steps on the window's and the executive's adaptive
    variables (a fresh optimiser every call).

    On the CPU with the native kernels all of them run in one call
    ([`pvrnn.window_inference`][pvrnn.window_inference]), elsewhere as a ``fori_loop`` of JAX operations;
    the two agree to float32 rounding.

    Args:
      net: the network.
      model: the model section.
      test: the test section (iterations, learning rate, window).
      state: the loop state of step ``state.t``, its sensation taken in.
    """
    # The first window is generated open loop: no inference until it is full.
    n = jnp.where(state.t >= test.window - 1, test.iterations, 0)
    run = lambda native: lambda: native(net, model, test, state, n)
    dtype = jnp.result_type(*jax.tree.leaves((net, state.window, state.executive, state.targets, state.carried)))
    if test.iterations and window_inference.applies(model, dtype):
        params = jax.lax.platform_dependent(cpu=run(_infer_native), default=run(_infer_jax))
    else:
        params = _infer_jax(net, model, test, state, n)
    return dataclasses.replace(state, window=params[0], executive=params[1])


def _infer_jax(net: Network, model: ModelConfig, test: TestConfig, state: LoopState, n: Array):
    opt = optax.adam(test.learning_rate, **ADAM)
    area_mask, exe_mask = _inferred_mask(model, test)
    grad = jax.grad(lambda params, noise: window_free_energy(net, model, test, state, params[0], params[1], noise))

    def body(i, carry):
        params, opt_state = carry
        g_window, g_exe = grad(params, iteration_noise(model, test, state, i))
        # areas left out of the inference keep their posterior = prior: no gradient reaches them
        g = (tuple(m * x for m, x in zip(area_mask, g_window)), exe_mask * g_exe)
        updates, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    params = (state.window, state.executive)
    params, _ = jax.lax.fori_loop(0, n, body, (params, opt.init(params)))
    return params


def _infer_native(net: Network, model: ModelConfig, test: TestConfig, state: LoopState, n: Array):
    """The same iterations in one call of the native kernel."""
    H, K = test.window, _trials(state)
    draws = jax.vmap(lambda i: iteration_noise(model, test, state, i))(jnp.arange(test.iterations))
    noise = jnp.concatenate([draws.executive, *draws.areas], axis=-1)  # (N, H, K, z_C + Σz)
    coefficients = sum_coefficients(model, H, K, *_window_weighting(test, state))
    area_mask, exe_mask = _inferred_mask(model, test)
    mask = np.concatenate(
        [np.full(model.executive_z_units, exe_mask)] + [np.full(a.z_units, m) for a, m in zip(model.areas, area_mask)]
    ).astype(np.float32)
    adam = {"learning_rate": test.learning_rate, **ADAM}
    return window_inference.infer_window(
        net.weights,
        net.biases,
        model,
        state.window,
        state.executive,
        state.carried,
        state.targets,
        noise,
        coefficients,
        jnp.asarray(mask),
        n,
        adam,
    )


def _write(full: Array, window_values: Array, start_: Array, valid: Array) -> Array:
    old = jax.lax.dynamic_slice_in_dim(full, start_, window_values.shape[0], axis=0)
    mask = valid.reshape((-1,) + (1,) * (window_values.ndim - 1))
    return jax.lax.dynamic_update_slice_in_dim(full, jnp.where(mask, window_values, old), start_, axis=0)


def _record(
    model: ModelConfig,
    test: TestConfig,
    state: LoopState,
    traj,
    terms,
    sensation: Array,
    proposal: tuple[Array, ...] | None,
) -> Records:
    """The records with step t's values and the window's postdicted ones written in."""
    r, t = state.records, state.t
    valid = _valid_steps(test, state)
    w = lambda full, new: _write(full, new, state.start, valid)
    at_t = lambda full, value: jax.lax.dynamic_update_index_in_dim(full, value, t, axis=0)
    exe_q = traj.executive_posterior
    per_step = free_energy_per_step(terms, model, executive_weight=jnp.zeros(test.window))
    return Records(
        posterior_mu=tuple(w(f, q.mu) for f, q in zip(r.posterior_mu, traj.posterior)),
        posterior_sigma=tuple(w(f, q.sigma) for f, q in zip(r.posterior_sigma, traj.posterior)),
        prior_mu=tuple(w(f, p.mu) for f, p in zip(r.prior_mu, traj.prior)),
        prior_sigma=tuple(w(f, p.sigma) for f, p in zip(r.prior_sigma, traj.prior)),
        executive_mu=at_t(r.executive_mu, exe_q.mu),
        executive_sigma=at_t(r.executive_sigma, exe_q.sigma),
        prediction=tuple(w(f, x) for f, x in zip(r.prediction, traj.predictions)),
        proposal=r.proposal if proposal is None else tuple(at_t(f, x) for f, x in zip(r.proposal, proposal)),
        sensation=at_t(r.sensation, sensation),
        prediction_error=tuple(w(f, x) for f, x in zip(r.prediction_error, terms.prediction_error)),
        kl=tuple(w(f, x) for f, x in zip(r.kl, terms.kl)),
        kl_executive=at_t(
            r.kl_executive, kl_divergence(exe_q, standard_normal_like(exe_q)) / max(model.executive_z_units, 1)
        ),
        free_energy=w(r.free_energy, per_step),
    )


def observe(
    net: Network,
    model: ModelConfig,
    test: TestConfig,
    state: LoopState,
    sensation: Array,
    proposal: tuple[Array, ...] | None = None,
) -> LoopState:
    """Take in step t's sensation (K, D), infer, record, and prepare step t + 1.

    ``state`` is the one [`propose`][pvrnn.inference.propose] returned for step t, ``proposal`` its
    predictions (recorded when given).

    Args:
      net: the network.
      model: the model section.
      test: the test section.
      state: the loop state [`propose`][pvrnn.inference.propose] returned for step t.
      sensation: (K, D) step t's sensation of every trial.
      proposal: [`propose`][pvrnn.inference.propose]'s predictions, per sensory area (K, dim), recorded when given.
    """
    H, K = test.window, sensation.shape[0]
    t, s0 = state.t, state.start
    pos = t - s0
    state = dataclasses.replace(
        state, targets=jax.lax.dynamic_update_index_in_dim(state.targets, sensation, pos, axis=0)
    )
    state = infer(net, model, test, state)

    # final values of the window: a posterior-mean pass, or (published code) a sampled one
    if test.published_quirks and test.sample:
        record_noise = draw_noise(jax.random.fold_in(jax.random.fold_in(state.key, RECORD_STREAM), t), model, H, K)
    else:
        record_noise = zero_noise(model, H, K)
    traj = _window_pass(net, model, state, state.window, state.executive, record_noise)
    terms = free_energy_terms(traj, state.targets, model)
    records = _record(model, test, state, traj, terms, sensation, proposal)

    # the next step's posterior starts from its prior; slide a full window
    full = pos == H - 1
    nxt = jnp.minimum(pos + 1, H - 1)
    new_window = []
    for aw, win, d in zip(net.weights.areas, state.window, traj.d):
        prior_next = prior_preactivation(aw, d[pos])  # (K, 2, z)
        shifted = jnp.concatenate([win[1:], prior_next[None]], axis=0)
        grown = jax.lax.dynamic_update_index_in_dim(win, prior_next, nxt, axis=0)
        new_window.append(jnp.where(full, shifted, grown))
    targets = state.targets
    shifted_targets = jnp.concatenate([targets[1:], jnp.zeros_like(targets[:1])], axis=0)
    first = State(tuple(h[0] for h in traj.h), tuple(d[0] for d in traj.d))
    carried = jax.tree_util.tree_map(lambda a, b: jnp.where(full, a, b), first, state.carried)
    return dataclasses.replace(
        state,
        t=t + 1,
        start=jnp.where(full, s0 + 1, s0),
        carried=carried,
        window=tuple(new_window),
        targets=jnp.where(full, shifted_targets, targets),
        records=records,
    )
