"""Online inference with active inference: the closed-loop test phase (docs/model.md#test-phase).

The weights are fixed. At every step t the network

1. *proposes*: regenerates its window and predicts step t; the motor area's
   prediction is the arm's goal (:func:`propose`). By default (``test.goal =
   "sampled"``, as the published code) that is the pass of the step's first
   inference iteration, which samples the latents and starts the new step's
   posterior at its prior along that pass;
2. the environment acts and senses — here the PID-driven arm of :mod:`pvrnn.arm`,
   the object being the hand or a recorded trajectory (:func:`arm_sensation`);
3. *observes*: the sensation enters the window, the adaptive variables of the
   window (and the executive's) are optimised by Adam for ``iterations`` steps
   (optimiser state reset), the window's final (postdicted) values are recorded,
   and the next step's posterior is initialised from its prior; once the window is
   full it slides by one, the state before it becoming its old first step
   (:func:`observe`).

:func:`run_trials` runs all trials of all networks in one compiled program (a
``lax.scan`` over steps, ``vmap`` over networks); :func:`start`, :func:`propose` and
:func:`observe` drive a loop step by step from a notebook or another environment.

Shapes: N networks, K trials per network, T steps, H window, D sensations.
Recorded arrays are (T, K, ...) per network, (N, T, K, ...) from :func:`run_trials`.
Postdicted values come from a posterior-mean (noise-free) pass over the window, or
from a sampled pass under ``test.published_quirks`` (docs/semantics.md).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .arm import PID, forward_kinematics, pid_track
from .errors import CheckpointError
from .files import load_arrays, save_arrays
from .config import ConfigError, ModelConfig, TestConfig
from .free_energy import free_energy_terms, standard_normal_like, kl_divergence
from .model import (Noise, Posterior, State, Weights, _pytree, draw_noise, generate, initial_state, prior_preactivation, zero_noise)

Array = jax.Array

#: fold_in tags that keep the test phase's key streams apart from learning's and
#: from each other: the trial noise of a network, and the sampled record pass.
_TRIAL_TAG = 0x7E57
_RECORD_TAG = 0x5EC0


@_pytree
class Network:
    """One network's fixed parameters."""

    weights: Weights
    biases: tuple[Array, ...]


