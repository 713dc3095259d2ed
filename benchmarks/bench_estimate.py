"""Rare violation probabilities (``ncsverify.estimate``) against known answers.

1. Closed form: "the sum of k = 5 delays, i.i.d. uniform on [0, τmax], exceeds a threshold",
   whose probability is the exact Irwin–Hall tail (``ncsverify.estimate.cases``, rational
   arithmetic). At p = 1e-6 each method is repeated with a budget of 2×10^4 simulations: the
   spread of the estimates over the repetitions (their empirical coefficient of variation, the
   figure the issue's target is on), the mean reported CoV, the empirical coverage of the true p
   by the reported 95 % intervals, and the runs crude Monte Carlo needs for the same CoV,
   ``(1 − p)/(p·0.3²)`` ≈ 1.1×10^7. Then the coverage study at p = 1e-3, 1e-5, 1e-7 (budget
   10^4), with crude Monte Carlo at the same budget (its Clopper–Pearson coverage and how often
   it sees a failure at all) for contrast; and a half-space in standard-normal space (p = Φ(−β)).
2. Simulator: ``benchmarks/data/servo-rare.toml`` (a DC servo whose tightened tracking
   requirement I6_tracking fails in about 1 run in 1000): subset simulation and cross-entropy
   estimates with the simulations they used, against a crude Monte Carlo estimate by the
   campaign runner itself (``run_campaign``: the campaign's own samplers, not the estimator's
   inverse CDFs, so it checks the input mapping too) with its Clopper–Pearson interval.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from ncsverify.estimate import cross_entropy, subset_simulation
from ncsverify.estimate.cases import DelaySum, HalfSpace
from ncsverify.stats import clopper_pearson

HERE = Path(__file__).resolve().parent
CAMPAIGN = HERE / "data" / "servo-rare.toml"
TARGET_COV = 0.3


def _methods(budget: int) -> dict:
    return {
        "ce_exponential": lambda f, d, rng: cross_entropy(
            f, d, rng, budget=budget, n_per_stage=1000, family="exponential"
        ),
        "ce_normal": lambda f, d, rng: cross_entropy(
            f, d, rng, budget=budget, n_per_stage=1000, family="normal"
        ),
        "subset": lambda f, d, rng: subset_simulation(
            f, d, rng, budget=budget, n_per_level=min(2000, budget // 8)
        ),
    }


def _repeat(case, method, reps: int, seed: int) -> dict[str, float]:
    p = case.probability
    est = [method(case, case.dim, np.random.default_rng([seed, r])) for r in range(reps)]
    ok = [e for e in est if e.reported]
    values = np.array([e.probability for e in ok])
    covered = [e.interval[0] <= p <= e.interval[1] for e in ok]
    return {
        "refused": float(len(est) - len(ok)),
        "mean_over_p": float(values.mean() / p) if len(ok) else math.nan,
        "empirical_cov": float(values.std(ddof=1) / values.mean()) if len(ok) > 1 else math.nan,
        "reported_cov": float(np.mean([e.cov for e in ok])) if ok else math.nan,
        "coverage": float(np.mean(covered)) if ok else math.nan,
        "simulations": float(np.mean([e.n_evaluations for e in est])),
    }


def _crude(case, budget: int, reps: int, seed: int) -> dict[str, float]:
    p, hits, seen, upper = case.probability, 0, 0, 0.0
    for r in range(reps):
        rng = np.random.default_rng([seed, r])
        k = int(np.sum(case(rng.random((budget, case.dim))) < 0))
        lo, hi = clopper_pearson(k, budget, sided="two-sided")
        hits += lo <= p <= hi
        seen += k > 0
        upper += hi / p
    # Covering p is easy with no failure ([0, 3.7e-4] at 10^4 runs covers 1e-7): the contrast is
    # how often it sees a failure at all and how far above p its upper bound lies.
    return {"coverage": hits / reps, "sees_a_failure": seen / reps, "upper_over_p": upper / reps}


def _closed_form(quick: bool) -> list[dict]:
    out: list[dict] = []
    reps = 30 if quick else 100
    case = DelaySum.with_probability(1e-6, k=5, dim=5)
    p = case.probability
    out.append({"name": "p1e-6_crude_runs_for_cov_0.3", "value": (1 - p) / (p * TARGET_COV**2),
                "unit": "runs"})  # fmt: skip
    for name, method in _methods(20_000).items():
        r = _repeat(case, method, reps, seed=1)
        out += [
            {"name": f"p1e-6_{name}_empirical_cov", "value": r["empirical_cov"], "unit": "cov"},
            {"name": f"p1e-6_{name}_reported_cov", "value": r["reported_cov"], "unit": "cov"},
            {"name": f"p1e-6_{name}_mean_over_p", "value": r["mean_over_p"], "unit": "ratio"},
            {"name": f"p1e-6_{name}_coverage_95", "value": r["coverage"], "unit": "rate"},
            {"name": f"p1e-6_{name}_refused", "value": r["refused"], "unit": "count"},
            {"name": f"p1e-6_{name}_simulations", "value": r["simulations"], "unit": "runs"},
        ]
    budget = 10_000
    for label, p_true in (("1e-3", 1e-3), ("1e-5", 1e-5), ("1e-7", 1e-7)):
        for case_name, case in (
            ("sum", DelaySum.with_probability(p_true, k=5, dim=5)),
            ("halfspace", HalfSpace.with_probability(p_true, dim=5)),
        ):
            for name, method in _methods(budget).items():
                r = _repeat(case, method, reps, seed=2)
                out += [
                    {"name": f"{case_name}_p{label}_{name}_coverage_95", "value": r["coverage"],
                     "unit": "rate"},
                    {"name": f"{case_name}_p{label}_{name}_mean_over_p",
                     "value": r["mean_over_p"], "unit": "ratio"},
                    {"name": f"{case_name}_p{label}_{name}_refused", "value": r["refused"],
                     "unit": "count"},
                ]  # fmt: skip
            crude = _crude(case, budget, reps, seed=3)
            out += [
                {"name": f"{case_name}_p{label}_crude_coverage_95", "value": crude["coverage"],
                 "unit": "rate"},
                {"name": f"{case_name}_p{label}_crude_sees_a_failure",
                 "value": crude["sees_a_failure"], "unit": "rate"},
                {"name": f"{case_name}_p{label}_crude_upper_bound_over_p",
                 "value": crude["upper_over_p"], "unit": "ratio"},
            ]  # fmt: skip
    return out


def _simulator(quick: bool) -> list[dict]:
    from ncsverify.campaign import load_campaign
    from ncsverify.estimate.campaign import EstimateSettings, estimate_campaign
    from ncsverify.results import read_results
    from ncsverify.runner import run_campaign

    spec = load_campaign(CAMPAIGN)
    out: list[dict] = []
    crude_runs = 4000 if quick else spec.runs
    with tempfile.TemporaryDirectory() as tmp:
        # Subset simulation from three seeds (its spread against its reported CoV), and
        # cross-entropy once: its per-segment tilts do not capture this failure, which depends
        # on the pattern of the delays rather than on their level, and it refuses.
        runs = [
            (f"subset_seed{seed}", EstimateSettings(invariant="I6_tracking", method="subset",
                                                    budget=6000, per_stage=1000, seed=seed,
                                                    jobs=2))
            for seed in (1, 2, 3)
        ]  # fmt: skip
        runs.append(
            ("ce_normal", EstimateSettings(invariant="I6_tracking", budget=8000, jobs=2))
        )
        for name, settings in runs[:1] if quick else runs:
            t0 = time.perf_counter()
            result = estimate_campaign(spec, settings, out_dir=Path(tmp) / name).summary
            wall = time.perf_counter() - t0
            lo, hi = result["interval"]
            out += [
                {"name": f"servo_{name}_p", "value": result["probability"] or math.nan,
                 "unit": "prob"},
                {"name": f"servo_{name}_interval_low", "value": lo or math.nan, "unit": "prob"},
                {"name": f"servo_{name}_interval_high", "value": hi or math.nan, "unit": "prob"},
                {"name": f"servo_{name}_cov", "value": result["cov"] or math.nan, "unit": "cov"},
                {"name": f"servo_{name}_refused", "value": float(not result["reported"]),
                 "unit": "bool"},
                {"name": f"servo_{name}_simulations", "value": result["evaluations"],
                 "unit": "runs"},
                {"name": f"servo_{name}_wall", "value": wall, "unit": "s"},
            ]  # fmt: skip
        t0 = time.perf_counter()
        crude = run_campaign(spec, out_dir=Path(tmp) / "crude", runs=crude_runs, n_jobs=2)
        wall = time.perf_counter() - t0
        table = read_results(crude.results_dir)
        k = int((table["I6_tracking_pass"] == False).sum())  # noqa: E712 (nullable booleans)
        lo, hi = clopper_pearson(k, len(table), sided="two-sided")
        out += [
            {"name": "servo_crude_p", "value": k / len(table), "unit": "prob"},
            {"name": "servo_crude_interval_low", "value": lo, "unit": "prob"},
            {"name": "servo_crude_interval_high", "value": hi, "unit": "prob"},
            {"name": "servo_crude_runs", "value": float(len(table)), "unit": "runs"},
            {"name": "servo_crude_wall", "value": wall, "unit": "s"},
        ]
    return out


def run(quick: bool = False) -> list[dict]:
    return _closed_form(quick) + _simulator(quick)


if __name__ == "__main__":
    for record in run():
        print(f"{record['name']:55s} {record['value']:.6g} {record['unit']}")
