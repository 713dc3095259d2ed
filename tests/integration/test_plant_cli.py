"""`python -m ncsverify plant --gear N` end to end (subprocess)."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "ncsverify", "plant", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.parametrize("gear", [1, 2])
def test_plant_summary_prints_modes_shuffle_and_steady_states(gear):
    proc = _run("--gear", str(gear))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    for mode in ("mode 1 open", "mode 2 closing", "mode 3 closed", "mode 4 locked"):
        assert mode in out
    for piece in ("closed+", "closed-", "locked+", "locked-", "stuck", "breakaway", "moving"):
        assert piece in out
    shuffle = re.search(r"shuffle mode: ([0-9.]+) Hz", out)
    assert shuffle, out
    assert float(shuffle.group(1)) == pytest.approx({1: 2.6, 2: 3.5}[gear], rel=0.15)
    assert re.search(r"^  10 km/h: ", out, re.M) and re.search(r"^  30 km/h: mode 3", out, re.M)
    if gear == 1:
        assert re.search(r"^  10 km/h: mode 3 .*u_ss = [0-9.]+ Nm", out, re.M)
    else:  # 10 km/h in 2nd gear is 729 rpm, below the closing speed: stated, not hidden
        assert "10 km/h: no moving equilibrium in gear 2" in out


@pytest.mark.parametrize("gear", ["0", "9"])
def test_bad_gear_exits_2_naming_gear(gear):
    proc = _run("--gear", gear)
    assert proc.returncode == 2
    assert "gear" in proc.stderr and "Traceback" not in proc.stderr
