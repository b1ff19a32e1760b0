"""The closed loop of the test phase: a network and an environment, every network
and trial in one compiled program ([docs/model.md#test-phase](../model.md#test-phase)).

[`closed_loop_step`][pvrnn.closed_loop.closed_loop_step] is one step — the network proposes, the environment acts on
its action area's prediction and senses, the network observes
([`pvrnn.inference`][pvrnn.inference], [`pvrnn.environment`][pvrnn.environment]).
[`run_trials`][pvrnn.closed_loop.run_trials] scans it over
the steps and ``vmap``s it over the networks; on a CPU the networks are spread over
the native kernels' threads ([`pvrnn.parallel`][pvrnn.parallel]).

Shapes: N networks, K trials per network, T steps.
"""

from __future__ import annotations

import threading
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .config import ConfigError, ModelConfig, TestConfig
from .environment import check_environment, sensation_vector
from .inference import TRIAL_STREAM, LoopState, Network, Records, observe, propose, start, start_posterior
from .model import Posterior, Weights, pytree_dataclass
from .parallel import join_groups, network_groups, runs_in_groups, side_by_side, split_groups, use_threads

__all__ = ["TestResults", "closed_loop_step", "network_start", "step", "run_trials", "trial_keys"]

Array = jax.Array


@pytree_dataclass
class TestResults:
    """The test phase of every network and trial.

    Attributes:
      records: the network's [`Records`][pvrnn.inference.Records], arrays (N, T, K, ...).
      environment: the environment's per-step record (e.g. [`pvrnn.arm.ArmRecord`][pvrnn.arm.ArmRecord]),
        arrays (N, T, K, ...).
    """

    records: Records
    environment: Any


def closed_loop_step(
    net: Network, model: ModelConfig, test: TestConfig, env, loop: LoopState, env_state
) -> tuple[LoopState, Any, Any]:
    """One step: propose → the environment acts and senses → observe.

    Args:
      net: the network's fixed parameters.
      model: the model section of the config.
      test: the test section of the config.
      env: the environment ([`pvrnn.environment.Environment`][pvrnn.environment.Environment]).
      loop: the network's [`LoopState`][pvrnn.inference.LoopState] before the step.
      env_state: the environment's state before the step.
    Returns (the network's loop state, the environment's state, the environment's
    record of this step).
    """
    proposal, loop = propose(net, model, test, loop)
    action = proposal[model.sensory_index(env.action_area)]
    env_state, sensed, env_record = env.step(env_state, action, loop.t)
    sensation = sensation_vector(model, sensed, type(env).__name__)
    return observe(net, model, test, loop, sensation, proposal), env_state, env_record


def _advance_local(nets: Network, loops: LoopState, env_states, env, model: ModelConfig, test: TestConfig, steps: int):
    """``steps`` closed-loop steps of every network (leading axis N), ``vmap``ped; the
    environment's records of these steps (N, steps, K, ...)."""

    def one(net, loop, env_state):
        def body(carry, _):
            loop, env_state = carry
            loop, env_state, record = closed_loop_step(net, model, test, env, loop, env_state)
            return (loop, env_state), record

        (loop, env_state), records = jax.lax.scan(body, (loop, env_state), None, length=steps)
        return loop, env_state, records

    return jax.vmap(one)(nets, loops, env_states)


#: ``steps`` closed-loop steps of every network, compiled (one program whatever the
#: machine: the native kernels spread the networks over their threads).
_advance = partial(jax.jit, static_argnums=(4, 5, 6))(_advance_local)


@partial(jax.jit, static_argnums=(3, 4, 5))
def _start_all(starts, keys, env, model, test, trials):
    loops = jax.vmap(lambda s, k: start(model, test, s[0], s[1], trials, k))(starts, keys)
    env_state = env.reset(trials)
    env_states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (keys.shape[0],) + x.shape), env_state)
    return loops, env_states


def trial_keys(test: TestConfig, seeds: tuple[int, ...]) -> Array:
    """The latent-noise key of each network's trials (N, 2), from its seed and ``test.seed``.

    Args:
      test: the test section (its ``seed``).
      seeds: the networks' seeds (N of them).
    """
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), TRIAL_STREAM + test.seed) for s in seeds])


