"""What drives failures (ncsverify.sensitivity), against independent oracles.

* the distances against scipy's two-sample KS statistic and a hand count of category shares;
* a synthetic table whose margin depends on one factor only: that factor ranks first in both
  splits, the independent ones stay at their noise level;
* the "too few runs" rule: no ranking, a reason naming the counts;
* the delay features by hand on a short sequence;
* Sobol' indices through ``design.kind = "saltelli"`` and :func:`sobol_indices` against the
  Ishigami function's and a linear model's closed forms.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from ncsverify.campaign import parse_campaign, sample_design, unit_cube
from ncsverify.campaign.strategies import minimal_campaign
from ncsverify.errors import ConfigError
from ncsverify.runner import delay_features
from ncsverify.sensitivity import (
    MIN_GROUP,
    MIN_RUNS,
    MIN_SOBOL_BASE,
    Factors,
    SampledDesign,
    analyse_invariant,
    rsa,
    sobol_indices,
)


def _factors(columns: dict[str, np.ndarray], categorical: dict[str, tuple[str, ...]] | None = None):
    cats = categorical or {}
    return Factors(
        keys=tuple(columns), labels=tuple(columns),
        values=tuple(np.asarray(v, dtype=float) for v in columns.values()),
        categories=tuple(cats.get(k) for k in columns),
    )  # fmt: skip


def _table(name: str, margin: np.ndarray, tolerance: float = 0.0) -> pd.DataFrame:
    return pd.DataFrame({
        "run_index": np.arange(margin.size),
        f"{name}_margin": margin,
        f"{name}_pass": pd.array(margin >= tolerance, dtype="boolean"),
    })  # fmt: skip


def test_distance_is_scipys_two_sample_ks_statistic():
    rng = np.random.default_rng(3)
    n = 300
    group = rng.random(n) < 0.3
    x_cont = rng.normal(size=n) + 0.8 * group
    x_ties = rng.integers(0, 4, size=n).astype(float) + group  # many ties
    effects, constant = rsa(_factors({"cont": x_cont, "ties": x_ties}), group,
                            rng=np.random.default_rng(0), resamples=50)  # fmt: skip
    assert constant == []
    got = {e.key: e.distance for e in effects}
    for key, x in (("cont", x_cont), ("ties", x_ties)):
        want = stats.ks_2samp(x[group], x[~group]).statistic
        assert got[key] == pytest.approx(want, abs=1e-12), key


def test_categorical_distance_is_the_total_variation_of_the_shares():
    rng = np.random.default_rng(4)
    n = 400
    group = rng.random(n) < 0.4
    codes = np.where(group, rng.choice(3, size=n, p=[0.6, 0.3, 0.1]),
                     rng.choice(3, size=n, p=[0.2, 0.3, 0.5]))  # fmt: skip
    (effect,), _ = rsa(_factors({"c": codes}, {"c": ("a", "b", "c")}), group,
                       rng=np.random.default_rng(0), resamples=50)  # fmt: skip
    shares_in = [np.mean(codes[group] == c) for c in range(3)]
    shares_out = [np.mean(codes[~group] == c) for c in range(3)]
    tv = 0.5 * sum(abs(a - b) for a, b in zip(shares_in, shares_out, strict=True))
    assert effect.distance == pytest.approx(tv, abs=1e-12)
    assert effect.categorical and effect.low <= effect.distance <= effect.high + 0.05


def test_the_one_factor_the_margin_depends_on_ranks_first_and_the_others_are_noise():
    rng = np.random.default_rng(11)
    n = 2000
    cols = {f"x{j}": rng.random(n) for j in range(5)}
    cols["choice"] = rng.integers(0, 2, size=n).astype(float)
    margin = 1.0 - 2.0 * cols["x2"] ** 2  # fails (margin < 0) for x2 > 0.707
    factors = _factors(cols, {"choice": ("a", "b")})
    pf, mg = analyse_invariant(_table("I3", margin), factors, "I3", rng=np.random.default_rng(1))
    for analysis in (pf, mg):
        assert analysis.reason is None and analysis.n == n
        first, *rest = analysis.effects
        assert first.key == "x2" and first.distance > 0.9 and first.above_noise
        assert first.low - 1e-9 <= first.distance <= first.high + 1e-9
        for e in rest:  # independent of the margin: at the level chance reaches
            assert e.distance < 1.3 * e.noise and e.distance < 0.1, e
    assert pf.n_group == int((margin < 0).sum())
    assert mg.n_group == pytest.approx(0.1 * n, abs=1)


def test_too_few_runs_or_violations_rank_nothing_and_say_why():
    rng = np.random.default_rng(5)
    factors = _factors({"x": rng.random(MIN_RUNS - 1)})
    pf, mg = analyse_invariant(_table("I4", rng.normal(size=MIN_RUNS - 1)), factors, "I4",
                               rng=rng)  # fmt: skip
    for a in (pf, mg):
        assert a.effects == () and f"{MIN_RUNS - 1} checked runs" in a.reason
    n = 200
    margin = np.ones(n)
    margin[: MIN_GROUP - 1] = -1.0  # MIN_GROUP - 1 violations: too few to compare
    margin += rng.random(n) * 1e-3
    pf, mg = analyse_invariant(_table("I4", margin), _factors({"x": rng.random(n)}), "I4",
                               rng=rng)  # fmt: skip
    assert pf.effects == () and f"{MIN_GROUP - 1} of the {n} checked runs violate it" in (
        pf.reason
    )
    assert mg.reason is None and mg.effects  # the margin split still has 20 runs in its group
    constant = analyse_invariant(_table("I1", np.zeros(n)), _factors({"x": rng.random(n)}), "I1",
                                 rng=rng)[1]  # fmt: skip
    assert constant.effects == () and "one value" in constant.reason
    none = analyse_invariant(_table("I1", np.ones(n)), _factors({"x": rng.random(n)}), "I1",
                             rng=rng)[0]  # fmt: skip
    assert none.effects == () and f"none of the {n} checked runs violate it" in none.reason


def test_unchecked_runs_are_left_out():
    rng = np.random.default_rng(6)
    n = 100
    table = _table("I6", rng.normal(size=n))
    table.loc[:9, "I6_pass"] = pd.NA
    pf, _ = analyse_invariant(table, _factors({"x": rng.random(n)}), "I6", rng=rng)
    assert pf.n == n - 10


def test_delay_features_by_hand():
    tau = 0.017
    d = np.array([0.0, np.inf, 0.016, 0.0155, 0.001, np.inf, 0.017, 0.002])
    f = delay_features(d, tau)
    # near τmax: delivered and >= 0.9·17 ms = 15.3 ms -> 16, 15.5 and 17 ms
    assert f["share_near_tau_max"] == pytest.approx(3 / 8)
    assert f["losses"] == 2
    # lost or near: F T T T F T T F -> longest run 3
    assert f["longest_burst"] == 3
    assert f["mean_delay_ms"] == pytest.approx(1e3 * np.mean([0, 0.016, 0.0155, 0.001, 0.017,
                                                             0.002]))  # fmt: skip
    none = delay_features(np.zeros(5), 0.0)
    assert none["share_near_tau_max"] == 0 and none["longest_burst"] == 0


# ------------------------------------------------------------------------------------------
# The Saltelli design and Sobol' indices.
def _saltelli(runs: int, params: dict, seed: int = 7):
    m = minimal_campaign()
    m["seed"] = seed
    m["design"] = {"kind": "saltelli"}
    m["plant"]["parameters"] = params
    m["runs"] = runs
    return parse_campaign(m)


# Plant parameters must stay positive: the Ishigami inputs are these values minus SHIFT.
SHIFT = 1.0 + math.pi
UNIFORM3 = {k: {"dist": "uniform", "low": 1.0, "high": 1.0 + 2 * math.pi}
            for k in ("k_s", "c_s", "mass_kg")}  # fmt: skip


def test_saltelli_layout_and_determinism():
    spec = _saltelli(8 * 5, UNIFORM3)
    u = unit_cube(spec)
    assert u.shape == (40, 3)
    rows = u.reshape(8, 5, 3)  # per base point: A, AB^(1..3), B
    a, b = rows[:, 0], rows[:, 4]
    for j in range(3):
        ab = rows[:, 1 + j]
        assert np.array_equal(ab[:, j], b[:, j])
        others = [k for k in range(3) if k != j]
        assert np.array_equal(ab[:, others], a[:, others])
    assert np.array_equal(u, unit_cube(_saltelli(40, UNIFORM3)))
    assert not np.array_equal(u, unit_cube(_saltelli(40, UNIFORM3, seed=8)))
    # A and B together are 8 points of a 6-dimensional scrambled Sobol' net: one per eighth
    for col in np.concatenate([a, b], axis=1).T:
        assert sorted(np.floor(col * 8).astype(int).tolist()) == list(range(8))
    table = sample_design(spec)
    for col in table.columns:
        assert np.all((col > 1.0) & (col < 1.0 + 2 * math.pi))


@pytest.mark.parametrize("runs", [41, 7 * 5, 0])
def test_saltelli_runs_must_be_a_power_of_two_times_d_plus_2(runs):
    with pytest.raises(ConfigError, match=r"runs must be|runs must be >= 1") as err:
        _saltelli(runs, UNIFORM3)
    if runs == 41:
        assert "use 40 or 80" in str(err.value)


def _sobol_table(spec, f) -> pd.DataFrame:
    design = sample_design(spec)
    x = np.stack(design.columns, axis=1).astype(float)
    return _table("I3", f(x), tolerance=-np.inf)


def test_sobol_indices_of_the_ishigami_function_match_the_closed_form():
    a, b = 7.0, 0.1
    spec = _saltelli(2048 * 5, UNIFORM3, seed=1)

    def ishigami(x):
        x = x - SHIFT  # each input uniform on (-π, π)
        return np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0])

    table = _sobol_table(spec, ishigami)
    (margin, violation) = sobol_indices(SampledDesign.of(spec), table, ["I3"])
    # Ishigami & Homma (1990); Sobol' & Levitan (1999): the partial variances.
    pi4, pi8 = math.pi**4, math.pi**8
    v1 = 0.5 * (1 + b * pi4 / 5) ** 2
    v2 = a**2 / 8
    v13 = 8 * b**2 * pi8 / 225
    var = v1 + v2 + v13
    s1 = [v1 / var, v2 / var, 0.0]
    st = [(v1 + v13) / var, v2 / var, v13 / var]
    assert margin.reason is None and margin.n_base == 2048
    assert margin.factors == ("plant.parameters.k_s", "plant.parameters.c_s",
                              "plant.parameters.mass_kg")  # fmt: skip
    for got, conf, want in ((margin.s1, margin.s1_conf, s1), (margin.st, margin.st_conf, st)):
        for g, c, w in zip(got, conf, want, strict=True):
            assert abs(g - w) < max(3 * c, 0.02), (got, want)
            assert 0 < c < 0.1
    # every run passes (tolerance -inf): the indicator has no variance, and the page says so
    assert violation.reason is not None and "no variance" in violation.reason


def test_sobol_indices_of_a_linear_model_are_its_variance_shares():
    params = {"k_s": {"dist": "uniform", "low": 1.0, "high": 2.0},
              "c_s": {"dist": "uniform", "low": 1.0, "high": 3.0},
              "mass_kg": {"dist": "uniform", "low": 1.0, "high": 2.0}}  # fmt: skip
    spec = _saltelli(1024 * 5, params, seed=2)
    coef = np.array([1.0, 1.0, 0.0])
    table = _sobol_table(spec, lambda x: x @ coef)
    (margin, _) = sobol_indices(SampledDesign.of(spec), table, ["I3"])
    variances = coef**2 * np.array([1.0, 4.0, 1.0]) / 12  # Var U(0, w) = w²/12
    want = variances / variances.sum()  # additive: S1 = ST = the variance share
    for got in (margin.s1, margin.st):
        assert np.allclose(got, want, atol=0.02), got


def test_sobol_indices_need_a_saltelli_design_every_run_and_enough_of_them():
    spec = _saltelli(MIN_SOBOL_BASE * 5, UNIFORM3)
    table = _sobol_table(spec, lambda x: x[:, 0])
    table.loc[3, "I3_pass"] = pd.NA
    margin, _ = sobol_indices(SampledDesign.of(spec), table, ["I3"])
    assert margin.reason is not None and f"1 of the design's {spec.runs} runs" in margin.reason
    small = _saltelli((MIN_SOBOL_BASE // 2) * 5, UNIFORM3)
    table = _sobol_table(small, lambda x: x[:, 0])
    margin, _ = sobol_indices(SampledDesign.of(small), table, ["I3"])
    assert margin.s1 == () and "too few" in margin.reason
    m = minimal_campaign()
    with pytest.raises(ConfigError, match="saltelli"):
        sobol_indices(SampledDesign.of(parse_campaign(m)), table, ["I3"])
