"""The campaign runner: backend/worker independence, resume after a kill, error rows, replay."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _smoke import short_smoke_text

from ncsverify._kernels import kernels
from ncsverify.campaign import RunSpec, load_campaign
from ncsverify.invariants import INVARIANTS
from ncsverify.results import DESIGN_FILE, chunk_files, read_results
from ncsverify.runner import controller_design, design_key, replay, run_campaign

ROOT = Path(__file__).resolve().parents[2]


def _campaign(tmp_path: Path, *, runs: int, extra: str = "", name: str = "runner-test") -> Path:
    """The smoke campaign, shorter and with more runs."""
    text = short_smoke_text(name, runs=runs) + extra
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _comparable(df: pd.DataFrame) -> pd.DataFrame:
    return df.reset_index(drop=True)  # every column: no wall time is recorded


def _verdict(summary: dict) -> dict:
    """The summary without what is measured in wall time (reported beside the verdict)."""
    return {k: v for k, v in summary.items() if k not in ("latency", "results_dir")}


def test_same_table_verdict_and_traces_for_workers_dask_and_a_loaded_machine(tmp_path):
    spec = load_campaign(_campaign(tmp_path, runs=6))
    one = run_campaign(spec, out_dir=tmp_path / "one", n_jobs=1, chunk_runs=2)
    two = run_campaign(spec, out_dir=tmp_path / "two", n_jobs=2, chunk_runs=3)
    # A CPU-bound process beside the campaign: only measured times may change, and none is
    # recorded in the table.
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        loaded = run_campaign(spec, out_dir=tmp_path / "loaded", n_jobs=1, chunk_runs=6)
    finally:
        burner.kill()
        burner.wait()
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster:
        dask = run_campaign(
            spec, out_dir=tmp_path / "dask", backend="dask", scheduler=cluster.scheduler_address,
            chunk_runs=4,
        )  # fmt: skip
    assert len(one.table) == 6 and list(one.table["run_index"]) == list(range(6))
    assert (one.table["outcome"] != "error").all(), one.table["error"].dropna().tolist()
    for other in (two, loaded, dask):
        pd.testing.assert_frame_equal(_comparable(one.table), _comparable(other.table))
        assert _verdict(other.summary) == _verdict(one.summary)
    # Kept traces are re-simulated on the workers: the same files, whoever wrote them.
    names = sorted(p.name for p in (tmp_path / "one" / "traces").glob("*.parquet"))
    assert names and not list((tmp_path / "one" / "traces").glob("*.tmp"))
    for folder in ("two", "loaded", "dask"):
        assert sorted(p.name for p in (tmp_path / folder / "traces").glob("*.parquet")) == names
        for name in names:
            pd.testing.assert_frame_equal(
                pd.read_parquet(tmp_path / "one" / "traces" / name),
                pd.read_parquet(tmp_path / folder / "traces" / name),
            )


def test_same_table_on_the_numba_and_the_numpy_kernels(tmp_path):
    """NCSVERIFY_KERNELS changes speed only: every deterministic column (margins, outcomes, the
    solver's work measure) is the same bits, end to end, on the smoke campaign's four runs."""
    spec = load_campaign(_campaign(tmp_path, runs=4))
    tables = {}
    for choice in ("numba", "numpy"):
        with kernels(choice):
            tables[choice] = run_campaign(
                spec, out_dir=tmp_path / choice, n_jobs=2 if choice == "numpy" else 1,
                chunk_runs=2,
            ).table  # fmt: skip
    numba, numpy_ = tables["numba"], tables["numpy"]
    assert (numba["outcome"] != "error").all(), numba["error"].dropna().tolist()
    assert (numba["solver_work_max"] > 0).all()
    assert (numba["solver_work_total"] >= numba["solver_work_max"]).all()
    pd.testing.assert_frame_equal(_comparable(numba), _comparable(numpy_))


def test_a_bad_kernel_switch_is_refused_before_any_run(tmp_path, monkeypatch):
    from ncsverify import _kernels
    from ncsverify.errors import EnvironmentProblem

    monkeypatch.setattr(_kernels, "_CHOICE", None)
    monkeypatch.setenv("NCSVERIFY_KERNELS", "gpu")
    spec = load_campaign(_campaign(tmp_path, runs=2))
    with pytest.raises(EnvironmentProblem, match="NCSVERIFY_KERNELS must be one of"):
        run_campaign(spec, out_dir=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_spawned_pool_gives_the_same_table(tmp_path, monkeypatch):
    # The pool where fork is unavailable (macOS, Windows), exercised here on Linux too.
    monkeypatch.setattr("ncsverify._pool._use_fork", lambda: False)
    spec = load_campaign(_campaign(tmp_path, runs=4))
    one = run_campaign(spec, out_dir=tmp_path / "one", n_jobs=1, chunk_runs=2).table
    two = run_campaign(spec, out_dir=tmp_path / "spawned", n_jobs=2, chunk_runs=1).table
    pd.testing.assert_frame_equal(_comparable(one), _comparable(two))
    # The design record (built on the parent) is the same, and it is the simulated design's.
    record = (tmp_path / "one" / DESIGN_FILE).read_text()
    assert (tmp_path / "spawned" / DESIGN_FILE).read_text() == record
    (design,) = json.loads(record)["designs"]
    run = RunSpec.from_dict(json.loads(one["run_spec_json"].iloc[0]))
    live = controller_design(run)
    assert design["runs"] == list(range(4)) and design["key"] == design_key(run)
    assert [p["rho_v"] for p in design["pieces"]] == list(live.rho_v_pieces)
    assert [p["name"] for p in design["pieces"]] == [p.name for p in live.model.pieces]


def test_kill_then_resume_equals_uninterrupted(tmp_path):
    path = _campaign(tmp_path, runs=10)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "ncsverify", "run", str(path), "--out", str(out),
           "--chunk-runs", "1", "--no-report"]  # fmt: skip
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    with subprocess.Popen(cmd, cwd=ROOT, **quiet) as proc:
        deadline = time.monotonic() + 120
        while len(chunk_files(out)) < 3 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, "the campaign finished before it could be interrupted"
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    survived = {p.name: pd.read_parquet(p) for p in chunk_files(out)}
    assert 3 <= len(survived) < 10

    resumed = subprocess.run([*cmd, "--resume"], cwd=ROOT, capture_output=True, text=True)
    assert resumed.returncode in (0, 1, 3), resumed.stderr
    for name, frame in survived.items():  # no finished chunk was lost or rewritten
        pd.testing.assert_frame_equal(pd.read_parquet(out / "chunks" / name), frame)
    straight = run_campaign(load_campaign(path), out_dir=tmp_path / "straight").table
    pd.testing.assert_frame_equal(_comparable(read_results(out)), _comparable(straight))


def test_existing_results_are_never_overwritten(tmp_path, monkeypatch):
    # The code that made the results, as the manifest records it and as it is now.
    state = {"commit": "0" * 40, "dirty": False}
    for module in ("ncsverify.runner.campaign", "ncsverify.results"):
        monkeypatch.setattr(f"{module}.git_state", lambda *args, **kwargs: dict(state))
    spec = load_campaign(_campaign(tmp_path, runs=2))
    first = run_campaign(spec, out_dir=tmp_path / "out", chunk_runs=1)
    chunks = {p.name: p.read_bytes() for p in chunk_files(tmp_path / "out")}
    # Complete results of the same campaign by the same code: reused, nothing simulated.
    again = run_campaign(spec, out_dir=tmp_path / "out")
    assert again.reused and again.exit_code == first.exit_code
    pd.testing.assert_frame_equal(again.table, first.table)
    assert {p.name: p.read_bytes() for p in chunk_files(tmp_path / "out")} == chunks
    # Other code (uncommitted changes), or an incomplete folder: refused.
    state["dirty"] = True
    with pytest.raises(Exception, match=r"resume=True"):
        run_campaign(spec, out_dir=tmp_path / "out")
    state["dirty"] = False
    chunk_files(tmp_path / "out")[0].unlink()
    with pytest.raises(Exception, match=r"resume=True"):
        run_campaign(spec, out_dir=tmp_path / "out")


def test_a_run_that_raises_is_an_error_row_and_the_campaign_goes_on(tmp_path):
    # A step to 3 km/h validates (it is a well-formed profile) but has no steady state in 1st
    # gear (the engine would turn below the clutch's closing speed): those runs raise inside the
    # simulation; the others must still be simulated and checked.
    path = _campaign(tmp_path, runs=6)
    text = path.read_text()
    start = text.index("[reference]")
    end = text.index("[controller]")
    text = (
        text[:start]
        + """[reference]
kind = "choice"
options = [
  { kind = "step", name = "ok", start = 10.0, end = 15.0, at_s = 0.1, duration_s = 0.6 },
  { kind = "step", name = "no-equilibrium", start = 10.0, end = 3.0, at_s = 0.1, duration_s = 0.6 },
]

"""
        + text[end:]
    )
    path.write_text(text)
    table = run_campaign(load_campaign(path), out_dir=tmp_path / "out").table
    errors = table[table["outcome"] == "error"]
    assert len(table) == 6
    assert 0 < len(errors) < 6, table[["run_index", "reference", "outcome"]]
    assert errors["error"].str.contains("Traceback").all()
    assert errors["error"].str.contains("no moving equilibrium").all()
    assert (table.loc[table["outcome"] != "error", "error"].isna()).all()


def test_replay_reproduces_the_stored_row(tmp_path):
    spec = load_campaign(_campaign(tmp_path, runs=3))
    table = run_campaign(spec, out_dir=tmp_path / "out").table
    for index in (0, 2):
        _, row, frame = replay(tmp_path / "out", index)
        stored = table.set_index("run_index").loc[index]
        for name in INVARIANTS:  # NaN: not checked (I6 here: no segment as long as its window)
            new, old = row[f"{name}_margin"], stored[f"{name}_margin"]
            assert new == old or (np.isnan(new) and np.isnan(old)), name
        assert row["outcome"] == stored["outcome"]
        assert len(frame) == round(0.6 / 0.005)


def test_run_cli_exit_codes(tmp_path):
    good = _campaign(tmp_path, runs=1)
    bad = tmp_path / "bad.toml"
    bad.write_text(good.read_text().replace("runs = 1", "runs = 1\nrunz = 3"))
    env = {**os.environ, "CI": "true"}
    res = subprocess.run(
        [sys.executable, "-m", "ncsverify", "run", str(bad), "--out", str(tmp_path / "b")],
        cwd=ROOT, capture_output=True, text=True, env=env,
    )  # fmt: skip
    assert res.returncode == 2 and "runz" in res.stderr
    junit = tmp_path / "junit.xml"
    res = subprocess.run(
        [sys.executable, "-m", "ncsverify", "run", str(good), "--out", str(tmp_path / "g"),
         "--junit", str(junit), "--no-report"],
        cwd=ROOT, capture_output=True, text=True, env=env,
    )  # fmt: skip
    summary = pd.read_json(tmp_path / "g" / "summary.json", typ="series")
    assert res.returncode == summary["exit_code"] and res.returncode in (0, 1, 3), res.stderr
    assert junit.exists() and "verdict" in res.stdout


def test_resume_refuses_another_campaigns_folder(tmp_path):
    path = _campaign(tmp_path, runs=2)
    run_campaign(load_campaign(path), out_dir=tmp_path / "out")
    other = tmp_path / "other.toml"
    text = path.read_text()
    other.write_text(text.replace("design_tau_max_s = 0.017", "design_tau_max_s = 0.01"))
    with pytest.raises(Exception, match="another campaign"):
        run_campaign(load_campaign(other), out_dir=tmp_path / "out", resume=True)
    # --runs changes a space-filling design: also another campaign.
    with pytest.raises(Exception, match="another campaign"):
        run_campaign(load_campaign(path), out_dir=tmp_path / "out", resume=True, runs=3)


def test_a_missing_chunk_is_recomputed_never_overwriting_and_gaps_fail_the_verdict(tmp_path):
    spec = load_campaign(_campaign(tmp_path, runs=3))
    out = tmp_path / "out"
    run_campaign(spec, out_dir=out, chunk_runs=1)
    files = chunk_files(out)
    assert len(files) == 3
    kept = {p.name: pd.read_parquet(p) for p in files[1:]}
    files[0].unlink()
    from ncsverify.ci_report import campaign_summary

    gap = campaign_summary(read_results(out), spec, results_dir=out)
    assert not gap["complete"] and gap["verdict"] in ("error", "fail")  # never pass or unsure
    outcome = run_campaign(spec, out_dir=out, chunk_runs=1, resume=True)
    for name, frame in kept.items():  # the surviving chunks are untouched
        pd.testing.assert_frame_equal(pd.read_parquet(out / "chunks" / name), frame)
    assert sorted(outcome.table["run_index"]) == [0, 1, 2]
    assert outcome.summary["complete"] is True
