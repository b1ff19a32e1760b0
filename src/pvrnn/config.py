"""Typed, frozen configuration of the model, the data, learning and the test phase.

Every architectural and protocol value of [docs/model.md](../model.md) lives here, with the paper's
values as defaults. A configuration cannot exist in an invalid state: every dataclass
checks itself in ``__post_init__``, so direct construction, ``dataclasses.replace``,
[`from_dict`][pvrnn.config.from_dict], [`load_config`][pvrnn.config.load_config] (TOML/JSON files) and
[`with_overrides`][pvrnn.config.with_overrides]
(``--set KEY=VALUE``) all raise [`ConfigError`][pvrnn.errors.ConfigError] on an unknown key, a value of the
wrong type, a choice outside its ``Literal`` or a value out of range. The message names
the field by its dotted path, e.g. ``model.association.d_units: expected >= 1, got -4``
or ``test.window: the window (12) is longer than the trial (test.length = 10)``.

A string choice is written once, as a ``typing.Literal`` annotation; [`choices`][pvrnn.config.choices]
reads it back (e.g. for the command line's ``click.Choice``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
import re
import tomllib
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NoReturn

import numpy as np

from .errors import ConfigError, FieldError

__all__ = [
    "AreaConfig",
    "ConfigError",
    "DataConfig",
    "DEFAULT_ENVIRONMENT",
    "EnvironmentConfig",
    "ExperimentConfig",
    "ModelConfig",
    "PROFILES",
    "TestConfig",
    "check_field",
    "TrainConfig",
    "choices",
    "config_from_json",
    "config_to_json",
    "from_dict",
    "load_config",
    "parse_key",
    "parse_override",
    "profile_config",
    "set_key",
    "split_override",
    "to_dict",
    "with_overrides",
]


# ------------------------------------------------------------------ checking


def _join(prefix: str, name: str) -> str:
    """``("model", "sensory[1].dim")`` → ``"model.sensory[1].dim"``; an empty prefix adds nothing."""
    if not prefix:
        return name
    return f"{prefix}{name}" if name.startswith("[") else f"{prefix}.{name}"


def _checker(section: str) -> Callable[[bool, str, str], None]:
    """``require(condition, field_name, detail)``, raising [`FieldError`][pvrnn.errors.FieldError] in ``section``."""

    def require(condition: bool, field_name: str, detail: str) -> None:
        if not condition:
            raise FieldError(section, field_name, detail)

    return require


def check_field(condition: bool, field_name: str, detail: str, section: str = "environment") -> None:
    """Raise [`ConfigError`][pvrnn.config.ConfigError] naming ``section.field_name`` unless ``condition``: the
    check an environment's config class ([`EnvironmentConfig`][pvrnn.config.EnvironmentConfig]) makes of a value in
    its ``__post_init__``, e.g. ``check_field(self.gain > 0, "gain", f"expected > 0, got {self.gain}")``.

    Args:
      condition: whether the value is acceptable.
      field_name: the field's name within its section.
      detail: what was expected and what was given.
      section: the config section the field belongs to.
    """
    _checker(section)(condition, field_name, detail)


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    """The resolved annotation of every field of config dataclass ``cls`` (the module
    uses postponed annotations, so ``cls.__annotations__`` holds strings)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _describe_choices(allowed: tuple[str, ...]) -> str:
    return ", ".join(repr(a) for a in allowed)


