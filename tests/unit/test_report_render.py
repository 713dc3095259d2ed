"""The HTML report and the comparison page on synthetic results folders (no simulation).

A synthetic folder is a real campaign expanded into runs (so every row has its true
``run_spec_json``) with random margins instead of simulated ones, written with the same writers
the runner uses (results chunks, manifest, summary from ``ci_report.campaign_summary``), plus
synthetic traces for the kept runs. The numbers on the page are checked against the summary file
and against counts recomputed from the Parquet table.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import lxml.html
import numpy as np
import pandas as pd
import pytest

from ncsverify.campaign import expand, load_campaign, parse_campaign
from ncsverify.campaign.strategies import minimal_campaign
from ncsverify.ci_report import campaign_summary, replay_command, write_summary_json
from ncsverify.plant import dc_servo
from ncsverify.plant.base import signals_of
from ncsverify.plant.lti import lti_plant
from ncsverify.report import figures as F
from ncsverify.report import plot_run_panels, render_comparison, render_report
from ncsverify.results import (
    DESIGN_FILE,
    INVARIANT_NAMES,
    InvariantRecord,
    make_row,
    read_results,
    results_frame,
    write_chunk,
    write_manifest,
)
from ncsverify.runner import design_record

ROOT = Path(__file__).resolve().parents[2]
# src/href attributes or CSS url(...) pointing at a network address.
NETWORK_REF = re.compile(
    r"""\b(?:src|href)\s*=\s*["']?\s*(?:https?:)?//|url\(\s*["']?\s*(?:https?:)?//""",
    re.IGNORECASE,
)


def synthetic_trace(rng: np.random.Generator, n_steps: int, Ts_s: float = 0.005) -> pd.DataFrame:
    """A per-step trace with the report's columns; noisy, so its figures do not compress."""
    t = np.arange(n_steps) * Ts_s
    ramp = 1e4 * np.exp(-t)
    lam = np.where(rng.random(n_steps) < 0.3, rng.random(n_steps) * ramp * 0.01, 0.0)
    tau = rng.uniform(0, 0.017, size=(2, n_steps))
    tau[0, rng.random(n_steps) < 0.01] = np.inf  # lost messages
    u = np.clip(60 + np.cumsum(rng.normal(0, 2, n_steps)), 0, 187)
    return pd.DataFrame(
        {
            "t_s": t, "reference": np.where(t > 0.2, 30.0, 0.0),
            "u": u, "u_applied": np.roll(u, 2), "lam": lam, "ramp": ramp,
            "solve_time_s": rng.lognormal(np.log(3e-4), 0.5, n_steps),
            "status": np.zeros(n_steps, dtype=np.int8),
            "tau_sc_s": tau[0], "tau_ca_s": tau[1],
            "output": np.cumsum(rng.random(n_steps)) * 30 / n_steps,
            "axle_wrap": rng.normal(0, 0.3, n_steps),
            "mode": rng.integers(1, 5, n_steps),
        }
    )  # fmt: skip


