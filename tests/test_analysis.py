import numpy as np
import pytest
from scipy import stats

from pvrnn import analysis


def test_posterior_response_on_known_series():
    # μ_t = 0, 1, 3, 6 → |Δ| = 1, 2, 3
    mu = np.array([0.0, 1.0, 3.0, 6.0])[:, None]
    assert analysis.posterior_response(mu) == pytest.approx(2.0)
    assert analysis.posterior_response(mu, formula="published") == pytest.approx(6.0 / 4)
    # context spans: [0, 2) has the change at step 1 only; [2, 4) includes the change into step 2
    assert analysis.posterior_response(mu, 0, 2) == pytest.approx(1.0)
    assert analysis.posterior_response(mu, 2, 4) == pytest.approx(2.5)
    # several units: Euclidean norm / z
    mu2 = np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]])
    assert analysis.posterior_response(mu2) == pytest.approx(5.0 / 3)


def test_prior_sigma_on_known_series():
    sigma = np.array([1.0, 0.2, 0.4, 0.6])[:, None]
    assert analysis.prior_sigma(sigma) == pytest.approx(0.4)  # steps 1–3
    assert analysis.prior_sigma(sigma, formula="published") == pytest.approx(0.55)  # includes σ ≡ 1 at t = 0
    assert analysis.prior_sigma(sigma, 2, 4) == pytest.approx(0.5)
    assert analysis.prior_sigma(np.stack([sigma[:, 0], 2 * sigma[:, 0]], -1), 1, 4) == pytest.approx(0.6)


def test_moving_average_first_steps():
    x = np.arange(1.0, 7.0)  # 1..6
    ma = analysis.trailing_moving_average(x, window=3)
    np.testing.assert_allclose(ma, [1, 1.5, 2, 3, 4, 5])
    pub = analysis.trailing_moving_average(x, window=3, formula="published")  # 2 steps before, excluding t
    assert np.isnan(pub[0])
    np.testing.assert_allclose(pub[1:], [1, 1.5, 2.5, 3.5, 4.5])


def test_context_spans_and_measures():
    assert analysis.context_spans(100, 200) == {"self": (0, 100), "external": (100, 200)}
    assert analysis.context_spans(100, 200, "external_to_self") == {"external": (0, 100), "self": (100, 200)}
    T = 10
    mu = np.zeros((1, T, 1, 1))
    mu[0, 5:, 0, 0] = np.arange(5) % 2  # flips after the switch at 5
    sig = np.ones((1, T, 1, 1)) * 0.5
    sig[0, 5:] = 2.0
    cm = analysis.test_context_measures({"a": mu}, {"a": sig}, analysis.context_spans(5, T))
    assert cm.response["a"]["self"][0, 0] == pytest.approx(0.0)
    assert cm.response["a"]["external"][0, 0] == pytest.approx(0.8)  # changes 0,1,1,1,1 over steps 5..9
    assert cm.sigma["a"]["self"][0, 0] == pytest.approx(0.5)
    assert cm.sigma["a"]["external"][0, 0] == pytest.approx(2.0)


def test_executive_distance():
    mu = np.array([-1.0, -0.8, -0.9, 0.7, 1.0, 0.9])[:, None]
    is_self = np.array([True] * 3 + [False] * 3)
    assert analysis.executive_distance(mu, is_self)[0] == pytest.approx(1.8)


def test_paired_t_test_against_scipy_and_by_hand(rng):
    a = rng.normal(0.05, 0.01, 10)
    b = a + rng.normal(0.2, 0.05, 10)
    res = analysis.paired_t_test(a, b)
    ref = stats.ttest_rel(a, b)
    assert res.t == pytest.approx(ref.statistic) and res.p == pytest.approx(ref.pvalue)
    d = a - b
    t_hand = d.mean() / (d.std(ddof=1) / np.sqrt(10))
    assert res.t == pytest.approx(t_hand)
    assert res.p == pytest.approx(2 * stats.t.sf(abs(t_hand), 9))
    assert res.df == 9 and res.t < 0
    assert res.cohen_dz == pytest.approx(d.mean() / d.std(ddof=1))
    sd_av = (a.std(ddof=1) + b.std(ddof=1)) / 2
    assert res.hedges_gav == pytest.approx(d.mean() / sd_av * (1 - 3 / (4 * 9 - 1)))
    # the 95 % confidence interval of the mean difference, as SciPy gives it
    ci = ref.confidence_interval(0.95)
    assert (res.ci_low, res.ci_high) == (pytest.approx(ci.low), pytest.approx(ci.high))
    assert res.ci_low < res.mean_difference < res.ci_high < 0
    with pytest.raises(ValueError):
        analysis.paired_t_test(a, b[:5])