def _canonical(tp: Any, value: Any, require: Callable[[bool, str, str], None], name: str) -> Any:
    """``value`` checked against annotation ``tp`` and in its canonical form.

    Integers become ``int`` (so that numpy integers serialise to JSON), numbers of a
    float field become ``float``, a list of a tuple field becomes a tuple (the configs
    are hashable). Raises [`FieldError`][pvrnn.errors.FieldError] through ``require`` for field ``name``.
    """
    origin = typing.get_origin(tp)
    if origin is Literal:
        allowed = typing.get_args(tp)
        require(
            isinstance(value, str) and value in allowed,
            name,
            f"expected one of {_describe_choices(allowed)}, got {value!r}",
        )
        return value
    if origin is tuple:
        require(isinstance(value, (tuple, list)), name, f"expected a list, got {value!r}")
        item_type = typing.get_args(tp)[0]  # tuple[X, ...]: the only tuple form used here
        return tuple(_canonical(item_type, v, require, f"{name}[{i}]") for i, v in enumerate(value))
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        require(
            isinstance(value, tp),
            name,
            f"expected a {tp.__name__} (a table in a config file), got {type(value).__name__}",
        )
        return value
    if tp is bool:
        require(isinstance(value, (bool, np.bool_)), name, f"expected true/false, got {value!r}")
        return bool(value)
    if tp is int:
        require(
            isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_)),
            name,
            f"expected an integer, got {value!r}",
        )
        return int(value)
    if tp is float:
        require(
            isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)),
            name,
            f"expected a number, got {value!r}",
        )
        require(math.isfinite(value), name, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        require(isinstance(value, str), name, f"expected a string, got {value!r}")
        return str(value)
    raise TypeError(f"config field {name}: unsupported annotation {tp!r}")  # a programming error


def _check_types(obj: Any, section: str) -> None:
    """Check every field of dataclass ``obj`` against its annotation and store its
    canonical form (see `_canonical`); the one place types and choices are checked."""
    require = _checker(section)
    # classes are hashable; mypy does not match type[...] to functools.cache's Hashable
    for name, tp in _field_types(type(obj)).items():  # type: ignore[arg-type]
        value = getattr(obj, name)
        canonical = _canonical(tp, value, require, name)
        if canonical is not value:
            object.__setattr__(obj, name, canonical)  # frozen: the documented way in __post_init__


def choices(cls: type, field_name: str) -> tuple[str, ...]:
    """The allowed values of a choice field, read from its ``Literal`` annotation.

    Example: ``choices(TestConfig, "executive_kl") == ("once", "every_step")``.

    Args:
      cls: a config dataclass.
      field_name: one of its fields annotated with a ``Literal``.
    Raises [`ConfigError`][pvrnn.errors.ConfigError] when ``cls`` has no such field or it is not a choice.
    """
    if not dataclasses.is_dataclass(cls):
        raise ConfigError(f"choices: {cls!r} is not a config dataclass")
    types_ = _field_types(cls)
    if field_name not in types_:
        raise ConfigError(f"{cls.__name__} has no field {field_name!r}; expected one of {sorted(types_)}")
    tp = types_[field_name]
    if typing.get_origin(tp) is not Literal:
        raise ConfigError(f"{cls.__name__}.{field_name} is not a choice field (its type is {tp!r})")
    return typing.get_args(tp)


# ------------------------------------------------------------------ sections


def _area_section(name: Any) -> str:
    """Where an area is named when it is checked on its own: ``model.areas[exteroception]``
    (the key syntax of sweep files; an area does not know whether it is the association
    or which sensory area it is, [`ModelConfig`][pvrnn.config.ModelConfig] checks that)."""
    label = name if isinstance(name, str) and name.isidentifier() else repr(name)
    return f"model.areas[{label}]"


@dataclass(frozen=True)
class AreaConfig:
    """One area below the executive: the association area or a sensory area.

    Attributes:
      name: identifier used in files, results and figures.
      d_units: number of deterministic (context) units.
      z_units: number of stochastic latent units.
      tau: time constants of the unit groups; the ``d_units`` are split into
        ``len(tau)`` consecutive groups, the last group taking the remainder
        (15 units with ``(4, 2)`` gives 7 units of tau 4, then 8 of tau 2).
      meta_prior: weight W of this area's KL term.
      dim: sensory dimension predicted by this area (0 for the association area;
        [`ModelConfig`][pvrnn.config.ModelConfig] checks each area's dim against its role).
    """

    name: str
    d_units: int = 15
    z_units: int = 1
    tau: tuple[float, ...] = (4.0, 2.0)
    meta_prior: float = 0.005
    dim: int = 0

    def __post_init__(self) -> None:
        section = _area_section(self.name)
        _check_types(self, section)
        require = _checker(section)
        require(self.name.isidentifier(), "name", f"expected an identifier, got {self.name!r}")
        require(self.d_units >= 1, "d_units", f"expected >= 1, got {self.d_units}")
        require(self.z_units >= 1, "z_units", f"expected >= 1, got {self.z_units}")
        require(len(self.tau) >= 1, "tau", "expected at least one time constant")
        require(len(self.tau) <= self.d_units, "tau", f"{len(self.tau)} time constants for {self.d_units} units")
        for t in self.tau:
            require(t >= 1.0, "tau", f"time constants must be >= 1, got {t}")
        require(self.meta_prior >= 0.0, "meta_prior", f"expected >= 0, got {self.meta_prior}")
        require(self.dim >= 0, "dim", f"expected >= 0, got {self.dim}")

    @property
    def tau_counts(self) -> tuple[int, ...]:
        """Units per time-constant group (the last group takes the remainder)."""
        base = self.d_units // len(self.tau)
        counts = [base] * len(self.tau)
        counts[-1] += self.d_units - base * len(self.tau)
        return tuple(counts)

    def tau_vector(self) -> np.ndarray:
        """Per-unit time constants, shape ``(d_units,)``."""
        return np.repeat(np.asarray(self.tau, np.float32), self.tau_counts)


def _default_sensory() -> tuple[AreaConfig, ...]:
    return (
        AreaConfig("proprioception", d_units=15, z_units=1, dim=3),
        AreaConfig("exteroception", d_units=15, z_units=1, dim=2),
    )


#: The name ``test.infer_areas`` uses for the executive area, so no other area may take it.
_EXECUTIVE = "executive"


@dataclass(frozen=True)
class ModelConfig:
    """The PV-RNN hierarchy: executive → association → sensory areas
    ([docs/model.md#the-hierarchy](../model.md#the-hierarchy)).

    Attributes:
      executive_z_units: latent units of the executive area; 0 removes the area.
      executive_meta_prior: W of the executive KL (counted once per sequence).
      association: the association area.
      sensory: the sensory areas, in the column order of the data files.
      pe_factor: factor before the squared prediction error. 1.0 is the published
        code; 0.5 is the paper's equation (and the C++ port), see
        [docs/semantics.md#the-prediction-error-factor](../semantics.md#the-prediction-error-factor).
      recurrence: which code runs the recurrence on a CPU: ``"auto"`` (the native kernel
        when JAX's default backend is the CPU and the kernel builds, else ``lax.scan``),
        ``"native"`` (an error when it cannot be built) or ``"scan"`` (the portable JAX
        loops; what accelerators always run, and what "auto" is there).
        The paths agree to float32 rounding, not bit for bit
        ([docs/model.md#the-native-kernel](../model.md#the-native-kernel)).
      noise: ``"auto"`` (on the CPU the latent noise drawn natively, the same numbers as
        ``jax.random.normal`` to a few ulp) or ``"jax"`` (``jax.random.normal``, what
        "auto" is on an accelerator).
    Neither of the last two is part of the architecture: a checkpoint may be tested
    with either.
    """

    executive_z_units: int = 1
    executive_meta_prior: float = 0.005
    association: AreaConfig = AreaConfig("association", d_units=15, z_units=3)
    sensory: tuple[AreaConfig, ...] = field(default_factory=_default_sensory)
    pe_factor: float = 1.0
    recurrence: Literal["auto", "native", "scan"] = "auto"
    noise: Literal["auto", "jax"] = "auto"

    def __post_init__(self) -> None:
        _check_types(self, "model")
        require = _checker("model")
        require(self.executive_z_units >= 0, "executive_z_units", f"expected >= 0, got {self.executive_z_units}")
        require(
            self.executive_meta_prior >= 0, "executive_meta_prior", f"expected >= 0, got {self.executive_meta_prior}"
        )
        require(self.pe_factor > 0, "pe_factor", f"expected > 0, got {self.pe_factor}")
        require(
            self.association.dim == 0,
            "association.dim",
            f"the association area predicts no sensation, expected 0, got {self.association.dim}",
        )
        require(len(self.sensory) >= 1, "sensory", "expected at least one sensory area")
        for i, s in enumerate(self.sensory):
            require(s.dim >= 1, f"sensory[{i}].dim", f"a sensory area needs dim >= 1, got {s.dim}")
        names = [a.name for a in self.areas]
        require(len(set(names)) == len(names), "sensory", f"area names repeat: {names}")
        for path, area in (
            ("association", self.association),
            *((f"sensory[{i}]", s) for i, s in enumerate(self.sensory)),
        ):
            require(
                area.name != _EXECUTIVE,
                f"{path}.name",
                f"{_EXECUTIVE!r} names the executive area (in test.infer_areas); choose another name",
            )

    @property
    def areas(self) -> tuple[AreaConfig, ...]:
        """Association first, then the sensory areas: the order used everywhere."""
        return (self.association, *self.sensory)

    @property
    def sensory_dim(self) -> int:
        """Columns of a data row: the sum of the sensory areas' ``dim``."""
        return sum(s.dim for s in self.sensory)

    def sensory_slices(self) -> tuple[slice, ...]:
        """Column ranges of each sensory area in a data row."""
        out, start = [], 0
        for s in self.sensory:
            out.append(slice(start, start + s.dim))
            start += s.dim
        return tuple(out)

    def sensory_index(self, name: str) -> int:
        """Position of the sensory area ``name`` in `sensory`; ConfigError if absent.

        Args:
          name: the sensory area's name.
        """
        for i, s in enumerate(self.sensory):
            if s.name == name:
                return i
        raise ConfigError(f"no sensory area named {name!r}; have {[s.name for s in self.sensory]}")


@dataclass(frozen=True)
class DataConfig:
    """Where the sequences come from.

    Attributes:
      source: ``"synthetic"`` (the embedded default) or a directory of
        ``target_*.txt`` files in the authors' layout
        ([docs/model.md#the-published-recordings](../model.md#the-published-recordings)).
      test_source: directory of test ``target_*.txt`` files (object columns used);
        empty means synthetic test trajectories.
      self_count: number of self-produced sequences; for a directory, the first
        ``self_count`` files are self-produced, the rest externally produced.
        -1 for a directory means "half of the files", the authors' layout.
      length: sequence length (synthetic only; a directory's files define it).
      test_count: number of test object trajectories (synthetic only).
      seed: seed of the synthetic generator.
    """

    source: str = "synthetic"
    test_source: str = ""
    self_count: int = 24
    length: int = 200
    test_count: int = 8
    seed: int = 0

    def __post_init__(self) -> None:
        _check_types(self, "data")
        require = _checker("data")
        require(self.source != "", "source", "expected 'synthetic' or a directory, got ''")
        if self.source == "synthetic":
            require(self.self_count >= 1, "self_count", f"expected >= 1, got {self.self_count}")
        else:
            require(
                self.self_count >= -1,
                "self_count",
                f"expected >= 0 (or -1 for half of the files), got {self.self_count}",
            )
        require(self.length >= 2, "length", f"expected >= 2, got {self.length}")
        require(self.test_count >= 1, "test_count", f"expected >= 1, got {self.test_count}")
        require(self.seed >= 0, "seed", f"expected >= 0, got {self.seed}")


@dataclass(frozen=True)
class TrainConfig:
    """Learning ([docs/model.md#learning](../model.md#learning)): one Adam step per epoch over all sequences.

    Attributes:
      networks: number of networks (seeds ``seed .. seed+networks-1``) learned at once.
      seed: seed of the first network.
      epochs: number of epochs (Adam steps).
      learning_rate, beta1, beta2, eps: Adam's settings.
      checkpoint_every: epochs between checkpoints (and learning-history records).
      chunk: epochs run inside one compiled call (a divisor of checkpoint_every
        is used so that checkpoints fall on chunk boundaries).
    """

    networks: int = 10
    seed: int = 0
    epochs: int = 200_000
    learning_rate: float = 0.001
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    checkpoint_every: int = 5_000
    chunk: int = 100

    def __post_init__(self) -> None:
        _check_types(self, "train")
        require = _checker("train")
        require(self.networks >= 1, "networks", f"expected >= 1, got {self.networks}")
        require(self.seed >= 0, "seed", f"expected >= 0, got {self.seed}")
        require(self.epochs >= 0, "epochs", f"expected >= 0, got {self.epochs}")
        require(self.learning_rate > 0, "learning_rate", f"expected > 0, got {self.learning_rate}")
        require(0 <= self.beta1 < 1, "beta1", f"expected in [0, 1), got {self.beta1}")
        require(0 <= self.beta2 < 1, "beta2", f"expected in [0, 1), got {self.beta2}")
        require(self.eps > 0, "eps", f"expected > 0, got {self.eps}")
        require(self.checkpoint_every >= 1, "checkpoint_every", f"expected >= 1, got {self.checkpoint_every}")
        require(self.chunk >= 1, "chunk", f"expected >= 1, got {self.chunk}")


@dataclass(frozen=True)
class TestConfig:
    """The closed-loop test phase's protocol ([docs/model.md#test-phase](../model.md#test-phase)); the
    environment acted on has a table of its own ([`EnvironmentConfig`][pvrnn.config.EnvironmentConfig],
    ``[environment]``).

    Attributes:
      window: length H of the sliding inference window.
      iterations: Adam iterations per step.
      learning_rate: Adam's learning rate for the adaptive variables.
      switch_step: first step of the second context.
      length: steps per trial.
      direction: ``"self_to_external"`` (the paper) or ``"external_to_self"``.
      infer_areas: names of the areas whose posteriors are inferred (``"executive"``
        included); empty means all. Areas not listed keep their posterior = prior.
      executive_kl: where the executive KL counts in the window: ``"once"`` (the
        paper: once per window, like once per sequence in learning) or
        ``"every_step"`` (at every step of the window).
      published_quirks: reproduce the published code's test-phase quirks
        ([docs/semantics.md#summary](../semantics.md#summary)):
        executive KL at steps 0,2,4,6,8 of the first window and every step later
        (overrides ``executive_kl``), PID restart from angle 0, lower median.
        Default: the paper's semantics.
      sample: sample the latents (reparameterised) in each iteration; False uses
        the posterior mean.
      goal: where the motor goal of a new step comes from. ``"sampled"`` (default,
        as the published code): the motor prediction of the first inference
        iteration's forward pass of that step, which samples the latents and sets the
        new step's posterior to its prior along that same pass. ``"mean"``: a
        noise-free pass. The paper is silent; see [docs/semantics.md](../semantics.md).
      compare_executive_kl: ``pvrnn reproduce`` also runs the test phase under the
        other executive-KL weightings (``once`` and ``every_step`` without the published
        quirks, and the published code's, ``published_quirks``) and reports them side by
        side: whether the executive infers the context switch can depend on this choice.
      trials: number of test trajectories per network (-1: all available).
      seed: seed of the latent noise.
    """

    window: int = 10
    iterations: int = 50
    learning_rate: float = 0.09
    switch_step: int = 100
    length: int = 200
    direction: Literal["self_to_external", "external_to_self"] = "self_to_external"
    infer_areas: tuple[str, ...] = ()
    executive_kl: Literal["once", "every_step"] = "once"
    published_quirks: bool = False
    sample: bool = True
    goal: Literal["sampled", "mean"] = "sampled"
    compare_executive_kl: bool = True
    trials: int = -1
    seed: int = 0

    def __post_init__(self) -> None:
        _check_types(self, "test")
        require = _checker("test")
        require(self.window >= 1, "window", f"expected >= 1, got {self.window}")
        require(self.iterations >= 0, "iterations", f"expected >= 0, got {self.iterations}")
        require(self.learning_rate > 0, "learning_rate", f"expected > 0, got {self.learning_rate}")
        require(self.length >= 2, "length", f"expected >= 2, got {self.length}")
        # Both contexts must hold steps: the first needs two (a response is a change
        # from the step before, and the paper's prior sigma leaves out step 0), the
        # second at least one; otherwise every context statistic is NaN.
        require(
            2 <= self.switch_step <= self.length - 1,
            "switch_step",
            f"expected within the trial, 2 ... {self.length - 1} (test.length - 1), so that both contexts "
            f"hold steps, got {self.switch_step}",
        )
        require(self.trials >= -1 and self.trials != 0, "trials", f"expected >= 1 or -1 (all), got {self.trials}")
        require(self.seed >= 0, "seed", f"expected >= 0, got {self.seed}")


#: The environment of a config that names none: the paper's arm ([`pvrnn.arm.ArmConfig`][pvrnn.arm.ArmConfig]).
DEFAULT_ENVIRONMENT = "arm"


@dataclass(frozen=True)
class EnvironmentConfig:
    """The parameters of the test phase's environment: the ``[environment]`` table.

    ``kind`` names the environment in [`pvrnn.environment`][pvrnn.environment]'s registry (``"arm"``,
    a name a package registered, or ``"module:ATTRIBUTE"`` / ``"file.py:ATTRIBUTE"``);
    that entry's config class, a subclass of this one, holds the other keys (the
    arm's: [`pvrnn.arm.ArmConfig`][pvrnn.arm.ArmConfig]) and checks them in ``__post_init__``
    (calling this class's first) and against the model in [`check_model`][pvrnn.config.EnvironmentConfig.check_model].
    """

    kind: str = DEFAULT_ENVIRONMENT

    def __post_init__(self) -> None:
        _check_types(self, "environment")
        _checker("environment")(self.kind != "", "kind", f"expected an environment's name, got {self.kind!r}")

    def check_model(self, model: ModelConfig) -> None:
        """Raise [`ConfigError`][pvrnn.config.ConfigError] (naming ``environment.<key>``) unless the parameters fit
        ``model``.

        Args:
          model: the model section the environment will drive.
        """


def _default_environment() -> EnvironmentConfig:
    from .arm import ArmConfig  # the arm imports this module

    return ArmConfig()


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything one run needs: model, data, learning, test phase and its environment.

    Each section checks itself; this class checks what needs two sections (the test
    phase's areas exist in the model, the window fits the trial, the synthetic test
    trajectories are long and many enough, the environment fits the model).
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    test: TestConfig = field(default_factory=TestConfig)
    environment: EnvironmentConfig = field(default_factory=_default_environment)

    def __post_init__(self) -> None:
        _check_types(self, "")
        require = _checker("")
        model, data, test = self.model, self.data, self.test
        names = {a.name for a in model.areas} | {_EXECUTIVE}
        for i, n in enumerate(test.infer_areas):
            require(n in names, f"test.infer_areas[{i}]", f"unknown area {n!r}; have {sorted(names)}")
        require(
            test.window <= test.length,
            "test.window",
            f"the window ({test.window}) is longer than the trial (test.length = {test.length})",
        )
        if data.source == "synthetic" and not data.test_source:  # the synthetic test trajectories are used
            require(
                test.trials <= data.test_count,
                "test.trials",
                f"{test.trials} trials per network, but data.test_count = {data.test_count}; "
                "set test.trials=-1 (one trial per test trajectory) or raise data.test_count",
            )
            require(
                test.length <= data.length,
                "test.length",
                f"{test.length} steps, but the synthetic test trajectories have data.length = {data.length}",
            )
        self.environment.check_model(model)


# --------------------------------------------------------------------------- I/O


def _structure(tp: Any, value: Any, where: str) -> Any:
    """Tables of ``value`` built into the dataclasses ``tp`` calls for (lists of tables
    into tuples of them); anything else is passed on for the dataclass to check."""
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        if tp is EnvironmentConfig:
            from .environment import environment_kind  # the registry imports this module

            kind = value.get("kind", DEFAULT_ENVIRONMENT)
            if not isinstance(kind, str):
                raise ConfigError(f"{where}.kind: expected an environment's name, got {kind!r}")
            tp = environment_kind(kind).config
        return from_dict(tp, value, where)
    if typing.get_origin(tp) is tuple and isinstance(value, (list, tuple)):
        item_type = typing.get_args(tp)[0]
        return tuple(_structure(item_type, v, f"{where}[{i}]") for i, v in enumerate(value))
    return value


def from_dict(cls: type, data: dict, where: str = "") -> Any:
    """Build config dataclass ``cls`` from a nested dict (the form of [`to_dict`][pvrnn.config.to_dict]).

    ``where`` is the dotted path of ``data`` in the whole config (``"model.sensory[1]"``);
    errors name fields by it. Unknown keys, missing required keys and invalid values
    raise [`ConfigError`][pvrnn.errors.ConfigError]; missing optional keys keep their defaults.

    Args:
      cls: the config dataclass to build.
      data: its fields as a nested dict.
      where: the dotted path of ``data`` in the whole config, for error messages.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a table, got {type(data).__name__}")
    if cls is ExperimentConfig:
        data = _moved_test_keys(data)
    types_ = _field_types(cls)
    for key in data:
        if key not in types_:
            raise ConfigError(f"{_join(where, str(key))}: unknown key; expected one of {sorted(types_)}")
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if required and f.name not in data:
            raise ConfigError(f"{_join(where, f.name)}: required key missing")
    kwargs = {name: _structure(types_[name], value, _join(where, name)) for name, value in data.items()}
    try:
        return cls(**kwargs)
    except FieldError as err:
        # At the top (where == "") the section's own name is the path already.
        raise (err.at(where) if where else err) from None


#: Keys of the arm that stood in ``[test]`` before the environment had a table of its own.
_MOVED_TEST_KEYS = ("motor_area", "object_area", "kp", "ki", "kd", "pid_updates")


def _moved_test_keys(data: dict) -> dict:
    """``data`` with the arm's keys of an older ``[test]`` table (config files, run
    directories' config.json, checkpoints) moved into ``[environment]``, where they
    replace the values there: the same numbers, read from their new place."""
    test = data.get("test")
    if not isinstance(test, dict) or not any(k in test for k in _MOVED_TEST_KEYS):
        return data
    environment = data.get("environment", {})
    if not isinstance(environment, dict):
        return data  # the environment's own check names the error
    if environment.get("kind", DEFAULT_ENVIRONMENT) != DEFAULT_ENVIRONMENT:
        first = sorted(k for k in test if k in _MOVED_TEST_KEYS)[0]
        raise ConfigError(
            f"test.{first}: the arm's parameters belong in [environment] (kind = {environment['kind']!r} here)"
        )
    moved = {k: v for k, v in test.items() if k in _MOVED_TEST_KEYS}
    rest = {k: v for k, v in test.items() if k not in _MOVED_TEST_KEYS}
    return {**data, "test": rest, "environment": {**environment, **moved}}


def to_dict(obj: Any) -> dict:
    """A JSON/TOML-ready nested dict of a config dataclass (tuples become lists).

    Args:
      obj: a config dataclass (or any value inside one).
    """

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(obj)


def _merge(base: dict, override: dict) -> dict:
    """``base`` with ``override`` laid over it: tables merge, anything else replaces
    (so a given list, e.g. ``model.sensory``, replaces the whole list)."""
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _merge_config(base: dict, override: dict) -> dict:
    """``_merge`` of whole configs, except that an override naming another
    environment kind replaces the base's environment table (its keys are another kind's)."""
    env = override.get("environment")
    base_env = base.get("environment")
    if isinstance(env, dict) and isinstance(base_env, dict) and "kind" in env:
        if env["kind"] != base_env.get("kind", DEFAULT_ENVIRONMENT):
            base = {k: v for k, v in base.items() if k != "environment"}
    return _merge(base, override)


def split_override(text: str) -> tuple[str, Any]:
    """``"train.epochs=100"`` → ``("train.epochs", 100)``: the key and its value in TOML
    syntax (a bare word is taken as a string).

    Args:
      text: ``KEY=VALUE``.
    """
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE, e.g. train.epochs=100")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not all(p.strip() for p in key.split(".")):
        raise ConfigError(f"override {text!r}: expected a dotted KEY before '=', e.g. train.epochs=100")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return ".".join(p.strip() for p in key.split(".")), value


def parse_override(text: str) -> dict:
    """``"train.epochs=100"`` → ``{"train": {"epochs": 100}}`` (see [`split_override`][pvrnn.config.split_override];
    an indexed key such as ``model.sensory[0].d_units`` stays one part, ``sensory[0]``).

    Args:
      text: ``KEY=VALUE``.
    """
    key, value = split_override(text)
    out: dict = {}
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


# One part of a key: a field name, optionally indexed by [*], [number] or [area name].
_KEY_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\*|\d+|[A-Za-z_][A-Za-z0-9_]*)\])?")


def parse_key(key: str, where: str = "") -> list[tuple[str, str | None]]:
    """``model.sensory[*].d_units`` → ``[("model", None), ("sensory", "*"), ("d_units", None)]``.

    Args:
      key: a dotted key, parts optionally indexed.
      where: put before the error message (e.g. the override's text).
    Raises [`ConfigError`][pvrnn.errors.ConfigError] (prefixed by ``where``) for a part that is not a name
    with an optional ``[*]``, ``[index]`` or ``[name]``.
    """
    parts = []
    for part in key.split("."):
        m = _KEY_PART.fullmatch(part)
        if m is None:
            raise ConfigError(
                f"{where + ': ' if where else ''}bad key {key!r}: expected dotted names, "
                "a list field with [*], [index] or [name]"
            )
        parts.append((m.group(1), m.group(2)))
    return parts


def _merge_into(target: dict, value: dict) -> None:
    """Lay ``value`` over ``target`` in place: tables merge, anything else replaces."""
    for k, v in value.items():
        if isinstance(v, dict) and isinstance(target.get(k), dict):
            _merge_into(target[k], v)
        else:
            target[k] = v


def _place(container: Any, slot: Any, value: Any) -> None:
    """``container[slot] = value``, except that a table merges into the table there."""
    current = container.get(slot) if isinstance(container, dict) else container[slot]
    if isinstance(value, dict) and isinstance(current, dict):
        _merge_into(current, value)
    else:
        container[slot] = value


def _selected(node: dict, name: str, index: str, fail: Callable[[str], NoReturn], areas: bool) -> list:
    """The list elements ``name[index]`` selects in ``node``, as ``(list, position)`` pairs.

    ``areas``: ``model.areas`` stands for the association area and every sensory area.
    """
    items: Any
    if areas:
        items = [node.get("association"), *node.get("sensory", [])]
        slots = [(node, "association")] + [(node["sensory"], i) for i in range(len(items) - 1)]
    else:
        items = node.get(name)
        if not isinstance(items, list):
            fail(f"{name} is not a list field; [{index}] selects list elements")
        slots = [(items, i) for i in range(len(items))]
    if index == "*":
        return slots
    if index.isdigit():
        if int(index) >= len(items):
            fail(f"index {index} of a list of {len(items)}")
        return [slots[int(index)]]
    chosen = [slot for slot, it in zip(slots, items) if isinstance(it, dict) and it.get("name") == index]
    if not chosen:
        fail(f"no element named {index!r}; have {[it.get('name') for it in items if isinstance(it, dict)]}")
    return chosen


def set_key(data: dict, key: str, value: Any, where: str = "") -> None:
    """Set ``key`` to ``value`` in a nested config dict (the form of [`to_dict`][pvrnn.config.to_dict]), in place.

    Plain dotted keys: a table merges into the table there, anything else replaces it
    (so a list, e.g. ``model.sensory``, replaces the whole list). ``name[*]``,
    ``name[i]`` and ``name[area]`` select elements of a list field:
    ``model.sensory[*].meta_prior`` (every sensory area), ``model.sensory[0].d_units``,
    ``model.sensory[exteroception].d_units``; ``model.areas[*].d_units`` stands for the
    association area and every sensory area. Unknown names are left for
    [`from_dict`][pvrnn.config.from_dict] to report.

    Args:
      data: a nested config dict, changed in place.
      key: the dotted key (see [`parse_key`][pvrnn.config.parse_key]).
      value: the value to set.
      where: put before error messages (e.g. the override's text).
    """
    parts = parse_key(key, where)

    def fail(message: str) -> NoReturn:
        raise ConfigError(f"{where + ': ' if where else ''}{key}: {message}")

    slots: list = [(None, data)]  # (container, slot) pairs; the root is data itself
    for depth, (name, index) in enumerate(parts):
        nodes = [data if c is None else (c.get(s) if isinstance(c, dict) else c[s]) for c, s in slots]
        slots = []
        for node in nodes:
            if not isinstance(node, dict):
                fail(f"{'.'.join(p for p, _ in parts[:depth])} is not a table")
            if index is None:
                if depth < len(parts) - 1:
                    node.setdefault(name, {})  # an unknown name is left for from_dict to report
                slots.append((node, name))
            else:
                areas = name == "areas" and depth == 1 and parts[0][0] == "model"
                slots.extend(_selected(node, name, index, fail, areas))
    for container, slot in slots:
        _place(container, slot, value)


def _read_config_file(path: Path) -> dict:
    """The table of sections of a TOML or JSON (``.json``) config file."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config file ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{path}: not a UTF-8 text file (byte {err.object[err.start]:#04x} at offset {err.start})"
        ) from None
    kind = "JSON" if path.suffix == ".json" else "TOML"
    try:
        loaded = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path}: not a valid {kind} file: {err}") from None
    if not isinstance(loaded, dict):
        raise ConfigError(
            f"{path}: expected a {kind} table of sections (model, data, train, test, environment), "
            f"got a {type(loaded).__name__}"
        )
    return loaded