def write_synthetic(
    out: Path, spec, *, seed: int, n_steps: int = 300, violate=None, errored=()
) -> Path:
    """Write a results folder for ``spec`` with random margins.

    ``violate`` maps invariant -> boolean array over runs forcing a violation (margin < 0);
    runs in ``errored`` are error rows (a traceback, no invariant checked).
    """
    rng = np.random.default_rng(seed)
    runs = expand(spec)
    n = len(runs)
    margins = {name: np.abs(rng.normal(1.0, 0.4, n)) + 0.05 for name in INVARIANT_NAMES}
    margins["I7"] = rng.uniform(2e-4, 1.5e-3, n)  # seconds
    margins["I9"] = rng.uniform(1e-5, 5e-3, n)  # seconds
    for name, mask in (violate or {}).items():
        margins[name] = np.where(mask, -margins[name], margins[name])
    rows = []
    for r, run in enumerate(runs):
        records = {
            name: InvariantRecord(
                margin=float(margins[name][r]), t_worst_s=0.01 * (r % 50),
                passed=bool(margins[name][r] >= 0),
            )
            for name in INVARIANT_NAMES
        }  # fmt: skip
        error = "Traceback (most recent call last):\nValueError: boom" if r in errored else None
        rows.append(make_row(run, records, error=error))
    sampled = [path for path, _ in spec.dimensions()]
    write_chunk(out, 0, results_frame(rows, sampled_paths=sampled))
    table = read_results(out)
    kept = set()
    ok = table[table["outcome"] != "error"]
    for name in INVARIANT_NAMES:
        kept.update(ok.nsmallest(spec.keep.worst_per_invariant, f"{name}_margin")["run_index"])
    kept.update(rng.choice(ok["run_index"], min(spec.keep.random_sample, len(ok)), replace=False))
    kept = sorted(int(k) for k in kept)
    (out / "traces").mkdir(parents=True, exist_ok=True)
    for k in kept:
        synthetic_trace(rng, n_steps).to_parquet(out / "traces" / f"run_{k:06d}.parquet")
    write_manifest(
        out, campaign_hash=spec.campaign_hash(), seed=spec.seed, campaign_text=spec.text,
        command_line=["python", "-m", "ncsverify", "run", "synthetic.toml"],
        extra={"kept_traces": kept, "invariants": {i.name: i.to_config() for i in spec.invariants}},
    )  # fmt: skip
    write_summary_json(out / "summary.json", campaign_summary(table, spec, results_dir=out))
    runs = [json.loads(t) for t in table["run_spec_json"]]
    write_summary_json(out / DESIGN_FILE, design_record(runs, spec))
    return out


def _toml_spec(mapping: dict, text: str):
    return parse_campaign(mapping, text=text)


def small_spec(
    name: str = "synthetic", description: str = "a synthetic campaign", runs: int = 40, **extra
):
    import tomllib

    from ncsverify.campaign.strategies import to_toml

    m = minimal_campaign()
    m.update(name=name, description=description, runs=runs)
    m["simulation"]["fidelity"] = {"dist": "choice", "values": ["sampled", "on-arrival"]}
    m["keep"] = {"worst_per_invariant": 2, "random_sample": 3}
    m.update(extra)
    text = to_toml(m)
    return parse_campaign(tomllib.loads(text), text=text)


def verdict_cells(doc) -> dict[str, dict[str, str]]:
    out = {}
    for tr in doc.xpath('//table[@id="verdict-table"]//tr[@data-invariant]'):
        out[tr.get("data-invariant")] = {
            td.get("data-field"): td.get("data-value") for td in tr.xpath("td[@data-field]")
        }
    return out


@pytest.fixture(scope="module")
def failing_set(tmp_path_factory) -> Path:
    spec = small_spec()
    rng = np.random.default_rng(11)
    n = spec.runs
    violate = {"I3": rng.random(n) < 0.2, "I8": rng.random(n) < 0.5}
    return write_synthetic(tmp_path_factory.mktemp("fail") / "res", spec, seed=1, violate=violate)


@pytest.fixture(scope="module")
def failing_report(failing_set, tmp_path_factory) -> tuple[Path, str]:
    out = render_report(failing_set, tmp_path_factory.mktemp("rep") / "index.html")
    return out, out.read_text(encoding="utf-8")


def test_report_numbers_equal_summary_and_table(failing_set, failing_report):
    _, html = failing_report
    doc = lxml.html.fromstring(html)
    summary = json.loads((failing_set / "summary.json").read_text())
    table = read_results(failing_set)
    cells = verdict_cells(doc)
    embedded = json.loads(doc.get_element_by_id("report-data").text)
    assert set(cells) == set(summary["invariants"]) == set(embedded["invariants"])
    for name, s in summary["invariants"].items():
        c = cells[name]
        assert int(c["checked"]) == s["checked"]
        assert int(c["violations"]) == s["violations"]
        assert float(c["upper"]) == s["upper"]
        assert float(c["target_p"]) == s["target_p"]
        assert float(c["worst_margin"]) == s["worst_runs"][0]["margin"]
        assert float(c["upper"]) == s["upper"]
        assert c["decision"] == s["decision"]
        for key in ("checked", "violations", "upper", "lower", "decision"):
            assert embedded["invariants"][name][key] == s[key]
        # Independent of the summary: the counts recomputed from the Parquet table.
        flags = table[f"{name}_pass"].astype("boolean")
        assert s["checked"] == int(flags.notna().sum())
        assert s["violations"] == int((flags == False).sum())  # noqa: E712 (nullable boolean)
        assert float(c["worst_margin"]) == table[f"{name}_margin"].min()
    # The displayed text is the same number, rounded.
    for tr in doc.xpath('//table[@id="verdict-table"]//tr[@data-invariant]'):
        upper_td = tr.xpath('td[@data-field="upper"]')[0]
        low, high = (float(x) for x in upper_td.text_content().strip("[]").split(","))
        assert high == pytest.approx(float(upper_td.get("data-value")), rel=5e-3)
        assert low == pytest.approx(float(upper_td.get("data-lower")), rel=5e-3)
    verdict = doc.get_element_by_id("verdict")
    assert verdict.get("data-verdict") == summary["verdict"] == "fail"
    assert embedded["verdict"] == summary["verdict"]


