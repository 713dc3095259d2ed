"""The example user project (examples/dc_motor): its campaign runs from this clone and makes a
report in the motor's own terms, its own tests pass, and its entry point names its plant."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
PROJECT = ROOT / "examples" / "dc_motor"


def _env(*paths: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([*map(str, paths), env.get("PYTHONPATH", "")])
    return env


def _ncsverify(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ncsverify", *args], capture_output=True,
                          text=True, cwd=ROOT, env=env, timeout=600)  # fmt: skip


def test_the_example_campaign_runs_and_reports_in_the_motors_terms(tmp_path):
    out = tmp_path / "dc-motor"
    proc = _ncsverify("run", str(PROJECT / "campaign.toml"), "--runs", "2", "--out", str(out),
                      env=_env(PROJECT))  # fmt: skip
    assert proc.returncode in (0, 1, 3), proc.stderr  # a verdict, not an error
    summary = json.loads((out / "summary.json").read_text())
    own = summary["invariants"]["overshoot"]  # the project's invariant, gated like I1..I10
    assert own["gated"] and own["role"] == "requirement" and own["checked"] == 2
    html = (out / "index.html").read_text()
    assert "rad/s" in html and "km/h" not in html  # the run panels speak the motor's terms
    replay = _ncsverify("replay", str(out), "--run", "0", "--plot", str(tmp_path / "r.svg"),
                        "--out", str(tmp_path / "replay"), env=_env(PROJECT))  # fmt: skip
    assert replay.returncode == 0, replay.stdout + replay.stderr
    svg = (tmp_path / "r.svg").read_text()
    assert "speed (rad/s)" in svg and "voltage (V)" in svg and "km/h" not in svg


def test_the_example_projects_own_tests_pass():
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(PROJECT / "tests")],
        capture_output=True, text=True, cwd=PROJECT, env=_env(PROJECT), timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _fake_install(site: Path, target: str) -> None:
    """What ``pip install examples/dc_motor`` leaves for importlib.metadata: a dist-info with
    the project's entry points (here pointing at ``target``)."""
    info = site / "ncsverify_dc_motor-0.1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ncsverify-dc-motor\n"
                                   "Version: 0.1.0\n")  # fmt: skip
    (info / "entry_points.txt").write_text(f"[ncsverify.plants]\ndc-motor = {target}\n")


@pytest.mark.parametrize(
    ("target", "code", "words"),
    [
        ("dcmotor.plant:motor", 0, ""),
        ("dcmotor.plant:nothing", 2, "plant.kind = 'dc-motor': loading entry point"),
    ],
)
def test_the_entry_point_names_the_plant(tmp_path, target, code, words):
    _fake_install(tmp_path / "site", target)
    text = (PROJECT / "campaign.toml").read_text()
    campaign = tmp_path / "campaign.toml"
    campaign.write_text(text.replace('kind = "dcmotor.plant:motor"', 'kind = "dc-motor"'))
    proc = _ncsverify("validate", str(campaign), env=_env(tmp_path / "site", PROJECT))
    assert proc.returncode == code, proc.stderr
    assert words in proc.stderr and "Traceback" not in proc.stderr
