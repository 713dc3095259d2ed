"""The example nightly GitHub Actions workflow: its YAML parses and its commands are our CLI's."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from ncsverify.campaign import load_campaign
from ncsverify.cli import build_parser

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
WORKFLOW = ROOT / ".github" / "workflows" / "nightly.yml"


@pytest.fixture(scope="module")
def steps() -> list[dict]:
    doc = yaml.safe_load(WORKFLOW.read_text(encoding="utf-8"))
    # YAML 1.1 reads the bare key `on` as True.
    triggers = doc.get("on", doc.get(True))
    assert "schedule" in triggers and "workflow_dispatch" in triggers
    (job,) = doc["jobs"].values()
    return job["steps"]


def _ncsverify_commands(steps: list[dict], sub: str) -> list[list[str]]:
    """Arguments after ``python -m ncsverify`` of every such command line with subcommand sub."""
    out = []
    for step in steps:
        for line in step.get("run", "").splitlines():
            words = shlex.split(line.strip()) if "ncsverify" in line else []
            if words[:3] == ["python", "-m", "ncsverify"] and words[3:4] == [sub]:
                out.append(words[3:])
    return out


def _uses(steps: list[dict], action: str) -> list[dict]:
    return [s for s in steps if s.get("uses", "").split("@")[0] == action]


def test_sets_up_python_311_and_installs_the_package(steps):
    (setup,) = _uses(steps, "actions/setup-python")
    assert str(setup["with"]["python-version"]) == "3.11"
    assert any("pip install -e '.[dev]'" in s.get("run", "") for s in steps)


def test_runs_the_nightly_campaign_with_our_cli_and_keeps_its_exit_code(steps):
    (args,) = _ncsverify_commands(steps, "run")
    parsed = build_parser().parse_args(args)  # exits (fails the test) on an unknown option
    assert parsed.file == "campaigns/nightly.toml" and parsed.jobs == 2
    assert parsed.out == "reports/nightly" and parsed.junit == "reports/nightly/junit.xml"
    assert load_campaign(ROOT / parsed.file).name == "nightly"
    (run_step,) = [s for s in steps if "ncsverify run" in s.get("run", "")]
    assert "set +e" in run_step["run"] and "$GITHUB_OUTPUT" in run_step["run"]
    # Every later step runs whatever the campaign's verdict, and the last one re-raises it.
    later = steps[steps.index(run_step) + 1 :]
    assert all(s.get("if") == "always()" for s in later)
    assert f"steps.{run_step['id']}.outputs.exit_code" in later[-1]["run"]


def test_uploads_the_report_folder_and_publishes_the_junit_file(steps):
    run_args = build_parser().parse_args(_ncsverify_commands(steps, "run")[0])
    (upload,) = _uses(steps, "actions/upload-artifact")
    assert upload["with"]["path"] == run_args.out
    (junit,) = _uses(steps, "mikepenz/action-junit-report")
    assert junit["with"]["report_paths"] == run_args.junit


def test_compares_with_last_nights_artifact(steps):
    (upload,) = _uses(steps, "actions/upload-artifact")
    (download,) = _uses(steps, "dawidd6/action-download-artifact")
    assert download["with"]["name"] == upload["with"]["name"]
    assert download["with"]["workflow"] == WORKFLOW.name
    (args,) = _ncsverify_commands(steps, "report")
    parsed = build_parser().parse_args(args)
    old, new = parsed.compare
    assert old == download["with"]["path"] and new == upload["with"]["path"]
    assert parsed.output is not None


@pytest.mark.parametrize("sub", ["run", "report"])
def test_the_subcommands_exist_in_the_installed_cli(sub):
    proc = subprocess.run(
        [sys.executable, "-m", "ncsverify", sub, "--help"], cwd=ROOT, capture_output=True,
        text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert {"run": "--junit", "report": "--compare"}[sub] in proc.stdout