def _starts(posterior: Posterior, is_self: np.ndarray, lower: bool):
    """Start posteriors of every network: per area (N, 2, z) and the executive (N, 2, z_C)."""
    return start_posterior(tuple(a[:, 0] for a in posterior.areas), posterior.executive, is_self, lower)


def run_trials(
    weights: Weights,
    biases: tuple[Array, ...],
    posterior: Posterior,
    is_self: np.ndarray,
    model: ModelConfig,
    test: TestConfig,
    environment,
    seeds: tuple[int, ...],
    trials: int | None = None,
    progress: bool = False,
    chunk: int = 20,
    threads: int | None = None,
) -> TestResults:
    """The test phase of every network (leading axis N of the parameters) in
    ``environment``, all in one compiled program (advanced ``chunk`` steps per call
    so that a progress bar can follow).

    Args:
      weights: the learned [`Weights`][pvrnn.model.Weights] of every network (leading axis N).
      biases: per area (N, d), the networks' fixed biases.
      posterior: learned adaptive variables (N, ...) — their t = 0 values over the
        self-produced sequences (``is_self``) give the start posterior.
      is_self: (S,) bool, the training sequences' contexts.
      model: the model section of the config.
      test: the test section of the config.
      environment: see [`pvrnn.environment`][pvrnn.environment]; the paper's is
        [`pvrnn.arm.ArmEnvironment.from_test_config`][pvrnn.arm.ArmEnvironment.from_test_config].
      seeds: per network, seeds of the latent noise (with ``test.seed``).
      trials: K; default ``environment.trials``.
      progress: show a progress bar of the steps.
      chunk: the steps advanced per compiled call (how often the progress bar moves).
      threads: how many threads the native kernels run the networks on; None keeps the
        setting of [`pvrnn.parallel.set_threads`][pvrnn.parallel.set_threads] (one per
        available core unless changed). The numbers do not depend on it.
    Returns [`TestResults`][pvrnn.closed_loop.TestResults] with arrays (N, T, K, ...).
    """
    from tqdm.auto import tqdm

    trials = _checked_trials(environment, model, test, posterior, seeds, trials)
    use_threads(threads)
    starts = _starts(posterior, is_self, test.published_quirks)
    nets = Network(weights, biases)
    loops, env_states = _start_all(starts, trial_keys(test, seeds), environment, model, test, trials)
    groups = network_groups(len(seeds), runs_in_groups(model, weights))
    bar = tqdm(total=test.length, unit="step", disable=not progress, desc=f"test phase ({len(seeds)}×{trials} trials)")
    every = (nets, loops, env_states)
    parts = _advance_groups(split_groups(every, groups), environment, model, test, chunk, bar)
    bar.close()
    records, environment_record = join_groups(parts)
    return TestResults(records, environment_record)


class _Progress:
    """The progress bar of groups run side by side: it shows the steps every group has done."""

    def __init__(self, bar, groups: int):
        self.bar, self.steps, self.shown, self.lock = bar, [0] * groups, 0, threading.Lock()
        self.stop = threading.Event()  # set when the caller gives up (an error, Ctrl-C)

    def advanced(self, group: int, steps: int) -> None:
        with self.lock:
            self.steps[group] += steps
            done = min(self.steps)
            self.bar.update(done - self.shown)
            self.shown = done


def _advance_groups(parts: list, environment, model: ModelConfig, test: TestConfig, chunk: int, bar) -> list:
    """Every group's ``(records, environment record)`` after all ``test.length`` steps, the
    groups run side by side (``parts``: each group's networks, loop states and
    environment states)."""
    progress = _Progress(bar, len(parts))

    def group(i: int):
        nets, loops, env_states = parts[i]
        return lambda: _advance_in_chunks(
            nets, loops, env_states, environment, model, test, chunk, partial(progress.advanced, i), progress.stop
        )

    return side_by_side([group(i) for i in range(len(parts))], progress.stop)


