"""What a run's report states, as typed data computed once (docs/model.md#analyses).

[`load_run`][pvrnn.summary.load_run] reads a run directory's files once (config, test results of every
executive-KL weighting, learning history, stages, provenance); [`analyze`][pvrnn.summary.analyze] turns
them into a [`RunSummary`][pvrnn.summary.RunSummary]; [`analyze_run`][pvrnn.summary.analyze_run] does both. report.md,
report.html and summary.json (``RunSummary.to_dict``, the JSON keys of earlier
pvrnn versions plus new ones) are rendered from it by [`pvrnn.report`][pvrnn.report], and a
committed ``summary.json`` reads back with [`RunSummary.from_dict`][pvrnn.summary.RunSummary.from_dict]; a
``summary.json`` of unknown origin (a sweep's settings) with [`read_summary`][pvrnn.summary.read_summary], which
checks every field's type first and names the file and field that is wrong.
"""

from __future__ import annotations

import functools
import json
import platform
import subprocess
import types
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import analysis
from .closed_loop import TestResults
from .config import ExperimentConfig, config_from_json, to_dict
from .errors import CheckpointError, os_error_line
from .history import History

__all__ = [
    "MIN_NETWORKS",
    "MIN_HISTORY_POINTS",
    "MeasureTest",
    "AreaMeasures",
    "TestSummary",
    "WeightingSummary",
    "LearningSummary",
    "SwitchCorrelation",
    "RunSummary",
    "SummaryError",
    "summary_from_json",
    "read_summary",
    "RunFiles",
    "PROVENANCE_FILE",
    "provenance",
    "versions",
    "load_run",
    "test_summary",
    "weighting_summary",
    "learning_summary",
    "switch_correlations",
    "analyze",
    "analyze_run",
]

#: Below these a run is underpowered: the paper's test has 10 networks, and a learning
#: curve of fewer points says little about its shape.
MIN_NETWORKS = 10
MIN_HISTORY_POINTS = 5
#: Where ``pvrnn reproduce`` records the command and the code that made a run.
PROVENANCE_FILE = "provenance.json"

_MEASURES = (("posterior response", "response"), ("prior sigma", "sigma"))


def _floats(values: Any) -> list[float]:
    return [float(v) for v in values]


@dataclass(frozen=True)
class MeasureTest:
    """One measure's paired t-test over networks, self (a) vs external (b), with the values tested."""

    test: analysis.PairedTest
    sd_a: float
    sd_b: float
    values_a: list[float]
    values_b: list[float]

    @classmethod
    def of(cls, a: np.ndarray, b: np.ndarray) -> MeasureTest:
        """The test of per-network values ``a`` (self) and ``b`` (external), each (N,), N ≥ 2.

        Args:
          a: (N,) per-network values in the self-produced context.
          b: (N,) the same networks' values in the externally produced context.
        """
        a, b = np.asarray(a), np.asarray(b)
        test = analysis.paired_t_test(a, b)
        return cls(test, float(np.std(a, ddof=1)), float(np.std(b, ddof=1)), _floats(a), _floats(b))

    def to_dict(self) -> dict:
        return {
            **asdict(self.test),
            "sd_a": self.sd_a,
            "sd_b": self.sd_b,
            "values_a": self.values_a,
            "values_b": self.values_b,
        }

    @classmethod
    def from_dict(cls, d: dict) -> MeasureTest:
        """From ``to_dict``'s form; a summary written before the confidence interval
        was recorded gets it from its values (the same numbers [`of`][pvrnn.summary.MeasureTest.of] computes).

        Args:
          d: the dict ``to_dict`` gave.
        """
        kw = {f.name: d[f.name] for f in fields(analysis.PairedTest) if f.name in d}
        if "ci_low" not in d:
            kw["ci_low"], kw["ci_high"] = analysis.paired_difference_ci(d["values_a"], d["values_b"])
        return cls(analysis.PairedTest(**kw), d["sd_a"], d["sd_b"], list(d["values_a"]), list(d["values_b"]))


