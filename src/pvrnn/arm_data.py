"""The arm's synthetic sensorimotor sequences (docs/model.md#the-data): the training data
of ``[environment] kind = "arm"`` when ``data.source = "synthetic"``.

Joint trajectories with the cycle structure of the published recordings (20-step
cycles of free movement, return and hold at the set posture), the hand seen as the
object in the self-produced sequences and another sequence's hand in the externally
produced ones ([`pvrnn.data.context_shuffle`][pvrnn.data.context_shuffle]).
"""

from __future__ import annotations

import math

import numpy as np

from .arm import JOINT_LIMIT, SET_POSTURE, forward_kinematics
from .config import DataConfig
from .data import SequenceSet, context_shuffle

__all__ = ["CYCLE", "synthetic_joints", "synthetic_sequences", "cycle_statistics"]

#: Steps per movement cycle: random movement, return, then holding the set posture.
CYCLE = 20

#: Per-phase envelope of the deviation from the set posture within a 20-step cycle:
#: the arm leaves the posture, moves freely (phases 1–13), returns (14–16), holds (17–19).
_ENVELOPE = np.array([0.35, 0.85] + [1.0] * 12 + [0.6, 0.3, 0.1, 0.0, 0.0, 0.0])
#: Stationary mean and spread of the free movement per joint (from the recordings).
_FREE_MEAN = np.array([0.0, -0.25, -0.15])
_FREE_STD = np.array([0.42, 0.46, 0.36])
#: Autocorrelation of the free movement between steps.
_FREE_RHO = 0.45
#: Residual tremor while holding the set posture, and how far the held posture of
#: one cycle lies from the nominal set posture.
_HOLD_STD = 0.004
_POSTURE_JITTER = 0.04


def synthetic_joints(rng: np.random.Generator, count: int, length: int) -> np.ndarray:
    """Joint trajectories with the cycle structure of the recordings. (count, length, 3).

    Args:
      rng: the random generator.
      count: how many trajectories.
      length: their length in steps.
    """
    t = np.arange(length)
    cycles = -(-length // CYCLE)
    jitter = _POSTURE_JITTER * rng.normal(size=(count, cycles, 3))
    posture = np.asarray(SET_POSTURE) + np.repeat(jitter, CYCLE, axis=1)[:, :length]
    env = _ENVELOPE[t % CYCLE]
    scale = rng.uniform(0.9, 1.1, size=(count, 1, 1))  # sequences differ in vigour
    free = np.empty((count, length, 3))
    x = rng.normal(size=(count, 3))
    innov = math.sqrt(1 - _FREE_RHO**2)
    for k in range(length):
        x = _FREE_RHO * x + innov * rng.normal(size=(count, 3))
        free[:, k] = x
    free = _FREE_MEAN + _FREE_STD * scale * free
    m = posture + env[None, :, None] * (free - posture)
    m = m + _HOLD_STD * rng.normal(size=m.shape) * (env[None, :, None] < 0.1)
    return np.clip(m, -JOINT_LIMIT, JOINT_LIMIT)


def synthetic_sequences(config: DataConfig) -> tuple[SequenceSet, np.ndarray]:
    """Self-produced and externally produced training sequences plus test objects.

    Self-produced sequence k: joints m_k and object FK(m_k). Externally produced
    sequence k: joints m_k and the object of self-produced sequence π(k). Test objects:
    FK of ``test_count`` unseen joint trajectories, shuffled with π.

    Args:
      config: the data section (counts, length, seed).
    Returns the training set (2·self_count sequences, 5 columns) and the test
    objects (test_count, length, 2), all float32, reproducible from ``config.seed``.
    """
    rng = np.random.default_rng(config.seed)
    n, length = config.self_count, config.length
    joints = synthetic_joints(rng, n, length)
    hand = forward_kinematics(joints)
    perm = context_shuffle(n)
    self_rows = np.concatenate([joints, hand], axis=-1)
    ext_rows = np.concatenate([joints, hand[perm]], axis=-1)
    targets = np.concatenate([self_rows, ext_rows]).astype(np.float32)
    is_self = np.arange(2 * n) < n
    names = tuple(f"synthetic_{i:04d}" for i in range(2 * n))
    test_joints = synthetic_joints(rng, config.test_count, length)
    test_hand = forward_kinematics(test_joints)
    if config.test_count >= 2:
        test_hand = test_hand[context_shuffle(config.test_count)]
    return (SequenceSet(targets, is_self, names, f"synthetic(seed={config.seed})"), test_hand.astype(np.float32))


def cycle_statistics(joints: np.ndarray) -> dict[str, float | np.ndarray]:
    """Statistics that characterise the recordings (used to check synthetic data).

    Returns mean |Δm| in the movement phases (1–14) and in the
    hold phases (17–19), the mean hold posture, its spread, and the range.

    Args:
      joints: (S, T, 3) joint trajectories.
    """
    diff = np.abs(np.diff(joints, axis=1))
    phase = np.arange(1, joints.shape[1]) % CYCLE
    move = diff[:, (phase >= 1) & (phase <= 14)]
    hold = diff[:, phase >= 17]
    hold_pos = joints[:, np.arange(joints.shape[1]) % CYCLE >= 17]
    per_seq_move = move.mean(axis=(1, 2))
    return {
        "move_mean_abs_step": float(move.mean()),
        "move_per_sequence_min": float(np.min(per_seq_move)),
        "move_per_sequence_max": float(np.max(per_seq_move)),
        "hold_mean_abs_step": float(hold.mean()),
        "hold_posture": hold_pos.mean(axis=(0, 1)),
        "hold_spread": float(np.max(hold_pos.std(axis=(0, 1)))),
        "min": float(joints.min()),
        "max": float(joints.max()),
        "move_std": joints[
            :, (np.arange(joints.shape[1]) % CYCLE >= 2) & (np.arange(joints.shape[1]) % CYCLE <= 13)
        ].std(axis=(0, 1)),
    }
