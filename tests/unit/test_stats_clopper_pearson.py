"""Clopper–Pearson bounds against scipy's binomtest and the binomial CDF; runs needed; gates."""

from __future__ import annotations

import math

import pandas as pd
import pytest
from scipy import stats

from ncsverify.errors import ConfigError
from ncsverify.stats import (
    GateRule,
    campaign_stats,
    clopper_pearson,
    invariant_stats,
    runs_needed,
    upper_bound,
)

CASES = [(0, 1), (0, 10), (1, 10), (5, 10), (10, 10), (0, 1000), (3, 1000), (17, 250), (99, 100)]


@pytest.mark.parametrize(("k", "n"), CASES)
@pytest.mark.parametrize("conf", [0.9, 0.95, 0.99])
def test_two_sided_matches_binomtest(k, n, conf):
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=conf, method="exact")
    low, high = clopper_pearson(k, n, confidence=conf, sided="two-sided")
    assert low == pytest.approx(ci.low, abs=1e-12)
    assert high == pytest.approx(ci.high, abs=1e-12)


@pytest.mark.parametrize(("k", "n"), CASES)
@pytest.mark.parametrize("conf", [0.9, 0.95, 0.99])
def test_one_sided_upper_is_the_beta_quantile_and_solves_the_binomial_tail(k, n, conf):
    low, high = clopper_pearson(k, n, confidence=conf, sided="one-sided")
    assert low == 0.0
    if k == n:
        assert high == 1.0
        return
    assert high == pytest.approx(stats.beta.ppf(conf, k + 1, n - k), rel=1e-12)
    # defining property: P(X <= k | p = high) = 1 - conf (binomial CDF, an independent route)
    assert stats.binom.cdf(k, n, high) == pytest.approx(1 - conf, rel=1e-7)
    # one-sided at conf equals the two-sided upper bound at 2 conf - 1
    assert high == pytest.approx(
        stats.binomtest(k, n).proportion_ci(2 * conf - 1, method="exact").high, rel=1e-10
    )


def test_zero_trials_is_vacuous():
    assert clopper_pearson(0, 0) == (0.0, 1.0)
    with pytest.raises(ConfigError, match="k must be <= n"):
        clopper_pearson(3, 2)


@pytest.mark.parametrize("p", [0.1, 0.01, 0.001, 0.0123])
@pytest.mark.parametrize("conf", [0.9, 0.95, 0.99])
def test_clean_runs_needed_closed_form(p, conf):
    n = runs_needed(p, confidence=conf)
    x = math.log(1 - conf) / math.log(1 - p)
    assert n in (math.ceil(x), math.floor(x) + 1)  # equal unless x is an integer
    assert upper_bound(0, n, confidence=conf) < p <= upper_bound(0, n - 1, confidence=conf)


@pytest.mark.parametrize("failures", [0, 1, 3, 10])
@pytest.mark.parametrize("sided", ["one-sided", "two-sided"])
@pytest.mark.parametrize("p", [0.05, 0.01])
def test_runs_needed_is_the_smallest_n(failures, sided, p):
    n = runs_needed(p, confidence=0.95, failures=failures, sided=sided)
    assert upper_bound(failures, n, confidence=0.95, sided=sided) < p
    assert upper_bound(failures, n - 1, confidence=0.95, sided=sided) >= p


def test_rule_of_three():
    # 95 % one-sided, zero failures: n ≈ 3/p (the classical rule of three)
    assert runs_needed(0.001) == pytest.approx(3000, rel=0.01)


def test_invariant_stats_counts_and_na():
    flags = [True] * 95 + [False] * 3 + [None] * 2
    s = invariant_stats("I3", flags, rule=GateRule(target_p=0.05))
    assert (s.checked, s.violations) == (98, 3)
    assert s.p_hat == pytest.approx(3 / 98)
    assert s.upper == pytest.approx(stats.beta.ppf(0.95, 4, 95))
    assert s.decision == "inconclusive"  # upper ≈ 0.079 above 0.05, lower ≈ 0.008 below it
    assert s.runs_needed == runs_needed(0.05, failures=3)
    assert s.more_runs_needed == max(0, s.runs_needed - 98)
    ungated = invariant_stats("I8", flags, rule=GateRule(target_p=0.05), gate=False)
    assert ungated.decision == "not-gated" and not ungated.gated


def test_campaign_stats_from_a_table():
    from ncsverify.campaign import parse_campaign
    from ncsverify.campaign.strategies import minimal_campaign

    spec = parse_campaign(minimal_campaign())
    df = pd.DataFrame({"I1_pass": pd.array([True, False, None, True], dtype="boolean")})
    out = {s.name: s for s in campaign_stats(df, spec.invariants)}
    assert (out["I1"].checked, out["I1"].violations) == (3, 1)
    assert out["I1"].decision == "fail"  # I1 is hard: one violation is a counterexample
    assert out["I2"].checked == 0 and out["I2"].decision == "inconclusive"  # no evidence
    assert out["I8"].decision == "not-gated"
