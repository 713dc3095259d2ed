"""No lost work and no orphans: a real ``--jobs 2`` campaign is interrupted (SIGTERM, SIGKILL to
the parent only), has a worker killed, or finds a truncated chunk; the workers never survive
their campaign and ``--resume`` always ends with the uninterrupted table."""

from __future__ import annotations

import dataclasses
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from _smoke import short_smoke_text

from ncsverify.campaign import load_campaign
from ncsverify.errors import ConfigError
from ncsverify.results import chunk_files, read_results
from ncsverify.runner import configure_process, process_settings, run_campaign, simulate_chunk

psutil = pytest.importorskip("psutil")

ROOT = Path(__file__).resolve().parents[2]
RUNS = 6
ENV = {**os.environ, "CI": "true"}


def _campaign(folder: Path) -> Path:
    """The smoke campaign with 0.6 s runs, one kept trace and a solve-time budget no machine
    misses (so the outcome never depends on timing)."""
    # worst_per_invariant = 0: only the one random kept trace
    text = short_smoke_text("reliability", runs=RUNS,
                            replace={"worst_per_invariant = 1": "worst_per_invariant = 0"})
    path = folder / "reliability.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """The campaign file and its uninterrupted table (simulated once for the module)."""
    folder = tmp_path_factory.mktemp("reliability")
    path = _campaign(folder)
    straight = run_campaign(load_campaign(path), out_dir=folder / "straight", progress=False)
    return path, straight.table


def _comparable(df: pd.DataFrame) -> pd.DataFrame:
    return df.reset_index(drop=True)  # every column: no measured time is recorded


def _command(path: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "ncsverify", "run", str(path), "--out", str(out),
            "--jobs", "2", "--chunk-runs", "1", "--no-report"]  # fmt: skip


def _start(cmd: list[str]) -> tuple[subprocess.Popen, list[int]]:
    """Start a campaign; return it and its two worker PIDs once its first chunk is written."""
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    out = Path(cmd[cmd.index("--out") + 1])
    deadline = time.monotonic() + 60
    workers: list[int] = []
    while time.monotonic() < deadline and proc.poll() is None:
        workers = [c.pid for c in psutil.Process(proc.pid).children()]
        if len(workers) >= 2 and chunk_files(out):
            break
        time.sleep(0.02)
    assert proc.poll() is None and len(workers) == 2, "the campaign ended before the test"
    return proc, workers


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _wait_gone(pids: list[int], timeout_s: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


def _resume(cmd: list[str]) -> subprocess.CompletedProcess:
    res = subprocess.run(
        [*cmd, "--resume"], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120
    )
    assert res.returncode in (0, 1, 3), res.stderr
    assert "Traceback" not in res.stderr
    return res


def test_sigterm_saves_the_chunks_in_flight_stops_the_workers_and_resume_completes(
    campaign, tmp_path
):
    path, straight = campaign
    out = tmp_path / "out"
    cmd = _command(path, out)
    proc, workers = _start(cmd)
    proc.send_signal(signal.SIGTERM)  # the parent only
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert _wait_gone(workers) == [], "workers survived their campaign"
    saved = len(read_results(out))
    assert 1 <= saved < RUNS
    (line,) = [ln for ln in stderr.splitlines() if "interrupted" in ln]
    assert f"{saved} of {RUNS} runs are saved in {out}" in line
    printed = shlex.split(line.split("complete the campaign with: ", 1)[1])
    assert printed[-1] == "--resume" and printed[3:] == [*cmd[3:], "--resume"]

    # The printed command, as printed (its interpreter is this one: "python" on PATH or the path).
    res = subprocess.run(
        [sys.executable, *printed[1:]], cwd=ROOT, env=ENV, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert res.returncode in (0, 1, 3) and "Traceback" not in res.stderr, res.stderr
    pd.testing.assert_frame_equal(_comparable(read_results(out)), _comparable(straight))


def test_sigkill_of_the_parent_takes_the_workers_with_it_and_resume_completes(campaign, tmp_path):
    path, straight = campaign
    out = tmp_path / "out"
    cmd = _command(path, out)
    proc, workers = _start(cmd)
    proc.send_signal(signal.SIGKILL)  # the parent only: nothing of ours runs in it any more
    proc.communicate(timeout=30)
    assert _wait_gone(workers) == [], "workers survived their campaign's process"
    assert len(read_results(out)) < RUNS
    _resume(cmd)
    pd.testing.assert_frame_equal(_comparable(read_results(out)), _comparable(straight))


def test_a_killed_worker_is_replaced_and_its_chunk_retried(campaign, tmp_path):
    path, straight = campaign
    out = tmp_path / "out"
    cmd = _command(path, out)
    proc, workers = _start(cmd)
    os.kill(workers[0], signal.SIGKILL)  # as the out-of-memory killer would
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode in (0, 1, 3), stderr
    assert "Traceback" not in stderr
    assert "was killed by SIGKILL" in stderr
    table = read_results(out)
    # Retried on a fresh worker: the same rows as without the kill (none recorded as errored).
    pd.testing.assert_frame_equal(_comparable(table), _comparable(straight))


def _work_killing_run_1(run_dicts, invariants):
    """The runner's worker function, except that a chunk holding run 1 kills its worker."""
    if any(d["index"] == 1 for d in run_dicts):
        os.kill(os.getpid(), signal.SIGKILL)
    return simulate_chunk(run_dicts, invariants)


