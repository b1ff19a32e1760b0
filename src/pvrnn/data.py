"""Sensorimotor sequences: the published recordings and the synthetic default
([docs/model.md#the-data](../model.md#the-data)).

A data row holds the sensations of every sensory area, concatenated in the order of
``ModelConfig.sensory`` (baseline: 3 joint angles, then the object's x, y).
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from .arm import JOINT_LIMIT, SET_POSTURE, forward_kinematics
from .config import DataConfig
from .errors import ConfigError, DataError
from .files import atomic_write

__all__ = [
    "BLOCK_SHUFFLE",
    "CYCLE",
    "TARGET_PATTERN",
    "SequenceSet",
    "context_shuffle",
    "read_target_file",
    "target_files",
    "read_directory",
    "load_sequences",
    "load_test_objects",
    "synthetic_joints",
    "synthetic_sequences",
    "write_sequences",
    "write_synthetic",
    "cycle_statistics",
    "resolve_data_dirs",
    "load_data",
]

#: Within each block of 8 sequences, externally produced sequence k sees the object
#: trajectory of self-produced sequence BLOCK_SHUFFLE[k mod 8] of the same block.
BLOCK_SHUFFLE = (2, 7, 4, 1, 6, 3, 0, 5)
#: Steps per movement cycle: random movement, return, then holding the set posture.
CYCLE = 20
TARGET_PATTERN = re.compile(r"target_(\d+)\.txt$")


@dataclass(frozen=True)
class SequenceSet:
    """Training sequences with their context labels.

    Attributes:
      targets: (S, T, D) float32 sensations, D = sum of the sensory dims.
      is_self: (S,) bool, True for self-produced sequences.
      names: (S,) file names (or synthetic ids), for messages and reports.
      source: where the sequences came from.
    """

    targets: np.ndarray
    is_self: np.ndarray
    names: tuple[str, ...]
    source: str

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.targets.shape


def context_shuffle(n: int) -> np.ndarray:
    """The derangement π used to pair joints with another sequence's object.

    Blocks of 8 use `BLOCK_SHUFFLE` (as in the published data); a shorter last
    block of r ≥ 2 sequences is rotated by one. Shape: (n,) int.
    """
    perm = np.empty(n, dtype=int)
    for start in range(0, n, 8):
        r = min(8, n - start)
        if r == 8:
            perm[start : start + 8] = start + np.asarray(BLOCK_SHUFFLE)
        elif r >= 2:
            perm[start : start + r] = start + (np.arange(r) + 1) % r
        else:
            raise ConfigError(
                f"data.self_count: {n} sequences leave a last block of one, which cannot be "
                "paired with another sequence's object; use a count that is not 1 more than a multiple of 8"
            )
    return perm


# ------------------------------------------------------------------ reading files


def read_target_file(path: str | Path, columns: int) -> np.ndarray:
    """Read one ``target_*.txt`` file: rows of ``columns`` whitespace-separated floats.

    Returns (T, columns) float32. Raises [`DataError`][pvrnn.errors.DataError] naming the file and line
    for a wrong column count, a non-number, a non-finite value or a value outside [-1, 1].
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err.strerror})") from None
    text = _decode(path, raw)
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != columns:
            raise DataError(f"{path}:{lineno}: expected {columns} columns, found {len(fields)}")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_float(f))
            raise DataError(f"{path}:{lineno}: {bad!r} is not a number") from None
        for col, v in enumerate(values):
            if not math.isfinite(v):
                raise DataError(f"{path}:{lineno}: column {col} is {v}, expected a finite number")
            if abs(v) > 1.0:
                raise DataError(f"{path}:{lineno}: column {col} is {v}, expected a value in [-1, 1]")
        rows.append(values)
    if not rows:
        raise DataError(f"{path}: the file holds no rows")
    return np.asarray(rows, dtype=np.float32)


