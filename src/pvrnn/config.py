"""Typed, frozen configuration of the model, the data, learning and the test phase.

Every architectural and protocol value of docs/model.md lives here, with the paper's
values as defaults. Configurations are read from TOML (or plain dicts) with strict
checking: an unknown key, a value of the wrong type or a value out of range raises
:class:`ConfigError` naming the field, e.g. ``model.association.d_units``.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError


def _check(condition: bool, where: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"{where}: {message}")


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
      dim: sensory dimension predicted by this area (0 for the association area).
    """

    name: str
    d_units: int = 15
    z_units: int = 1
    tau: tuple[float, ...] = (4.0, 2.0)
    meta_prior: float = 0.005
    dim: int = 0

    def validate(self, where: str, sensory: bool) -> None:
        _check(bool(self.name) and self.name.isidentifier(), f"{where}.name",
               f"expected an identifier, got {self.name!r}")
        _check(self.d_units >= 1, f"{where}.d_units", f"expected >= 1, got {self.d_units}")
        _check(self.z_units >= 1, f"{where}.z_units", f"expected >= 1, got {self.z_units}")
        _check(len(self.tau) >= 1, f"{where}.tau", "expected at least one time constant")
        _check(len(self.tau) <= self.d_units, f"{where}.tau",
               f"{len(self.tau)} time constants for {self.d_units} units")
        for t in self.tau:
            _check(t >= 1.0, f"{where}.tau", f"time constants must be >= 1, got {t}")
        _check(self.meta_prior >= 0.0, f"{where}.meta_prior",
               f"expected >= 0, got {self.meta_prior}")
        if sensory:
            _check(self.dim >= 1, f"{where}.dim", f"a sensory area needs dim >= 1, got {self.dim}")
        else:
            _check(self.dim == 0, f"{where}.dim", "the association area predicts no sensation")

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


@dataclass(frozen=True)
class ModelConfig:
    """The PV-RNN hierarchy: executive → association → sensory areas (docs/model.md#the-hierarchy).

    Attributes:
      executive_z_units: latent units of the executive area; 0 removes the area.
      executive_meta_prior: W of the executive KL (counted once per sequence).
      association: the association area.
      sensory: the sensory areas, in the column order of the data files.
      pe_factor: factor before the squared prediction error. 1.0 is the published
        code; 0.5 is the paper's equation (and the C++ port), see docs/semantics.md#the-prediction-error-factor.
    """

    executive_z_units: int = 1
    executive_meta_prior: float = 0.005
    association: AreaConfig = AreaConfig("association", d_units=15, z_units=3)
    sensory: tuple[AreaConfig, ...] = field(default_factory=_default_sensory)
    pe_factor: float = 1.0

    def validate(self, where: str = "model") -> None:
        _check(self.executive_z_units >= 0, f"{where}.executive_z_units",
               f"expected >= 0, got {self.executive_z_units}")
        _check(self.executive_meta_prior >= 0, f"{where}.executive_meta_prior",
               f"expected >= 0, got {self.executive_meta_prior}")
        _check(self.pe_factor > 0, f"{where}.pe_factor", f"expected > 0, got {self.pe_factor}")
        self.association.validate(f"{where}.association", sensory=False)
        _check(len(self.sensory) >= 1, f"{where}.sensory", "expected at least one sensory area")
        names = [self.association.name] + [s.name for s in self.sensory]
        _check(len(set(names)) == len(names), f"{where}.sensory", f"area names repeat: {names}")
        for i, s in enumerate(self.sensory):
            s.validate(f"{where}.sensory[{i}]", sensory=True)

    @property
    def areas(self) -> tuple[AreaConfig, ...]:
        """Association first, then the sensory areas: the order used everywhere."""
        return (self.association, *self.sensory)

    @property
    def sensory_dim(self) -> int:
        return sum(s.dim for s in self.sensory)

    def sensory_slices(self) -> tuple[slice, ...]:
        """Column ranges of each sensory area in a data row."""
        out, start = [], 0
        for s in self.sensory:
            out.append(slice(start, start + s.dim))
            start += s.dim
        return tuple(out)

    def sensory_index(self, name: str) -> int:
        for i, s in enumerate(self.sensory):
            if s.name == name:
                return i
        raise ConfigError(f"no sensory area named {name!r}; have {[s.name for s in self.sensory]}")


