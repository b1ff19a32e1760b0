"""Sensorimotor sequences: the published recordings, and synthetic data of an environment (docs/model.md#the-data).

A data row holds the sensations of every sensory area, concatenated in the order of
``ModelConfig.sensory`` (baseline: 3 joint angles, then the object's x, y). Synthetic
sequences are the environment's own
(``pvrnn.environment.EnvironmentKind.synthetic``;
the arm's: [`pvrnn.arm_data`][pvrnn.arm_data]).
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from .config import DataConfig, EnvironmentConfig, ModelConfig
from .errors import ConfigError, DataError
from .files import atomic_write

__all__ = [
    "BLOCK_SHUFFLE",
    "TARGET_PATTERN",
    "SequenceSet",
    "context_shuffle",
    "read_target_file",
    "target_files",
    "read_directory",
    "load_sequences",
    "load_test_objects",
    "synthetic_sequences",
    "synthetic_data",
    "write_sequences",
    "write_synthetic",
    "resolve_data_dirs",
    "load_data",
]

#: Within each block of 8 sequences, externally produced sequence k sees the object
#: trajectory of self-produced sequence BLOCK_SHUFFLE[k mod 8] of the same block.
BLOCK_SHUFFLE = (2, 7, 4, 1, 6, 3, 0, 5)
TARGET_PATTERN = re.compile(r"target_([0-9]+)\.txt")  # ASCII digits only (\d also takes e.g. Arabic-Indic ones)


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

    Args:
      n: the number of sequences to pair (``data.self_count``); a last block of
        one sequence (n = 8k + 1) raises [`ConfigError`][pvrnn.errors.ConfigError].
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

    Args:
      path: the file, UTF-8 (or ASCII) text; blank lines are skipped.
      columns: the number of values every row must hold (D, the sum of the sensory dims).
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


def _first_missing(numbers: list[int], at_most: int) -> list[int]:
    """The first ``at_most`` numbers missing between the smallest and largest of the sorted, distinct ``numbers``.

    Walks the gaps between neighbours, so the cost is bounded by the numbers present,
    not by the range they span (``target_999999999999.txt`` alone must not build a
    list of a trillion numbers).
    """
    missing: list[int] = []
    for a, b in zip(numbers, numbers[1:]):
        missing.extend(range(a + 1, min(b, a + 1 + at_most - len(missing))))
        if len(missing) >= at_most:
            break
    return missing


def target_files(directory: str | Path) -> list[Path]:
    """The ``target_*.txt`` files of a directory in numeric order.

    Raises [`DataError`][pvrnn.errors.DataError] when the directory holds none, when two
    files share a number, or when the numbering has a gap (a file's context follows from
    its position).

    Args:
      directory: the directory whose ``target_<number>.txt`` files are listed (ASCII digits).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise DataError(f"{directory}: not a directory")
    names = [p for p in directory.iterdir() if p.name.startswith("target_")]
    odd = next(
        (p.name for p in names if re.fullmatch(r"target_(\d+)\.txt", p.name) and not TARGET_PATTERN.fullmatch(p.name)),
        None,
    )
    if odd is not None:
        raise DataError(f"{directory}: {odd!a} numbers its file with digits other than ASCII 0-9; rename it")
    files = [p for p in names if TARGET_PATTERN.fullmatch(p.name)]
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
        missing = _first_missing([number(p) for p in files], 5)
        count = last - first + 1 - len(files)
        shown = ", ".join(map(str, missing)) + (" ..." if count > len(missing) else "")
        raise DataError(
            f"{directory}: the target files are numbered {first}-{last} but {count} number(s) "
            f"are missing ({shown}); the context of a file follows from its position, so renumber "
            "the files without gaps"
        )
    return files


