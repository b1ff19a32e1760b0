"""Add a modality: an interoceptive area, learned and tested in its own environment.

The paper's network senses the arm (proprioception) and the object (exteroception).
This example adds a third sensory area, *interoception*: a felt effort that rises
with the speed of one's own movement, e(t) = tanh(gain · ‖m_t − m_{t−1}‖). Two
things are needed, and nothing in the library changes:

1. the model: a third ``[[model.sensory]]`` table (``examples/interoception.toml``)
   and training sequences with one more column (:func:`with_effort`);
2. the test phase: an environment that senses it (:class:`EffortfulArm`), here the
   paper's arm (:class:`pvrnn.arm.ArmEnvironment`) plus the effort of the movement
   the PID made, recorded per step beside the arm's own records.

Run ``python examples/interoception.py --out runs/interoception`` (a few minutes on
two cores); ``--help`` lists the options. It prints, per area, the posterior
response in the self-produced and the externally produced context.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pvrnn import analysis
from pvrnn.arm import ArmEnvironment, ArmState
from pvrnn.closed_loop import TestResults, run_trials
from pvrnn.config import ExperimentConfig, load_config
from pvrnn.data import SequenceSet, synthetic_sequences
from pvrnn.learning import train
from pvrnn.results import save_results

CONFIG = Path(__file__).with_name("interoception.toml")
#: How strongly the felt effort grows with joint speed (normalised units per step).
EFFORT_GAIN = 4.0


def effort(joints_before, joints_after, gain: float = EFFORT_GAIN):
    """The felt effort of a movement, (..., 3) × (..., 3) → (..., 1) in [0, 1)."""
    xp = jnp if isinstance(joints_after, jax.Array) else np
    speed = xp.sqrt(xp.sum((joints_after - joints_before) ** 2, axis=-1, keepdims=True))
    return xp.tanh(gain * speed)


def with_effort(data: SequenceSet, gain: float = EFFORT_GAIN) -> SequenceSet:
    """The arm's training sequences (S, T, 5) with the effort as a sixth column (S, T, 6).

    The effort at step 0 is that of no movement (0).
    """
    joints = data.targets[..., :3]
    before = np.concatenate([joints[:, :1], joints[:, :-1]], axis=1)
    column = effort(before, joints, gain).astype(np.float32)
    return dataclasses.replace(data, targets=np.concatenate([data.targets, column], axis=-1))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EffortRecord:
    """Per step (K, ...): the arm's angles, hand and object, and the felt effort (K, 1)."""

    joints: jax.Array
    hand: jax.Array
    object: jax.Array
    effort: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EffortfulArm:
    """The paper's arm, which also senses the effort of each movement (an environment
    in the sense of :mod:`pvrnn.environment`)."""

    arm: ArmEnvironment
    gain: float = dataclasses.field(default=EFFORT_GAIN, metadata={"static": True})
    area: str = dataclasses.field(default="interoception", metadata={"static": True})

    @property
    def action_area(self) -> str:
        return self.arm.action_area

    @property
    def trials(self) -> int:
        return self.arm.trials

    def reset(self, trials: int) -> ArmState:
        return self.arm.reset(trials)

    def step(self, state: ArmState, action, t):
        new_state, sensation, rec = self.arm.step(state, action, t)
        felt = effort(state.joints, new_state.joints, self.gain)
        return new_state, {**sensation, self.area: felt}, EffortRecord(rec.joints, rec.hand, rec.object, felt)


def learn_and_test(
    run_dir: str | Path, overrides: tuple[str, ...] = (), progress: bool = True
) -> tuple[TestResults, ExperimentConfig]:
    """Learn the three-sense networks of ``examples/interoception.toml`` (with
    ``overrides``, e.g. ``("train.epochs=50",)``) into ``run_dir`` and run their test
    phase with :class:`EffortfulArm`; the results go to ``run_dir/test_results.npz``."""
    config = load_config(CONFIG, overrides)
    arm_data, objects = synthetic_sequences(config.data)
    state = train(config, with_effort(arm_data), run_dir, progress=progress)
    env = EffortfulArm(ArmEnvironment.from_test_config(config.test, objects))
    results = run_trials(
        state.weights,
        state.biases,
        state.posterior,
        arm_data.is_self,
        config.model,
        config.test,
        env,
        state.seeds,
        progress=progress,
    )
    save_results(
        Path(run_dir) / "test_results.npz", results, config, {"environment": "EffortfulArm", "seeds": list(state.seeds)}
    )
    return results, config


def context_responses(results: TestResults, config: ExperimentConfig) -> dict[str, tuple[float, float]]:
    """Per area, the posterior response (docs/model.md#analysis) averaged over networks
    and trials: (self-produced, externally produced)."""
    s, T = config.test.switch_step, config.test.length
    out = {}
    for area, recorded in zip(config.model.areas, results.records.posterior_mu):
        mu = np.swapaxes(np.asarray(recorded), 1, 2).reshape((-1, T, area.z_units))  # (N·K, T, z)
        out[area.name] = (
            float(analysis.posterior_response(mu, 0, s).mean()),
            float(analysis.posterior_response(mu, s, T).mean()),
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/interoception", help="run directory")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set train.epochs=500 (repeatable)",
    )
    args = parser.parse_args()
    results, config = learn_and_test(args.out, tuple(args.overrides))
    print(f"{'area':>16}  response self  response external")
    for name, (own, other) in context_responses(results, config).items():
        print(f"{name:>16}  {own:13.4f}  {other:17.4f}")
    print(f"results: {Path(args.out) / 'test_results.npz'}")


if __name__ == "__main__":
    main()
