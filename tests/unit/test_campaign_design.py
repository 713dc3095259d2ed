"""Sampling designs: stratification (LHS), balance (Sobol), Cartesian grids, marginals (KS)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import stats

from ncsverify.campaign import parse_campaign, sample_design, unit_cube
from ncsverify.campaign.strategies import minimal_campaign


def _campaign(kind: str, runs: int | None, params: dict, **design) -> dict:
    m = minimal_campaign()
    m["design"] = {"kind": kind, **design}
    m["plant"]["parameters"] = params
    if runs is None:
        m.pop("runs")
    else:
        m["runs"] = runs
    return m


THREE = {
    "k_s": {"dist": "uniform-relative", "low": -0.2, "high": 0.2},
    "c_s": {"dist": "uniform-relative", "low": -0.1, "high": 0.3},
    "mass_kg": {"dist": "uniform", "low": 1300.0, "high": 1600.0},
}


@pytest.mark.parametrize("n", [1, 7, 50])
def test_latin_hypercube_is_stratified(n):
    spec = parse_campaign(_campaign("latin-hypercube", n, THREE))
    u = unit_cube(spec)
    assert u.shape == (n, 3)
    for j in range(3):
        strata = np.floor(u[:, j] * n).astype(int)
        assert sorted(strata.tolist()) == list(range(n))  # each of n strata hit exactly once


@pytest.mark.parametrize("m", [0, 3, 6])
def test_sobol_is_balanced(m):
    n = 2**m
    spec = parse_campaign(_campaign("sobol", n, THREE))
    u = unit_cube(spec)
    assert u.shape == (n, 3)
    # A scrambled Sobol' net with n = 2^m points puts one point in each dyadic interval
    # [i/n, (i+1)/n) of every coordinate, and n/4 in each quarter of any coordinate pair (m >= 2).
    for j in range(3):
        assert sorted(np.floor(u[:, j] * n).astype(int).tolist()) == list(range(n))
    if m >= 2:
        cells = np.floor(u[:, :2] * 2).astype(int)
        counts = np.bincount(cells[:, 0] * 2 + cells[:, 1], minlength=4)
        assert counts.tolist() == [n // 4] * 4


def test_grid_is_the_cartesian_product():
    params = {
        "k_s": {"dist": "choice", "values": [7000.0, 7200.0, 7400.0]},
        "c_s": {"dist": "uniform", "low": 4.0, "high": 6.0},
    }
    m = _campaign("grid", None, params, levels={"plant.parameters.c_s": 4})
    m["simulation"]["fidelity"] = {"dist": "choice", "values": ["sampled", "on-arrival"]}
    spec = parse_campaign(m)
    assert spec.runs == 3 * 4 * 2
    table = sample_design(spec)
    rows = [tuple(table.row(i).values()) for i in range(spec.runs)]
    c_levels = [4.0 + 2.0 * (j + 0.5) / 4 for j in range(4)]  # midpoints of 4 equal strata
    expected = list(
        itertools.product([7000.0, 7200.0, 7400.0], c_levels, ["sampled", "on-arrival"])
    )
    assert len(set(rows)) == len(rows)
    assert [r[0] for r in rows] == [e[0] for e in expected]
    assert [r[2] for r in rows] == [e[2] for e in expected]
    np.testing.assert_allclose([r[1] for r in rows], [e[1] for e in expected], rtol=1e-12)


def test_tau_sweep_grid_covers_every_pair_once():
    from pathlib import Path

    from ncsverify.campaign import load_campaign

    spec = load_campaign(Path(__file__).parents[2] / "campaigns" / "tau-sweep.toml")
    table = sample_design(spec)
    pairs = {
        (
            table.row(i)["network.sensor_to_controller.tau_max_s"],
            table.row(i)["network.controller_to_actuator.tau_max_s"],
            table.row(i)["reference"],
        )
        for i in range(spec.runs)
    }
    assert len(pairs) == spec.runs == 6 * 6 * 2


def test_same_seed_same_design_other_seed_other_design():
    a = sample_design(parse_campaign(_campaign("latin-hypercube", 20, THREE)))
    b = sample_design(parse_campaign(_campaign("latin-hypercube", 20, THREE)))
    np.testing.assert_array_equal(a.unit, b.unit)
    m = _campaign("latin-hypercube", 20, THREE)
    m["seed"] = 8
    assert not np.array_equal(sample_design(parse_campaign(m)).unit, a.unit)


ALL_KINDS = {
    "k_s": {"dist": "uniform", "low": 7000.0, "high": 7400.0},
    "c_s": {"dist": "normal", "mean": 5.0, "std": 0.5},
    "je_kgm2": {"dist": "truncnormal", "mean": 0.21, "std": 0.05, "low": 0.19, "high": 0.3},
    "mass_kg": {"dist": "loguniform", "low": 1200.0, "high": 1800.0},
    "j_wheel_kgm2": {"dist": "choice", "values": [1.7, 1.8, 1.9], "weights": [1, 2, 1]},
    "r_w_m": {"dist": "uniform-relative", "low": -0.05, "high": 0.05},
    "g_f": {"dist": "constant", "value": 3.8},
}


@pytest.mark.parametrize("kind", ["monte-carlo", "latin-hypercube", "sobol"])
def test_every_value_lies_in_its_support(kind):
    spec = parse_campaign(_campaign(kind, 64, ALL_KINDS))
    table = sample_design(spec)
    dims = dict(spec.dimensions())
    assert "plant.parameters.g_f" not in dims  # a constant is not a dimension
    for path, col in zip(table.paths, table.columns, strict=True):
        assert all(dims[path].contains(v) for v in col), path
        assert np.all(np.isfinite(col.astype(float)))


def test_monte_carlo_marginals_pass_ks():
    params = {
        "k_s": {"dist": "uniform", "low": 7000.0, "high": 7400.0},
        "c_s": {"dist": "normal", "mean": 5.0, "std": 0.5},
    }
    spec = parse_campaign(_campaign("monte-carlo", 2000, params))
    table = sample_design(spec)
    k_s, c_s = table.columns
    # fixed seed; alpha = 0.01 so a correct sampler fails this with probability 1 % per seed
    assert stats.kstest(k_s, stats.uniform(7000.0, 400.0).cdf).pvalue > 0.01
    assert stats.kstest(c_s, stats.norm(5.0, 0.5).cdf).pvalue > 0.01
    # and the test has power: a shifted normal is rejected
    assert stats.kstest(c_s, stats.norm(5.1, 0.5).cdf).pvalue < 0.01


def test_weighted_choice_frequencies():
    params = {"k_s": {"dist": "choice", "values": [1.0, 2.0, 3.0], "weights": [1, 2, 1]}}
    spec = parse_campaign(_campaign("latin-hypercube", 400, params))
    (col,) = sample_design(spec).columns
    # stratified u: the counts equal n·w up to one per boundary
    counts = [int(np.sum(col == v)) for v in (1.0, 2.0, 3.0)]
    assert abs(counts[0] - 100) <= 1 and abs(counts[1] - 200) <= 1 and abs(counts[2] - 100) <= 1


def test_truncnormal_and_loguniform_ppf_match_scipy():
    from ncsverify.campaign.distributions import LogUniform, TruncNormal

    u = np.linspace(0.01, 0.99, 33)
    t = TruncNormal(mean=1.0, std=2.0, low=0.0, high=3.0)
    np.testing.assert_allclose(t.ppf(u), stats.truncnorm(-0.5, 1.0, loc=1.0, scale=2.0).ppf(u))
    lg = LogUniform(low=1e-3, high=1e-1)
    np.testing.assert_allclose(lg.ppf(u), stats.loguniform(1e-3, 1e-1).ppf(u), rtol=1e-12)
