"""The rare-event estimators against closed forms: the tilt family, the Irwin–Hall tail, the
coverage of the true p by the reported intervals (cheap version of `benchmarks --only
estimate`), crude Monte Carlo at the same budget for contrast, and the refusals."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from scipy import integrate, stats

from ncsverify.errors import ConfigError
from ncsverify.estimate import cross_entropy, subset_simulation, tilt, weight_diagnostics
from ncsverify.estimate.cases import DelaySum, HalfSpace, irwin_hall_tail
from ncsverify.estimate.core import pareto_k


@pytest.mark.parametrize("theta", [-300.0, -2.5, 0.0, 1e-8, 0.7, 40.0, 900.0])
def test_tilt_density_integrates_to_one_and_has_its_mean(theta: float) -> None:
    def pdf(u: float) -> float:
        return float(np.exp(tilt.log_density(np.array(u), np.array(theta))))

    points = [1.0 - 10.0 / abs(theta), 10.0 / abs(theta)] if abs(theta) > 20 else None
    mass, _ = integrate.quad(pdf, 0.0, 1.0, points=points, limit=200)
    first, _ = integrate.quad(lambda u: u * pdf(u), 0.0, 1.0, points=points, limit=200)
    assert mass == pytest.approx(1.0, rel=1e-9)
    assert float(tilt.mean(np.array(theta))) == pytest.approx(first, rel=1e-9, abs=1e-12)
    assert float(tilt.solve_mean(np.array(first))) == pytest.approx(theta, rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("theta", [-3.0, 0.0, 5.0, 200.0])
def test_tilt_samples_follow_the_density(theta: float) -> None:
    u = tilt.sample(np.random.default_rng(3), np.array([theta]), 4000)[:, 0]

    def cdf(x: np.ndarray) -> np.ndarray:
        if theta == 0:
            return x
        return np.expm1(theta * x) / np.expm1(theta)

    assert stats.kstest(u, cdf).pvalue > 1e-3


def test_irwin_hall_tail_matches_the_simplex_volume_and_the_triangle() -> None:
    # Σ U > k − s for s ≤ 1 is the corner simplex: volume s^k / k!.
    for k in (1, 3, 7):
        for s in (Fraction(1, 10), Fraction(1, 2), Fraction(1)):
            expected = float(s**k / math.factorial(k))
            assert irwin_hall_tail(k, k - s) == pytest.approx(expected, rel=1e-14)
    # k = 2: the triangular density, P(U1 + U2 > t) = 1 − t²/2 for t ≤ 1.
    assert irwin_hall_tail(2, 0.5) == pytest.approx(1 - 0.125, rel=1e-14)
    # Against the CDF of a sum sampled directly, away from the tail.
    sums = np.random.default_rng(0).random((200_000, 4)).sum(axis=1)
    assert irwin_hall_tail(4, 2.7) == pytest.approx(np.mean(sums > 2.7), abs=4e-3)


def test_delay_sum_threshold_has_the_requested_probability() -> None:
    case = DelaySum.with_probability(1e-6, k=6, dim=10)
    assert case.probability == pytest.approx(1e-6, rel=1e-9)
    u = np.random.default_rng(1).random((5, 10))
    assert np.allclose(case(u), case.threshold - u[:, :6].sum(axis=1))


def test_pareto_k_recovers_the_tail_shape() -> None:
    rng = np.random.default_rng(0)
    for xi in (0.2, 0.9):
        w = stats.genpareto.rvs(xi, size=20_000, random_state=rng)
        assert pareto_k(np.log(w)) == pytest.approx(xi, abs=0.15)
    assert math.isnan(pareto_k(np.zeros(5)))


def test_weight_diagnostics_of_equal_and_of_one_dominant_weight() -> None:
    failed = np.array([True, True, True, False])
    assert weight_diagnostics(failed, np.zeros(4)) == pytest.approx((3.0, 1 / 3))
    ess, share = weight_diagnostics(failed, np.array([0.0, 0.0, 50.0, 0.0]))
    assert ess == pytest.approx(1.0) and share == pytest.approx(1.0)


def _coverage(estimates: list, p: float) -> tuple[float, int]:
    reported = [e for e in estimates if e.reported]
    hits = sum(e.interval[0] <= p <= e.interval[1] for e in reported)
    return hits / max(1, len(reported)), len(estimates) - len(reported)


# 40 repetitions: with a true coverage of 0.95 the chance of ≤ 32 hits is 0.0009 (binomial), so
# the bound 0.8 fails only when the intervals really under-cover.
@pytest.mark.parametrize("p", [1e-3, 1e-5, 1e-7])
def test_cross_entropy_intervals_cover_the_irwin_hall_tail(p: float) -> None:
    # The exponential tilt pushes every delay toward τmax: the shape of this failure region.
    case = DelaySum.with_probability(p, k=5, dim=5)
    estimates = [
        cross_entropy(
            case,
            case.dim,
            np.random.default_rng([r, 1]),
            budget=4000,
            n_per_stage=500,
            family="exponential",
        )
        for r in range(40)
    ]
    coverage, refused = _coverage(estimates, case.probability)
    assert refused <= 2 and coverage >= 0.8
    assert all(e.n_evaluations <= 4000 for e in estimates)
    # Crude Monte Carlo at the same budget sees no failure at p ≤ 1e-5 (P(any) = 1 − (1 − p)^4000).
    crude = [np.mean(case(np.random.default_rng([r, 2]).random((4000, 5))) < 0) for r in range(40)]
    if p <= 1e-5:
        assert sum(c > 0 for c in crude) <= 3


@pytest.mark.parametrize("p", [1e-3, 1e-7])
def test_cross_entropy_normal_tilt_covers_a_half_space(p: float) -> None:
    case = HalfSpace.with_probability(p, dim=5)
    estimates = [
        cross_entropy(case, case.dim, np.random.default_rng([r, 3]), budget=4000, n_per_stage=500)
        for r in range(40)
    ]
    coverage, refused = _coverage(estimates, case.probability)
    assert refused == 0 and coverage >= 0.8


@pytest.mark.parametrize("p", [1e-3, 1e-5, 1e-7])
def test_subset_simulation_intervals_cover_the_irwin_hall_tail(p: float) -> None:
    case = DelaySum.with_probability(p, k=5, dim=5)
    estimates = [
        subset_simulation(
            case, case.dim, np.random.default_rng([r, 4]), budget=10_000, n_per_level=500
        )
        for r in range(40)
    ]
    coverage, refused = _coverage(estimates, case.probability)
    assert refused == 0 and coverage >= 0.8
    mean = np.mean([e.probability for e in estimates])
    assert mean == pytest.approx(case.probability, rel=0.35)


def test_cross_entropy_refuses_degenerate_weights_of_untied_high_dimensional_tilts() -> None:
    # 295 inputs the margin ignores, each with its own tilt fitted to noise: the likelihood
    # ratio is a product of 300 factors and a handful of samples carry all the weight.
    case = DelaySum.with_probability(1e-5, k=5, dim=300)
    for seed, family in [(0, "normal"), (1, "normal"), (2, "exponential")]:
        e = cross_entropy(
            case,
            case.dim,
            np.random.default_rng(seed),
            budget=4000,
            n_per_stage=500,
            family=family,
        )
        assert not e.reported and e.probability is None
        assert "weights degenerate" in (e.refused or "")
    # Tying the ignored inputs to one tilt removes the degeneracy and the estimate covers p.
    groups = np.r_[np.zeros(5, dtype=int), np.ones(295, dtype=int)]
    e = cross_entropy(
        case, case.dim, np.random.default_rng(0), budget=4000, n_per_stage=500, groups=groups
    )
    assert e.reported and e.interval[0] <= case.probability <= e.interval[1]


def test_normal_tilt_on_a_corner_region_with_too_small_a_budget_is_mostly_refused() -> None:
    case = DelaySum.with_probability(1e-7, k=5, dim=5)
    estimates = [
        cross_entropy(case, 5, np.random.default_rng([r, 1]), budget=4000, n_per_stage=500)
        for r in range(20)
    ]
    _, refused = _coverage(estimates, case.probability)
    assert refused >= 15 and all(
        "degenerate" in (e.refused or "") for e in estimates if not e.reported
    )


def test_refusals_when_the_failure_region_is_out_of_reach() -> None:
    case = DelaySum.with_probability(1e-7, k=5, dim=5)
    e = cross_entropy(case, 5, np.random.default_rng(0), budget=1500, n_per_stage=500)
    assert not e.reported and "did not reach" in (e.refused or "")
    assert e.n_evaluations <= 1500
    e = subset_simulation(case, 5, np.random.default_rng(0), budget=2000, n_per_level=500)
    assert not e.reported and "not reached" in (e.refused or "")
    assert e.n_evaluations <= 2000


def test_a_flat_margin_is_refused_not_turned_into_a_biased_level() -> None:
    # g = 1 on 99 % of the cube, then a ramp through 0 at u0 = 0.995: the 10 % quantile sits on
    # the plateau, whose P(g ≤ b) is 0.99, not p0. Neither method can see past it; both refuse.
    def plateau(u: np.ndarray) -> np.ndarray:
        return np.where(u[:, 0] < 0.99, 1.0, 1.0 - 200.0 * (u[:, 0] - 0.99))

    e = subset_simulation(plateau, 3, np.random.default_rng(0), budget=5000, n_per_level=500)
    assert not e.reported and "flat" in (e.refused or "")
    ce = cross_entropy(plateau, 3, np.random.default_rng(0), budget=5000, n_per_stage=500)
    assert not ce.reported and "did not reach" in (ce.refused or "")
    # Repeated states of a chain are not a plateau: a continuous margin is estimated.
    ramp = DelaySum.with_probability(1e-4, k=3, dim=3)
    e = subset_simulation(ramp, 3, np.random.default_rng(0), budget=5000, n_per_level=500)
    assert e.reported


def test_a_nan_margin_is_refused_not_counted() -> None:
    calls = []

    def broken(u: np.ndarray) -> np.ndarray:
        calls.append(u.shape[0])
        g = 1.0 - u[:, 0]
        g[0] = np.nan
        return g

    for method in (cross_entropy, subset_simulation):
        calls.clear()
        e = method(broken, 2, np.random.default_rng(0), budget=3000)
        assert not e.reported and "NaN" in (e.refused or "")
        # Every evaluated point is in a stage (the campaign writes one run per point).
        assert sum(s.margins.size for s in e.stages) == sum(calls) == e.n_evaluations


def test_bad_arguments_name_the_field() -> None:
    case = HalfSpace(beta=3.0, dim=2)
    with pytest.raises(ConfigError, match="p0"):
        subset_simulation(case, 2, np.random.default_rng(0), budget=100, n_per_level=100, p0=0.3)
    with pytest.raises(ConfigError, match="family"):
        cross_entropy(case, 2, np.random.default_rng(0), budget=100, family="beta")
    with pytest.raises(ConfigError, match="groups"):
        cross_entropy(case, 2, np.random.default_rng(0), budget=100, groups=np.zeros(3))


def test_a_seed_reproduces_the_estimate() -> None:
    case = DelaySum.with_probability(1e-4, k=3, dim=4)
    a = cross_entropy(case, 4, np.random.default_rng(5), budget=3000, n_per_stage=500)
    b = cross_entropy(case, 4, np.random.default_rng(5), budget=3000, n_per_stage=500)
    assert a.probability == b.probability
    c = subset_simulation(case, 4, np.random.default_rng(5), budget=5000, n_per_level=500)
    d = subset_simulation(case, 4, np.random.default_rng(5), budget=5000, n_per_level=500)
    assert c.probability == d.probability
