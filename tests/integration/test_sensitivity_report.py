"""What drives failures on real campaigns: the delay features recorded at campaign time are those
of the simulated delays, and the report's section renders in headless Chromium.

* a short smoke campaign: the recorded features of every kept run equal the ones computed by
  hand from its trace's delays; its report (4 runs) says why nothing is ranked and draws no
  sensitivity figure;
* a Saltelli campaign (N = 32 base points over k_s and the sensor channel's τmax, 128 runs): the
  report ranks factors and shows Sobol' indices, and the page loads in Chromium with no console
  message.
"""

from __future__ import annotations

import json
from pathlib import Path

import lxml.html
import numpy as np
import pandas as pd
import pytest
from _smoke import short_smoke_text
from test_report_browser import load_in_browser

from ncsverify.campaign import parse_campaign
from ncsverify.cli import main
from ncsverify.runner import DELAY_FEATURES_FILE, NEAR_TAU_MAX, run_campaign
from ncsverify.sensitivity import MIN_RUNS, MIN_SOBOL_BASE, campaign_factors


def _run(tmp_path_factory, name: str, text: str) -> tuple[Path, Path]:
    import tomllib

    base = tmp_path_factory.mktemp(name)
    spec = parse_campaign(tomllib.loads(text), source=str(base / "campaign.toml"), text=text)
    results = base / "results"
    run_campaign(spec, out_dir=results)
    out = results / "index.html"
    assert main(["report", str(results), "-o", str(out)]) == 0
    return results, out


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    text = short_smoke_text(
        "sens-smoke", runs=4, duration_s=0.6,
        replace={"random_sample = 1": "random_sample = 4",
                 'controller_to_actuator = { kind = "uniform", tau_max_s = 0.017 }':
                 'controller_to_actuator = { kind = "bernoulli_loss", p_loss = 0.1, '
                 'inner = { kind = "uniform", tau_max_s = 0.017 } }'},
    )  # fmt: skip
    return _run(tmp_path_factory, "sens-smoke", text)


SALTELLI = {
    'kind = "latin-hypercube"': 'kind = "saltelli"',
    "parameters = { k_s = { dist = \"uniform-relative\", low = -0.1, high = 0.1 } }":
        "parameters = { k_s = { dist = \"uniform-relative\", low = -0.3, high = 0.3 } }",
    'sensor_to_controller = { kind = "uniform", tau_max_s = 0.017 }':
        'sensor_to_controller = { kind = "uniform", tau_max_s = { dist = "uniform", '
        "low = 0.001, high = 0.017 } }",
    'fidelity = { dist = "choice", values = ["sampled", "on-arrival"] }': 'fidelity = "sampled"',
    "random_sample = 1": "random_sample = 0",
}  # fmt: skip


@pytest.fixture(scope="module")
def saltelli(tmp_path_factory):
    runs = MIN_SOBOL_BASE * (2 + 2)
    text = short_smoke_text("sens-saltelli", runs=runs, duration_s=0.4, replace=SALTELLI)
    return _run(tmp_path_factory, "sens-saltelli", text)


def test_recorded_delay_features_are_those_of_the_simulated_delays(smoke):
    # Oracle: the kept traces' own delay columns (what the simulation applied), summarised here
    # by hand, not by the runner's code.
    results, _ = smoke
    features = pd.read_parquet(results / DELAY_FEATURES_FILE).set_index("run_index")
    table = pd.read_parquet(results / "chunks").set_index("run_index")
    kept = sorted((results / "traces").glob("run_*.parquet"))
    assert len(kept) == 4
    lost = 0
    for path in kept:
        trace = pd.read_parquet(path)
        index = int(path.stem.split("_")[1])
        tau = json.loads(table.loc[index, "run_spec_json"])["network"]["design_tau_max_s"]
        for channel, short, column in (("sensor_to_controller", "sc", "tau_sc_s"),
                                       ("controller_to_actuator", "ca", "tau_ca_s")):  # fmt: skip
            seen = trace[column].to_numpy(dtype=float)
            delivered = seen[np.isfinite(seen)]
            near = np.isfinite(seen) & (seen >= NEAR_TAU_MAX * tau[channel])
            burst = longest = 0
            for high in np.isinf(seen) | near:
                burst = burst + 1 if high else 0
                longest = max(longest, burst)
            row = features.loc[index]
            assert row[f"delay.{short}.losses"] == np.isinf(seen).sum(), (index, channel)
            assert row[f"delay.{short}.mean_delay_ms"] == pytest.approx(delivered.mean() * 1e3)
            assert row[f"delay.{short}.share_near_tau_max"] == pytest.approx(near.mean())
            assert row[f"delay.{short}.longest_burst"] == longest, (index, channel)
            lost += int(np.isinf(seen).sum())
    assert lost > 0  # the loss process did drop messages, so "losses" was compared too


def test_delay_features_missing_from_the_results_are_said_so(smoke):
    results, _ = smoke
    table = pd.read_parquet(results / "chunks").sort_values("run_index")
    features = pd.read_parquet(results / DELAY_FEATURES_FILE)
    same = campaign_factors(table, ["plant.parameters.k_s"], features)
    assert same.problem is None and "delay.ca.losses" in same.keys
    none = campaign_factors(table, ["plant.parameters.k_s"], None)
    assert none.keys == ("plant.parameters.k_s",) and "no delay features" in none.problem
    partial = campaign_factors(table, ["plant.parameters.k_s"], features.iloc[1:])
    assert partial.keys == ("plant.parameters.k_s",) and "every run" in partial.problem


def test_too_few_runs_give_a_sentence_and_no_figure(smoke):
    _, html = smoke
    doc = lxml.html.fromstring(html.read_text(encoding="utf-8"))
    section = doc.get_element_by_id("sensitivity")
    sentence = doc.get_element_by_id("sensitivity-too-few").text_content()
    assert "4 runs are too few" in sentence and f"at least {MIN_RUNS}" in sentence
    assert section.xpath(".//img") == []
    assert doc.xpath('//table[@id="drivers"]') == []  # the Spearman table is gone


def test_saltelli_report_ranks_factors_and_shows_sobol_indices(saltelli, tmp_path):
    _, html = saltelli
    seen = load_in_browser(html, tmp_path / "chromium")
    assert seen["rc"] == (0, 0) and seen["console"] == [] and seen["requests"] == []
    doc = lxml.html.fromstring(seen["dom"])
    section = doc.get_element_by_id("sensitivity")
    ranked = section.xpath('.//div[@class="sensitivity-invariant"][.//img]')
    assert ranked, "no invariant was ranked on 128 runs"
    for block in ranked:
        img = block.xpath(".//img")[0]
        assert img.get("src").startswith("data:image/svg+xml;base64,") and img.get("alt")
        assert "n = 128 checked runs" in block.xpath(".//figcaption")[0].text_content()
        rows = block.xpath('.//table[@class="sensitivity-table"]//tbody/tr')
        assert rows  # the numbers behind the bars
    sobol = section.xpath('.//figure[starts-with(@id, "fig-sobol-")]')
    assert sobol and all(f"N = {MIN_SOBOL_BASE} base points" in f.text_content() for f in sobol)
