"""``python -m ncsverify simulate``: one closed loop of a named scenario, as a user runs it.

The tracking requirements of both scenarios are asserted in test_sim_scenarios.py; here the
command itself: it runs the paper's setting (1st gear, uniform delays up to τmax = 17 ms =
3.4 Ts on both channels) without error, prints the summary of the run it wrote, and the ``--csv``
trace is that run: one row per sample of the profile, the scenario's reference, delays inside
τmax, and the loop's indices recomputed from the recorded delays (docs/method.md §4).
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ncsverify.invariants import INVARIANTS
from ncsverify.plant import drivetrain
from ncsverify.sim.references import named_profile

ROOT = Path(__file__).resolve().parents[2]
TS = 0.005  # the command's sampling period (paper)
TAU_MAX = 0.017


def _simulate(tmp_path: Path, *args: str, plot: bool = False):
    csv = tmp_path / "trace.csv"
    cmd = [sys.executable, "-m", "ncsverify", "simulate", *args, "--csv", str(csv)]
    if plot:
        cmd += ["--plot", str(tmp_path / "panels.png")]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    return res, csv


def _newest(tau: np.ndarray) -> np.ndarray:
    """Newest message j with j Ts + τ_j ≤ k Ts at each k (−1: none), by brute force over (k, j)."""
    K = len(tau)
    j = np.arange(K)
    arrived = np.isfinite(tau)[None, :] & (
        j[None, :] * TS + np.where(np.isfinite(tau), tau, 0)[None, :] <= j[:, None] * TS + 1e-9 * TS
    )
    return np.where(arrived.any(axis=1), np.where(arrived, j[None, :], -1).max(axis=1), -1)


def _check_trace(frame: pd.DataFrame, scenario: str, stdout: str) -> None:
    profile = named_profile(scenario)
    K = round(profile.duration_s / TS)
    assert len(frame) == K
    np.testing.assert_allclose(frame["t_s"], np.arange(K) * TS, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(frame["reference"], profile.sample(TS, K))
    for channel in ("tau_sc_s", "tau_ca_s"):
        tau = frame[channel].to_numpy()
        assert np.all((tau >= 0) & (tau <= TAU_MAX)), channel
        assert np.ptp(tau) > 0.5 * TAU_MAX, f"{channel}: not uniform over [0, τmax]"
    meas = _newest(frame["tau_sc_s"].to_numpy())
    ctrl = _newest(frame["tau_ca_s"].to_numpy())
    np.testing.assert_array_equal(frame["meas_index"], meas)
    np.testing.assert_array_equal(frame["ctrl_index"], ctrl)
    np.testing.assert_array_equal(frame["a"], np.arange(K) - ctrl)
    # The input the plant saw is the computed control of the newest control message.
    u = frame["u"].to_numpy()
    p = drivetrain(gear=1).params
    assert np.all((u >= p.te_min_nm - 1e-9) & (u <= p.te_max_nm + 1e-9))
    np.testing.assert_array_equal(frame["u_applied"][ctrl >= 0], u[ctrl[ctrl >= 0]])
    # The printed summary describes this trace.
    final = float(re.search(r"final speed (-?[\d.]+) km/h", stdout).group(1))
    assert final == pytest.approx(frame["output"].iloc[-1], abs=0.006)
    assert all(f"{name}: margin" in stdout for name in INVARIANTS)


def test_simulate_acceleration_with_paper_delays(tmp_path):
    has_plot = importlib.util.find_spec("ncsverify.report.figures") is not None
    res, csv = _simulate(
        tmp_path, "--scenario", "acceleration", "--delay", "uniform", "--tau-max-ms", "17",
        "--seed", "1", plot=has_plot,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("acceleration: final speed")
    _check_trace(pd.read_csv(csv), "acceleration", res.stdout)
    if has_plot:
        png = tmp_path / "panels.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"plot: {png}" in res.stdout


@pytest.mark.slow
def test_simulate_tip_in_out_on_arrival(tmp_path):
    res, csv = _simulate(
        tmp_path, "--scenario", "tip-in-out", "--delay", "uniform", "--tau-max-ms", "17",
        "--seed", "2", "--fidelity", "on-arrival",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    _check_trace(pd.read_csv(csv), "tip-in-out", res.stdout)
    # The 10 km/h segment (1 s to 6 s) is out of reach at 0 ≤ u: reported with the time needed.
    pattern = r"segment at 1 s \(reference 10\) lasts 5 s but needs ([\d.]+) s"
    needed = re.search(pattern, res.stdout)
    assert needed is not None and 5.0 < float(needed.group(1)) < 30.0


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--delay", "gaussian"], "--delay"),
        (["--scenario", "launch"], "launch"),
        (["--fidelity", "exact"], "fidelity"),
    ],
)
def test_simulate_bad_option_is_a_usage_error(tmp_path, capsys, args, field):
    """Rejected before anything is simulated: exit 2, the field named, no trace written."""
    from ncsverify.cli import main

    csv = tmp_path / "trace.csv"
    assert main(["simulate", *args, "--csv", str(csv)]) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err
    assert not csv.exists()