def _environment_file_resolved(loaded: dict, path: Path) -> dict:
    """``loaded`` with an environment kind of the form ``FILE.py:ATTRIBUTE`` made absolute,
    FILE read relative to the config file ``path`` that names it (so that the run's
    config.json finds it from any working directory)."""
    env = loaded.get("environment")
    if not isinstance(env, dict):
        return loaded
    kind = env.get("kind")
    if not isinstance(kind, str) or ".py:" not in kind:
        return loaded
    file, attribute = kind.rsplit(":", 1)
    if Path(file).is_absolute():
        return loaded
    resolved = f"{(path.parent / file).resolve()}:{attribute}"
    return {**loaded, "environment": {**env, "kind": resolved}}


def load_config(
    path: str | Path | None = None,
    overrides: Iterable[str] = (),
    base: ExperimentConfig | None = None,
    profile: str | None = None,
) -> ExperimentConfig:
    """Read a TOML or JSON config file (optional), then apply ``KEY=VALUE`` overrides
    with [`with_overrides`][pvrnn.config.with_overrides].

    Keys the file leaves out keep their values in ``base``, or in the named ``profile``
    (one of [`PROFILES`][pvrnn.config.PROFILES]: ``"quick"``, ``"fast"``, ``"paper"``;
    see [`profile_config`][pvrnn.config.profile_config]); with neither, the paper's
    values (``"paper"``). A list the file gives (e.g. ``[[model.sensory]]``) replaces
    the whole list. Errors in the file name it: ``c.toml: train.networks: expected an
    integer, got 'ten'``.

    Args:
      path: a ``.toml`` or ``.json`` file of sections (``model``, ``data``, ``train``,
        ``test``), every key optional; None reads none.
      overrides: ``KEY=VALUE`` strings (e.g. ``"train.epochs=100"``), applied last.
      base: the config the file and overrides change; not together with ``profile``.
      profile: the name of the profile the file and overrides change.
    """
    if base is not None and profile is not None:
        raise ConfigError(f"load_config: give base= or profile={profile!r}, not both")
    config = base if base is not None else profile_config(profile or "paper")
    if path is not None:
        path = Path(path)
        loaded = _environment_file_resolved(_read_config_file(path), path)
        try:
            config = from_dict(ExperimentConfig, _merge_config(to_dict(config), loaded))
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from None
    return with_overrides(config, overrides)


