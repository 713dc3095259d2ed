"""Three-valued gates and the sequential test, against the binomial distribution directly.

The oracles do not use ncsverify.stats: the fixed-n decision is checked against binomial tail
probabilities (scipy.stats.binom), and the SPRT's error probabilities are computed exactly by
dynamic programming over the (runs, violations) lattice of a truncated test (the benchmark's
``exact_error_rates``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats as sps

from benchmarks.bench_verdicts import exact_error_rates
from ncsverify.errors import ConfigError
from ncsverify.stats import (
    GateRule,
    campaign_decision,
    decide,
    fixed_decision,
    invariant_stats,
    more_runs_to_decide,
    sequential_decision,
)


@given(
    n=st.integers(1, 3000),
    frac=st.floats(0, 1),
    target=st.sampled_from([0.001, 0.01, 0.05, 0.2, 0.5]),
    conf=st.sampled_from([0.9, 0.95, 0.99]),
)
def test_fixed_decision_is_the_binomial_tail_test(n, frac, target, conf):
    k = round(frac * n)
    decision = fixed_decision(k, n, GateRule(target_p=target, confidence=conf))
    # PASS: seeing at most k violations would be rarer than 1 − conf if p were the target.
    # FAIL: seeing at least k would be rarer than 1 − conf if p were the target.
    alpha = 1 - conf
    tail_low = sps.binom.cdf(k, n, target)
    tail_high = sps.binom.sf(k - 1, n, target)
    if tail_low < alpha * (1 - 1e-9):
        assert decision == "pass"
    elif tail_high < alpha * (1 - 1e-9):
        assert decision == "fail"
    elif tail_low > alpha * (1 + 1e-9) and tail_high > alpha * (1 + 1e-9):
        assert decision == "inconclusive"


def test_one_clean_run_is_not_a_pass():
    assert fixed_decision(0, 1, GateRule(target_p=0.01)) == "inconclusive"
    assert fixed_decision(0, 0, GateRule(target_p=0.01)) == "inconclusive"
    # the rule of three: 299 clean runs bound p below 0.01 at 95 %, 298 do not
    assert fixed_decision(0, 299, GateRule(target_p=0.01)) == "pass"
    assert fixed_decision(0, 298, GateRule(target_p=0.01)) == "inconclusive"
    assert more_runs_to_decide(0, 1, GateRule(target_p=0.01)) == 298


def test_hard_invariants_fail_on_one_violation_and_target_zero_never_passes():
    assert fixed_decision(1, 10_000, GateRule(target_p=0.01, hard=True)) == "fail"
    assert fixed_decision(1, 10_000, GateRule(target_p=0.01)) == "pass"
    assert fixed_decision(0, 10_000, GateRule(target_p=0.01, hard=True)) == "pass"
    zero = GateRule(target_p=0.0)
    assert zero.is_hard
    assert fixed_decision(0, 10**9, zero) == "inconclusive"
    assert fixed_decision(1, 10**9, zero) == "fail"
    assert more_runs_to_decide(0, 10, zero) == -1
    assert sequential_decision(np.zeros(100, bool), zero) == ("inconclusive", None)
    assert sequential_decision(np.r_[np.zeros(5, bool), True], zero) == ("fail", 6)


def test_errored_runs_that_could_change_the_decision_leave_it_undecided():
    rule = GateRule(target_p=0.01)
    # 299 clean runs pass; had the errored run been a violation, 1 of 300 (upper bound ~0.0158
    # > 0.01) would be inconclusive: the error decides, so the gate is undecided.
    s = invariant_stats("I3", [True] * 299, rule=rule, errored=1)
    assert s.decision == "errored"
    assert s.checked == 299 and s.errored == 1
    # 1000 clean runs: one errored run cannot change the pass (1 of 1001: upper ~0.0047).
    assert invariant_stats("I3", [True] * 1000, rule=rule, errored=1).decision == "pass"
    # every run errored: no evidence, and the errors decide it
    assert invariant_stats("I3", [None] * 4, rule=rule, errored=4).decision == "errored"


def test_campaign_decision_order():
    rule = GateRule(target_p=0.01)

    def gate(flags, errored=0, **kw):
        return invariant_stats("I3", flags, rule=rule, errored=errored, **kw)

    passing, failing = gate([True] * 400), gate([False] * 10)
    undecided = gate([True] * 10)
    assert campaign_decision([passing]) == "pass"
    assert campaign_decision([passing, undecided]) == "inconclusive"
    assert campaign_decision([undecided, failing]) == "fail"
    assert campaign_decision([passing, gate([True] * 299, errored=1)]) == "error"
    assert campaign_decision([passing], complete=False) == "error"
    # a gate that cannot apply to the controller does not gate
    assert campaign_decision([passing, gate([None] * 5, applicable=False)]) == "pass"


@pytest.mark.parametrize("target", [0.01, 0.05])
def test_sprt_error_rates_exactly_within_alpha_and_beta(target):
    cap = int(40 / target)

    def exact(p):
        return exact_error_rates(target, target / 4, 0.05, 0.05, p, cap)

    for p in (target, 4 * target):  # a PASS here is wrong
        assert exact(p)["pass"] <= 0.05
    assert exact(target / 4)["fail"] <= 0.05  # a FAIL here is wrong
    assert exact(target / 4)["pass"] > 0.9  # and it does decide, well before the cap
    # The oracle agrees with the shipped decision on simulated sequences (loosely: 400 draws).
    rule = GateRule(target_p=target, stopping="sequential")
    rng = np.random.default_rng(0)
    wrong = np.mean([sequential_decision(rng.random(cap) < target, rule)[0] == "pass"
                     for _ in range(400)])  # fmt: skip
    assert abs(wrong - exact(target)["pass"]) < 0.04


@given(st.lists(st.booleans(), max_size=60), st.sampled_from([0.05, 0.2, 0.5]))
def test_sequential_decision_is_the_first_crossing(flags, target):
    rule = GateRule(target_p=target, stopping="sequential", indifference=2.0)
    p0, p1 = target, target / 2
    llr, expected = 0.0, ("inconclusive", None)
    for n, violated in enumerate(flags, start=1):
        llr += math.log(p1 / p0) if violated else math.log((1 - p1) / (1 - p0))
        if llr >= math.log(20) or llr <= math.log(0.05):
            expected = ("pass" if llr >= math.log(20) else "fail", n)
            break
    assert decide(np.array(flags, dtype=bool), rule) == expected


def test_clean_runs_to_pass_sequentially():
    # p0 = 1e-3, alternative p0/4: log(20) / log((1 − p1)/(1 − p0)) clean runs
    rule = GateRule(target_p=1e-3, stopping="sequential")
    needed = math.ceil(math.log(20) / math.log((1 - 2.5e-4) / (1 - 1e-3)))
    assert sequential_decision(np.zeros(needed, bool), rule) == ("pass", needed)
    assert sequential_decision(np.zeros(needed - 1, bool), rule) == ("inconclusive", None)


def test_rule_validation():
    with pytest.raises(ConfigError, match="indifference"):
        GateRule(target_p=0.01, indifference=1.0)
    with pytest.raises(ConfigError, match="stopping"):
        GateRule(target_p=0.01, stopping="sometimes")


def test_guarantees_are_judged_where_their_assumptions_held():
    import pandas as pd

    from ncsverify.campaign import parse_campaign
    from ncsverify.campaign.strategies import minimal_campaign
    from ncsverify.invariants import DEPENDS_ON
    from ncsverify.stats import campaign_stats

    spec = parse_campaign(minimal_campaign())
    n = 400
    # Runs 0..9 lost a burst of controls (I9, the age, fails) and violate I3 there; I3 holds on
    # every run where the age stayed within the design.
    age_ok = np.arange(n) >= 10
    df = pd.DataFrame({
        "run_index": np.arange(n),
        "outcome": np.where(age_ok, "pass", "fail"),
        "I3_pass": pd.array(age_ok, dtype="boolean"),
        "I9_pass": pd.array(age_ok, dtype="boolean"),
        "I1_pass": pd.array(np.ones(n, bool), dtype="boolean"),
    })  # fmt: skip
    out = {s.name: s for s in campaign_stats(df, spec.invariants, depends_on=DEPENDS_ON)}
    i3 = out["I3"]
    assert (i3.checked, i3.violations, i3.excluded, i3.violations_excluded) == (390, 0, 10, 10)
    assert i3.decision == "pass"  # 390 clean runs inside the assumptions bound p below 0.01
    assert out["I1"].excluded == 0 and out["I1"].checked == n  # I1 assumes nothing
    assert out["I9"].violations == 10 and out["I9"].decision == "not-gated"  # reported
    # Without the assumptions the same table fails I3: the verdict would mix the two.
    assert {s.name: s for s in campaign_stats(df, spec.invariants)}["I3"].decision == "fail"


def test_the_evidence_path_ends_at_the_decision_and_uses_the_judged_runs():
    import pandas as pd

    from ncsverify.stats import Sprt, decision_bounds, evidence_path, judged_violations

    df = pd.DataFrame({
        "run_index": [3, 0, 2, 1],  # rows out of order: the path follows run order
        "I3_pass": pd.array([False, True, False, True], dtype="boolean"),
        "I9_pass": pd.array([False, True, True, True], dtype="boolean"),
    })  # fmt: skip
    violated = judged_violations(df, "I3", ["I9"])
    np.testing.assert_array_equal(violated, [False, False, True])  # run 3 is outside I9
    rule = GateRule(target_p=0.2)
    path = evidence_path(violated, rule)
    assert list(path["n"]) == [1, 2, 3]
    assert (path["lower"][-1], path["upper"][-1]) == decision_bounds(1, 3, rule)
    seq = GateRule(target_p=0.2, stopping="sequential")
    np.testing.assert_array_equal(
        evidence_path(violated, seq)["log_lr"], Sprt.of(seq).log_lr(violated)[1:]
    )