def test_failures_come_first_with_replay_commands(failing_set, failing_report):
    _, html = failing_report
    doc = lxml.html.fromstring(html)
    summary = json.loads((failing_set / "summary.json").read_text())
    failing = [n for n, s in summary["invariants"].items() if s["violations"]]
    assert failing == ["I3", "I8"]
    rows = doc.xpath('//table[@id="verdict-table"]//tr[@data-invariant]')
    order = [tr.get("data-invariant") for tr in rows]
    # Gate failures (I3), then ungated violations (I8, not gated by default), then the rest.
    assert order[:2] == ["I3", "I8"]
    # The failures section precedes every other section.
    sections = [s.get("id") for s in doc.xpath("//section")]
    assert sections[:2] == ["verdict-section", "failures"]
    table = read_results(failing_set)
    for name in failing:
        shown = doc.xpath(f'//tr[contains(@class, "failing-run")][@data-invariant="{name}"]')
        violating = table[table[f"{name}_pass"] == False]  # noqa: E712
        assert len(shown) == min(len(violating), 20)
        shown_runs = [int(tr.get("data-run")) for tr in shown]
        expect = violating.sort_values([f"{name}_margin", "run_index"])["run_index"].tolist()
        assert shown_runs == expect[: len(shown_runs)]
        # The summary's violating runs are the first ones shown.
        assert shown_runs[: len(summary["invariants"][name]["violating_runs"])] == [
            w["run"] for w in summary["invariants"][name]["violating_runs"]
        ]
        for tr, run in zip(shown, shown_runs, strict=True):
            cmd = tr.xpath('.//code[@class="replay"]')[0].text_content()
            assert cmd == replay_command(str(failing_set), run)
            margin = float(tr.get("data-margin"))
            assert margin == float(table.set_index("run_index").loc[run, f"{name}_margin"]) < 0


def test_report_is_self_contained(failing_report):
    _, html = failing_report
    assert NETWORK_REF.search(html) is None
    doc = lxml.html.fromstring(html)
    scripts = doc.xpath("//script")
    assert [s.get("type") for s in scripts] == ["application/json"]
    assert not doc.xpath("//link") and not doc.xpath("//iframe")
    imgs = doc.xpath("//img")
    assert imgs
    for img in imgs:
        assert img.get("src").startswith("data:image/svg+xml;base64,")
        assert img.get("alt").strip()
    assert "@media print" in html
    # The negative control of the reference check: it does flag a network reference.
    assert NETWORK_REF.search('<img src="https://example.com/x.png">')
    assert NETWORK_REF.search("background: url('//cdn.example/x')")


def test_campaign_text_is_escaped(tmp_path):
    evil = "<script>alert(1)</script>"
    spec = small_spec(name="escape-test", description=f"desc {evil} & <b>bold</b>", runs=6)
    folder = write_synthetic(tmp_path / "res", spec, seed=3)
    html = render_report(folder, tmp_path / "index.html").read_text(encoding="utf-8")
    assert evil not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    doc = lxml.html.fromstring(html)
    assert doc.get_element_by_id("campaign-name").text_content() == "escape-test"  # a slug
    assert evil in doc.get_element_by_id("campaign-description").text_content()
    assert evil in doc.get_element_by_id("campaign-text").text_content()
    assert [s.get("type") for s in doc.xpath("//script")] == ["application/json"]
    assert not doc.xpath("//b")


