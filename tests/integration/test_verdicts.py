"""Verdicts that are evidence: one run is not a pass, errors are not evidence, a controller is not
gated on what cannot apply to it, and a sequential campaign is the prefix of a fixed-size one."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
from _smoke import short_smoke_text

from ncsverify.campaign import load_campaign
from ncsverify.results import DESIGN_FILE, chunk_files, read_results
from ncsverify.runner import run_campaign

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "CI": "true"}


def _campaign(tmp_path: Path, name: str, *, runs: int = 2, extra: str = "", **replace) -> Path:
    """The smoke campaign, 0.6 s long, with ``replace`` applied to its text."""
    path = tmp_path / f"{name}.toml"
    path.write_text(short_smoke_text(name, runs=runs, replace=replace) + extra)
    return path


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ncsverify", *args], cwd=ROOT, capture_output=True, text=True,
        env=ENV,
    )  # fmt: skip


def test_one_run_is_inconclusive_not_a_pass(tmp_path):
    path = _campaign(tmp_path, "one-run", runs=1)
    junit = tmp_path / "junit.xml"
    res = _cli("run", str(path), "--out", str(tmp_path / "out"), "--junit", str(junit),
               "--no-report")  # fmt: skip
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    # I6 has no settled segment in 0.6 s (not checked), I8 does not gate; every other gate has
    # one clean run, far from the 299 that bound p below 0.01.
    assert summary["verdict"] == "inconclusive" and res.returncode == 3, res.stdout + res.stderr
    assert "INCONCLUSIVE" in res.stdout and "298 more clean runs would decide it" in res.stdout
    assert "PASS" not in res.stdout.replace("PASS when", "")
    assert "I3" in summary["inconclusive_gates"]
    assert "inconclusive" in junit.read_text()


def test_errored_runs_are_counted_and_named(tmp_path):
    # A step down to 3 km/h has no steady state in first gear: every such run raises.
    path = _campaign(tmp_path, "all-errored", runs=2, **{"end = 15.0": "end = 3.0"})
    res = _cli("run", str(path), "--out", str(tmp_path / "out"), "--no-report")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert res.returncode == 4 and summary["verdict"] == "error", res.stdout
    assert summary["runs_errored"] == 2 and summary["failed_gates"] == []
    assert "2 runs raised an error" in res.stdout and "no moving equilibrium" in res.stdout
    assert "FAIL" not in res.stdout.replace("FAIL when", "").replace("FAIL wrong", "")


def test_half_errored_runs_are_reported_and_cannot_pass(tmp_path):
    reference = """[reference]
kind = "choice"
options = [
  { kind = "step", name = "ok", start = 10.0, end = 15.0, at_s = 0.1, duration_s = 0.6 },
  { kind = "step", name = "no-equilibrium", start = 10.0, end = 3.0, at_s = 0.1, duration_s = 0.6 },
]
"""
    text = _campaign(tmp_path, "half", runs=6).read_text()
    start, end = text.index("[reference]"), text.index("[controller]")
    path = tmp_path / "half.toml"
    path.write_text(text[:start] + reference + "\n" + text[end:]
                    + "\n[invariants]\nI3 = { target_p = 0.9 }\n")  # fmt: skip
    outcome = run_campaign(load_campaign(path), out_dir=tmp_path / "out")
    s = outcome.summary
    assert 0 < s.runs_errored < 6
    assert "no moving equilibrium" in s.error_messages[0].message
    assert s.verdict in ("error", "fail")  # never pass with errored runs that could matter
    assert s.invariants["I1"].decision == "errored"  # hard: an error could hide a violation


def test_a_baseline_campaign_is_not_gated_on_the_clf_relaxation(tmp_path):
    path = _campaign(tmp_path, "baseline", runs=2,
                     **{'kind = "mpc"\nsolver = "exact"': 'kind = "baseline"'})  # fmt: skip
    summary = run_campaign(load_campaign(path), out_dir=tmp_path / "out").summary
    assert summary.invariants["I5"].decision == "not-applicable"
    assert summary.not_applicable == ("I5", "I6")  # λ* and its ramp (18)
    assert "I5" not in summary.inconclusive_gates + summary.failed_gates


SEQUENTIAL = """
[statistics]
stopping = "sequential"
batch_runs = 3

