"""The measures of sensory attenuation and their statistics ([docs/model.md#analyses](../model.md#analyses)), in
NumPy/SciPy.

Time is the second-to-last axis of a latent array (..., T, z). Two formulas exist
for the development measures:

* ``"paper"`` (default): the posterior response averages the T−1 differences
  |μ_t − μ_{t−1}|; the prior sigma averages steps 1…T−1 (the prior at t = 0 is
  N(0, 1) by construction and says nothing about learning).
* ``"published"``: the authors' code divides the T−1 differences by T and includes
  σ^p ≡ 1 at t = 0 in the mean. Use it to compare with their numbers
  ([docs/semantics.md#the-analysis-formulas](../semantics.md#the-analysis-formulas)).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = [
    "FORMULAS",
    "step_response",
    "posterior_response",
    "prior_sigma",
    "trailing_moving_average",
    "executive_distance",
    "executive_sign_changes",
    "executive_sign_changes_per_network",
    "MIN_RANK_PAIRS",
    "RankCorrelation",
    "rank_correlation",
    "PairedTest",
    "paired_t_test",
    "paired_difference_ci",
    "ContextMeasures",
    "context_spans",
    "test_context_measures",
    "per_network",
    "free_energy_series",
    "development_by_context",
    "attenuation_level",
]

FORMULAS = ("paper", "published")


def _check_formula(formula: str) -> None:
    if formula not in FORMULAS:
        raise ValueError(f"formula: expected one of {FORMULAS}, got {formula!r}")


def step_response(mu: np.ndarray) -> np.ndarray:
    """‖μ_t − μ_{t−1}‖ / z for t ≥ 1: (..., T, z) → (..., T−1). For one unit, |Δμ|.

    Args:
      mu: (..., T, z) posterior means.
    """
    mu = np.asarray(mu, np.float64)
    return np.linalg.norm(np.diff(mu, axis=-2), axis=-1) / mu.shape[-1]


def posterior_response(mu: np.ndarray, start: int = 0, stop: int | None = None, formula: str = "paper") -> np.ndarray:
    """Mean posterior response over steps [start, stop): (..., T, z) → (...).

    A step t counts its change from t−1 (the first step of a sequence has none), so
    the span [100, 200) includes the change at the switch step 100.

    Args:
      mu: (..., T, z) posterior means.
      start: the first step counted.
      stop: the step after the last counted; default T.
      formula: ``"paper"`` or ``"published"`` ([docs/semantics.md](../semantics.md)).
    """
    _check_formula(formula)
    T = mu.shape[-2]
    stop = T if stop is None else stop
    diffs = step_response(mu)[..., max(start, 1) - 1 : stop - 1]
    if formula == "published":
        return diffs.sum(axis=-1) / (stop - start)
    return diffs.mean(axis=-1)


def prior_sigma(sigma: np.ndarray, start: int = 0, stop: int | None = None, formula: str = "paper") -> np.ndarray:
    """Mean prior σ over steps [start, stop) and units: (..., T, z) → (...).

    The paper formula leaves out step 0 (a fixed N(0, 1)); the published one keeps it.

    Args:
      sigma: (..., T, z) prior standard deviations.
      start: the first step counted.
      stop: the step after the last counted; default T.
      formula: ``"paper"`` or ``"published"``: whether step 0 is left out.
    """
    _check_formula(formula)
    sigma = np.asarray(sigma, np.float64).mean(axis=-1)
    T = sigma.shape[-1]
    stop = T if stop is None else stop
    first = start if formula == "published" else max(start, 1)
    return sigma[..., first:stop].mean(axis=-1)


def trailing_moving_average(x: np.ndarray, window: int = 20, formula: str = "paper") -> np.ndarray:
    """Moving average along the last axis.

    ``"paper"``: mean of the ``window`` steps ending at and including t (fewer at the
    start). ``"published"``: mean of the ``window − 1`` steps before t, excluding t
    (the first step, with nothing before it, is NaN).

    Args:
      x: (..., T) the series.
      window: how many steps the average spans.
      formula: ``"paper"`` or ``"published"``, as above.
    """
    _check_formula(formula)
    x = np.asarray(x, np.float64)
    c = np.concatenate([np.zeros(x.shape[:-1] + (1,)), np.cumsum(x, axis=-1)], axis=-1)
    T = x.shape[-1]
    t = np.arange(T)
    if formula == "paper":
        lo = np.maximum(t + 1 - window, 0)
        return (c[..., t + 1] - c[..., lo]) / (t + 1 - lo)
    lo = np.maximum(t - (window - 1), 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (c[..., t] - c[..., lo]) / (t - lo)


def executive_distance(mu_executive: np.ndarray, is_self: np.ndarray) -> np.ndarray:
    """|median over self sequences − median over external sequences| of the executive
    posterior mean: (..., S, z) → (..., z).

    Args:
      mu_executive: (..., S, z) executive posterior means per sequence.
      is_self: (S,) bool, which sequences are self-produced.
    """
    mu = np.asarray(mu_executive)
    return np.abs(np.median(mu[..., is_self, :], axis=-2) - np.median(mu[..., ~is_self, :], axis=-2))


def executive_sign_changes_per_network(exe_mu: np.ndarray, switch: int, horizon: int = 30) -> np.ndarray:
    """Per network, the trials whose executive posterior mean changes sign within
    ``horizon`` steps after the switch (the executive's switch): ``exe_mu`` (N, T, K) →
    (N,) counts. A trial with a NaN or inf in the step before the switch or in the
    horizon is never counted (NaN is no sign change).

    Args:
      exe_mu: (N, T, K) the executive posterior mean (one unit) of every step and trial.
      switch: the step at which the context switches.
      horizon: how many steps after the switch count.
    """
    exe = np.asarray(exe_mu, np.float64)
    T = exe.shape[1]
    if not 0 < switch < T:
        return np.zeros(exe.shape[0], int)
    before, after = exe[:, switch - 1], exe[:, switch : min(switch + horizon, T)]
    valid = np.isfinite(before) & np.isfinite(after).all(axis=1)
    changed = (np.sign(after) != np.sign(before)[:, None]).any(axis=1) & (before != 0)
    return np.sum(changed & valid, axis=-1).astype(int)


def executive_sign_changes(exe_mu: np.ndarray, switch: int, horizon: int = 30) -> int:
    """Trials of all networks whose executive posterior mean changes sign within
    ``horizon`` steps after the switch
    ([`executive_sign_changes_per_network`][pvrnn.analysis.executive_sign_changes_per_network], summed).

    Args:
      exe_mu: (N, T, K) the executive posterior mean (one unit) of every step and trial.
      switch: the step at which the context switches.
      horizon: how many steps after the switch count.
    """
    return int(executive_sign_changes_per_network(exe_mu, switch, horizon).sum())


#: Fewer pairs than this give no rank correlation (with 2, ρ is ±1 whatever the data).
MIN_RANK_PAIRS = 3


@dataclass(frozen=True)
class RankCorrelation:
    """Spearman's rank correlation of two per-network measures: ``rho``, its two-tailed
    ``p`` and the number of pairs ``n``. ``rho`` and ``p`` are NaN where the correlation is
    undefined: fewer than ``MIN_RANK_PAIRS`` (3) pairs, a measure
    that is the same for every pair (no ranks to compare), or a NaN value.
    """

    rho: float
    p: float
    n: int

    @property
    def defined(self) -> bool:
        """Whether ``rho`` is a number."""
        return bool(np.isfinite(self.rho))


def rank_correlation(a: np.ndarray, b: np.ndarray) -> RankCorrelation:
    """Spearman's rank correlation (``scipy.stats.spearmanr``, ties get their mean rank)
    of ``a`` with ``b``, each (n,), one value per network (e.g. its switch count and its
    executive distance).

    Args:
      a: (n,) the first measure.
      b: (n,) the second, paired with ``a``.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"rank_correlation: need two equal-length vectors, got {a.shape} and {b.shape}")
    n = a.size
    if n < MIN_RANK_PAIRS or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return RankCorrelation(float("nan"), float("nan"), n)
    with warnings.catch_warnings():  # a constant measure: SciPy warns and gives NaN, which is our answer
        warnings.simplefilter("ignore", stats.ConstantInputWarning)
        res = stats.spearmanr(a, b)
    return RankCorrelation(float(res.statistic), float(res.pvalue), n)


