"""JUnit XML validates against the shipped XSDs; the JSON summary equals the table's statistics."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pytest
from lxml import etree
from scipy import stats

from ncsverify.campaign import expand, load_campaign
from ncsverify.ci_report import (
    CampaignSummary,
    campaign_summary,
    junit_xml,
    write_junit,
    write_summary_json,
)
from ncsverify.results import INVARIANT_NAMES, InvariantRecord, make_row, results_frame

ROOT = Path(__file__).parents[2]
XSDS = [ROOT / "tests" / "data" / "junit-10.xsd", ROOT / "tests" / "data" / "JUnit-windyroad.xsd"]


@pytest.fixture(scope="module")
def schemas():
    return [etree.XMLSchema(etree.parse(str(p))) for p in XSDS]


@pytest.fixture(scope="module")
def paper():
    return load_campaign(ROOT / "campaigns" / "paper-acceleration.toml")


def _table(spec, *, fail=None, errors=()):
    fail = fail or {}
    rows = []
    for run in expand(spec):
        records = {}
        for j, name in enumerate(INVARIANT_NAMES):
            bad = run.index in fail.get(name, ())
            margin = -(1.0 + run.index % 7) * 1e-3 if bad else 0.5 + 0.001 * run.index + j
            records[name] = InvariantRecord(
                margin=margin, t_worst_s=0.005 * (run.index % 50), passed=not bad
            )
        err = "RuntimeError: diverged" if run.index in errors else None
        rows.append(make_row(run, records, error=err))
    return results_frame(rows, sampled_paths=[p for p, _ in spec.dimensions()])


STAMP = dt.datetime(2024, 5, 1, 12, 30, 0)


def _validate(schemas, text):
    doc = etree.fromstring(text.encode())
    for schema in schemas:
        assert schema.validate(doc), schema.error_log
    return doc


def test_passing_campaign(schemas, paper, tmp_path):
    df = _table(paper)
    summary = campaign_summary(df, paper, results_dir=tmp_path)
    assert summary.verdict == "pass" and summary.exit_code == 0
    doc = _validate(schemas, junit_xml(summary, timestamp=STAMP, hostname="ci"))
    suite = doc.find("testsuite")
    assert suite.get("name") == "paper-acceleration"
    assert [c.get("name") for c in suite.findall("testcase")] == list(INVARIANT_NAMES)
    assert suite.get("failures") == "0" and suite.get("errors") == "0"
    assert doc.findall(".//failure") == []


def test_failing_campaign_names_worst_runs_and_replay(schemas, paper, tmp_path):
    # I3 violated on 20 runs of 1000: upper bound ≈ 0.029 > target 0.01 -> gate fails.
    # I4 violated on 1 run: upper ≈ 0.0047 < 0.01 -> gate passes despite the violation.
    # I8 violated on 300 runs but not gated.
    fail = {"I3": set(range(0, 1000, 50)), "I4": {7}, "I8": set(range(300))}
    df = _table(paper, fail=fail, errors={999})
    summary = campaign_summary(df, paper, results_dir=tmp_path / "res")
    assert summary.failed_gates == ("I3",)
    assert summary.verdict == "fail" and summary.exit_code == 1
    assert summary.runs_errored == 1 and summary.errored_runs == (999,)
    path = write_junit(tmp_path / "junit.xml", summary, timestamp=STAMP, hostname="ci")
    doc = _validate(schemas, path.read_text().split("\n", 1)[1])
    cases = {c.get("name"): c for c in doc.iter("testcase")}
    failure = cases["I3"].find("failure")
    assert failure is not None and cases["I4"].find("failure") is None
    assert cases["I8"].find("failure") is None
    k = paper.keep.worst_per_invariant
    worst = summary.invariants["I3"].violating_runs
    assert len(worst) == k
    for w in worst:
        assert f"run {w.run}: margin" in failure.text
        assert f"python -m ncsverify replay {tmp_path / 'res'} --run {w.run}" in failure.text
    assert cases["runs"].find("error") is not None
    # The errored run could have been a counterexample to the hard I1: undecided.
    assert summary.errored_gates == ("I1",)
    assert cases["I1"].find("error").get("type") == "EvidenceIncomplete"
    assert doc.find("testsuite").get("errors") == "2"


def test_json_summary_equals_statistics_from_the_table(paper, tmp_path):
    fail = {"I3": set(range(0, 1000, 50)), "I5": {3, 4}}
    df = _table(paper, fail=fail, errors={10, 11})
    summary = campaign_summary(df, paper, results_dir=tmp_path)
    back = json.loads(write_summary_json(tmp_path / "summary.json", summary).read_text())
    conf = paper.statistics.confidence
    for name in INVARIANT_NAMES:
        entry = back["invariants"][name]
        col = df[f"{name}_pass"]
        checked = int(col.notna().sum())
        k = int((col == False).sum())  # noqa: E712  (nullable boolean)
        assert (entry["checked"], entry["violations"]) == (checked, k)
        assert checked == 998
        upper = 1.0 if k == checked else stats.beta.ppf(conf, k + 1, checked - k)
        assert entry["upper"] == pytest.approx(upper, rel=1e-12)
        margins = df.loc[col.notna(), f"{name}_margin"]
        assert entry["worst_runs"][0]["margin"] == pytest.approx(margins.min())
        assert entry["decision"] == _expected_decision(paper.invariant(name), k, checked, 2)
    assert back["runs_errored"] == 2 and back["verdict"] == "fail"
    assert back["error_messages"] == [
        {"message": "RuntimeError: diverged", "runs": 2, "first_run": 10}
    ]
    # The file reads back into the same object (non-finite numbers aside, none here).
    assert CampaignSummary.from_json(back) == summary


def _expected_decision(inv, k, n, errored, conf=0.95):
    """The gate rule from binomial tails (scipy), the errored runs counted both ways."""
    if not inv.gated:
        return "not-gated"

    def one(k, n):
        if k and (inv.hard or inv.target_p == 0):
            return "fail"
        if stats.binom.cdf(k, n, inv.target_p) < 1 - conf:
            return "pass"
        if stats.binom.sf(k - 1, n, inv.target_p) < 1 - conf:
            return "fail"
        return "inconclusive"

    best, worst = one(k, n + errored), one(k + errored, n + errored)
    return best if best == worst else "errored"


def test_inconclusive_gates_are_skipped_with_the_runs_that_would_decide_them(schemas, tmp_path):
    from ncsverify.campaign import parse_campaign
    from ncsverify.campaign.strategies import minimal_campaign

    m = minimal_campaign()
    m["runs"] = 3
    spec = parse_campaign(m)
    summary = campaign_summary(_table(spec), spec, results_dir=tmp_path)
    assert summary.verdict == "inconclusive" and summary.exit_code == 3
    doc = _validate(schemas, junit_xml(summary, timestamp=STAMP, hostname="ci"))
    case = next(c for c in doc.iter("testcase") if c.get("name") == "I3")
    skipped = case.find("skipped")
    assert skipped is not None and "inconclusive" in skipped.get("message")
    assert "296 more clean runs would decide it" in skipped.get("message")  # 299 − 3
    assert doc.find(".//failure") is None


def test_all_runs_errored_is_an_error_verdict_not_a_failed_gate(schemas, tmp_path):
    from ncsverify.campaign import parse_campaign
    from ncsverify.campaign.strategies import minimal_campaign

    m = minimal_campaign()
    m["runs"] = 4
    spec = parse_campaign(m)
    summary = campaign_summary(_table(spec, errors={0, 1, 2, 3}), spec, results_dir=tmp_path)
    assert summary.verdict == "error" and summary.exit_code == 4
    assert summary.failed_gates == () and summary.runs_errored == 4
    doc = _validate(schemas, junit_xml(summary, timestamp=STAMP, hostname="ci"))
    assert doc.find(".//failure") is None
    assert doc.find("testsuite").get("errors") == str(1 + len(summary.errored_gates))
    assert "RuntimeError: diverged" in doc.find(".//testcase[@name='runs']/error").get("message")


def test_disabled_invariant_is_skipped(schemas, tmp_path):
    from ncsverify.campaign import parse_campaign
    from ncsverify.campaign.strategies import minimal_campaign

    m = minimal_campaign()
    m["invariants"] = {"I6": {"enabled": False}}
    spec = parse_campaign(m)
    summary = campaign_summary(_table(spec), spec, results_dir=tmp_path)
    doc = _validate(schemas, junit_xml(summary, timestamp=STAMP, hostname="ci"))
    case = next(c for c in doc.iter("testcase") if c.get("name") == "I6")
    assert case.find("skipped").get("message") == "disabled in the campaign"
    assert summary.invariants["I6"].decision == "disabled"
    assert "I6" not in summary.inconclusive_gates