def read_directory(directory: str | Path, columns: int, limit: int | None = None) -> tuple[np.ndarray, list[Path]]:
    """Read ``target_*.txt`` files of one directory into (S, T, columns) float32.

    Returns the array and the files read, in numeric order. Raises
    [`DataError`][pvrnn.errors.DataError] when the files differ in length.

    Args:
      directory: the directory ([`target_files`][pvrnn.data.target_files]).
      columns: the number of values per row ([`read_target_file`][pvrnn.data.read_target_file]).
      limit: read only the first ``limit`` files; None reads all.
    """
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

    Args:
      directory: the directory of ``target_*.txt`` files (the authors' ``training_targets/``).
      columns: the number of values per row, D = the sum of the sensory dims.
      self_count: how many of the files (in numeric order) are self-produced; -1 for half.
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
    """Test object trajectories: the object columns of a directory's files. (K, T, dim).

    Args:
      directory: the directory of ``target_*.txt`` files (the authors' ``test_targets/``).
      columns: the number of values per row of those files (all columns, D).
      object_columns: the columns kept (dim of them), e.g. the object's x, y.
      count: read only the first ``count`` files (K = count); -1 reads all.
    """
    targets, _ = read_directory(directory, columns, None if count == -1 else count)
    return targets[:, :, object_columns]


def _write_sequence_text(f: IO[bytes], seq: np.ndarray) -> None:
    """One (T, D) sequence as tab-separated text, full float64 precision."""
    np.savetxt(f, np.asarray(seq, np.float64), delimiter="\t", fmt="%.18e")


def write_sequences(directory: str | Path, targets: np.ndarray, start: int = 0) -> list[Path]:
    """Write (S, T, D) sequences as ``target_XXXX.txt`` files in the authors' format.

    Each file is written atomically, one row per step, tab-separated, at full float64
    precision. Returns the paths written.

    Args:
      directory: where the files go; created if missing.
      targets: (S, T, D) sequences, one file each.
      start: the number of the first file (``target_{start:04d}.txt``).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, seq in enumerate(targets):
        path = directory / f"target_{start + i:04d}.txt"
        atomic_write(path, functools.partial(_write_sequence_text, seq=seq))
        paths.append(path)
    return paths


def synthetic_sequences(config: DataConfig) -> tuple[SequenceSet, np.ndarray]:
    """The arm's synthetic training sequences and test objects
    ([`pvrnn.arm_data.synthetic_sequences`][pvrnn.arm_data.synthetic_sequences]).

    Args:
      config: the data settings (``self_count``, ``test_count``, length and seed).
    """
    from .arm_data import synthetic_sequences as arm_sequences

    return arm_sequences(config)


def synthetic_data(config: DataConfig, environment: EnvironmentConfig) -> tuple[SequenceSet, np.ndarray]:
    """The synthetic training sequences and test trajectories of ``environment``'s kind;
    [`ConfigError`][pvrnn.errors.ConfigError] when it has none.

    Args:
      config: the data settings (``self_count``, ``test_count``, length and seed).
      environment: the environment whose kind generates the data
        ([`EnvironmentKind.synthetic`][pvrnn.environment.EnvironmentKind]).
    """
    from .environment import environment_kind

    kind = environment_kind(environment.kind)
    if kind.synthetic is None:
        raise ConfigError(f"data.source: the environment {kind.name!r} has no synthetic data; give a data directory")
    return kind.synthetic(config, environment)


def write_synthetic(
    config: DataConfig,
    directory: str | Path,
    environment: EnvironmentConfig | None = None,
    model: ModelConfig | None = None,
) -> tuple[list[Path], list[Path]]:
    """Write the synthetic data of ``config`` in the authors' layout under ``directory``.

    ``directory/training_targets/`` receives the 2·``self_count`` training sequences
    (self-produced first), ``directory/test_targets/`` the ``test_count`` test
    trajectories, each a full data row per step: the columns of the test trajectories
    (for the arm, the object's;
    ``pvrnn.environment.EnvironmentKind.test_columns``)
    hold them and the others zeros, since the test phase reads only those (the
    authors' test files have the same 5 columns). ``environment`` and ``model``
    default to the paper's (the arm). ``config.source`` is ignored.

    Returns the training and the test files written. Raises [`ConfigError`][pvrnn.errors.ConfigError] for a
    ``self_count`` below 1 and [`OutputError`][pvrnn.errors.OutputError] when ``training_targets/`` exists
    already (files of another data set would mix with these).

    Args:
      config: the data settings of the synthetic set (``source`` is ignored).
      directory: the directory that receives ``training_targets/`` and ``test_targets/``.
      environment: the environment that generates the data; None for the paper's arm.
      model: the model whose sensory areas lay out a data row; None for the paper's.
    """
    from .environment import environment_kind
    from .errors import OutputError

    if config.self_count < 1:
        raise ConfigError(f"data.self_count: synthetic data need >= 1 self-produced sequence, got {config.self_count}")
    if environment is None:
        from .config import ExperimentConfig

        environment = ExperimentConfig().environment
    model = ModelConfig() if model is None else model
    directory = Path(directory)
    train_dir, test_dir = directory / "training_targets", directory / "test_targets"
    if train_dir.exists():
        raise OutputError(f"{train_dir} exists already; choose another directory")
    train, test_trajectories = synthetic_data(config, environment)
    kind = environment_kind(environment.kind)
    columns = slice(None) if kind.test_columns is None else kind.test_columns(environment, model)
    test_rows = np.zeros(test_trajectories.shape[:2] + train.targets.shape[2:], np.float32)
    test_rows[..., columns] = test_trajectories
    return write_sequences(train_dir, train.targets), write_sequences(test_dir, test_rows)


def resolve_data_dirs(path: str | Path) -> tuple[Path, Path | None]:
    """Training and test directories of a data path.

    A directory in the published layout (``training_targets/`` and ``test_targets/``
    inside) gives both; a directory of ``target_*.txt`` files is the training set
    (and None for the test directory).

    Args:
      path: a data directory in either layout.
    """
    path = Path(path)
    if (path / "training_targets").is_dir():
        test = path / "test_targets"
        return path / "training_targets", test if test.is_dir() else None
    return path, None


def load_data(
    config: DataConfig, columns: int, object_columns: slice, environment: EnvironmentConfig | None = None
) -> tuple[SequenceSet, np.ndarray | None]:
    """The training set and test trajectories a [`DataConfig`][pvrnn.config.DataConfig] describes.

    The test trajectories, (K, T, dim), are None for a data directory without
    ``test_targets/`` and without ``test_source``.

    Args:
      config: where the data come from (``source``, ``test_source``, ``self_count``).
      columns: the number of values per data row, D = the sum of the model's sensory dims.
      object_columns: the columns of a data row that are the test trajectories (dim of them).
      environment: whose synthetic data ``source = "synthetic"`` means; None for the arm's.
    """
    test: np.ndarray | None
    if config.source == "synthetic":
        if environment is None:
            from .config import ExperimentConfig

            environment = ExperimentConfig().environment
        train, test = synthetic_data(config, environment)
        if train.targets.shape[-1] != columns:
            raise ConfigError(
                f"data.source: the synthetic data of environment {environment.kind!r} has "
                f"{train.targets.shape[-1]} columns, but the model's sensory areas need {columns}; "
                "give a data directory or another environment"
            )
    else:
        train_dir, test_dir = resolve_data_dirs(config.source)
        train = load_sequences(train_dir, columns, config.self_count)
        test = None if test_dir is None else load_test_objects(test_dir, columns, object_columns)
    if config.test_source:
        test = load_test_objects(config.test_source, columns, object_columns)
    return train, test