@_pytree
class Records:
    """Everything recorded per step and trial, (T, K, ...).

    Attributes:
      posterior_mu, posterior_sigma, prior_mu, prior_sigma: per area (T, K, z),
        final (postdicted) values; association first.
      executive_mu, executive_sigma: (T, K, z_C) executive posterior after step t's inference.
      prediction: per sensory area (T, K, dim), postdicted.
      goal: (T, K, dim_motor) the motor prediction that drove the arm at step t.
      sensation: (T, K, D) what the network sensed.
      joints, hand: (T, K, 3), (T, K, 2) the arm's reached angles and hand position.
      object: (T, K, 2) where the object was.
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
    goal: Array
    sensation: Array
    joints: Array
    hand: Array
    object: Array
    prediction_error: tuple[Array, ...]
    kl: tuple[Array, ...]
    kl_executive: Array
    free_energy: Array


@_pytree
class LoopState:
    """The closed loop between steps.

    Attributes:
      t: the step to process next (int32).
      start: first step held by the window (int32).
      carried: the state before the window, per area (K, d).
      window: adaptive variables of the window, per area (H, K, 2, z).
      executive: executive adaptive variables (K, 2, z_C).
      targets: sensations of the window (H, K, D).
      joints: the arm's current angles (K, 3).
      key: PRNG key of the latent noise.
      records: :class:`Records` of the whole trial.
    """

    t: Array
    start: Array
    carried: State
    window: tuple[Array, ...]
    executive: Array
    targets: Array
    joints: Array
    key: Array
    records: Records


# --------------------------------------------------------------- the start


def start_posterior(posterior_t0: tuple[Array, ...], executive: Array, is_self: np.ndarray,
                    lower_median: bool = False) -> tuple[tuple[Array, ...], Array]:
    """Element-wise median over the self-produced training sequences of the learned
    adaptive variables at t = 0.

    Args:
      posterior_t0: per area (S, 2, z) learned a at t = 0.
      executive: (S, 2, z_C).
      lower_median: the published code's torch.median (lower of the two middle values).
    Returns per area (2, z) and the executive (2, z_C).
    """
    is_self = np.asarray(is_self, bool)
    if not is_self.any():
        raise ConfigError("the test phase starts from the self-produced training posteriors, "
                          "but no training sequence is labelled self-produced")

    def med(x):
        x = jnp.asarray(x)[is_self]
        if lower_median:
            return jnp.sort(x, axis=0)[(x.shape[0] - 1) // 2]
        return jnp.median(x, axis=0)

    return tuple(med(a) for a in posterior_t0), med(executive)


def _empty_records(model: ModelConfig, test: TestConfig, T: int, K: int) -> Records:
    z = lambda *s: jnp.zeros((T, K) + s)
    motor = model.sensory_index(test.motor_area)
    return Records(
        posterior_mu=tuple(z(a.z_units) for a in model.areas),
        posterior_sigma=tuple(z(a.z_units) for a in model.areas),
        prior_mu=tuple(z(a.z_units) for a in model.areas),
        prior_sigma=tuple(z(a.z_units) for a in model.areas),
        executive_mu=z(model.executive_z_units), executive_sigma=z(model.executive_z_units),
        prediction=tuple(z(a.dim) for a in model.sensory),
        goal=z(model.sensory[motor].dim),
        sensation=z(model.sensory_dim), joints=z(3), hand=z(2), object=z(2),
        prediction_error=tuple(z() for _ in model.sensory), kl=tuple(z() for _ in model.areas),
        kl_executive=z(), free_energy=z())


def start(model: ModelConfig, test: TestConfig, start_areas: tuple[Array, ...], start_executive: Array,
          trials: int, key: Array, joints: Array | None = None) -> LoopState:
    """The loop before step 0: window position 0 holds the start posterior of every
    area (``start_areas`` per area (2, z)); the arm rests at ``joints`` (K, 3), default 0."""
    H, K, T = test.window, trials, test.length
    window = []
    for a, area in zip(start_areas, model.areas):
        w = jnp.zeros((H, K, 2, area.z_units))
        window.append(w.at[0].set(jnp.broadcast_to(a, (K, 2, area.z_units))))
    exe = jnp.broadcast_to(start_executive, (K, 2, model.executive_z_units))
    joints = jnp.zeros((K, 3)) if joints is None else jnp.asarray(joints, jnp.float32)
    return LoopState(jnp.int32(0), jnp.int32(0), initial_state(model, K), tuple(window), exe,
                     jnp.zeros((H, K, model.sensory_dim)), joints, key, _empty_records(model, test, T, K))


# --------------------------------------------------------- one step, pieces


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
    zero when ``test.sample`` is off."""
    H, K = test.window, state.joints.shape[0]
    if not test.sample:
        return zero_noise(model, H, K)
    return draw_noise(jax.random.fold_in(_step_key(test, state), iteration), model, H, K)


def with_new_step_prior(net: Network, model: ModelConfig, state: LoopState, noise: Noise) -> tuple[Array, ...]:
    """The window with the new step's adaptive variables set to its prior
    pre-activation along a pass with ``noise`` (step 0 keeps the start posterior).

    The prior of step t depends only on the steps before it, so one pass gives it;
    a second pass with the same ``noise`` then continues that same trajectory
    through step t.
    """
    pos = state.t - state.start
    traj = _window_pass(net, model, state, state.window, state.executive, noise)
    out = []
    for aw, win, d in zip(net.weights.areas, state.window, traj.d):
        d_prev = jax.lax.dynamic_index_in_dim(d, jnp.maximum(pos - 1, 0), axis=0, keepdims=False)
        new = jnp.where(state.t == 0, win[pos], prior_preactivation(aw, d_prev))
        out.append(jax.lax.dynamic_update_index_in_dim(win, new, pos, axis=0))
    return tuple(out)