@dataclass(frozen=True)
class PairedTest:
    """A paired two-tailed t-test of ``a`` against ``b`` over networks.

    ``cohen_dz`` is the mean difference over its standard deviation;
    ``hedges_gav`` uses the average of both conditions' SDs, bias-corrected;
    ``ci_low``, ``ci_high`` bound the 95 % confidence interval of the mean difference
    (mean ± t₀.₉₇₅(n − 1) · sd / √n).
    """

    t: float
    df: int
    p: float
    mean_a: float
    mean_b: float
    mean_difference: float
    cohen_dz: float
    hedges_gav: float
    n: int
    ci_low: float = float("nan")
    ci_high: float = float("nan")


def paired_difference_ci(a: np.ndarray, b: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The ``level`` confidence interval of the mean paired difference a − b (Student's t): (low, high).

    Args:
      a: (n,) the first measure, one value per pair.
      b: (n,) the second, paired with ``a``.
      level: the interval's confidence level.
    """
    diff = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    n = diff.size
    half = stats.t.ppf(0.5 + level / 2, n - 1) * diff.std(ddof=1) / np.sqrt(n)
    return float(diff.mean() - half), float(diff.mean() + half)


def paired_t_test(a: np.ndarray, b: np.ndarray) -> PairedTest:
    """Paired two-tailed t-test (SciPy) with effect sizes; ``a``, ``b`` of shape (n,).

    Args:
      a: (n,) the first measure, one value per pair (e.g. per network, self).
      b: (n,) the second, paired with ``a`` (e.g. external).
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size < 2:
        raise ValueError(
            f"paired_t_test: need two equal-length vectors of at least 2 values, got {a.shape} and {b.shape}"
        )
    res = stats.ttest_rel(a, b)
    diff = a - b
    sd = diff.std(ddof=1)
    n = a.size
    dz = diff.mean() / sd if sd > 0 else np.inf * np.sign(diff.mean())
    sd_av = (a.std(ddof=1) + b.std(ddof=1)) / 2
    d_av = diff.mean() / sd_av if sd_av > 0 else np.nan
    correction = 1 - 3 / (4 * (n - 1) - 1)
    low, high = paired_difference_ci(a, b)
    return PairedTest(
        float(res.statistic),
        n - 1,
        float(res.pvalue),
        float(a.mean()),
        float(b.mean()),
        float(diff.mean()),
        float(dz),
        float(d_av * correction),
        n,
        low,
        high,
    )


# ------------------------------------------------------------ the test phase


@dataclass(frozen=True)
class ContextMeasures:
    """Posterior response and prior sigma per area and context of test trials.

    ``response[area]`` and ``sigma[area]`` are dicts ``{"self": (N, K), "external": (N, K)}``.
    """

    response: dict[str, dict[str, np.ndarray]]
    sigma: dict[str, dict[str, np.ndarray]]


def context_spans(switch: int, length: int, direction: str = "self_to_external") -> dict[str, tuple[int, int]]:
    """Steps [start, stop) of each context in a trial.

    Args:
      switch: the step at which the context switches.
      length: T, the trial's length.
      direction: ``"self_to_external"`` (self first) or the reverse.
    """
    first, second = (0, switch), (switch, length)
    if direction == "self_to_external":
        return {"self": first, "external": second}
    return {"external": first, "self": second}


def test_context_measures(
    posterior_mus: dict[str, np.ndarray],
    prior_sigmas: dict[str, np.ndarray],
    spans: dict[str, tuple[int, int]],
    formula: str = "paper",
) -> ContextMeasures:
    """Context measures from recorded (N, T, K, z) arrays keyed by area name.

    Args:
      posterior_mus: (N, T, K, z) posterior means by area name.
      prior_sigmas: (N, T, K, z) prior σ by area name.
      spans: steps [start, stop) of each context ([`context_spans`][pvrnn.analysis.context_spans]).
      formula: ``"paper"`` or ``"published"`` ([docs/semantics.md](../semantics.md)).
    """
    resp, sig = {}, {}
    for area, mu in posterior_mus.items():
        m = np.moveaxis(np.asarray(mu), 1, 2)  # (N, K, T, z)
        s = np.moveaxis(np.asarray(prior_sigmas[area]), 1, 2)
        resp[area] = {c: posterior_response(m, a, b, formula) for c, (a, b) in spans.items()}
        sig[area] = {c: prior_sigma(s, a, b, formula) for c, (a, b) in spans.items()}
    return ContextMeasures(resp, sig)


def per_network(measure: dict[str, dict[str, np.ndarray]], areas: list[str]) -> dict[str, np.ndarray]:
    """Mean over ``areas`` and over trials (or sequences): {context: (N,)}.

    Args:
      measure: {area: {context: (N, K) or (N, S)}}.
      areas: the areas averaged over.
    """
    contexts = next(iter(measure.values())).keys()
    return {c: np.mean([measure[a][c].mean(axis=-1) for a in areas], axis=0) for c in contexts}


def free_energy_series(free_energy: np.ndarray, window: int = 20, formula: str = "paper") -> np.ndarray:
    """Moving average of the per-step free energy of every trial: (N, T, K) → (N, K, T).

    Args:
      free_energy: (N, T, K) free energy per step and trial.
      window: the moving average's length in steps.
      formula: ``"paper"`` or ``"published"`` ([`trailing_moving_average`][pvrnn.analysis.trailing_moving_average]).
    """
    return trailing_moving_average(np.moveaxis(np.asarray(free_energy), 1, 2), window, formula)


# ------------------------------------------------------------- development


def development_by_context(values: np.ndarray, is_self: np.ndarray) -> dict[str, np.ndarray]:
    """Split per-sequence records (R, N, S) into context means {context: (R, N)}.

    Args:
      values: (R, N, S) per record, network and sequence.
      is_self: (S,) bool, which sequences are self-produced.
    """
    is_self = np.asarray(is_self, bool)
    return {"self": values[..., is_self].mean(-1), "external": values[..., ~is_self].mean(-1)}


def attenuation_level(response_self: np.ndarray, response_external: np.ndarray) -> np.ndarray:
    """Attenuation level
    ([docs/model.md#attenuation-level](../model.md#attenuation-level); Idei et al. 2022, Fig. S4/S9):
    external − self sensory posterior response.

    Args:
      response_self: the sensory posterior response in the self-produced context.
      response_external: the same in the externally produced context, of the same shape.
    """
    return np.asarray(response_external) - np.asarray(response_self)