@dataclass(frozen=True)
class DataConfig:
    """Where the sequences come from.

    Attributes:
      source: ``"synthetic"`` (the embedded default) or a directory of
        ``target_*.txt`` files in the authors' layout (docs/model.md#the-published-recordings).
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

    def validate(self, where: str = "data") -> None:
        _check(self.source != "", f"{where}.source", "expected 'synthetic' or a directory")
        if self.source == "synthetic":
            _check(self.self_count >= 1, f"{where}.self_count", f"expected >= 1, got {self.self_count}")
        else:
            _check(self.self_count >= -1, f"{where}.self_count",
                   f"expected >= 0 (or -1 for half of the files), got {self.self_count}")
        _check(self.length >= 2, f"{where}.length", f"expected >= 2, got {self.length}")
        _check(self.test_count >= 1, f"{where}.test_count", f"expected >= 1, got {self.test_count}")


@dataclass(frozen=True)
class TrainConfig:
    """Learning (docs/model.md#learning): one Adam step per epoch over all sequences.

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

    def validate(self, where: str = "train") -> None:
        _check(self.networks >= 1, f"{where}.networks", f"expected >= 1, got {self.networks}")
        _check(self.seed >= 0, f"{where}.seed", f"expected >= 0, got {self.seed}")
        _check(self.epochs >= 0, f"{where}.epochs", f"expected >= 0, got {self.epochs}")
        _check(self.learning_rate > 0, f"{where}.learning_rate", f"expected > 0, got {self.learning_rate}")
        _check(0 <= self.beta1 < 1 and 0 <= self.beta2 < 1, f"{where}.beta1/beta2", "expected in [0, 1)")
        _check(self.eps > 0, f"{where}.eps", f"expected > 0, got {self.eps}")
        _check(self.checkpoint_every >= 1, f"{where}.checkpoint_every",
               f"expected >= 1, got {self.checkpoint_every}")
        _check(self.chunk >= 1, f"{where}.chunk", f"expected >= 1, got {self.chunk}")


@dataclass(frozen=True)
class TestConfig:
    """The closed-loop test phase (docs/model.md#the-arm, docs/model.md#test-phase).

    Attributes:
      window: length H of the sliding inference window.
      iterations: Adam iterations per step.
      learning_rate: Adam's learning rate for the adaptive variables.
      switch_step: first step of the second context.
      length: steps per trial.
      direction: ``"self_to_external"`` (the paper) or ``"external_to_self"``.
      infer_areas: names of the areas whose posteriors are inferred (``"executive"``
        included); empty means all. Areas not listed keep their posterior = prior.
      motor_area: the sensory area whose prediction drives the arm.
      object_area: the sensory area that sees the object.
      kp, ki, kd, pid_updates: the arm's PID controller.
      executive_kl: where the executive KL counts in the window: ``"once"`` (the
        paper: once per window, like once per sequence in learning) or
        ``"every_step"`` (at every step of the window).
      published_quirks: reproduce the published code's test-phase quirks (docs/semantics.md#summary):
        executive KL at steps 0,2,4,6,8 of the first window and every step later
        (overrides ``executive_kl``), PID restart from angle 0, lower median.
        Default: the paper's semantics.
      sample: sample the latents (reparameterised) in each iteration; False uses
        the posterior mean.
      goal: where the motor goal of a new step comes from. ``"sampled"`` (default,
        as the published code): the motor prediction of the first inference
        iteration's forward pass of that step, which samples the latents and sets the
        new step's posterior to its prior along that same pass. ``"mean"``: a
        noise-free pass. The paper is silent; see docs/semantics.md.
      compare_executive_kl: ``pvrnn reproduce`` also runs the test phase under the
        other executive-KL weightings (``once``, ``every_step``, without the published
        quirks) and reports them side by side: whether the executive infers the
        context switch can depend on this choice.
      trials: number of test trajectories per network (-1: all available).
      seed: seed of the latent noise.
    """

    window: int = 10
    iterations: int = 50
    learning_rate: float = 0.09
    switch_step: int = 100
    length: int = 200
    direction: str = "self_to_external"
    infer_areas: tuple[str, ...] = ()
    motor_area: str = "proprioception"
    object_area: str = "exteroception"
    kp: float = 0.3
    ki: float = 0.3
    kd: float = 0.02
    pid_updates: int = 49
    executive_kl: str = "once"
    published_quirks: bool = False
    sample: bool = True
    goal: str = "sampled"
    compare_executive_kl: bool = True
    trials: int = -1
    seed: int = 0

    def validate(self, where: str = "test") -> None:
        _check(self.window >= 1, f"{where}.window", f"expected >= 1, got {self.window}")
        _check(self.iterations >= 0, f"{where}.iterations", f"expected >= 0, got {self.iterations}")
        _check(self.learning_rate > 0, f"{where}.learning_rate", f"expected > 0, got {self.learning_rate}")
        _check(self.length >= 2, f"{where}.length", f"expected >= 2, got {self.length}")
        # Both contexts must hold steps: the first needs two (a response is a change
        # from the step before, and the paper's prior sigma leaves out step 0), the
        # second at least one; otherwise every context statistic is NaN.
        _check(2 <= self.switch_step <= self.length - 1, f"{where}.switch_step",
               f"expected within the trial, 2 ... {self.length - 1} (test.length - 1), so that both contexts "
               f"hold steps, got {self.switch_step}")
        _check(self.direction in ("self_to_external", "external_to_self"), f"{where}.direction",
               f"expected 'self_to_external' or 'external_to_self', got {self.direction!r}")
        _check(self.executive_kl in ("once", "every_step"), f"{where}.executive_kl",
               f"expected 'once' or 'every_step', got {self.executive_kl!r}")
        _check(self.goal in ("sampled", "mean"), f"{where}.goal",
               f"expected 'sampled' or 'mean', got {self.goal!r}")
        _check(self.pid_updates >= 1, f"{where}.pid_updates", f"expected >= 1, got {self.pid_updates}")
        _check(self.trials >= -1 and self.trials != 0, f"{where}.trials",
               f"expected >= 1 or -1 (all), got {self.trials}")


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything one run needs: model, data, learning and test phase."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    test: TestConfig = field(default_factory=TestConfig)

    def validate(self) -> "ExperimentConfig":
        self.model.validate("model")
        self.data.validate("data")
        self.train.validate("train")
        self.test.validate("test")
        names = {a.name for a in self.model.areas} | {"executive"}
        for n in self.test.infer_areas:
            _check(n in names, "test.infer_areas", f"unknown area {n!r}; have {sorted(names)}")
        _check(self.test.window <= self.test.length, "test.window",
               f"the window ({self.test.window}) is longer than the trial (test.length = {self.test.length})")
        if self.data.source == "synthetic":
            _check(self.test.trials <= self.data.test_count, "test.trials",
                   f"{self.test.trials} trials per network, but data.test_count = {self.data.test_count}")
            _check(self.test.length <= self.data.length, "test.length",
                   f"{self.test.length} steps, but the synthetic test trajectories have data.length = {self.data.length}")
        for key in ("motor_area", "object_area"):
            n = getattr(self.test, key)
            _check(n in {s.name for s in self.model.sensory}, f"test.{key}",
                   f"{n!r} is not a sensory area; have {[s.name for s in self.model.sensory]}")
        return self


# --------------------------------------------------------------------------- I/O


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        _check(isinstance(value, dict), where, f"expected a table, got {type(value).__name__}")
        return from_dict(tp, value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        _check(isinstance(value, (list, tuple)), where, f"expected a list, got {value!r}")
        item = args[0]
        return tuple(_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{where}: unsupported type {tp}")
    if tp is bool:
        _check(isinstance(value, bool), where, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        _check(isinstance(value, int) and not isinstance(value, bool), where,
               f"expected an integer, got {value!r}")
        return value
    if tp is float:
        _check(isinstance(value, (int, float)) and not isinstance(value, bool), where,
               f"expected a number, got {value!r}")
        return float(value)
    if tp is str:
        _check(isinstance(value, str), where, f"expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {tp}")


def from_dict(cls: type, data: dict, where: str = "") -> Any:
    """Build dataclass ``cls`` from a nested dict, rejecting unknown keys."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        path = f"{where}.{key}" if where else key
        _check(key in known, path, f"unknown key; expected one of {sorted(known)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            path = f"{where}.{f.name}" if where else f.name
            kwargs[f.name] = _convert(hints[f.name], data[f.name], path)
    try:
        return cls(**kwargs)
    except TypeError as err:  # a required field (e.g. an area's name) is missing
        raise ConfigError(f"{where or cls.__name__}: {err}") from None


def to_dict(obj: Any) -> dict:
    """A JSON/TOML-ready nested dict of a config dataclass (tuples become lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(obj)


def _merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_override(text: str) -> dict:
    """``"train.epochs=100"`` → ``{"train": {"epochs": 100}}`` (values in TOML syntax;
    a bare word is taken as a string)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE, e.g. train.epochs=100")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    out: dict = {}
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


def load_config(path: str | Path | None = None, overrides: typing.Iterable[str] = (),
                base: ExperimentConfig | None = None) -> ExperimentConfig:
    """Read a TOML or JSON config file (optional), apply ``KEY=VALUE`` overrides, validate.

    Missing keys keep their defaults (those of ``base`` when given).
    """
    data = to_dict(base if base is not None else ExperimentConfig())
    if path is not None:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as err:
            raise ConfigError(f"{path}: cannot read config file ({err.strerror})") from None
        except UnicodeDecodeError as err:
            raise ConfigError(f"{path}: not a UTF-8 text file (byte {err.object[err.start]:#04x} at offset "
                              f"{err.start})") from None
        kind = "JSON" if path.suffix == ".json" else "TOML"
        try:
            loaded = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
            raise ConfigError(f"{path}: not a valid {kind} file: {err}") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a {kind} table of sections (model, data, train, test), "
                              f"got a {type(loaded).__name__}")
        if isinstance(loaded.get("model"), dict) and "sensory" in loaded["model"]:
            data["model"]["sensory"] = []  # a given list of sensory areas replaces the default
        try:
            from_dict(ExperimentConfig, _merge(data, loaded)).validate()
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from None
        data = _merge(data, loaded)
    for o in overrides:
        data = _merge(data, parse_override(o))
    return from_dict(ExperimentConfig, data).validate()


def with_overrides(config: ExperimentConfig, overrides: typing.Iterable[str]) -> ExperimentConfig:
    """``config`` with ``KEY=VALUE`` overrides applied and validated."""
    data = to_dict(config)
    for o in overrides:
        data = _merge(data, parse_override(o))
    return from_dict(ExperimentConfig, data).validate()


def config_from_json(text: str, source: str | Path = "") -> ExperimentConfig:
    """A config from JSON text (a run's ``config.json``, a checkpoint's metadata).

    ``source`` names where the text came from in error messages.
    """
    where = f"{source}: " if source else ""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{where}not valid JSON ({err}); the file is truncated or was edited by hand") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{where}expected a JSON object of sections (model, data, train, test), "
                          f"got a {type(data).__name__}")
    try:
        return from_dict(ExperimentConfig, data).validate()
    except ConfigError as err:
        raise ConfigError(f"{where}{err}") from None


def config_to_json(config: ExperimentConfig) -> str:
    return json.dumps(to_dict(config), indent=2, sort_keys=True)