def test_errored_runs_disabled_invariants_and_no_traces(tmp_path):
    spec = small_spec(
        runs=8, keep={"worst_per_invariant": 0, "random_sample": 0},
        invariants={"I2": {"enabled": False}},
    )  # fmt: skip
    folder = write_synthetic(tmp_path / "res", spec, seed=4, errored={2, 5})
    assert not any((folder / "traces").iterdir())
    html = render_report(folder, tmp_path / "index.html").read_text(encoding="utf-8")
    doc = lxml.html.fromstring(html)
    errored = [int(tr.get("data-run")) for tr in doc.xpath('//tr[@class="errored-run"]')]
    assert errored == [2, 5]
    cmds = [
        c.text_content() for c in doc.xpath('//tr[@class="errored-run"]//code[@class="replay"]')
    ]
    assert cmds == [replay_command(str(folder), 2), replay_command(str(folder), 5)]
    cells = verdict_cells(doc)
    assert cells["I2"]["checked"] == "0" and cells["I1"]["checked"] == "6"
    assert doc.xpath('//tr[@data-invariant="I2"]')[0].get("class") == "disabled"
    assert "No traces were kept" in html
    # The errored runs could be counterexamples to the hard I1: no pass, no decision.
    assert doc.get_element_by_id("verdict").get("data-verdict") == "error"
    assert doc.get_element_by_id("errored-count").get("data-value") == "2"
    assert "ValueError: boom" in doc.get_element_by_id("verdict").text_content()


@pytest.mark.slow
def test_report_of_10000_runs_stays_small(tmp_path):
    spec = dataclasses.replace(load_campaign(ROOT / "campaigns" / "nightly.toml"), runs=10_000)
    rng = np.random.default_rng(5)
    violate = {"I8": rng.random(spec.runs) < 0.1, "I4": rng.random(spec.runs) < 0.001}
    # 12 s runs (2400 steps at Ts = 5 ms): the longest of nightly's references (tip-in-out).
    folder = write_synthetic(tmp_path / "res", spec, seed=5, n_steps=2400, violate=violate)
    out = render_report(folder, tmp_path / "index.html")
    size = out.stat().st_size
    print(f"report of {spec.runs} runs: {size / 1e6:.2f} MB")
    assert size < 5_000_000
    html = out.read_text(encoding="utf-8")
    assert NETWORK_REF.search(html) is None
    doc = lxml.html.fromstring(html)
    assert int(verdict_cells(doc)["I8"]["checked"]) == 10_000


def test_comparison_lists_new_failures_first(tmp_path):
    spec = small_spec(runs=30)
    rng = np.random.default_rng(2)
    new_i3 = rng.random(spec.runs) < 0.3
    i8 = rng.random(spec.runs) < 0.4
    old = write_synthetic(tmp_path / "old", spec, seed=7, violate={"I8": i8, "I5": i8})
    new = write_synthetic(tmp_path / "new", spec, seed=7, violate={"I8": i8, "I3": new_i3})
    html = render_comparison(old, new, tmp_path / "cmp.html").read_text(encoding="utf-8")
    doc = lxml.html.fromstring(html)
    rows = doc.xpath('//table[@id="change-table"]//tr[@data-invariant]')
    changes = [(tr.get("data-invariant"), tr.get("data-change")) for tr in rows]
    assert changes[0] == ("I3", "new failure")
    assert ("I5", "fixed") in changes and ("I8", "still failing") in changes
    assert [c for _, c in changes].index("fixed") > [c for _, c in changes].index("still failing")
    xpath = '//div[@data-invariant="I3"]//tr[@class="newly-failing"]'
    shown = [int(tr.get("data-run")) for tr in doc.xpath(xpath)]
    assert sorted(shown) == sorted(np.flatnonzero(new_i3).tolist())
    data = json.loads(doc.get_element_by_id("report-data").text)
    assert data["same_campaign"] is True
    assert data["changes"][0]["invariant"] == "I3"
    assert NETWORK_REF.search(html) is None