def with_overrides(config: ExperimentConfig, overrides: Iterable[str]) -> ExperimentConfig:
    """``config`` with ``KEY=VALUE`` overrides (see [`split_override`][pvrnn.config.split_override] and, for
    the indexed keys such as ``model.sensory[*].z_units``, [`set_key`][pvrnn.config.set_key]) applied.

    All overrides are applied before the result is checked, so that values that must
    agree (e.g. ``test.length`` and ``test.switch_step``) can change together.

    Args:
      config: the config to start from.
      overrides: ``KEY=VALUE`` strings, applied in order.
    """
    data = to_dict(config)
    for text in overrides:
        key, value = split_override(text)
        env = data.get("environment")
        if key == "environment.kind" and isinstance(env, dict) and value != env.get("kind", DEFAULT_ENVIRONMENT):
            data["environment"] = {}  # another kind starts from its own defaults, not the base's keys
        set_key(data, key, value, f"override {text!r}")
    return from_dict(ExperimentConfig, data)


def config_from_json(text: str, source: str | Path = "") -> ExperimentConfig:
    """A config from JSON text (a run's ``config.json``, a checkpoint's metadata).

    ``source`` names where the text came from in error messages.

    Args:
      text: the JSON text of a config.
      source: where it came from (a file), for error messages.
    """
    where = f"{source}: " if source else ""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{where}not valid JSON ({err}); the file is truncated or was edited by hand") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"{where}expected a JSON object of sections (model, data, train, test, environment), "
            f"got a {type(data).__name__}"
        )
    try:
        return from_dict(ExperimentConfig, data)
    except ConfigError as err:
        raise ConfigError(f"{where}{err}") from None