def propose(net: Network, model: ModelConfig, test: TestConfig, state: LoopState) -> Array:
    """The network's prediction of the motor area at step ``state.t`` (K, dim): the goal.

    ``test.goal = "sampled"``: the prediction of the first inference iteration's
    pass of step t (its noise, the new step's posterior = its prior along that pass);
    ``"mean"``: a noise-free pass over the window as it stands.
    """
    H, K = test.window, state.joints.shape[0]
    if test.goal == "mean":
        traj = _window_pass(net, model, state, state.window, state.executive, zero_noise(model, H, K))
    else:
        noise = iteration_noise(model, test, state, 0)
        window = with_new_step_prior(net, model, state, noise)
        traj = _window_pass(net, model, state, window, state.executive, noise)
    motor = model.sensory_index(test.motor_area)
    return traj.predictions[motor][state.t - state.start]


def _is_self_step(test: TestConfig, t: Array) -> Array:
    before = t < test.switch_step
    return before if test.direction == "self_to_external" else ~before


def arm_sensation(model: ModelConfig, test: TestConfig, joints: Array, goal: Array, t: Array,
                  objects: Array) -> tuple[Array, Array, Array]:
    """The built-in environment: the PID moves the arm towards ``goal``; the object is
    the hand in the self-produced context and ``objects[t]`` (K, 2) otherwise.

    Returns (new joints (K, 3), sensation (K, D), object position (K, 2)).
    """
    pid = PID(test.kp, test.ki, test.kd, test.pid_updates)
    y0 = jnp.zeros_like(joints) if test.published_quirks else joints
    joints = pid_track(y0, goal, pid)
    hand = forward_kinematics(joints)
    obj = jnp.where(_is_self_step(test, t), hand, objects[t])
    parts = []
    for area in model.sensory:
        if area.name == test.motor_area:
            parts.append(joints)
        elif area.name == test.object_area:
            parts.append(obj)
        else:
            raise ConfigError(f"the built-in arm senses only {test.motor_area!r} and {test.object_area!r}; "
                              f"area {area.name!r} needs an environment of its own (drive the loop with observe())")
    return joints, jnp.concatenate(parts, axis=-1), obj


def _executive_weight(test: TestConfig, start_: Array, H: int) -> Array:
    """Where the executive KL counts in the window (H,): once (position 0), at every
    position, or the published code's slip — positions 0,2,4,… of the first window,
    every position later."""
    if not test.published_quirks:
        if test.executive_kl == "every_step":
            return jnp.ones(H)
        return jnp.zeros(H).at[0].set(1.0)
    first = (jnp.arange(H) % 2 == 0).astype(jnp.float32)
    return jnp.where(start_ == 0, first, jnp.ones(H))


def _inferred_mask(model: ModelConfig, test: TestConfig) -> tuple[tuple[float, ...], float]:
    names = set(test.infer_areas) if test.infer_areas else {a.name for a in model.areas} | {"executive"}
    return tuple(float(a.name in names) for a in model.areas), float("executive" in names)


def window_free_energy(net: Network, model: ModelConfig, test: TestConfig, state: LoopState,
                       window, executive, noise: Noise) -> Array:
    """F over the window's valid steps (steps ≤ t), executive KL per the weighting."""
    traj = _window_pass(net, model, state, window, executive, noise)
    terms = free_energy_terms(traj, state.targets, model)
    H = test.window
    valid = (jnp.arange(H) <= state.t - state.start).astype(jnp.float32)
    per_step = sum(terms.prediction_error) + sum(a.meta_prior * k for a, k in zip(model.areas, terms.kl))
    F = jnp.sum(per_step * valid[:, None])
    exe_w = _executive_weight(test, state.start, H) * valid
    return F + model.executive_meta_prior * jnp.sum(exe_w) * jnp.sum(terms.kl_executive)


