"""The sequential gate (Wald's SPRT) measured on simulated Bernoulli run sequences.

For the claim "p < p0" (p0 = 1e-3 at 95 %, β = 0.05, alternative p0/4) it draws ``sequences``
independent sequences of run outcomes at p = p0, 4·p0 (where a PASS is wrong) and p0/4 (where a
FAIL is wrong), runs the shipped decision (``ncsverify.stats.sequential_decision``) on each, up
to a cap of 20/p0 runs, and reports the error rates, the share left undecided and the mean and
median number of runs to a decision. It compares them with fixed-n designs for the same claim:
the Clopper–Pearson n that passes with no violation (2,995 for p0 = 1e-3), and the smallest
fixed-n test with the same two error rates (found by search over the binomial distribution).
The simulated rates carry sampling noise (about ±0.004 at 10,000 sequences), so the exact error
probabilities of the truncated test are computed too, by dynamic programming over the (runs,
violations) lattice — code that shares nothing with ``ncsverify.stats`` — and the targets are
judged on those; the simulated rate's 95 % interval must contain the exact one.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats as sps

from ncsverify.stats import GateRule, runs_needed, sequential_decision

P0 = 1e-3
ALPHA = BETA = 0.05
INDIFFERENCE = 4.0


def _simulate(rule: GateRule, p: float, sequences: int, cap: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    decisions, lengths = [], []
    for _ in range(sequences):
        decision, n = sequential_decision(rng.random(cap) < p, rule)
        decisions.append(decision)
        lengths.append(cap if n is None else n)
    d = np.array(decisions)
    return {
        "pass": float(np.mean(d == "pass")), "fail": float(np.mean(d == "fail")),
        "undecided": float(np.mean(d == "inconclusive")),
        "mean_runs": float(np.mean(lengths)), "median_runs": float(np.median(lengths)),
    }  # fmt: skip


def exact_error_rates(
    p0: float, p1: float, alpha: float, beta: float, p: float, cap: int
) -> dict[str, float]:
    """P(PASS), P(FAIL) and E[runs] of the SPRT of p0 against p1 truncated at ``cap`` runs,
    exactly: the probability mass of "k violations so far, undecided" is pushed run by run."""
    upper, lower = math.log(1 / alpha), math.log(beta)
    bad, clean = math.log(p1 / p0), math.log((1 - p1) / (1 - p0))
    mass = np.zeros(cap + 2)
    mass[0] = 1.0
    k = np.arange(cap + 2)
    p_pass = p_fail = runs = 0.0
    for n in range(1, cap + 1):
        new = mass * (1 - p)
        new[1:] += mass[:-1] * p
        llr = k * bad + (n - k) * clean
        hit_pass, hit_fail = llr >= upper, llr <= lower
        a, b = new[hit_pass].sum(), new[hit_fail].sum()
        p_pass, p_fail, runs = p_pass + a, p_fail + b, runs + n * (a + b)
        new[hit_pass | hit_fail] = 0.0
        mass = new
    undecided = mass.sum()
    return {"pass": p_pass, "fail": p_fail, "undecided": undecided,
            "mean_runs": runs + cap * undecided}  # fmt: skip


def fixed_n_same_errors(p0: float, p1: float, alpha: float, beta: float) -> int:
    """The smallest n (searched in steps of 2 % above 100) with a cut c such that a fixed-n
    test "PASS iff X ≤ c" has P(X ≤ c | p0) ≤ α and P(X ≤ c | p1) ≥ 1 − β."""
    n = 1
    while True:
        c = int(sps.binom.ppf(alpha, n, p0))  # largest c with cdf(c | p0) <= alpha, roughly
        while c >= 0 and sps.binom.cdf(c, n, p0) > alpha:
            c -= 1
        if c >= 0 and sps.binom.cdf(c, n, p1) >= 1 - beta:
            return n
        n = math.ceil(n * 1.02) if n > 100 else n + 1


def run(quick: bool = False, sequences: int | None = None) -> list[dict]:
    sequences = sequences or (2_000 if quick else 10_000)
    rule = GateRule(
        target_p=P0, confidence=1 - ALPHA, stopping="sequential", beta=BETA,
        indifference=INDIFFERENCE,
    )  # fmt: skip
    cap = int(20 / P0)
    out: list[dict] = []
    for label, p, seed in (("p0", P0, 1), ("4p0", 4 * P0, 2), ("p0_over_4", P0 / 4, 3)):
        r = _simulate(rule, p, sequences, cap, seed)
        exact = exact_error_rates(P0, P0 / INDIFFERENCE, ALPHA, BETA, p, cap)
        key = "pass" if p >= P0 else "fail"  # the wrong decision at this p
        low, high = sps.binomtest(round(r[key] * sequences), sequences).proportion_ci(0.95)
        out += [
            {"name": f"exact_wrong_decision_at_{label}", "value": exact[key], "unit": "rate",
             "better": "lower"},
            {"name": f"sprt_wrong_decision_at_{label}", "value": r[key], "unit": "rate",
             "better": "lower"},
            {"name": f"sprt_wrong_decision_ci_covers_exact_at_{label}",
             "value": float(low <= exact[key] <= high), "unit": "bool"},
            {"name": f"sprt_undecided_at_{label}", "value": r["undecided"], "unit": "rate"},
            {"name": f"exact_mean_runs_at_{label}", "value": exact["mean_runs"], "unit": "runs",
             "better": "lower"},
            {"name": f"sprt_mean_runs_at_{label}", "value": r["mean_runs"], "unit": "runs",
             "better": "lower"},
            {"name": f"sprt_median_runs_at_{label}", "value": r["median_runs"], "unit": "runs",
             "better": "lower"},
        ]  # fmt: skip
    zero, n_zero = sequential_decision(np.zeros(cap, bool), rule)
    out += [
        {"name": "sprt_runs_to_pass_at_p_zero", "value": float(n_zero), "unit": "runs",
         "better": "lower"},
        {"name": "fixed_n_clopper_pearson_runs_to_pass_at_p_zero",
         "value": float(runs_needed(P0, confidence=1 - ALPHA)), "unit": "runs"},
        {"name": "fixed_n_runs_same_alpha_beta",
         "value": float(fixed_n_same_errors(P0, P0 / INDIFFERENCE, ALPHA, BETA)), "unit": "runs"},
        {"name": "sequences_per_p", "value": float(sequences), "unit": "count"},
    ]  # fmt: skip
    assert zero == "pass"
    return out


if __name__ == "__main__":
    for rec in run():
        print(f"{rec['name']:<52} {rec['value']:>12.5g} {rec['unit']}")
