"""``python -m ncsverify estimate``, as a user runs it, on a small DC-servo campaign: the
estimate against crude Monte Carlo of the same runs, the written runs replay exactly, the page,
the refusal exit code and one-line errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from ncsverify.results import read_results

ROOT = Path(__file__).resolve().parents[2]

# Actuator delays up to 10.2 ms against a design bound of 9 ms (a = 2 samples): a control older
# than 2 samples (I9 violated) needs a delay above 10 ms, 2 % of the messages.
SERVO = """
name = "servo-estimate"
seed = 11
runs = 10

[plant]
kind = "dc-servo"

[network]
design_tau_max_s = 0.009
sensor_to_controller = { kind = "uniform", tau_max_s = 0.009 }
controller_to_actuator = { kind = "uniform", tau_max_s = %(tau)s }

[reference]
kind = "step"
name = "s"
start = 0.0
end = 1.0
at_s = 0.05
duration_s = %(duration)s

[controller]
kind = "mpc"
solver = "exact"

[simulation]
fidelity = "sampled"
Ts_s = 0.005
"""


def _campaign(tmp_path: Path, *, tau: float = 0.0102, duration: float = 0.25) -> Path:
    path = tmp_path / "servo.toml"
    path.write_text(SERVO % {"tau": tau, "duration": duration}, encoding="utf-8")
    return path


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ncsverify", *args], cwd=ROOT, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip


def test_subset_estimate_of_a_frequent_violation_is_its_monte_carlo_fraction_and_replays(
    tmp_path: Path,
) -> None:
    out = tmp_path / "est"
    res = _cli("estimate", str(_campaign(tmp_path)), "--invariant", "I9", "--method", "subset",
               "--budget", "400", "--per-stage", "200", "--out", str(out))  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "estimate.json").read_text())
    table = read_results(out)
    evaluations = pd.read_parquet(out / "evaluations.parquet")
    # Level 0 already fails in more than p0 of the runs: the estimate is the plain fraction of
    # the 200 simulated runs, which the results table holds.
    assert summary["evaluations"] == len(table) == len(evaluations) == 200
    fraction = float((table["I9_margin"] < 0).mean())
    assert summary["probability"] == pytest.approx(fraction)
    assert list(evaluations["failed"]) == list(table.sort_values("run_index")["I9_margin"] < 0)
    assert "p̂ =" in (out / "estimate.html").read_text(encoding="utf-8")
    run = summary["most_likely_failure"]
    assert f"replay {out} --run {run}" in res.stdout
    # The most likely failing run is the failing one nearest the nominal point, and is kept.
    failing = evaluations[evaluations["failed"]]
    assert run == int(failing.loc[failing["z_norm"].idxmin(), "run_index"])
    kept = pd.read_parquet(out / "traces" / f"run_{run:06d}.parquet")
    assert len(kept) > 0
    replay = _cli("replay", str(out), "--run", str(run), "--out", str(tmp_path / "replay"))
    assert replay.returncode == 0, replay.stdout + replay.stderr
    assert "DIFFERS" not in replay.stdout and "replayed fail" in replay.stdout


def test_cross_entropy_refuses_with_exit_3_when_the_failure_region_is_never_reached(
    tmp_path: Path,
) -> None:
    # Delays within the design: I9 holds on every run (its margin is ≥ 0 whatever the delays).
    out = tmp_path / "est"
    res = _cli("estimate", str(_campaign(tmp_path, tau=0.009)), "--invariant", "I9",
               "--budget", "200", "--per-stage", "50", "--out", str(out))  # fmt: skip
    assert res.returncode == 3, res.stderr
    assert "no estimate" in res.stdout
    summary = json.loads((out / "estimate.json").read_text())
    assert summary["probability"] is None and summary["refused"]
    assert "No estimate" in (out / "estimate.html").read_text(encoding="utf-8")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--invariant", "I99"], "--invariant must be one of"),
        (["--invariant", "I3", "--budget", "5"], "--budget must be >= 20"),
        (["--invariant", "I3", "--method", "splitting"], "--method"),
        (["--invariant", "I3", "--budget", "100", "--per-stage", "80"], "twice --per-stage"),
    ],
)
def test_bad_flags_are_one_line_errors_with_exit_2(
    tmp_path: Path, args: list[str], message: str
) -> None:
    res = _cli("estimate", str(_campaign(tmp_path)), *args, "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    assert message in res.stderr and len(res.stderr.strip().splitlines()) <= 2
    assert "Traceback" not in res.stderr


def test_an_existing_results_folder_is_not_overwritten(tmp_path: Path) -> None:
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    res = _cli("estimate", str(_campaign(tmp_path)), "--invariant", "I3", "--out", str(out))
    assert res.returncode == 2 and "not empty" in res.stderr
    assert (out / "keep.txt").read_text() == "x"
