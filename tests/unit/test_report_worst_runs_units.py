"""The report on synthetic results: every enabled invariant's worst run is in the worst-runs
section (no cap), units and labels come from the invariant registry, tolerances are shown."""

from __future__ import annotations

import json

import lxml.html
import numpy as np
from test_report_render import small_spec, write_synthetic

from ncsverify.invariants import INVARIANTS, LABELS, resolve_options, shown_margin, shown_unit
from ncsverify.plant.drivetrain import DRIVETRAIN_SIGNALS
from ncsverify.report import data as R
from ncsverify.report import render_report


def _report(tmp_path, **extra):
    spec = small_spec(runs=60, **extra)
    rng = np.random.default_rng(2)
    violate = {"I7": rng.random(spec.runs) < 0.1, "I9": rng.random(spec.runs) < 0.1,
               "I3": rng.random(spec.runs) < 0.05}  # fmt: skip
    folder = write_synthetic(tmp_path / "res", spec, seed=9, violate=violate)
    html = render_report(folder, tmp_path / "index.html").read_text(encoding="utf-8")
    return spec, folder, lxml.html.fromstring(html), html


def test_every_invariants_worst_run_is_shown(tmp_path):
    _, folder, doc, _ = _report(tmp_path)
    summary = json.loads((folder / "summary.json").read_text())
    expected = {}
    for name, s in summary["invariants"].items():
        pick = s["violating_runs"] or s["worst_runs"]
        if s["enabled"] and pick:
            expected[name] = pick[0]["run"]
    assert len(expected) == len(INVARIANTS)  # all eleven, more than any earlier cap of six
    shown = {}
    for div in doc.xpath('//section[@id="drilldown"]/div[@data-run]'):
        heading = div.xpath("h3")[0].text_content()
        for name in expected:
            if f" {name} (" in heading or f": {name} (" in heading:
                shown[name] = int(div.get("data-run"))
    assert shown == expected
    runs = doc.xpath('//section[@id="drilldown"]/div[@data-run]')
    assert len(runs) == len(set(expected.values()))
    note = doc.get_element_by_id("drilldown-count").text_content()
    assert f"{len(expected)} enabled invariants" in note and f"{len(runs)} distinct runs" in note


def test_units_labels_and_tolerances_come_from_the_registry(tmp_path):
    assert not hasattr(R, "INVARIANT_INFO")
    _, folder, doc, html = _report(tmp_path, invariants={"I3": {"tolerance": 0.001}})
    summary = json.loads((folder / "summary.json").read_text())
    opts = resolve_options({"I3": {"tolerance": 0.001}})
    for tr in doc.xpath('//table[@id="verdict-table"]//tr[@data-invariant]'):
        name = tr.get("data-invariant")
        unit = shown_unit(name, DRIVETRAIN_SIGNALS)
        cell = tr.xpath('td[@data-field="worst_margin"]')[0]
        assert cell.get("data-unit") == unit
        assert LABELS[name] in tr.xpath("td")[0].text_content()
        worst = summary["invariants"][name]["worst_runs"][0]["margin"]
        assert R.fmt(shown_margin(name, worst)) in cell.text_content()
        tol = cell.xpath('.//span[@data-field="tolerance"]')[0].text_content()
        assert tol == f"tolerance {R.fmt(shown_margin(name, opts[name]['tolerance']), 3)} {unit}"
    assert "tolerance 0.001 Nm" in html  # the campaign's value, not the default 1e-9
    assert shown_unit("I2", DRIVETRAIN_SIGNALS) == "rad/s" and shown_unit("I9") == "ms"
    assert "λ units" not in html and "state units" not in html