def _decode(path: Path, raw: bytes) -> str:
    """The text of a data file: UTF-8 (ASCII in practice), a leading BOM accepted."""
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise DataError(f"{path}: a UTF-16 text file; expected UTF-8 (or ASCII) text, e.g. re-save it as UTF-8")
    nul = raw.find(b"\0")
    if nul >= 0:
        raise DataError(
            f"{path}: holds a NUL byte at offset {nul}; a binary or UTF-16 file, "
            "expected UTF-8 text with rows of numbers"
        )
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise DataError(
            f"{path}:{line}: byte {raw[err.start]:#04x} at offset {err.start} is not UTF-8; expected "
            "UTF-8 (or ASCII) text with rows of numbers (a Latin-1 or binary file?)"
        ) from None


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def target_files(directory: str | Path) -> list[Path]:
    """The ``target_*.txt`` files of a directory in numeric order."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DataError(f"{directory}: not a directory")
    files = [p for p in directory.iterdir() if TARGET_PATTERN.fullmatch(p.name)]
    if not files:
        raise DataError(f"{directory}: no target_*.txt files")

    def number(p: Path) -> int:
        match = TARGET_PATTERN.fullmatch(p.name)
        assert match is not None  # files holds only names that match
        return int(match.group(1))

    files.sort(key=lambda p: (number(p), p.name))
    for a, b in zip(files, files[1:]):
        if number(a) == number(b):
            raise DataError(f"{directory}: {a.name} and {b.name} both have number {number(a)}; keep one of them")
    # Which files are self-produced follows from their position, so a gap in the
    # numbering would silently move the boundary between the contexts.
    first, last = number(files[0]), number(files[-1])
    if last - first + 1 != len(files):
        present = {number(p) for p in files}
        missing = [n for n in range(first, last + 1) if n not in present]
        shown = ", ".join(map(str, missing[:5])) + (" ..." if len(missing) > 5 else "")
        raise DataError(
            f"{directory}: the target files are numbered {first}-{last} but {len(missing)} number(s) "
            f"are missing ({shown}); the context of a file follows from its position, so renumber "
            "the files without gaps"
        )
    return files


def read_directory(directory: str | Path, columns: int, limit: int | None = None) -> tuple[np.ndarray, list[Path]]:
    """Read ``target_*.txt`` files of one directory into (S, T, columns) float32."""
    files = target_files(directory)
    if limit is not None:
        files = files[:limit]
    arrays = [read_target_file(f, columns) for f in files]
    lengths = {a.shape[0] for a in arrays}
    if len(lengths) > 1:
        first = arrays[0].shape[0]
        odd, rows = next((f, a.shape[0]) for f, a in zip(files, arrays) if a.shape[0] != first)
        raise DataError(f"{odd}: {rows} rows, but {files[0].name} has {first}; all sequences must have the same length")
    return np.stack(arrays), files


def load_sequences(directory: str | Path, columns: int, self_count: int = -1) -> SequenceSet:
    """The training sequences of a directory in the authors' layout.

    ``self_count`` ≥ 0 marks the first ``self_count`` files self-produced and the rest
    externally produced; -1 takes the authors' layout (first half self-produced),
    which needs an even number of files.
    """
    targets, files = read_directory(directory, columns)
    n = len(files)
    if self_count == -1:
        if n % 2:
            raise DataError(
                f"{directory}: {n} files cannot follow the authors' layout (half self-produced, "
                "half externally produced); give data.self_count explicitly"
            )
        self_count = n // 2
    if not 0 <= self_count <= n:
        raise DataError(f"{directory}: data.self_count = {self_count}, but the directory holds {n} files")
    is_self = np.arange(n) < self_count
    return SequenceSet(targets, is_self, tuple(f.name for f in files), str(directory))


def load_test_objects(directory: str | Path, columns: int, object_columns: slice, count: int = -1) -> np.ndarray:
    """Test object trajectories: the object columns of a directory's files. (K, T, dim)."""
    targets, _ = read_directory(directory, columns, None if count == -1 else count)
    return targets[:, :, object_columns]