def infer(net: Network, model: ModelConfig, test: TestConfig, state: LoopState) -> LoopState:
    """``test.iterations`` Adam steps on the window's and the executive's adaptive
    variables (a fresh optimiser every call)."""
    opt = optax.adam(test.learning_rate)
    area_mask, exe_mask = _inferred_mask(model, test)
    grad = jax.grad(lambda params, noise: window_free_energy(net, model, test, state, params[0], params[1], noise))

    def body(i, carry):
        params, opt_state = carry
        noise = iteration_noise(model, test, state, i)
        g_window, g_exe = grad(params, noise)
        g = (tuple(m * x for m, x in zip(area_mask, g_window)), exe_mask * g_exe)
        updates, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    params = (state.window, state.executive)
    # The first window is generated open loop: no inference until it is full.
    n = jnp.where(state.t >= test.window - 1, test.iterations, 0)
    params, _ = jax.lax.fori_loop(0, n, body, (params, opt.init(params)))
    return dataclasses.replace(state, window=params[0], executive=params[1])


def _write(full: Array, window_values: Array, start_: Array, valid: Array) -> Array:
    old = jax.lax.dynamic_slice_in_dim(full, start_, window_values.shape[0], axis=0)
    mask = valid.reshape((-1,) + (1,) * (window_values.ndim - 1))
    return jax.lax.dynamic_update_slice_in_dim(full, jnp.where(mask, window_values, old), start_, axis=0)


def observe(net: Network, model: ModelConfig, test: TestConfig, state: LoopState, sensation: Array,
            joints: Array | None = None, goal: Array | None = None, obj: Array | None = None) -> LoopState:
    """Take in step t's sensation (K, D), infer, record, and prepare step t + 1."""
    H, K = test.window, sensation.shape[0]
    t, s0 = state.t, state.start
    pos = t - s0
    targets = jax.lax.dynamic_update_index_in_dim(state.targets, sensation, pos, axis=0)
    joints = state.joints if joints is None else joints
    state = dataclasses.replace(state, targets=targets, joints=joints)
    if test.goal == "sampled":  # the new step starts where the goal's pass put it (see propose)
        state = dataclasses.replace(state, window=with_new_step_prior(net, model, state, iteration_noise(model, test, state, 0)))
    state = infer(net, model, test, state)

    # final values of the window: a posterior-mean pass, or (published code) a sampled one
    if test.published_quirks and test.sample:
        record_noise = draw_noise(jax.random.fold_in(jax.random.fold_in(state.key, _RECORD_TAG), t), model, H, K)
    else:
        record_noise = zero_noise(model, H, K)
    traj = _window_pass(net, model, state, state.window, state.executive, record_noise)
    terms = free_energy_terms(traj, targets, model)
    valid = jnp.arange(H) <= pos
    r = state.records
    w = lambda full, new: _write(full, new, s0, valid)
    per_step = sum(terms.prediction_error) + sum(a.meta_prior * k for a, k in zip(model.areas, terms.kl))
    exe_q = traj.executive_posterior
    at_t = lambda full, value: jax.lax.dynamic_update_index_in_dim(full, value, t, axis=0)
    hand = forward_kinematics(joints)
    records = Records(
        posterior_mu=tuple(w(f, q.mu) for f, q in zip(r.posterior_mu, traj.posterior)),
        posterior_sigma=tuple(w(f, q.sigma) for f, q in zip(r.posterior_sigma, traj.posterior)),
        prior_mu=tuple(w(f, p.mu) for f, p in zip(r.prior_mu, traj.prior)),
        prior_sigma=tuple(w(f, p.sigma) for f, p in zip(r.prior_sigma, traj.prior)),
        executive_mu=at_t(r.executive_mu, exe_q.mu), executive_sigma=at_t(r.executive_sigma, exe_q.sigma),
        prediction=tuple(w(f, x) for f, x in zip(r.prediction, traj.predictions)),
        goal=r.goal if goal is None else at_t(r.goal, goal),
        sensation=at_t(r.sensation, sensation), joints=at_t(r.joints, joints), hand=at_t(r.hand, hand),
        object=r.object if obj is None else at_t(r.object, obj),
        prediction_error=tuple(w(f, x) for f, x in zip(r.prediction_error, terms.prediction_error)),
        kl=tuple(w(f, x) for f, x in zip(r.kl, terms.kl)),
        kl_executive=at_t(r.kl_executive, kl_divergence(exe_q, standard_normal_like(exe_q)) / max(model.executive_z_units, 1)),
        free_energy=w(r.free_energy, per_step))

    # the next step's posterior starts from its prior; slide a full window
    full = pos == H - 1
    nxt = jnp.minimum(pos + 1, H - 1)
    new_window = []
    for aw, win, d in zip(net.weights.areas, state.window, traj.d):
        prior_next = prior_preactivation(aw, d[pos])                  # (K, 2, z)
        shifted = jnp.concatenate([win[1:], prior_next[None]], axis=0)
        grown = jax.lax.dynamic_update_index_in_dim(win, prior_next, nxt, axis=0)
        new_window.append(jnp.where(full, shifted, grown))
    shifted_targets = jnp.concatenate([targets[1:], jnp.zeros_like(targets[:1])], axis=0)
    first = State(tuple(h[0] for h in traj.h), tuple(d[0] for d in traj.d))
    carried = jax.tree_util.tree_map(lambda a, b: jnp.where(full, a, b), first, state.carried)
    return LoopState(t + 1, jnp.where(full, s0 + 1, s0), carried, tuple(new_window), state.executive,
                     jnp.where(full, shifted_targets, targets), joints, state.key, records)


