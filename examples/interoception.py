"""Add a modality: an interoceptive area, learned and tested in its own environment.

The paper's network senses the arm (proprioception) and the object (exteroception).
This example adds a third sensory area, *interoception*: a felt effort that rises
with the speed of one's own movement, e(t) = tanh(gain · ‖m_t − m_{t−1}‖). Nothing in
the library changes; this file and ``examples/interoception.toml`` are all of it:

1. the model: a third ``[[model.sensory]]`` table in the config;
2. the environment, named by the config's ``[environment] kind =
   "interoception.py:EFFORTFUL_ARM"`` (:data:`EFFORTFUL_ARM`, an
   :class:`pvrnn.environment.EnvironmentKind`): its parameters
   (:class:`EffortfulArmConfig`), its synthetic training data (the arm's, with the
   effort as a sixth column: :func:`with_effort`), the environment of the test phase
   (:class:`EffortfulArm`: the paper's arm plus the effort of the movement the PID
   made, recorded per step as :class:`EffortRecord`), and the effort's panel in the
   report's one-trial figure.

Then the whole experiment runs as any other: ``pvrnn reproduce --config
examples/interoception.toml --out runs/interoception`` (data, learning, test phase,
analysis and report; a few minutes on two cores), or ``python examples/interoception.py
--out runs/interoception``, which also prints, per area, the posterior response in
the self-produced and the externally produced context.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pvrnn import analysis, pipeline
from pvrnn.arm import ARM, ArmConfig, ArmEnvironment, ArmState, arm_panels
from pvrnn.closed_loop import TestResults
from pvrnn.config import ExperimentConfig, check_field, load_config
from pvrnn.data import SequenceSet
from pvrnn.environment import EnvironmentKind
from pvrnn.figures import Line, Panel
from pvrnn.results import load_results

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


@dataclasses.dataclass(frozen=True)
class EffortfulArmConfig(ArmConfig):
    """The ``[environment]`` table: the arm's keys, plus the effort's gain and area."""

    gain: float = EFFORT_GAIN
    effort_area: str = "interoception"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_field(self.gain > 0, "gain", f"expected > 0, got {self.gain}")

    def check_model(self, model) -> None:
        super().check_model(model)
        names = [s.name for s in model.sensory]
        check_field(
            self.effort_area in names, "effort_area", f"{self.effort_area!r} is not a sensory area; have {names}"
        )
        dim = model.sensory[names.index(self.effort_area)].dim
        check_field(dim == 1, "effort_area", f"the effort is one number per step, but {self.effort_area} has dim {dim}")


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


def _build(config: EffortfulArmConfig, test, model, objects) -> EffortfulArm:
    return EffortfulArm(ArmEnvironment.from_test_config(test, objects, arm=config), config.gain, config.effort_area)


def _synthetic(data, config: EffortfulArmConfig) -> tuple[SequenceSet, np.ndarray]:
    """The arm's synthetic sequences with the effort column, and the arm's test objects."""
    assert ARM.synthetic is not None  # the arm has synthetic data
    arm_data, objects = ARM.synthetic(data, config)
    return with_effort(arm_data, config.gain), objects


def _panels(record, config: EffortfulArmConfig, model) -> list[Panel]:
    """The arm's positions, then the felt effort."""
    effort_line = Line("felt effort", np.asarray(record["effort"])[:, 0], "purple")
    return arm_panels(record, config, model) + [Panel("effort", (effort_line,))]


#: The environment of this example, as the config names it (``kind = "interoception.py:EFFORTFUL_ARM"``).
EFFORTFUL_ARM = EnvironmentKind(
    name="effortful arm",
    config=EffortfulArmConfig,
    build=_build,
    synthetic=_synthetic,
    test_columns=ARM.test_columns,
    trial_panels=_panels,
    animation=ARM.animation,
)


def learn_and_test(
    run_dir: str | Path, overrides: tuple[str, ...] = (), progress: bool = True
) -> tuple[TestResults, ExperimentConfig]:
    """Run ``examples/interoception.toml`` (with ``overrides``, e.g. ``("train.epochs=50",)``)
    through ``pvrnn reproduce`` into ``run_dir``: data, learning, the test phase in
    :class:`EffortfulArm`, analysis and report. Returns the test results as read back
    from ``run_dir/test_results.npz``, and the config."""
    config = load_config(CONFIG, overrides)
    pipeline.reproduce(config, run_dir, progress=progress)
    results, _, _ = load_results(Path(run_dir) / "test_results.npz")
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