def test_plot_run_panels_has_the_paper_panels():
    frame = synthetic_trace(np.random.default_rng(0), 500)
    fig = plot_run_panels(frame, title="run 0")
    axes = fig.get_axes()
    assert len(axes) == 5
    labels = [ax.get_ylabel() for ax in axes]
    assert labels == ["vehicle speed (km/h)", "engine torque (Nm)", "axle wrap (rad/s)",
                      "λ (V units)", "clutch mode"]  # fmt: skip
    assert axes[-1].get_xlabel() == "time (s)"
    assert all(ax.get_title() for ax in axes)
    assert fig.get_suptitle() == "run 0"
    # Without the optional columns the panels are left out rather than failing.
    fig2 = plot_run_panels(frame[["t_s", "reference", "u", "u_applied"]], title="linear")
    assert len(fig2.get_axes()) == 2


def test_plot_run_panels_speak_the_plants_terms():
    frame = synthetic_trace(np.random.default_rng(0), 500).drop(columns=["axle_wrap"],
                                                                 errors="ignore")  # fmt: skip
    servo = signals_of(dc_servo())
    fig = plot_run_panels(frame, title="servo", signals=servo)
    labels = [ax.get_ylabel() for ax in fig.get_axes()]
    titles = " ".join(ax.get_title() for ax in fig.get_axes())
    assert labels == ["position", "voltage", "λ (V units)"]  # one mode: no mode panel
    assert "km/h" not in titles + " ".join(labels) and "torque" not in titles
    # a controller without λ* (NaN throughout) gets no λ panel
    fig = plot_run_panels(frame.assign(lam=np.nan, ramp=np.nan), title="lqr", signals=servo)
    assert [ax.get_ylabel() for ax in fig.get_axes()] == ["position", "voltage"]
    motor = lti_plant([[-1.0]], [1.0], [1.0], u_min=-12.0, u_max=12.0, output_name="speed",
                      output_unit="rad/s", input_name="voltage", input_unit="V")  # fmt: skip
    fig = plot_run_panels(frame, title="motor", signals=signals_of(motor))
    assert [ax.get_ylabel() for ax in fig.get_axes()][:2] == ["speed (rad/s)", "voltage (V)"]


def test_decimate_keeps_every_bin_extreme():
    rng = np.random.default_rng(4)
    t = np.arange(10_000) * 0.005
    y = rng.normal(size=t.size)
    td, yd = F.decimate(t, y, max_points=400)
    assert len(yd) <= 400
    assert yd.max() == y.max() and yd.min() == y.min()
    assert td[0] == t[0] and td[-1] == t[-1] and np.all(np.diff(td) > 0)
    idx = np.searchsorted(t, td)
    np.testing.assert_array_equal(y[idx], yd)  # only original samples, in order


def test_bin_margins_matches_a_groupby():
    rng = np.random.default_rng(8)
    v = rng.uniform(-1, 1, 500)
    m = v + rng.normal(0, 0.3, 500)
    p = np.where(rng.random(500) < 0.1, np.nan, (m >= 0).astype(float))
    b = F.bin_margins(v, m, p, categories=None, n_bins=5)
    edges = np.quantile(v, np.linspace(0, 1, 6))
    codes = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, 4)
    df = pd.DataFrame({"c": codes, "m": m, "p": p})[~np.isnan(p)]
    g = df.groupby("c")
    np.testing.assert_allclose(b.minimum, g["m"].min().to_numpy())
    np.testing.assert_allclose(b.median, g["m"].median().to_numpy())
    np.testing.assert_array_equal(b.violations, g["p"].apply(lambda s: int((s == 0).sum())))
    np.testing.assert_array_equal(b.runs, g.size().to_numpy())


