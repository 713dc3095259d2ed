"""The command line's small contract: --version, help text with defaults and the registries'
choices, units from the invariant registry in every printout, `simulate --controller baseline`,
`report DIR` writing DIR/index.html, and the run's provenance in the manifest and on the page."""

from __future__ import annotations

import argparse
import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import lxml.html
import pytest
from _smoke import short_smoke_text

from ncsverify import __version__
from ncsverify.cli import build_parser, main
from ncsverify.invariants import INVARIANTS, margin_text, shown_unit
from ncsverify.plant.drivetrain import DRIVETRAIN_SIGNALS

ROOT = Path(__file__).resolve().parents[2]


def _campaign_text() -> str:
    text = short_smoke_text("cli-ux", runs=2, duration_s=0.3)
    # I8 fails by construction (METHOD.md §8): as a hard gate it gives JUnit a failure to print.
    return text + "[invariants]\nI8 = { gate = true, hard = true }\n"


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """`run` through the CLI (with JUnit), its stdout, and the results folder."""
    folder = tmp_path_factory.mktemp("cli-ux")
    path = folder / "campaign.toml"
    path.write_text(_campaign_text())
    results, junit = folder / "results", folder / "junit.xml"
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["run", str(path), "--out", str(results), "--junit", str(junit),
                     "--no-report"])  # fmt: skip
    return code, out.getvalue(), results, junit


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"ncsverify {__version__}"


def _subparsers():
    parser = build_parser()
    (action,) = [a for a in parser._actions if a.dest == "command"]
    return parser, action.choices


def test_help_is_plain_text_with_defaults_and_registry_choices():
    from ncsverify.runner import BACKENDS
    from ncsverify.sim.controller_node import CONTROLLERS
    from ncsverify.sim.engine import FIDELITIES
    from ncsverify.sim.references import NAMED_PROFILES

    parser, subs = _subparsers()
    for text in [parser.format_help(), *(p.format_help() for p in subs.values())]:
        assert "``" not in text and ":func:" not in text and ":data:" not in text
    for name, sub in subs.items():
        help_text = " ".join(sub.format_help().split())
        for action in sub._actions:
            default = action.default
            shown = not (default is None or default is False or default == []
                         or default == argparse.SUPPRESS)  # fmt: skip
            if action.option_strings and action.help and shown and "default" not in action.help:
                assert f"(default: {default})" in help_text, (name, action.dest)
    choices = {(n, a.dest): tuple(a.choices) for n, p in subs.items() for a in p._actions
               if a.choices is not None}  # fmt: skip
    assert choices[("run", "backend")] == BACKENDS
    assert choices[("simulate", "controller")] == CONTROLLERS.names
    assert choices[("simulate", "fidelity")] == FIDELITIES.names
    assert choices[("simulate", "scenario")] == tuple(NAMED_PROFILES)


def test_an_enumerated_flag_refuses_a_value_outside_its_choices(capsys):
    assert main(["simulate", "--controller", "pid"]) == 2
    err = capsys.readouterr().err
    assert "--controller" in err and "'mpc', 'baseline'" in err and len(err.splitlines()) == 1


def test_simulate_the_baseline_controller(capsys):
    assert main(["simulate", "--controller", "baseline", "--scenario", "acceleration"]) == 0
    out = capsys.readouterr().out
    lines = {ln.split(":")[0].strip(): ln for ln in out.splitlines() if ln.startswith("  I")}
    assert set(lines) >= set(INVARIANTS)
    # The baseline has no λ*: the invariants about it are not checked, not passed.
    assert "not checked" in lines["I5"] and "not checked" in lines["I6"]
    assert "margin n/a" in lines["I5"] and "final λ* n/a" in out
    for name in set(INVARIANTS) - {"I5", "I6"}:
        assert shown_unit(name, DRIVETRAIN_SIGNALS) in lines[name]


def test_run_prints_margins_in_the_registrys_units(ran):
    code, out, results, junit = ran
    summary = json.loads((results / "summary.json").read_text())
    assert code == summary["exit_code"]
    for name, inv in summary["invariants"].items():
        if inv["decision"] in ("disabled", "not-applicable") or not inv["worst_runs"]:
            continue
        want = margin_text(name, inv["worst_runs"][0]["margin"],
                           unit=shown_unit(name, DRIVETRAIN_SIGNALS))
        assert f"  {name} ({inv['role']}): " in out and f"worst margin {want}," in out
    assert "rad/s" in out and " ms," in out and "λ units" not in out
    # JUnit: every failure's margins carry their unit too.
    failures = list(ET.parse(junit).getroot().iter("failure"))
    assert len(failures) == len(summary["failed_gates"]) > 0
    for failure in failures:
        name = failure.get("message").split(":")[0]
        unit = re.escape(shown_unit(name, DRIVETRAIN_SIGNALS))
        for line in failure.text.splitlines():
            assert re.search(rf"margin \S+ {unit} at", line)


def test_report_dir_without_o_writes_into_dir_with_the_provenance(ran, capsys, monkeypatch,
                                                                   tmp_path):  # fmt: skip
    _, _, results, _ = ran
    monkeypatch.chdir(tmp_path)  # a "reports/" folder here would be the old default
    assert main(["report", str(results)]) == 0
    assert capsys.readouterr().out.strip() == f"report written to {results / 'index.html'}"
    assert not (tmp_path / "reports").exists()
    manifest = json.loads((results / "manifest.json").read_text())
    stamp = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ$")
    assert stamp.match(manifest["started_utc"]) and stamp.match(manifest["finished_utc"])
    assert manifest["started_utc"] <= manifest["finished_utc"]
    machine = manifest["machine"]
    assert machine["host"] and machine["cores"] >= 1 and "cpu" in machine
    assert {"commit", "dirty"} <= set(manifest["git"])
    doc = lxml.html.fromstring((results / "index.html").read_text(encoding="utf-8"))
    place = doc.get_element_by_id("run-place").text_content()
    assert manifest["started_utc"] in place and manifest["finished_utc"] in place
    assert machine["host"] in place and f"{machine['cores']} cores" in place
    prov = doc.get_element_by_id("prov-machine").text_content()
    assert machine["host"] in prov and str(machine["cpu"] or "CPU not recorded") in prov
    git = doc.get_element_by_id("prov-git").text_content()
    assert (manifest["git"]["commit"] or "unknown") in git
    assert ("uncommitted" in git) == bool(manifest["git"]["dirty"])