[invariants]
I1 = { gate = false }
I2 = { gate = false }
I4 = { gate = false }
I5 = { gate = false }
I6 = { gate = false }
I6_tracking = { gate = false }
I7 = { gate = false }
I9 = { gate = false }
I3 = { target_p = 0.6 }
"""


def _without_hash(table: pd.DataFrame) -> pd.DataFrame:
    """The campaign hash differs between a sequential campaign and its fixed-size prefix (their
    statistics settings differ); everything else about the runs must be identical."""
    out = table.copy()
    specs = [json.loads(text) for text in out["run_spec_json"]]
    out["run_spec_json"] = [json.dumps({**s, "campaign_hash": ""}, sort_keys=True) for s in specs]
    return out.reset_index(drop=True)


def test_sequential_stopping_is_the_prefix_of_a_fixed_campaign_and_resumes(tmp_path):
    design = {'kind = "latin-hypercube"': 'kind = "monte-carlo"'}
    path = _campaign(tmp_path, "sequential", runs=30, extra=SEQUENTIAL, **design)
    spec = load_campaign(path)
    seq = run_campaign(spec, out_dir=tmp_path / "seq", chunk_runs=2)
    s = seq.summary.invariants["I3"]
    # p0 = 0.6 against p1 = 0.15 (indifference 4): each clean run multiplies the ratio by
    # 0.85/0.4, so 4 clean runs pass it (log 20 / log 2.125 = 3.97); batches of 3 stop at 6.
    assert s.decision == "pass" and s.decided_at == 4 and s.procedure == "sprt"
    assert seq.summary.runs_done == 6 and seq.summary.runs_planned == 6
    assert seq.summary.verdict == "pass" and seq.summary.complete

    fixed_text = path.read_text().replace('stopping = "sequential"', 'stopping = "fixed"')
    fixed_path = tmp_path / "fixed.toml"
    fixed_path.write_text(fixed_text.replace("runs = 30", "runs = 6"))
    fixed = run_campaign(load_campaign(fixed_path), out_dir=tmp_path / "fixed", chunk_runs=4)
    pd.testing.assert_frame_equal(_without_hash(seq.table), _without_hash(fixed.table))

    # Interrupted after the first batch: --resume continues to the same table.
    partial = tmp_path / "partial"
    shutil.copytree(tmp_path / "seq", partial)
    for chunk in chunk_files(partial):
        if pd.read_parquet(chunk)["run_index"].max() >= 3:
            chunk.unlink()
    (partial / DESIGN_FILE).unlink()
    resumed = run_campaign(spec, out_dir=partial, resume=True, chunk_runs=1)
    pd.testing.assert_frame_equal(resumed.table, seq.table)
    # The design record is written again, equal to the uninterrupted one.
    assert (partial / DESIGN_FILE).read_text() == (tmp_path / "seq" / DESIGN_FILE).read_text()
    assert resumed.summary.invariants["I3"].decided_at == 4


def test_until_decided_flag_and_cap(tmp_path):
    design = {'kind = "latin-hypercube"': 'kind = "monte-carlo"'}
    path = _campaign(tmp_path, "cap", runs=30, extra=SEQUENTIAL.replace(
        'stopping = "sequential"\n', "").replace("0.6", "0.05"), **design)  # fmt: skip
    # target 0.05, alternative 0.0125: 78 clean runs would pass it; the cap of 5 stops first.
    res = _cli("run", str(path), "--out", str(tmp_path / "out"), "--until-decided",
               "--max-runs", "5", "--no-report")  # fmt: skip
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert res.returncode == 3, res.stdout + res.stderr
    assert summary["stopping"] == "sequential" and summary["runs_done"] == 5
    assert len(read_results(tmp_path / "out")) == 5
    bad = _cli("run", str(path), "--out", str(tmp_path / "x"), "--max-runs", "5")
    assert bad.returncode == 2 and "--until-decided" in bad.stderr


def test_runs_whose_assumptions_failed_are_excluded_from_the_guarantees(tmp_path):
    # Bursty loss on the controller -> actuator channel: the actuator holds old controls, the age
    # check (I9) fails on those runs, and I3/I4 are judged on the others only.
    loss = ('controller_to_actuator = { kind = "gilbert_elliott_loss", p_gb = 0.2, p_bg = 0.3, '
            'inner = { kind = "uniform", tau_max_s = 0.017 } }')  # fmt: skip
    path = _campaign(tmp_path, "lossy", runs=6, **{
        'controller_to_actuator = { kind = "uniform", tau_max_s = 0.017 }': loss})  # fmt: skip
    outcome = run_campaign(load_campaign(path), out_dir=tmp_path / "out")
    table, summary = outcome.table, outcome.summary
    age_failed = table["I9_pass"].astype("boolean") == False  # noqa: E712
    assert age_failed.any(), "the loss process should break the age bound in some run"
    for name in ("I3", "I4"):
        s = summary.invariants[name]
        flags = table[f"{name}_pass"].astype("boolean")
        inside = flags[~age_failed.fillna(False)]
        assert s.checked == int(inside.notna().sum())
        assert s.violations == int((inside == False).sum())  # noqa: E712
        assert s.excluded == int((age_failed.fillna(False) & flags.notna()).sum()) > 0
        assert s.depends_on == ("I9",) and s.role == "guarantee"
    assert summary.invariants["I9"].decision == "not-gated"  # reported, not gated
    assert "excluded because an assumption (I9) failed" in summary.invariants["I3"].reading


def test_latency_is_measured_apart_on_deterministically_chosen_steps(tmp_path):
    tiny = "[invariants]\nI7_latency = { budget_s = 1e-9, gate = true, repeats = 3 }\n"
    path = _campaign(tmp_path, "latency", runs=3, extra=tiny)
    spec = load_campaign(path)
    first = run_campaign(spec, out_dir=tmp_path / "a")
    second = run_campaign(spec, out_dir=tmp_path / "b", n_jobs=2)
    lat = first.summary.latency
    # The steps come from deterministic data only: the same ones in both executions.
    chosen = [(m["run"], m["step"], m["work"], m["chosen"]) for m in lat["steps"]]
    assert chosen == [(m["run"], m["step"], m["work"], m["chosen"])
                      for m in second.summary.latency["steps"]]  # fmt: skip
    # The run with the largest work comes first, with its largest-work step.
    table = first.table
    top = table.sort_values(["solver_work_max", "run_index"], ascending=[False, True]).iloc[0]
    assert (chosen[0][0], chosen[0][1]) == (top["run_index"], top["solver_work_max_step"])
    assert chosen[0][2] == top["solver_work_max"] and chosen[0][3] == "largest work"
    assert all(m["repeats"] == 3 and 0 < m["min_s"] <= m["median_s"] for m in lat["steps"])
    assert lat["machine"]["cores"] and lat["gate"]
    # No machine solves a step in a nanosecond: the opt-in gate fails the campaign...
    assert lat["decision"] == "fail" and first.summary.verdict == "fail"
    assert "I7_latency" in first.summary.failed_gates
    # ... while the evidence about the runs is untouched by it.
    assert first.summary.invariants == second.summary.invariants
