"""The report of real campaigns, through the CLI, in a real browser (headless Chromium).

* the smoke campaign's report loads from disk with no console message and no network request
  (Chromium runs with its proxy pointed at a dead local port, and its net log is searched for
  any request the page made), and a screenshot is taken;
* a campaign whose name and description are HTML/script shows them as text;
* a failing campaign (realised delays beyond the design τmax, so I9 fails by construction)
  lists its failures first, and replaying the run shown reproduces the failing margin.

Chromium comes from Debian's package ``chromium``. Without it the browser tests are skipped,
except under CI (environment variable ``CI`` set), where they fail.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tomllib
from pathlib import Path

import lxml.html
import numpy as np
import pandas as pd
import pytest

from ncsverify.campaign import load_campaign, parse_campaign
from ncsverify.ci_report import replay_command
from ncsverify.cli import main
from ncsverify.runner import replay, run_campaign

ROOT = Path(__file__).resolve().parents[2]
EVIL = "<script>alert(1)</script>"
CHROMIUM_NAMES = ("chromium", "chromium-browser")

FAILING_CAMPAIGN = f"""
name = "browser-escape"
description = {json.dumps(EVIL + " delays beyond the bound <img src=x onerror=alert(2)> & co")}
seed = 99
runs = 2

[plant]
kind = "drivetrain"
gear = 1

[network]
design_tau_max_s = 0.017
sensor_to_controller = {{ kind = "uniform", tau_max_s = 0.03 }}
controller_to_actuator = {{ kind = "uniform", tau_max_s = 0.03 }}

[reference]
kind = "step"
start = 10.0
end = 15.0
at_s = 0.2
duration_s = 0.5

[simulation]
fidelity = "sampled"
Ts_s = 0.005

[invariants]
I9 = {{ gate = true }}  # this campaign claims its delays stay within the design's age bound

[keep]
worst_per_invariant = 1
random_sample = 0
"""


def chromium() -> str:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("CI"):
        pytest.fail("chromium is not installed (apt-get install -y chromium); required in CI")
    pytest.skip("chromium is not installed (apt-get install -y chromium) and CI is not set")


def _flags(profile: Path) -> list[str]:
    return [
        "--headless=new", "--disable-gpu", "--no-sandbox", "--no-first-run",
        f"--user-data-dir={profile}", "--enable-logging=stderr", "--log-level=0",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--disable-default-apps", "--disable-extensions", "--hide-scrollbars",
        # Any request the page made would go to a dead proxy and fail to resolve.
        "--proxy-server=127.0.0.1:9", "--host-resolver-rules=MAP * ~NOTFOUND",
    ]  # fmt: skip


def page_requests(netlog: Path) -> list[str]:
    """URLs of requests whose top frame is a file:// page (the browser's own are excluded)."""
    log = json.loads(netlog.read_text(encoding="utf-8"))
    start_job = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    urls = []
    for event in log["events"]:
        params = event.get("params") or {}
        if event["type"] != start_job or "url" not in params:
            continue
        key = str(params.get("network_isolation_key", ""))
        if "file://" in key or params.get("initiator") not in (None, "not an origin"):
            urls.append(params["url"])
    return urls