def test_executive_switches_are_counted_per_network():
    """A sign change within 30 steps after the switch counts; later, none, or NaN does not."""
    exe = np.full((2, 60, 3), 0.5)  # (N, T, K)
    exe[0, 25:, 0] = -0.5  # network 0, trial 0: changes at step 25 (switch 20)
    exe[0, 55:, 1] = -0.5  # too late (after 20 + 30)
    exe[1, 21:, 2] = -0.5  # network 1, trial 2
    exe[1, 30, 0] = np.nan  # a NaN in the horizon is never counted
    exe[1, 31:, 0] = -0.5
    np.testing.assert_array_equal(analysis.executive_sign_changes_per_network(exe, 20), [1, 1])
    assert analysis.executive_sign_changes(exe, 20) == 2


def test_rank_correlation_against_scipy_and_where_it_is_undefined(rng):
    """Spearman's ρ and p as SciPy gives them (ties included); NaN, not a number, for a
    constant measure, fewer than 3 networks or a NaN value."""
    switches = np.array([0, 8, 8, 6, 0, 3, 2, 8, 8, 5])  # per network, of 8 trials (ties)
    distance = rng.uniform(0.2, 1.9, 10)
    got = analysis.rank_correlation(switches, distance)
    want = stats.spearmanr(switches, distance)
    assert (got.rho, got.p, got.n) == (pytest.approx(want.statistic), pytest.approx(want.pvalue), 10)
    assert got.defined and -1 <= got.rho <= 1
    ordered = analysis.rank_correlation(switches, switches**3 + 1.0)  # the same ranks: ρ = 1
    assert ordered.rho == pytest.approx(1.0)
    for a, b in ((np.full(10, 4), distance), (switches[:2], distance[:2]), (switches, np.r_[distance[:9], np.nan])):
        undefined = analysis.rank_correlation(a, b)
        assert np.isnan(undefined.rho) and np.isnan(undefined.p) and not undefined.defined
        assert undefined.n == len(a)
    with pytest.raises(ValueError, match="equal-length"):
        analysis.rank_correlation(switches, distance[:9])


def test_published_training_reference_numbers(published):
    """The development measures, with the published formulas, on the authors' own
    learning-phase record equal docs/semantics.md#reference-numbers-of-the-published-network
    (to the 3 decimals given there)."""
    pytest.importorskip("torch")
    from pvrnn.importer import read_published

    d = published / "trained_model"
    _, res = read_published(d / "model_00200000.pth", d / "generate_00200000.npy")
    is_self = np.arange(48) < 24
    expect = {"prop": ((0.038, 0.270), (0.065, 0.290)), "vision": ((0.018, 0.265), (0.045, 0.255))}
    for key, (resp, sig) in expect.items():
        mu, sigma = res[f"{key}_mu_q"][0], res[f"{key}_sigma_p"][0]  # (48, 200, 1)
        r = analysis.posterior_response(mu, formula="published")
        s = analysis.prior_sigma(sigma, formula="published")
        assert r[is_self].mean() == pytest.approx(resp[0], abs=5e-4)
        assert r[~is_self].mean() == pytest.approx(resp[1], abs=5e-4)
        assert s[is_self].mean() == pytest.approx(sig[0], abs=5e-4)
        assert s[~is_self].mean() == pytest.approx(sig[1], abs=5e-4)
        # the paper's formulas differ slightly (T−1 instead of T; no σ ≡ 1 at t = 0)
        assert analysis.posterior_response(mu)[is_self].mean() == pytest.approx(resp[0] * 200 / 199, abs=5e-4)
    exe = res["top_mu_q"][0][:, 0, 0]
    assert np.all(exe[:24] < -0.9) and np.all(exe[24:] > 0.8)