def closed_loop_step(net: Network, model: ModelConfig, test: TestConfig, state: LoopState,
                     objects: Array) -> LoopState:
    """One step with the built-in arm: propose → move and sense → observe.

    ``objects``: (T, K, 2) the external object trajectories.
    """
    goal = propose(net, model, test, state)
    joints, sensation, obj = arm_sensation(model, test, state.joints, goal, state.t, objects)
    return observe(net, model, test, state, sensation, joints=joints, goal=goal, obj=obj)


step = jax.jit(closed_loop_step, static_argnums=(1, 2))


# ------------------------------------------------------------ many trials


@partial(jax.jit, static_argnums=(3, 4, 5))
def _advance(nets: Network, states: LoopState, objects: Array, model: ModelConfig, test: TestConfig,
             steps: int) -> LoopState:
    """``steps`` closed-loop steps of every network (leading axis N)."""
    def one(net, state):
        def body(state, _):
            return closed_loop_step(net, model, test, state, objects), None
        return jax.lax.scan(body, state, None, length=steps)[0]

    return jax.vmap(one)(nets, states)


@partial(jax.jit, static_argnums=(2, 3, 4))
def _start_all(starts, keys, model, test, trials, joints0):
    return jax.vmap(lambda s, k: start(model, test, s[0], s[1], trials, k, joints0))(starts, keys)


def run_trials(weights: Weights, biases: tuple[Array, ...], posterior: Posterior, is_self: np.ndarray,
               model: ModelConfig, test: TestConfig, objects: np.ndarray, seeds: tuple[int, ...],
               joints0: np.ndarray | None = None, progress: bool = False, chunk: int = 20) -> Records:
    """The test phase of every network (leading axis N of the parameters) on every
    test trajectory, all in one compiled program (advanced ``chunk`` steps per call
    so that a progress bar can follow).

    Args:
      posterior: learned adaptive variables (N, ...) — their t = 0 values over the
        self-produced sequences (``is_self``) give the start posterior.
      objects: (K, T', 2) external object trajectories, T' ≥ ``test.length``.
      seeds: per network, seeds of the latent noise (with ``test.seed``).
      joints0: (3,) the arm's angles before step 0; default the set posture.
    Returns :class:`Records` with arrays (N, T, K, ...).
    """
    from tqdm.auto import tqdm

    from .arm import SET_POSTURE
    objects = np.asarray(objects, np.float32)
    if objects.ndim != 3 or objects.shape[2] != 2:
        raise ConfigError(f"test trajectories: expected shape (trials, steps, 2), got {objects.shape}")
    if objects.shape[1] < test.length:
        raise ConfigError(f"test trajectories have {objects.shape[1]} steps, but test.length is {test.length}")
    if test.window > test.length:
        raise ConfigError(f"test.window ({test.window}) is longer than the trial (test.length = {test.length})")
    if test.trials != -1:
        if test.trials > objects.shape[0]:
            raise ConfigError(f"test.trials = {test.trials}, but only {objects.shape[0]} test trajectories exist")
        objects = objects[:test.trials]
    K = objects.shape[0]
    starts = _starts(posterior, is_self, test.published_quirks)
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), _TRIAL_TAG + test.seed) for s in seeds])
    joints0 = np.asarray(SET_POSTURE if joints0 is None else joints0, np.float32)
    j0 = jnp.broadcast_to(jnp.asarray(joints0), (K, 3))
    objs = jnp.swapaxes(jnp.asarray(objects[:, :test.length]), 0, 1)      # (T, K, 2)
    nets = Network(weights, biases)
    states = _start_all(starts, keys, model, test, K, j0)
    bar = tqdm(total=test.length, unit="step", disable=not progress, desc=f"test phase ({len(seeds)}×{K} trials)")
    done = 0
    while done < test.length:
        n = min(chunk, test.length - done)
        states = _advance(nets, states, objs, model, test, n)
        jax.block_until_ready(states.t)
        done += n
        bar.update(n)
    bar.close()
    return states.records


