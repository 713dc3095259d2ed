"""Two campaigns never write one results folder: while a live process holds the folder, a second
run_campaign (or ``ncsverify run``) on it is refused with one line naming it (exit 2); once the
holder ends, even by SIGKILL, the folder is free again (the hold goes with the process)."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest
from _smoke import short_smoke_text

from ncsverify.campaign import load_campaign
from ncsverify.cli import main
from ncsverify.errors import ConfigError
from ncsverify.runner import hold_results_folder, run_campaign

pytest.importorskip("fcntl")

#: Holds the folder given as argv[1] the way a running campaign does, until killed.
HOLDER = """
import sys, time
from pathlib import Path
from ncsverify.runner import hold_results_folder
with hold_results_folder(Path(sys.argv[1])):
    print("holding", flush=True)
    time.sleep(600)
"""


@pytest.fixture
def campaign(tmp_path) -> Path:
    path = tmp_path / "lock.toml"
    path.write_text(short_smoke_text("lock", runs=2, duration_s=0.3))
    return path


def test_a_folder_held_by_a_live_process_is_refused_and_free_once_it_is_killed(
    campaign, tmp_path, capsys
):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "holding"
        spec = load_campaign(campaign)
        with pytest.raises(ConfigError, match=f"^out_dir='{out}' is in use by another campaign"):
            run_campaign(spec, out_dir=out, progress=False)
        code = main(["run", str(campaign), "--out", str(out), "--no-report"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert err[0].startswith(f"ncsverify run: error: --out {out} is in use"), err
        assert list(out.iterdir()) == []  # nothing was written by the refused campaigns
    finally:
        holder.send_signal(signal.SIGKILL)  # no clean-up: the hold must go with the process
        holder.wait(30)
        holder.stdout.close()
    outcome = run_campaign(load_campaign(campaign), out_dir=out, progress=False)
    assert len(outcome.table) == 2


def test_a_released_hold_frees_the_folder_in_the_same_process(campaign, tmp_path):
    out = tmp_path / "out"
    with hold_results_folder(out):
        with pytest.raises(ConfigError, match="is in use"), hold_results_folder(out):
            pass
    assert len(run_campaign(load_campaign(campaign), out_dir=out, progress=False).table) == 2