@dataclass(frozen=True)
class AreaMeasures:
    """One area's posterior response and prior sigma, by context (``{"self": …, "external": …}``)."""

    response: dict[str, float]
    sigma: dict[str, float]

    @classmethod
    def from_dict(cls, d: dict) -> AreaMeasures:
        """The per-area measures read back from its ``to_dict`` form (as in ``summary.json``).

        Args:
          d: the dict (``response`` and ``sigma`` by context).
        """
        return cls(dict(d["response"]), dict(d["sigma"]))


@dataclass(frozen=True)
class TestSummary:
    """The test phase's statistics under one executive-KL weighting.

    ``per_network[measure][context]`` holds each network's mean over the sensory areas
    and trials; ``tests`` is empty for one network; ``executive_flips`` counts the
    trials whose executive posterior mean changes sign within 30 steps of the switch
    ([`pvrnn.analysis.executive_sign_changes`][pvrnn.analysis.executive_sign_changes]), ``executive_flips_per_network``
    the same per network (None in a summary written before it was recorded).
    """

    networks: int
    trials: int
    switch_step: int
    spans: dict[str, tuple[int, int]]
    tests: dict[str, MeasureTest]
    areas: dict[str, AreaMeasures]
    per_network: dict[str, dict[str, list[float]]]
    free_energy_context_means: dict[str, float]
    executive_flips: int
    executive_flips_per_network: list[int] | None = None

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["tests"] = {k: v.to_dict() for k, v in self.tests.items()}
        d["areas"] = {k: asdict(v) for k, v in self.areas.items()}
        d["spans"] = {k: list(v) for k, v in self.spans.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TestSummary:
        """The test summary read back from its ``to_dict`` form (as in ``summary.json``).

        Args:
          d: the dict ``to_dict`` gave.
        """
        return cls(
            d["networks"],
            d["trials"],
            d["switch_step"],
            {k: (int(v[0]), int(v[1])) for k, v in d["spans"].items()},
            {k: MeasureTest.from_dict(v) for k, v in d["tests"].items()},
            {k: AreaMeasures.from_dict(v) for k, v in d["areas"].items()},
            d["per_network"],
            d["free_energy_context_means"],
            d["executive_flips"],
            d.get("executive_flips_per_network"),
        )

    def boxes(self) -> dict[str, dict[str, np.ndarray]]:
        """Per measure and context, the per-network values (N,) (Fig. 4a–b)."""
        return {m: {c: np.asarray(v) for c, v in per.items()} for m, per in self.per_network.items()}


@dataclass(frozen=True)
class WeightingSummary:
    """The headline numbers of one executive-KL weighting, for the comparison table.

    ``response`` and ``sigma`` hold the sensory means ``self`` and ``external`` over
    networks and, from 2 networks on, the paired test's ``t``, ``df`` and ``p``.
    """

    networks: int
    trials: int
    executive_flips: int
    response: dict[str, float]
    sigma: dict[str, float]
    executive_flips_per_network: list[int] | None = None

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> WeightingSummary:
        """The weighting summary read back from its ``to_dict`` form (as in ``summary.json``).

        Args:
          d: the dict (its fields by name).
        """
        return cls(
            d["networks"],
            d["trials"],
            d["executive_flips"],
            d["response"],
            d["sigma"],
            d.get("executive_flips_per_network"),
        )


@dataclass(frozen=True)
class LearningSummary:
    """Development measures on the training data at the last recorded epoch.

    ``attenuation_level`` per network (external − self sensory posterior response);
    ``executive_distance`` the mean over networks of |median μ_self − median μ_external|
    of the executive posterior ([`pvrnn.analysis.executive_distance`][pvrnn.analysis.executive_distance]), and per
    network ``executive_distance_per_network``; ``executive_sigma_per_network`` each
    network's mean executive posterior σ over the sequences (None where the history
    does not hold it: written before pvrnn recorded it, or no executive area);
    ``history_points`` the epochs recorded (None in an older summary).
    """

    epoch: int
    networks: int
    areas: dict[str, AreaMeasures]
    attenuation_level: list[float]
    executive_distance: float
    prediction_error: dict[str, float]
    free_energy: dict[str, float]
    history_points: int | None = None
    executive_distance_per_network: list[float] | None = None
    executive_sigma_per_network: list[float] | None = None

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["areas"] = {k: asdict(v) for k, v in self.areas.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> LearningSummary:
        """The learning summary read back from its ``to_dict`` form (as in ``summary.json``).

        Args:
          d: the dict (its fields by name; ``areas`` as [`AreaMeasures`][pvrnn.summary.AreaMeasures] dicts).
        """
        kw = {f.name: d[f.name] for f in fields(cls) if f.name in d}
        kw["areas"] = {k: AreaMeasures.from_dict(v) for k, v in d["areas"].items()}
        return cls(**kw)


def _rank_from_dict(d: dict | None) -> analysis.RankCorrelation | None:
    return analysis.RankCorrelation(float(d["rho"]), float(d["p"]), int(d["n"])) if d else None


@dataclass(frozen=True)
class SwitchCorrelation:
    """Whether the executive's switch under one executive-KL weighting follows how far each
    network's executive separated the contexts: over the networks, Spearman's rank
    correlation ([`pvrnn.analysis.rank_correlation`][pvrnn.analysis.rank_correlation]) of
    each network's switch count with its executive distance (``distance``) and with its
    executive σ^q (``sigma``), both at the end of learning. ``sigma`` is None where the
    learning history holds no σ^q (written before pvrnn recorded it).
    """

    distance: analysis.RankCorrelation
    sigma: analysis.RankCorrelation | None = None

    @property
    def networks(self) -> int:
        """How many networks were ranked."""
        return self.distance.n

    def to_dict(self) -> dict:
        return {"distance": asdict(self.distance), "sigma": asdict(self.sigma) if self.sigma else None}

    @classmethod
    def from_dict(cls, d: dict) -> SwitchCorrelation:
        """The correlation read back from its ``to_dict`` form (as in ``summary.json``).

        Args:
          d: the dict (``distance`` and ``sigma``, each ``rho``, ``p``, ``n``; ``sigma`` may be None).
        """
        distance = _rank_from_dict(d["distance"])
        assert distance is not None  # a required field, checked by the reader
        return cls(distance, _rank_from_dict(d.get("sigma")))


@dataclass
class RunSummary:
    """Everything the report states ([`to_dict`][pvrnn.summary.to_dict] gives summary.json).

    ``test`` is the test phase of ``test_results.npz``; ``weightings`` holds every
    executive-KL weighting tested (that one included), by label (``once``,
    ``every_step``, ``published``); ``command`` and ``git_commit`` say what made the
    run (None when not recorded); ``switch_correlations`` by the same labels whether each
    weighting's switches follow the executive's separation at the end of learning (empty
    without per-network switches or executive distances, and in an older summary).
    """

    config: dict
    formula: str
    test: TestSummary | None = None
    weightings: dict[str, WeightingSummary] = field(default_factory=dict)
    learning: LearningSummary | None = None
    stages: dict = field(default_factory=dict)
    versions: dict = field(default_factory=dict)
    command: str | None = None
    git_commit: str | None = None
    switch_correlations: dict[str, SwitchCorrelation] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "config": self.config,
            "formula": self.formula,
            "test": self.test.to_dict() if self.test else {},
            "weightings": {k: v.to_dict() for k, v in self.weightings.items()},
            "learning": self.learning.to_dict() if self.learning else {},
            "stages": self.stages,
            "versions": self.versions,
            "command": self.command,
            "git_commit": self.git_commit,
            "switch_correlations": {k: v.to_dict() for k, v in self.switch_correlations.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> RunSummary:
        """A summary.json read back (also one written by an older pvrnn, without the newer keys).

        Args:
          d: the dict, ``summary.json``'s content.
        """
        return cls(
            d["config"],
            d["formula"],
            TestSummary.from_dict(d["test"]) if d.get("test") else None,
            {k: WeightingSummary.from_dict(v) for k, v in d.get("weightings", {}).items()},
            LearningSummary.from_dict(d["learning"]) if d.get("learning") else None,
            d.get("stages", {}),
            d.get("versions", {}),
            d.get("command"),
            d.get("git_commit"),
            {k: SwitchCorrelation.from_dict(v) for k, v in d.get("switch_correlations", {}).items()},
        )

    def to_markdown(self) -> str:
        """The report's text as Markdown ([`pvrnn.report.run_markdown`][pvrnn.report.run_markdown])."""
        from .report import run_markdown  # the report renders this module's summaries

        return run_markdown(self)

    @property
    def networks(self) -> int | None:
        """How many networks the run has (None without test phase or learning)."""
        part = self.test or self.learning
        return part.networks if part is not None else None

    def underpowered(self) -> list[str]:
        """Why the run's statistics should be read with care; empty when nothing is wrong."""
        out = []
        n = self.networks
        if n is not None and n < MIN_NETWORKS:
            out.append(
                f"{n} network{'s' if n != 1 else ''}: the paired t-tests have {max(n - 1, 0)} "
                f"degree{'' if n == 2 else 's'} of freedom, fewer than the paper's 9 (10 networks); a "
                "difference, or its absence, may be chance"
            )
        points = self.learning.history_points if self.learning else None
        if points is not None and points < MIN_HISTORY_POINTS:
            out.append(
                f"the learning history holds {points} recorded epoch{'s' if points != 1 else ''} (fewer than "
                f"{MIN_HISTORY_POINTS}): the development curves are straight lines between them"
            )
        return out


# ------------------------------------------------------------------ summary.json, checked


class SummaryError(CheckpointError):
    """A ``summary.json`` that is a JSON object but not a run summary: one field is missing
    or of the wrong type. ``field_name`` is its dotted path (``test.tests['prior sigma'].t``)."""

    def __init__(self, source: str | Path, field_name: str, detail: str):
        super().__init__(f"{source}: {field_name}: {detail}")
        self.field_name = field_name
        self.detail = detail

    def __reduce__(self):
        # Unpickles as the plain CheckpointError it reads as (the arguments differ from the message).
        return CheckpointError, (str(self),)


class _Mismatch(Exception):
    """One field that does not fit (raised inside the check, re-raised as SummaryError with the file)."""

    def __init__(self, where: str, detail: str):
        super().__init__(where, detail)
        self.where, self.detail = where, detail


#: Dataclass fields whose JSON form is spread into the enclosing object (``MeasureTest.to_dict``).
_FLATTENED = {(MeasureTest, "test")}
_EXPECTED = {float: "a number", int: "an integer", str: "a string", dict: "an object"}


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_fields(cls: type, d: Any, where: str) -> None:
    """``d`` is the JSON form of dataclass ``cls``: every required field there, every field present of its type."""
    if not isinstance(d, dict):
        raise _Mismatch(where or "(top level)", f"expected an object, got {_short(d)}")
    for f in fields(cls):
        path = f"{where}.{f.name}" if where else f.name
        if (cls, f.name) in _FLATTENED:
            _check_fields(_hints(cls)[f.name], d, where)
        elif f.name in d:
            _check_value(_hints(cls)[f.name], d[f.name], path)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise _Mismatch(path, "required key missing")


def _check_value(tp: Any, value: Any, where: str) -> None:
    """``value`` (read from JSON) is of type ``tp`` (a field's annotation), else `_Mismatch` naming ``where``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):  # X | None; None, and {} for a dataclass, read as None
        (inner,) = [a for a in args if a is not type(None)]
        if value is None or (value == {} and is_dataclass(inner)):
            return
        return _check_value(inner, value, where)
    if isinstance(tp, type) and is_dataclass(tp):
        return _check_fields(tp, value, where)
    if origin is dict:
        _check_value(dict, value, where)
        for k, v in value.items():
            _check_value(args[1], v, f"{where}[{k!r}]")
        return
    if origin in (list, tuple):
        if not isinstance(value, list) or (origin is tuple and len(value) != len(args)):
            size = f" of {len(args)} items" if origin is tuple else ""
            raise _Mismatch(where, f"expected a list{size}, got {_short(value)}")
        for i, v in enumerate(value):
            _check_value(args[i] if origin is tuple else args[0], v, f"{where}[{i}]")
        return
    allowed = (int, float) if tp is float else (tp,)
    if isinstance(value, bool) or not isinstance(value, allowed):  # JSON's true/false are no numbers here
        raise _Mismatch(where, f"expected {_EXPECTED[tp]}, got {_short(value)}")


def summary_from_json(doc: Any, source: str | Path) -> RunSummary:
    """``summary.json``'s parsed content as a [`RunSummary`][pvrnn.summary.RunSummary], each field's type checked
    first (keys a newer pvrnn added are ignored, as [`RunSummary.from_dict`][pvrnn.summary.RunSummary.from_dict]
    ignores them).

    Raises [`CheckpointError`][pvrnn.errors.CheckpointError] when ``doc`` is not a JSON object, and its subclass
    [`SummaryError`][pvrnn.summary.SummaryError], naming ``source`` and the field, when a field is missing or of
    the wrong type.

    Args:
      doc: the parsed JSON.
      source: the file it came from, for error messages.
    """
    if not isinstance(doc, dict):
        raise CheckpointError(f"{source}: expected a JSON object, got {type(doc).__name__}")
    try:
        _check_fields(RunSummary, doc, "")
    except _Mismatch as err:
        raise SummaryError(source, err.where, err.detail) from None
    return RunSummary.from_dict(doc)


def read_summary(path: str | Path) -> RunSummary:
    """A run's ``summary.json`` read and checked ([`summary_from_json`][pvrnn.summary.summary_from_json]).

    Raises [`CheckpointError`][pvrnn.errors.CheckpointError] naming the file when it cannot be read, is not
    UTF-8 or not JSON, and [`SummaryError`][pvrnn.summary.SummaryError] naming the file and field when it is
    JSON but not a run summary.

    Args:
      path: the ``summary.json`` file.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise CheckpointError(os_error_line(err, "cannot read")) from None
    except UnicodeDecodeError as err:
        raise CheckpointError(
            f"{path}: not a UTF-8 text file (byte {err.object[err.start]:#04x} at offset {err.start})"
        ) from None
    try:
        doc = json.loads(text)
    except ValueError as err:
        raise CheckpointError(f"{path}: not valid JSON ({err})") from None
    return summary_from_json(doc, path)


# ------------------------------------------------------------------ the run's files


@dataclass(frozen=True)
class RunFiles:
    """A run directory's files, read once.

    Attributes:
      run_dir: the directory.
      config: its config (``config.json``, else that of its test results).
      results: test results by executive-KL weighting label, ``test_results.npz``'s
        first, each with the config it ran with.
      main: the label of ``test_results.npz`` (None without a test phase).
      history: the learning history (None without one).
      stages: ``stages.json`` of ``pvrnn reproduce`` ({} without).
      provenance: ``provenance.json`` ({} without).
    """

    run_dir: Path
    config: ExperimentConfig
    results: dict[str, tuple[TestResults, ExperimentConfig]]
    main: str | None
    history: History | None
    stages: dict
    provenance: dict


def _run_config(run_dir: Path, results: tuple[TestResults, ExperimentConfig] | None) -> ExperimentConfig:
    path = run_dir / "config.json"
    if path.is_file():
        from .checkpoint import check_run_config

        config = config_from_json(path.read_text(encoding="utf-8", errors="replace"), source=path)
        check_run_config(run_dir, config, path)  # a hand-edited config.json must not misreport the networks
        return config
    if results is not None:
        return results[1]
    raise CheckpointError(f"{run_dir}: neither config.json nor test_results.npz; not a pvrnn run directory")


def _json_file(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        found = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: not valid JSON ({err})") from None
    return found if isinstance(found, dict) else {}


def load_run(run_dir: str | Path) -> RunFiles:
    """Read every file of a run directory the report uses, once.

    Args:
      run_dir: the run directory.
    """
    from .experiment import EXECUTIVE_KL_WEIGHTINGS, executive_kl_label, variant_results_path
    from .history import load_history
    from .results import load_results

    run_dir = Path(run_dir)
    results: dict[str, tuple[TestResults, ExperimentConfig]] = {}
    main_path, main = run_dir / "test_results.npz", None
    first = None
    if main_path.is_file():
        loaded, tconfig, _ = load_results(main_path)
        first = (loaded, tconfig)
        main = executive_kl_label(tconfig.test)
        results[main] = first
    config = _run_config(run_dir, first)
    if first is not None and to_dict(first[1].model) != to_dict(config.model):
        raise CheckpointError(f"{main_path}: results of another architecture than {run_dir / 'config.json'}")
    for weighting in EXECUTIVE_KL_WEIGHTINGS:
        path = variant_results_path(run_dir, weighting)
        if first is not None and weighting not in results and path.is_file():
            v_results, v_config, _ = load_results(path)
            results[weighting] = (v_results, v_config)
    history = load_history(run_dir / "history.npz")[0] if (run_dir / "history.npz").is_file() else None
    if not results and history is None:
        raise CheckpointError(f"{run_dir}: neither history.npz nor test_results.npz; nothing to analyse")
    stages = _json_file(run_dir / "stages.json")
    return RunFiles(run_dir, config, results, main, history, stages, _json_file(run_dir / PROVENANCE_FILE))


# ------------------------------------------------------------------ the statistics


def test_summary(results: TestResults, config: ExperimentConfig, formula: str = "paper") -> TestSummary:
    """The statistics of one test phase's results (arrays (N, T, K, ...)).

    Args:
      results: the test phase's [`TestResults`][pvrnn.closed_loop.TestResults].
      config: the config they ran with.
      formula: ``"paper"`` or ``"published"``: which formulas of the measures.
    """
    records, model, test = results.records, config.model, config.test
    spans = analysis.context_spans(test.switch_step, test.length, test.direction)
    names = [a.name for a in model.areas]
    mu = {n: np.asarray(x) for n, x in zip(names, records.posterior_mu)}
    sig = {n: np.asarray(x) for n, x in zip(names, records.prior_sigma)}
    cm = analysis.test_context_measures(mu, sig, spans, formula)
    sensory = [s.name for s in model.sensory]
    per = {"posterior response": analysis.per_network(cm.response, sensory)}
    per["prior sigma"] = analysis.per_network(cm.sigma, sensory)
    fe = np.asarray(records.free_energy)
    N, _, K = fe.shape
    tests = {name: MeasureTest.of(v["self"], v["external"]) for name, v in per.items()} if N >= 2 else {}
    if model.executive_z_units:
        flips = analysis.executive_sign_changes_per_network(np.asarray(records.executive_mu)[..., 0], test.switch_step)
    else:
        flips = np.zeros(N, int)
    return TestSummary(
        networks=N,
        trials=K,
        switch_step=test.switch_step,
        spans=spans,
        tests=tests,
        areas={
            a: AreaMeasures(
                {c: float(cm.response[a][c].mean()) for c in spans}, {c: float(cm.sigma[a][c].mean()) for c in spans}
            )
            for a in names
        },
        per_network={m: {c: _floats(v) for c, v in ctx.items()} for m, ctx in per.items()},
        free_energy_context_means={c: float(fe[:, a:b].mean()) for c, (a, b) in spans.items()},
        executive_flips=int(flips.sum()),
        executive_flips_per_network=[int(f) for f in flips],
    )


def weighting_summary(test: TestSummary) -> WeightingSummary:
    """The headline numbers of one test summary, for the weighting comparison.

    Args:
      test: the [`TestSummary`][pvrnn.summary.TestSummary] of one weighting.
    """
    cells = {}
    for name, key in _MEASURES:
        per = test.per_network[name]
        cells[key] = {"self": float(np.mean(per["self"])), "external": float(np.mean(per["external"]))}
        st = test.tests.get(name)
        cells[key].update({"t": st.test.t, "df": st.test.df, "p": st.test.p} if st else {})
    return WeightingSummary(
        test.networks,
        test.trials,
        test.executive_flips,
        cells["response"],
        cells["sigma"],
        test.executive_flips_per_network,
    )


def learning_summary(history: History, config: ExperimentConfig) -> LearningSummary:
    """Development measures at the last recorded epoch (history from [`pvrnn.learning`][pvrnn.learning]).

    Args:
      history: the run's learning [`History`][pvrnn.history.History].
      config: the run's config.
    """
    v, is_self = history.values, history.is_self
    last = {k: x[-1:] for k, x in v.items()}

    def by(key: str) -> dict[str, np.ndarray]:
        return analysis.development_by_context(last[key], is_self)

    def ctx(key: str) -> dict[str, float]:
        return {c: float(a.mean()) for c, a in by(key).items()}

    areas = {
        a.name: AreaMeasures(ctx(f"posterior_response.{a.name}"), ctx(f"prior_sigma.{a.name}"))
        for a in config.model.areas
    }
    sens = [s.name for s in config.model.sensory]
    r_self = np.mean([by(f"posterior_response.{s}")["self"][0] for s in sens], axis=0)
    r_ext = np.mean([by(f"posterior_response.{s}")["external"][0] for s in sens], axis=0)
    distance = sigma = None
    if config.model.executive_z_units:
        per = analysis.executive_distance(last["executive_mu"], is_self)[0]  # (N, z)
        mean_distance = float(analysis.executive_distance(last["executive_mu"], is_self).mean())
        distance = _floats(per.mean(-1))
        if "executive_sigma" in last:
            sigma = _floats(last["executive_sigma"][0].mean(axis=(-2, -1)))
    else:
        mean_distance = float("nan")
    return LearningSummary(
        epoch=int(history.epochs[-1]),
        networks=int(last["free_energy"].shape[1]),
        areas=areas,
        attenuation_level=_floats(analysis.attenuation_level(r_self, r_ext)),
        executive_distance=mean_distance,
        prediction_error=ctx("prediction_error"),
        free_energy=ctx("free_energy"),
        history_points=int(history.epochs.size),
        executive_distance_per_network=distance,
        executive_sigma_per_network=sigma,
    )


def switch_correlations(
    learning: LearningSummary | None, weightings: dict[str, WeightingSummary]
) -> dict[str, SwitchCorrelation]:
    """Per executive-KL weighting with per-network switch counts, their rank correlation
    with the executive distance and σ^q at the end of learning
    ([`SwitchCorrelation`][pvrnn.summary.SwitchCorrelation]); empty without a learning
    history's executive distances. A weighting tested on other networks than the history
    holds (another count) is left out.

    Args:
      learning: the run's learning summary, None without a history.
      weightings: the test phase's weighting summaries by label.
    """
    distance = learning.executive_distance_per_network if learning is not None else None
    if learning is None or distance is None:
        return {}
    sigma = learning.executive_sigma_per_network
    out = {}
    for label, w in weightings.items():
        if w.executive_flips_per_network is None or len(w.executive_flips_per_network) != len(distance):
            continue
        flips = np.asarray(w.executive_flips_per_network)
        by_sigma = None
        if sigma is not None and len(sigma) == flips.size:
            by_sigma = analysis.rank_correlation(flips, np.asarray(sigma))
        out[label] = SwitchCorrelation(analysis.rank_correlation(flips, np.asarray(distance)), by_sigma)
    return out


def versions() -> dict[str, str]:
    """The versions of pvrnn, Python and the libraries that computed the numbers, and the machine."""
    from importlib.metadata import version

    import jax
    import matplotlib
    import scipy

    return {
        "pvrnn": version("pvrnn"),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "matplotlib": matplotlib.__version__,
        "machine": f"{platform.machine()} {jax.default_backend()}",
    }


def provenance(command: str | None = None) -> dict[str, str | None]:
    """What makes a run now: ``command`` (the command line; None when not given) and the
    git commit of the pvrnn source (None when it is not a git checkout, or git is missing).

    Args:
      command: the command line, when known.
    """
    commit: str | None
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
        commit = done.stdout.strip() if done.returncode == 0 and done.stdout.strip() else None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"command": command, "git_commit": commit}


def analyze(files: RunFiles, formula: str = "paper") -> RunSummary:
    """The statistics of a run's files (whatever of learning and test they hold).

    Args:
      files: a run's files ([`load_run`][pvrnn.summary.load_run]).
      formula: ``"paper"`` or ``"published"``: which formulas of the measures.
    """
    summary = RunSummary(config=to_dict(files.config), formula=formula, versions=versions())
    for label, (results, tconfig) in files.results.items():
        test = test_summary(results, tconfig, formula)
        if label == files.main:
            summary.test = test
        summary.weightings[label] = weighting_summary(test)
    if files.history is not None:
        summary.learning = learning_summary(files.history, files.config)
    summary.switch_correlations = switch_correlations(summary.learning, summary.weightings)
    summary.stages = files.stages
    summary.command = files.provenance.get("command")
    summary.git_commit = files.provenance.get("git_commit")
    return summary


def analyze_run(run_dir: str | Path, formula: str = "paper") -> RunSummary:
    """The statistics of a run directory ([`load_run`][pvrnn.summary.load_run], then
    [`analyze`][pvrnn.summary.analyze]).

    Args:
      run_dir: the run directory.
      formula: ``"paper"`` or ``"published"``: which formulas of the measures.
    """
    return analyze(load_run(run_dir), formula)