def config_to_json(config: ExperimentConfig) -> str:
    """``config`` as indented JSON with sorted keys (stable, so it can be hashed).

    Args:
      config: the config.
    """
    return json.dumps(to_dict(config), indent=2, sort_keys=True)


# ------------------------------------------------------------------ profiles

PROFILES: tuple[str, ...] = ("quick", "fast", "paper")
"""The named scales of the experiment, shared by [`load_config`][pvrnn.config.load_config] (``profile=``),
every command that learns (``--profile``) and the sweep base: the same model, data
layout and test phase, learned for longer or shorter.

* ``"quick"``: the embedded default of ``pvrnn reproduce`` (minutes on 2 cores):
  8 + 8 synthetic sequences of 200 steps, 10 networks × 12,000 epochs at learning
  rate 0.01, 4 test trials per network ([docs/semantics.md#the-embedded-default](../semantics.md#the-embedded-default)).
* ``"fast"``: ``configs/fast.toml``: 10 networks × 20,000 epochs at 0.005, one
  test trial per test trajectory
  ([docs/semantics.md#the-fast-learning-profile](../semantics.md#the-fast-learning-profile)).
* ``"paper"``: the paper's values (the dataclasses' defaults): 10 networks ×
  200,000 epochs at 0.001, 24 + 24 sequences, 8 test trials per network.
"""