def _starts(posterior: Posterior, is_self: np.ndarray, lower: bool):
    """Start posteriors of every network: per area (N, 2, z) and the executive (N, 2, z_C)."""
    N = posterior.executive.shape[0]
    per = [start_posterior(tuple(a[n, 0] for a in posterior.areas), posterior.executive[n], is_self, lower)
           for n in range(N)]
    return (tuple(jnp.stack([p[0][k] for p in per]) for k in range(len(per[0][0]))),
            jnp.stack([p[1] for p in per]))


# ------------------------------------------------------------------ results file

RESULTS_FORMAT = "pvrnn-test-results"


def _field_areas(name: str, model: ModelConfig) -> list[str] | None:
    """Area names of a per-area :class:`Records` field (None for a plain array)."""
    if name in ("prediction", "prediction_error"):
        return [a.name for a in model.sensory]
    if name in ("posterior_mu", "posterior_sigma", "prior_mu", "prior_sigma", "kl"):
        return [a.name for a in model.areas]
    return None


def records_to_arrays(records: Records, model: ModelConfig) -> dict[str, np.ndarray]:
    """Named arrays of :class:`Records`: per-area fields as ``field.<area>``."""
    out = {}
    for f in dataclasses.fields(Records):
        value, names = getattr(records, f.name), _field_areas(f.name, model)
        if names is None:
            out[f.name] = np.asarray(value)
        else:
            out.update({f"{f.name}.{n}": np.asarray(v) for n, v in zip(names, value)})
    return out


def arrays_to_records(arrays: dict[str, np.ndarray], model: ModelConfig, source: str) -> Records:
    """The inverse of :func:`records_to_arrays`; a missing array is a clear error."""
    kw = {}
    for f in dataclasses.fields(Records):
        names = _field_areas(f.name, model)
        try:
            kw[f.name] = arrays[f.name] if names is None else tuple(arrays[f"{f.name}.{n}"] for n in names)
        except KeyError as err:
            raise CheckpointError(f"{source}: missing array {err}; truncated or not a pvrnn test-results file") from None
    return Records(**kw)


def save_results(path, records: Records, config, meta: dict) -> None:
    """Write test results atomically: arrays (N, T, K, ...) plus config and provenance."""
    from .config import to_dict
    full = {"format": RESULTS_FORMAT, "version": 1, "config": to_dict(config)}
    full.update(meta)
    save_arrays(path, records_to_arrays(records, config.model), full)


def load_results(path):
    """Read a test-results file: (records as NumPy, config, meta)."""
    from .config import config_from_json
    import json
    arrays, meta = load_arrays(path)
    if meta.get("format") != RESULTS_FORMAT:
        raise CheckpointError(f"{path}: not a pvrnn test-results file")
    config = config_from_json(json.dumps(meta["config"]))
    return arrays_to_records(arrays, config.model, str(path)), config, meta
