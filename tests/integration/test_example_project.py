"""The example user project (examples/dc_motor): its campaign runs from this clone and makes a
report in the motor's own terms, its own tests pass, and its entry point names its plant."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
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
    # The margins of the input and state bounds are in the motor's units: V, and A (the
    # current is its one bounded state), in summary.json, the terminal and the report.
    units = {name: summary["invariants"][name]["unit"] for name in ("I1", "I2", "I3", "I9")}
    assert units == {"I1": "V", "I2": "A", "I3": "V", "I9": "ms"}
    assert re.search(r"I2 \(guarantee\): .*worst margin \S+ A,", proc.stdout)
    html = (out / "index.html").read_text()
    assert "rad/s" in html and "km/h" not in html  # the run panels speak the motor's terms
    text = re.sub(r"data:image/[^\"]+", "", html)  # base64 may spell anything
    assert "Nm" not in text and "state units" not in text
    for name, unit in units.items():
        assert f'data-invariant="{name}"' in html
        assert re.search(rf'data-invariant="{name}".*?data-unit="{re.escape(unit)}"', html, re.S)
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


def _fake_install(site: Path, **targets: str) -> None:
    """What ``pip install examples/dc_motor`` leaves for importlib.metadata: a dist-info with
    the project's entry points (its pyproject.toml's, or the ``targets`` given by group)."""
    groups = {"plants": "dc-motor = dcmotor.plant:motor",
              "controllers": "dc-motor-pi = dcmotor.control:pi",
              "delays": "can-link = dcmotor.network:CanLink",
              "invariants": "dc-motor-overshoot = dcmotor.invariants:overshoot"}  # fmt: skip
    groups.update(targets)
    pyproject = (PROJECT / "pyproject.toml").read_text()
    for line in groups.values():  # the fake declares what the project's package declares
        assert line.split(" = ")[0] in pyproject
    info = site / "ncsverify_dc_motor-0.1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ncsverify-dc-motor\n"
                                   "Version: 0.1.0\n")  # fmt: skip
    (info / "entry_points.txt").write_text(
        "".join(f"[ncsverify.{group}]\n{line}\n" for group, line in groups.items())
    )


def _installed_campaign(tmp_path: Path) -> Path:
    """The example campaign naming everything of the project's by its entry point."""
    text = (PROJECT / "campaign.toml").read_text()
    for ref, name in (("dcmotor.plant:motor", "dc-motor"), ("dcmotor.control:pi", "dc-motor-pi"),
                      ("dcmotor.network:CanLink", "can-link"),
                      ("dcmotor.invariants:overshoot", "dc-motor-overshoot")):  # fmt: skip
        assert f'"{ref}"' in text
        text = text.replace(f'"{ref}"', f'"{name}"')
    campaign = tmp_path / "campaign.toml"
    campaign.write_text(text)
    return campaign


def test_the_installed_projects_entry_points_run_its_campaign(tmp_path):
    _fake_install(tmp_path / "site")
    out = tmp_path / "out"
    proc = _ncsverify("run", str(_installed_campaign(tmp_path)), "--runs", "2", "--out", str(out),
                      env=_env(tmp_path / "site", PROJECT))  # fmt: skip
    assert proc.returncode in (0, 1, 3), proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["invariants"]["overshoot"]["checked"] == 2
    specs = pd.read_parquet(out / "chunks")["run_spec_json"].map(json.loads)
    assert {s["controller"]["kind"] for s in specs} == {"mpc", "dc-motor-pi"}
    assert {s["network"]["sensor_to_controller"]["kind"] for s in specs} == {"can-link"}


@pytest.mark.parametrize(
    ("group", "target", "words"),
    [
        ("plants", "dc-motor = dcmotor.plant:nothing",
         "plant.kind = 'dc-motor': loading entry point"),
        ("delays", "can-link = dcmotor.network:nothing",
         "network.sensor_to_controller.kind = 'can-link': loading entry point"),
        ("invariants", "dc-motor-overshoot = dcmotor.nothing:overshoot",
         "invariants.overshoot.check = 'dc-motor-overshoot': loading entry point"),
        ("controllers", "dc-motor-pi = dcmotor.control:nothing",
         "controller.kind.values[1] = 'dc-motor-pi': loading entry point"),
    ],
)
def test_a_broken_entry_point_is_exit_2_naming_the_key(tmp_path, group, target, words):
    _fake_install(tmp_path / "site", **{group: target})
    proc = _ncsverify("validate", str(_installed_campaign(tmp_path)),
                      env=_env(tmp_path / "site", PROJECT))  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert words in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