def _quick_profile() -> ExperimentConfig:
    # The paper's model, sequence length and test phase; what costs time is shrunk. At
    # 0.005 for 8,000-16,000 epochs the prior precision had separated in only some
    # networks (test-phase prior-sigma t-test p = 0.087-0.39); at 0.01 both measures
    # of sensory attenuation differ between the contexts.
    return ExperimentConfig(
        data=DataConfig(self_count=8, length=200, test_count=4),
        train=TrainConfig(networks=10, epochs=12_000, learning_rate=0.01, checkpoint_every=1000, chunk=100),
        test=TestConfig(trials=4),
    )


def _fast_profile() -> ExperimentConfig:
    # configs/fast.toml writes the same values out (a test holds the two equal)
    return ExperimentConfig(
        train=TrainConfig(networks=10, epochs=20_000, learning_rate=0.005, checkpoint_every=1000, chunk=100),
        test=TestConfig(trials=-1),
    )


def profile_config(name: str) -> ExperimentConfig:
    """The config of the profile ``name`` (one of [`PROFILES`][pvrnn.config.PROFILES]).

    Args:
      name: the profile's name (``quick``, ``fast`` or ``paper``).
    Raises:
      ConfigError: ``name`` is not a profile; the message lists them.
    """
    makers = {"quick": _quick_profile, "fast": _fast_profile, "paper": ExperimentConfig}
    if name not in makers:
        raise ConfigError(f"profile {name!r}: expected one of {', '.join(PROFILES)}")
    return makers[name]()