@pytest.fixture
def forked_workers():
    """Workers forked from this process (``configure_process``), restored afterwards."""
    before = process_settings()
    configure_process(
        fork_workers=True, reuse_freed_memory=False, handle_signals=before.handle_signals
    )
    yield
    configure_process(**dataclasses.asdict(before))


def test_a_chunk_whose_worker_always_dies_becomes_error_rows(
    campaign, tmp_path, monkeypatch, forked_workers
):
    path, straight = campaign
    # run_campaign looks its worker function up in ncsverify.runner.backends when it runs, and
    # forked workers inherit the patched module attribute.
    monkeypatch.setattr("ncsverify.runner.backends.simulate_chunk", _work_killing_run_1)
    table = run_campaign(
        load_campaign(path), out_dir=tmp_path / "out", n_jobs=2, chunk_runs=1, progress=False
    ).table
    assert len(table) == RUNS
    lost = table.set_index("run_index").loc[1]
    assert lost["outcome"] == "error" and "killed by SIGKILL" in lost["error"]
    assert "retried once" in lost["error"]
    others = table[table["run_index"] != 1]
    expected = straight[straight["run_index"] != 1]
    pd.testing.assert_frame_equal(_comparable(others), _comparable(expected))


def test_a_truncated_chunk_is_reported_then_quarantined_and_resimulated(campaign, tmp_path):
    path, straight = campaign
    out = tmp_path / "out"
    spec = load_campaign(path)
    run_campaign(spec, out_dir=out, chunk_runs=2, progress=False)
    victim = chunk_files(out)[1]
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    stale = out / "chunks" / ".chunk-000009.parquet.dead.tmp"
    stale.write_bytes(b"PAR1 partial")

    with pytest.raises(ConfigError, match=f"{victim.name}.*--resume"):
        read_results(out)
    for args in (
        ["report", str(out), "-o", str(tmp_path / "r.html")],
        ["replay", str(out), "--run", "0", "--out", str(tmp_path / "replay")],
        ["run", str(path), "--out", str(out)],
    ):
        res = subprocess.run(
            [sys.executable, "-m", "ncsverify", *args], cwd=ROOT, env=ENV, capture_output=True,
            text=True,
        )  # fmt: skip
        assert res.returncode == 2, (args, res.stderr)
        assert victim.name in res.stderr and "--resume" in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not (tmp_path / "r.html").exists() and not (tmp_path / "replay").exists()

    outcome = run_campaign(spec, out_dir=out, chunk_runs=2, resume=True, progress=False)
    moved = out / "quarantine" / victim.name
    assert moved.read_bytes() == data[: len(data) // 2]  # moved aside, never deleted
    assert not stale.exists()
    assert outcome.summary["complete"] is True
    pd.testing.assert_frame_equal(_comparable(outcome.table), _comparable(straight))


def test_the_chunks_folder_reads_as_one_dataset_and_files_are_shared(campaign, tmp_path, capsys):
    pyarrow_dataset = pytest.importorskip("pyarrow.dataset")
    path, _ = campaign
    # One run raises (no equilibrium), so some chunks have error text and others none: the
    # column must have one type in all of them.
    text = path.read_text()
    start, end = text.index("[reference]"), text.index("[controller]")
    step = '{{ kind = "step", name = "{}", start = 10.0, end = {}, at_s = 0.1, duration_s = 0.6 }}'
    options = ",\n".join([step.format("ok", 15.0), step.format("no-equilibrium", 3.0)])
    text = f'{text[:start]}[reference]\nkind = "choice"\noptions = [\n{options},\n]\n\n{text[end:]}'

    mixed = tmp_path / "mixed.toml"
    mixed.write_text(text)
    out = tmp_path / "out"
    old = os.umask(0o022)
    try:
        table = run_campaign(load_campaign(mixed), out_dir=out, chunk_runs=1).table
    finally:
        os.umask(old)
    # stderr is no terminal here: progress comes as log lines, then what is being written.
    log = capsys.readouterr().err
    assert f"progress: {RUNS}/{RUNS} runs (100 %)" in log and "runs/s" in log
    assert "re-simulating the" in log and "writing" in log and "summary.json" in log
    assert 0 < (table["outcome"] == "error").sum() < len(table)
    whole = pd.read_parquet(out / "chunks")
    assert sorted(whole["run_index"]) == list(range(RUNS))
    assert pyarrow_dataset.dataset(out / "chunks").to_table().num_rows == RUNS
    files = [*chunk_files(out), out / "manifest.json", out / "summary.json"]
    files += list((out / "traces").glob("*.parquet"))
    modes = {f.name: oct(f.stat().st_mode & 0o777) for f in files}
    assert set(modes.values()) == {"0o644"}, modes