# ------------------------------------------------------------- synthetic default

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
    """Joint trajectories with the cycle structure of the recordings. (count, length, 3)."""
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


def _write_sequence_text(f: IO[bytes], seq: np.ndarray) -> None:
    """One (T, D) sequence as tab-separated text, full float64 precision."""
    np.savetxt(f, np.asarray(seq, np.float64), delimiter="\t", fmt="%.18e")


def write_sequences(directory: str | Path, targets: np.ndarray, start: int = 0) -> list[Path]:
    """Write (S, T, D) sequences as ``target_XXXX.txt`` files in the authors' format."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, seq in enumerate(targets):
        path = directory / f"target_{start + i:04d}.txt"
        atomic_write(path, functools.partial(_write_sequence_text, seq=seq))
        paths.append(path)
    return paths


def write_synthetic(config: DataConfig, directory: str | Path) -> tuple[list[Path], list[Path]]:
    """Write the synthetic data of ``config`` in the authors' layout under ``directory``.

    ``directory/training_targets/`` receives the 2·``self_count`` training sequences
    (self-produced first), ``directory/test_targets/`` the ``test_count`` test
    trajectories, each (``length``, 5): the object columns hold the trajectory and
    the joint columns zeros, since the test phase reads only the object (the
    authors' test files have the same 5 columns). ``config.source`` is ignored.

    Returns the training and the test files written. Raises [`ConfigError`][pvrnn.errors.ConfigError] for a
    ``self_count`` below 1 and `OutputError` when ``training_targets/`` exists
    already (files of another data set would mix with these).
    """
    from .errors import OutputError

    if config.self_count < 1:
        raise ConfigError(f"data.self_count: synthetic data need >= 1 self-produced sequence, got {config.self_count}")
    directory = Path(directory)
    train_dir, test_dir = directory / "training_targets", directory / "test_targets"
    if train_dir.exists():
        raise OutputError(f"{train_dir} exists already; choose another directory")
    train, test_objects = synthetic_sequences(config)
    joints = np.zeros(test_objects.shape[:2] + (3,), np.float32)
    test_rows = np.concatenate([joints, test_objects], axis=-1)
    return write_sequences(train_dir, train.targets), write_sequences(test_dir, test_rows)


def cycle_statistics(joints: np.ndarray) -> dict[str, float | np.ndarray]:
    """Statistics that characterise the recordings (used to check synthetic data).

    ``joints``: (S, T, 3). Returns mean |Δm| in the movement phases (1–14) and in the
    hold phases (17–19), the mean hold posture, its spread, and the range.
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


def resolve_data_dirs(path: str | Path) -> tuple[Path, Path | None]:
    """Training and test directories of a data path.

    A directory in the published layout (``training_targets/`` and ``test_targets/``
    inside) gives both; a directory of ``target_*.txt`` files is the training set.
    """
    path = Path(path)
    if (path / "training_targets").is_dir():
        test = path / "test_targets"
        return path / "training_targets", test if test.is_dir() else None
    return path, None


def load_data(config: DataConfig, columns: int, object_columns: slice) -> tuple[SequenceSet, np.ndarray | None]:
    """The training set and test objects a [`DataConfig`][pvrnn.config.DataConfig] describes.

    The test objects are None for a data directory without ``test_source``.
    """
    test: np.ndarray | None
    if config.source == "synthetic":
        if columns != 5:
            raise ConfigError(
                f"data.source: synthetic data has 5 columns (3 joints, object x, y), "
                f"but the model's sensory areas need {columns}; give a data directory"
            )
        train, test = synthetic_sequences(config)
    else:
        train_dir, test_dir = resolve_data_dirs(config.source)
        train = load_sequences(train_dir, columns, config.self_count)
        test = None if test_dir is None else load_test_objects(test_dir, columns, object_columns)
    if config.test_source:
        test = load_test_objects(config.test_source, columns, object_columns)
    return train, test