def _checked_trials(
    environment, model: ModelConfig, test: TestConfig, posterior: Posterior, seeds: tuple[int, ...], trials: int | None
) -> int:
    """K for [`run_trials`][pvrnn.closed_loop.run_trials] (``trials``, else the environment's),
    after checking that the environment, the test settings and the seeds fit; else a
    [`ConfigError`][pvrnn.errors.ConfigError]."""
    check_environment(environment, model)
    if trials is None:
        if not hasattr(environment, "trials"):
            raise ConfigError(f"environment {type(environment).__name__}: has no 'trials'; pass trials=K")
        trials = int(environment.trials)
    if test.window > test.length:
        raise ConfigError(f"test.window ({test.window}) is longer than the trial (test.length = {test.length})")
    if len(seeds) != posterior.executive.shape[0]:
        raise ConfigError(f"{len(seeds)} seeds for {posterior.executive.shape[0]} networks")
    return trials


def _advance_in_chunks(
    nets: Network,
    loops: LoopState,
    env_states,
    environment,
    model: ModelConfig,
    test: TestConfig,
    chunk: int,
    advanced,
    stop: threading.Event,
) -> tuple[Records, Any]:
    """All ``test.length`` steps, ``chunk`` per compiled call, ``advanced(steps)`` called after
    each (until ``stop`` is set); returns the records and the environment's record, steps along axis 1."""
    env_records = []
    done = 0
    while done < test.length and not stop.is_set():
        n = min(chunk, test.length - done)
        loops, env_states, recs = _advance(nets, loops, env_states, environment, model, test, n)
        jax.block_until_ready(loops.t)
        env_records.append(recs)
        done += n
        advanced(n)
    return loops.records, jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=1), *env_records)


step = jax.jit(closed_loop_step, static_argnums=(1, 2))
"""One closed-loop step compiled: ``step(net, model, test, env, loop, env_state)`` →
``(loop, env_state, env_record)``, as [`closed_loop_step`][pvrnn.closed_loop.closed_loop_step] (``model`` and ``test``
static; compiled once per environment type and sizes).

Call it, not [`closed_loop_step`][pvrnn.closed_loop.closed_loop_step],
[`pvrnn.inference.propose`][pvrnn.inference.propose] or
[`pvrnn.inference.observe`][pvrnn.inference.observe], from a Python loop: un-jitted, each of those runs
eagerly, operation by operation (seconds per step instead of milliseconds).
"""


def network_start(
    state: Any,
    n: int,
    is_self: np.ndarray,
    model: ModelConfig,
    test: TestConfig,
    trials: int,
    key: Array | None = None,
) -> tuple[Network, LoopState]:
    """Network ``n`` of a learning state, and its loop state before step 0: what driving
    one network step by step ([`step`][pvrnn.closed_loop.step]) starts from.

    Args:
      state: a [`pvrnn.ensemble.LearningState`][pvrnn.ensemble.LearningState] (leading axis N), e.g. from
        [`pvrnn.experiment.learn`][pvrnn.experiment.learn] or
        [`pvrnn.checkpoint.load_checkpoint`][pvrnn.checkpoint.load_checkpoint].
      n: which network, 0 ≤ n < N.
      is_self: (S,) bool, the training sequences' contexts: the start posterior is the
        median of the self-produced sequences' learned values at t = 0
        ([`pvrnn.inference.start_posterior`][pvrnn.inference.start_posterior]).
      model: the model section of the config.
      test: the test section of the config.
      trials: K, the trials run side by side.
      key: the latent noise's PRNG key; default that of [`run_trials`][pvrnn.closed_loop.run_trials] for this
        network (its seed and ``test.seed``), so that the steps repeat its trials.
    Returns (the network, its [`pvrnn.inference.LoopState`][pvrnn.inference.LoopState] with arrays (K, ...)).
    """
    N = state.posterior.executive.shape[0]
    if not 0 <= n < N:
        raise ConfigError(f"network {n}: the learning state holds networks 0 to {N - 1}")
    pick = lambda x: x[n]
    net = Network(jax.tree_util.tree_map(pick, state.weights), tuple(pick(b) for b in state.biases))
    areas, executive = start_posterior(
        tuple(a[n, 0] for a in state.posterior.areas), state.posterior.executive[n], is_self, test.published_quirks
    )
    if key is None:
        key = trial_keys(test, (state.seeds[n],))[0]
    return net, start(model, test, areas, executive, trials, key)