def test_a_folder_without_its_summary_is_refused_in_one_line(tmp_path, capsys):
    """The report reads the verdict recorded at campaign time and never recomputes it: without
    summary.json the command exits 2 naming the file and the fix."""
    from ncsverify.cli import main

    spec = small_spec(runs=6)
    folder = write_synthetic(tmp_path / "res", spec, seed=6, violate={"I4": np.arange(6) < 2})
    (folder / "summary.json").unlink()
    assert main(["report", str(folder), "-o", str(tmp_path / "index.html")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "summary.json" in err[0] and "--resume" in err[0]
    assert not (tmp_path / "index.html").exists()


def test_cli_report_errors_exit_2(tmp_path, capsys):
    from ncsverify.cli import main

    assert main(["report", "-o", str(tmp_path / "x.html")]) == 2
    assert main(["report", str(tmp_path / "missing"), "-o", str(tmp_path / "x.html")]) == 2
    err = capsys.readouterr().err
    assert "needs a RESULTS folder" in err and "does not exist" in err


def test_clf_certificate_table_shows_each_pieces_contraction(failing_set, failing_report):
    """docs/method.md §6.1: the report lists ρ_V of the design's P on every PWA piece."""
    from ncsverify.campaign import RunSpec
    from ncsverify.runner import controller_design

    _, html = failing_report
    doc = lxml.html.fromstring(html)
    tables = doc.xpath('//table[@class="certificate"]')
    assert len(tables) == 1  # one design: every run shares plant, controller and τmax
    run = RunSpec.from_dict(json.loads(read_results(failing_set)["run_spec_json"].iloc[0]))
    design = controller_design(run)
    rows = tables[0].xpath(".//tr[@data-piece]")
    assert len(rows) == len(design.model.pieces)
    rho = np.array([float(r.get("data-rho")) for r in rows])
    np.testing.assert_array_equal(rho, design.rho_v_pieces)
    certified = [r.xpath("td")[3].text_content() == "yes" for r in rows]
    assert certified == list(rho < 1)
    # The design piece is certified by construction: synthesize_clf's own ρ_V, below 1.
    marked = [i for i, r in enumerate(rows) if "(design piece)" in r.text_content()]
    assert len(marked) == 1 and rho[marked[0]] == pytest.approx(design.clf.rho_v, rel=1e-9)
    assert rho[marked[0]] < 1


def _recorded_sections(html: str) -> list[str]:
    """The parts of the page drawn from the design record: the certificate tables, the delay
    processes' table and the realised-delays section (its figure marks the declared τmax)."""
    doc = lxml.html.fromstring(html)
    tables = [lxml.html.tostring(t, encoding="unicode") for t in doc.xpath("//table")]
    return [
        *(lxml.html.tostring(t, encoding="unicode")
          for t in doc.xpath('//table[@class="certificate"]')),
        *(t for t in tables if "declared τmax over the runs" in t),
        *(lxml.html.tostring(e, encoding="unicode") for e in doc.xpath('//section[@id="delays"]')),
    ]  # fmt: skip


def test_report_reads_the_design_record_and_rebuilds_nothing(
    failing_set, failing_report, tmp_path, monkeypatch
):
    """At render time no controller design and no delay process is built and the campaign is
    not re-validated: the page's certificate table and declared τmax come from design.json,
    unchanged from the page drawn from it."""
    import sys

    import ncsverify.campaign
    import ncsverify.campaign.schema
    import ncsverify.ci_report
    import ncsverify.network
    import ncsverify.runner.build
    import ncsverify.runner.records
    import ncsverify.sim.controller_node

    def refuse(*args, **kwargs):
        raise AssertionError("the report rebuilt a design")

    for module, name in [
        (ncsverify.runner, "controller_design"), (ncsverify.runner.build, "controller_design"),
        (ncsverify.runner.build, "design_for_key"), (ncsverify.runner, "design_record"),
        (ncsverify.runner.records, "design_record"),
        (ncsverify.runner.records, "delay_process_from_config"),
        (ncsverify.runner.build, "delay_process_from_config"),
        (ncsverify.sim.controller_node, "design_controller"),
        (ncsverify.campaign, "parse_campaign"), (ncsverify.campaign.schema, "parse_campaign"),
        (ncsverify.ci_report, "campaign_summary"),
    ]:  # fmt: skip
        monkeypatch.setattr(module, name, refuse)
    build, callers = ncsverify.network.delay_process_from_config, []

    def recording(*args, **kwargs):
        callers.append(sys._getframe(1).f_globals["__name__"])
        return build(*args, **kwargs)

    monkeypatch.setattr(ncsverify.network, "delay_process_from_config", recording)
    # The synthetic folder records no delay features: the page says so instead of drawing them.
    html = render_report(failing_set, tmp_path / "index.html").read_text(encoding="utf-8")
    assert "The delay features are missing: the results hold no delay features" in html
    assert callers == []
    before = _recorded_sections(failing_report[1])
    assert len(before) == 3 and _recorded_sections(html) == before
    assert 'id="certificate-unrecorded"' not in html


def test_declared_tau_max_is_the_recorded_one(failing_set, tmp_path):
    """The declared τmax on the page is the stored value (here edited to 20 ms on one channel),
    and the stored value is the delay process's own tau_max_s (the oracle)."""
    import shutil

    from ncsverify.network import delay_process_from_config

    record = json.loads((failing_set / DESIGN_FILE).read_text())
    specs = [json.loads(t) for t in read_results(failing_set)["run_spec_json"]]
    for ch in ("sensor_to_controller", "controller_to_actuator"):
        own = [delay_process_from_config(s["network"][ch], where=ch).tau_max_s for s in specs]
        assert record["declared_tau_max_s"][ch] == own
    assert record["declared_tau_max_s"]["run_index"] == [s["index"] for s in specs]
    folder = tmp_path / "res"
    shutil.copytree(failing_set, folder)
    n = len(specs)
    record["declared_tau_max_s"]["sensor_to_controller"] = [0.02] * n
    write_summary_json(folder / DESIGN_FILE, record)
    doc = lxml.html.fromstring(render_report(folder, tmp_path / "i.html").read_text())
    cells = {tr.xpath("td")[0].text_content(): tr.xpath("td")[2].text_content()
             for tr in doc.xpath("//tr") if len(tr.xpath("td")) == 4
             and tr.xpath("td")[0].text_content() in record["declared_tau_max_s"]}  # fmt: skip
    assert cells["sensor_to_controller"] == "20 ms"
    assert cells["controller_to_actuator"] == f"{own[0] * 1e3:g} ms"


def test_a_folder_without_the_design_record_says_so(failing_set, tmp_path):
    """An older results folder: the certificate table and the declared τmax are reported as
    unavailable, not recomputed."""
    import shutil

    folder = tmp_path / "old"
    shutil.copytree(failing_set, folder)
    (folder / DESIGN_FILE).unlink()
    html = render_report(folder, tmp_path / "index.html").read_text(encoding="utf-8")
    doc = lxml.html.fromstring(html)
    assert not doc.xpath('//table[@class="certificate"]')
    for note in ("certificate-unrecorded", "declared-unrecorded", "campaign-unrecorded"):
        assert DESIGN_FILE in doc.get_element_by_id(note).text_content()
    # The sampled inputs are still read from the table, without their distributions.
    assert "(campaign not recorded)" in html
    declared = [tr.xpath("td")[2].text_content() for tr in doc.xpath("//tr")
                if len(tr.xpath("td")) == 4 and "_to_" in tr.xpath("td")[0].text_content()]
    assert declared == ["unknown", "unknown"]


def test_an_optional_section_is_rendered_before_the_provenance(failing_set, tmp_path, monkeypatch):
    """A module adds a section through render.OPTIONAL_SECTIONS: it is numbered after the worst
    runs, listed in the contents, its text escaped; a builder returning None adds nothing."""
    from ncsverify.report import render as R

    seen = []

    def extra(rs, frames):
        seen.append((rs.summary.campaign, sorted(frames)))
        return R.OptionalSection(key="extra-section", title="An extra section", context={
            "paragraphs": ["<b>not bold</b>"],
            "tables": [{"caption": "t", "head": ["a", "b"], "rows": [[1, 2]]}],
        })  # fmt: skip

    monkeypatch.setattr(R, "OPTIONAL_SECTIONS", (extra, lambda rs, frames: None))
    html = render_report(failing_set, tmp_path / "index.html").read_text(encoding="utf-8")
    doc = lxml.html.fromstring(html)
    section = doc.get_element_by_id("extra-section")
    assert section.xpath("h2")[0].text_content() == "11. An extra section"
    assert doc.xpath('//section[@id="provenance"]/h2')[0].text_content() == "12. Provenance"
    assert doc.xpath('//nav//a[@href="#extra-section"]')
    assert "&lt;b&gt;not bold&lt;/b&gt;" in html and not section.xpath(".//b")
    assert [c.text_content() for c in section.xpath(".//td")] == ["1", "2"]
    kept = json.loads((failing_set / "manifest.json").read_text())["kept_traces"]
    assert seen == [("synthetic", sorted(kept))]
