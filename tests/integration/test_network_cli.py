"""``python -m ncsverify can-bound``: table, chains, bit-rate override, exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ncsverify.cli import main
from ncsverify.network import load_toml, response_time_analysis

ROOT = Path(__file__).parents[2]
EXAMPLE = ROOT / "ncsverify" / "network" / "data" / "drivetrain_bus.toml"
DBC = ROOT / "tests" / "data" / "network_drivetrain.dbc"


def test_toml_bus_prints_table_and_chain_tau_max(capsys):
    assert main(["can-bound", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    analysis = response_time_analysis(load_toml(EXAMPLE))
    wheel = next(line for line in out.splitlines() if line.startswith("wheel_speed "))
    assert f"{analysis.wcrt_s('wheel_speed') * 1e3:.3f}" in wheel
    assert "0x0d0" in wheel and "5.000" in wheel and "0.270" in wheel
    tau = analysis.wcrt_s("wheel_speed") + 2e-3 + analysis.wcrt_s("torque_request")
    assert "chain wheel_speed_loop:" in out and f"tau_max = {tau * 1e3:.3f} ms" in out


def test_dbc_bitrate_from_file_and_override(capsys):
    assert main(["can-bound", str(DBC)]) == 0
    assert "500000 bit/s" in capsys.readouterr().out
    argv = ["can-bound", str(DBC), "--bitrate", "250000", "--chain", "WheelSpeed,TorqueRequest"]
    assert main([*argv, "--controller-time-ms", "1"]) == 0
    out = capsys.readouterr().out
    assert "250000 bit/s" in out
    assert "0.540" in out  # 135 bits at 250 kbit/s
    assert "chain WheelSpeed->TorqueRequest" in out


def test_unschedulable_bus_exits_1(tmp_path, capsys):
    path = tmp_path / "slow.toml"
    path.write_text(EXAMPLE.read_text().replace("bitrate_bps = 500_000", "bitrate_bps = 125_000"))
    assert main(["can-bound", str(path)]) == 1
    assert "UNSCHEDULABLE" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (
            "[bus]\nbitrate_bps = 5e5\n[[messages]]\nname='a'\nid=1\nperiod_ms=5\nbytes=12\n",
            "line 7: messages[0] ('a').n_bytes must be <= 8",
        ),
        ("[[messages]]\nname='a'\nid=1\nperiod_ms=5\nbytes=8\n", "pass --bitrate"),
        ("[bus\n", "TOML syntax error"),
    ],
)
def test_bad_input_exits_2_naming_the_field(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["can-bound", str(path)]) == 2
    err = capsys.readouterr().err
    assert "ncsverify can-bound: error:" in err and needle in err


def test_module_entry_point_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "ncsverify", "can-bound", str(EXAMPLE)],
        capture_output=True,
        text=True,
        check=False,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    assert "tau_max" in proc.stdout