def load_in_browser(html: Path, work: Path) -> dict:
    """Screenshot, console messages, page requests and DOM of ``html`` opened from disk."""
    exe = chromium()
    work.mkdir(parents=True, exist_ok=True)
    shot, netlog = work / "screenshot.png", work / "netlog.json"
    url = html.resolve().as_uri()
    res = subprocess.run(
        [exe, *_flags(work / "profile"), f"--log-net-log={netlog}", f"--screenshot={shot}",
         "--window-size=1200,2400", url],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    dom = subprocess.run(
        [exe, *_flags(work / "profile-dom"), "--dump-dom", url],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    console = [ln for ln in (res.stderr + dom.stderr).splitlines() if ":CONSOLE" in ln]
    return {
        "rc": (res.returncode, dom.returncode), "screenshot": shot, "console": console,
        "requests": [u for u in page_requests(netlog) if not u.startswith(("file:", "data:"))],
        "dom": dom.stdout,
    }  # fmt: skip


@pytest.fixture(scope="module")
def smoke_report(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("smoke")
    results = base / "results"
    run_campaign(load_campaign(ROOT / "campaigns" / "smoke.toml"), out_dir=results)
    out = base / "reports" / "smoke" / "index.html"
    assert main(["report", str(results), "-o", str(out)]) == 0
    return results, out


@pytest.fixture(scope="module")
def failing_report(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("failing")
    spec = parse_campaign(tomllib.loads(FAILING_CAMPAIGN), text=FAILING_CAMPAIGN)
    results = base / "results"
    run_campaign(spec, out_dir=results)
    out = base / "index.html"
    assert main(["report", str(results), "-o", str(out)]) == 0
    return results, out


def test_browser_check_detects_console_errors_and_requests(tmp_path):
    """Negative control: the same check flags a page that logs and fetches."""
    bad = tmp_path / "bad.html"
    bad.write_text(
        '<!DOCTYPE html><html><body><p>x</p><script>console.error("boom")</script>'
        '<img src="http://example.invalid/x.png"></body></html>',
        encoding="utf-8",
    )
    seen = load_in_browser(bad, tmp_path / "chromium")
    assert any("boom" in line for line in seen["console"])
    assert "http://example.invalid/x.png" in seen["requests"]


def test_smoke_report_renders_in_chromium(smoke_report, tmp_path):
    results, html = smoke_report
    seen = load_in_browser(html, tmp_path / "chromium")
    assert seen["rc"] == (0, 0)
    assert seen["console"] == []
    assert seen["requests"] == []
    shot = seen["screenshot"]
    assert shot.is_file() and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert shot.stat().st_size > 20_000  # a rendered page, not a blank one
    doc = lxml.html.fromstring(seen["dom"])
    summary = json.loads((results / "summary.json").read_text())
    rows = doc.xpath('//table[@id="verdict-table"]//tr[@data-invariant]')
    assert {tr.get("data-invariant") for tr in rows} == set(summary["invariants"])
    assert len(doc.xpath("//img[starts-with(@src, 'data:image/svg+xml')]")) >= 5
    # Every enabled invariant's worst run is in the worst-runs section, and the page says so.
    worst = {s["violating_runs"][0]["run"] if s["violating_runs"] else s["worst_runs"][0]["run"]
             for s in summary["invariants"].values() if s["enabled"] and s["worst_runs"]}
    shown = {int(d.get("data-run")) for d in doc.xpath('//section[@id="drilldown"]/div[@data-run]')}
    assert shown == worst
    assert f"{len(worst)} distinct runs" in doc.get_element_by_id("drilldown-count").text_content()
    # Tolerances next to the margins; where and when the campaign ran.
    assert len(doc.xpath('//span[@data-field="tolerance"]')) == len(summary["invariants"])
    manifest = json.loads((results / "manifest.json").read_text())
    place = doc.get_element_by_id("run-place").text_content()
    assert manifest["started_utc"] in place and manifest["machine"]["host"] in place
    # One repeated margin (I7 is +1 on every smoke run) is a sentence, not a histogram.
    assert any(p.text_content().startswith("I7: all 4 runs: margin 1 ")
               for p in doc.xpath('//p[contains(@class, "degenerate")]'))
    keep = Path(os.environ.get("NCSVERIFY_SCREENSHOT_DIR", tmp_path))
    if keep != tmp_path:
        keep.mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, keep / "smoke-report.png")


def test_html_in_campaign_text_is_shown_as_text(failing_report, tmp_path):
    # The name is a folder-safe slug; the description and the file's text are free text.
    _, html = failing_report
    source = html.read_text(encoding="utf-8")
    assert EVIL not in source and "<img src=x" not in source
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in source
    seen = load_in_browser(html, tmp_path / "chromium")
    assert seen["console"] == [] and seen["requests"] == []
    doc = lxml.html.fromstring(seen["dom"])
    description = doc.get_element_by_id("campaign-description").text_content()
    assert EVIL in description and "<img src=x onerror=alert(2)>" in description
    assert EVIL in doc.get_element_by_id("campaign-text").text_content()
    # The only script element is the inert JSON block; no image came from the description.
    assert [s.get("type") for s in doc.xpath("//script")] == ["application/json"]
    assert all(img.get("src").startswith("data:image/svg+xml") for img in doc.xpath("//img"))


def test_failures_first_and_replay_reproduces_them(failing_report):
    results, html = failing_report
    doc = lxml.html.fromstring(html.read_text(encoding="utf-8"))
    summary = json.loads((results / "summary.json").read_text())
    assert summary["invariants"]["I9"]["violations"] == 2 and summary["verdict"] == "fail"
    first = doc.xpath('//table[@id="verdict-table"]//tr[@data-invariant]')[0]
    assert first.get("data-invariant") in summary["failed_gates"]
    shown = doc.xpath('//tr[contains(@class, "failing-run")][@data-invariant="I9"]')
    assert len(shown) == 2
    run = int(shown[0].get("data-run"))
    cmd = shown[0].xpath('.//code[@class="replay"]')[0].text_content()
    assert cmd == replay_command(str(results), run)
    margin = float(shown[0].get("data-margin"))
    assert margin < 0
    _, row, _ = replay(results, run)
    assert row["I9_pass"] is False
    assert np.float64(row["I9_margin"]) == margin


@pytest.mark.parametrize("which", ["smoke_report", "failing_report"])
def test_failures_are_diagnosed_where_they_appear(which, request, tmp_path):
    """Each violated invariant's failure block holds its diagnosis (sentences from the data, the
    violated quantity of its worst run against the bound, the certificate for I4); the worst-run
    headings name the invariants each run violates, checked against the results table."""
    from ncsverify.results import DESIGN_FILE, read_results

    results, html = request.getfixturevalue(which)
    seen = load_in_browser(html, tmp_path / "chromium")
    assert seen["rc"] == (0, 0) and seen["console"] == [] and seen["requests"] == []
    doc = lxml.html.fromstring(seen["dom"])
    summary = json.loads((results / "summary.json").read_text())
    table = read_results(results).set_index("run_index")
    kept = set(json.loads((results / "manifest.json").read_text())["kept_traces"])
    violated = [n for n, s in summary["invariants"].items() if s["enabled"] and s["violations"]]
    assert violated, "the fixture campaign should violate an invariant"
    shown = {d.get("data-invariant") for d in doc.xpath('//div[@class="diagnosis"]')}
    assert shown == set(violated)
    for name in violated:
        block = doc.get_element_by_id(f"diagnosis-{name}")
        facts = [li.text_content() for li in block.xpath('.//ul[@class="diagnosis-facts"]/li')]
        n = summary["invariants"][name]["violations"]
        assert any(f" of the {n} violating run" in f for f in facts), facts
        worst = summary["invariants"][name]["violating_runs"][0]["run"]
        figures = block.xpath(f'.//figure[@id="fig-violation-{name}-{worst}"]//img')
        notes = block.xpath('.//p[contains(@class, "trace-note")]')
        assert figures or notes
        if worst in kept and name != "I10":
            assert figures, f"{name}: the kept trace of run {worst} should be drawn"
            assert figures[0].get("src").startswith("data:image/svg+xml;base64,")
            # The trace records the signal and the margin per step: no note says one is missing.
            missing = [t for t in (p.text_content() for p in notes)
                       if "kept before" in t or "does not hold" in t or "holds neither" in t]
            assert not missing, missing
    if "I4" in violated:
        record = json.loads((results / DESIGN_FILE).read_text())
        rows = doc.get_element_by_id("diagnosis-I4").xpath(
            './/table[@class="certificate-near"]//tr[@data-piece]')
        assert [float(r.get("data-rho")) for r in rows] == [
            p["rho_v"] for p in record["designs"][0]["pieces"]]
    # The kept traces' per-step margins are the campaign's: their minimum over time is the
    # run's worst margin in the results table (a trace is re-simulated in another batch, and
    # results are bit-identical whatever the batching).
    for run in kept:
        frame = pd.read_parquet(results / "traces" / f"run_{run:06d}.parquet")
        for name in summary["invariants"]:
            col = f"margin_{name}"
            if col not in frame.columns or not frame[col].notna().any():
                continue
            assert frame[col].min() == table.loc[run, f"{name}_margin"], (run, name)
    for div in doc.xpath('//section[@id="drilldown"]/div[@data-run]'):
        run = int(div.get("data-run"))
        heading = div.xpath("h3")[0]
        flags = {n: table.loc[run, f"{n}_pass"] for n in summary["invariants"]
                 if f"{n}_pass" in table.columns}
        expected = [n for n, v in flags.items() if v is not pd.NA and v is not None and not v]
        got = heading.get("data-violated").split()
        assert sorted(got) == sorted(expected), heading.text_content()
        text = heading.text_content()
        assert ("violates " + ", ".join(got)) in text if got else "violates nothing" in text
