"""The latency pass in parts: the plan's draws, the batched recording split by run, and the
campaign's workers recording what this process would, against the one-run-at-a-time oracle."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _smoke import short_smoke_text

from ncsverify.campaign import RunSpec, load_campaign
from ncsverify.control.base import ControllerState, StepInput
from ncsverify.results import read_results
from ncsverify.runner import design_for_key, design_key, run_campaign, simulate_group
from ncsverify.runner.latency import LATENCY_FILE, latency_plan, record_runs
from ncsverify.sim.latency import RecordingController

ROOT = Path(__file__).resolve().parents[2]
EXTRA = ("[invariants]\nI7_latency = { worst_runs = 2, random_runs = 2, worst_steps = 3, "
         "random_steps = 4, repeats = 2 }\n")  # fmt: skip


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("latency")
    path = tmp / "latency.toml"
    path.write_text(short_smoke_text("latency", runs=6) + EXTRA)
    spec = load_campaign(path)
    one = run_campaign(spec, out_dir=tmp / "one")
    return spec, one, tmp


def _oracle(spec, table):
    """The pass as one loop here: each chosen run re-simulated alone, its steps drawn from the
    same generator right after it (the order the plan must reproduce)."""
    lat = spec.latency
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(3,)))
    ranked = table.sort_values(["solver_work_max", "run_index"], ascending=[False, True])
    chosen = [int(i) for i in ranked["run_index"].head(lat.worst_runs)]
    rest = np.setdiff1d(table["run_index"].to_numpy(), chosen)
    chosen += [int(i) for i in rng.choice(rest, min(lat.random_runs, len(rest)), replace=False)]
    specs = table.set_index("run_index")["run_spec_json"]
    out = []
    for index in chosen:
        run = RunSpec.from_dict(json.loads(specs.loc[index]))
        recorder = RecordingController(design_for_key(design_key(run)).controller)
        trace, _, _ = simulate_group([run], controller=recorder)
        work = trace.solver_work[0]
        order = np.lexsort((np.arange(len(work)), -work))
        steps = [(int(k), int(work[k]), "largest work") for k in order[: lat.worst_steps]]
        others = np.setdiff1d(np.arange(len(work)), [k for k, _, _ in steps])
        picked = np.sort(rng.choice(others, min(lat.random_steps, len(others)), replace=False))
        steps += [(int(k), int(work[k]), "random") for k in picked]
        out.append((index, steps, {k: recorder.calls[k] for k, _, _ in steps}))
    return out


def _same(a, b) -> bool:
    """Equal fields, arrays bit for bit (dtype, shape, values, NaN where NaN)."""
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not (x.dtype == y.dtype and x.shape == y.shape
                    and x.tobytes() == np.ascontiguousarray(y).tobytes()):  # fmt: skip
                return False
        elif x != y:
            return False
    return True


def test_the_draws_made_before_recording_are_the_ones_made_after():
    # rng.choice(others, n, replace=False) == others[rng.choice(len(others), n, replace=False)],
    # with the same state after, for every size the plan can meet (0 others included).
    for n_others in (0, 1, 2, 5, 37, 1995):
        for n in sorted({0, min(1, n_others), min(5, n_others), n_others}):
            a = np.random.default_rng(7)
            b = np.random.default_rng(7)
            others = np.arange(3, 3 + 2 * n_others, 2)
            assert np.array_equal(a.choice(others, n, replace=False),
                                  others[b.choice(n_others, n, replace=False)])  # fmt: skip
            assert a.integers(1 << 62) == b.integers(1 << 62)


def test_batched_recording_equals_each_run_alone(campaign):
    spec, one, _ = campaign
    plan = latency_plan(spec, one.table)
    assert plan is not None and len(plan) == 4
    recorded = record_runs(plan)
    oracle = _oracle(spec, one.table)
    assert [r.index for r in recorded] == [index for index, _, _ in oracle]
    for rec, (index, steps, calls) in zip(recorded, oracle, strict=True):
        assert list(rec.steps) == steps, index
        assert sorted(rec.calls) == sorted(calls)
        for k, (state, inputs) in calls.items():
            got_state, got_inputs = rec.calls[k]
            assert type(got_state) is ControllerState and type(got_inputs) is StepInput
            assert _same(got_state, state) and _same(got_inputs, inputs), (index, k)
            assert got_inputs.x_hat.shape[0] == 1
    # What a worker sends back is the same record.
    again = pickle.loads(pickle.dumps(recorded))
    assert all(list(a.steps) == list(b.steps) for a, b in zip(again, recorded, strict=True))


def test_campaign_on_workers_times_the_steps_the_oracle_chooses(campaign):
    spec, one, tmp = campaign
    two = run_campaign(spec, out_dir=tmp / "two", n_jobs=2)
    chosen = [(index, k, work, why) for index, steps, _ in _oracle(spec, one.table)
              for k, work, why in steps]  # fmt: skip
    for outcome in (one, two):
        lat = json.loads((outcome.results_dir / LATENCY_FILE).read_text())
        assert [(m["run"], m["step"], m["work"], m["chosen"]) for m in lat["steps"]] == chosen
        assert all(m["repeats"] == 2 and 0 < m["min_s"] <= m["median_s"] for m in lat["steps"])
    # Everything else written after the runs is the same whichever process made it.
    for name in ("design.json", "delay_features.parquet"):
        assert (one.results_dir / name).read_bytes() == (two.results_dir / name).read_bytes()
    assert sorted(p.name for p in (two.results_dir / "traces").iterdir()) == sorted(
        p.name for p in (one.results_dir / "traces").iterdir()
    )
    assert read_results(two.results_dir).equals(read_results(one.results_dir))


def test_no_plan_when_disabled_or_no_run_is_ok(campaign):
    spec, one, _ = campaign
    off = dataclasses.replace(spec, latency=dataclasses.replace(spec.latency, enabled=False))
    assert latency_plan(off, one.table) is None
    errored = one.table.assign(outcome="error")
    assert latency_plan(spec, errored) is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forked workers: Linux")
def test_the_cli_with_forked_warm_workers_writes_the_same_files(campaign):
    # The CLI forks its workers after simulating the first run here (warm_before_fork) and
    # does everything after the runs on them: the same table, traces and records.
    _, one, tmp = campaign
    out = tmp / "cli"
    env = {**os.environ, "CI": "true", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-m", "ncsverify", "run", str(tmp / "latency.toml"), "--jobs", "2",
         "--out", str(out), "--no-report"], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert proc.returncode in (0, 1, 3), proc.stderr
    assert read_results(out).equals(read_results(one.results_dir))
    for name in ("design.json", "delay_features.parquet"):
        assert (out / name).read_bytes() == (one.results_dir / name).read_bytes()
    for trace in (one.results_dir / "traces").iterdir():
        assert (out / "traces" / trace.name).read_bytes() == trace.read_bytes()
    keys = ("run", "step", "work", "chosen")
    chosen = [[tuple(m[k] for k in keys) for m in json.loads((d / LATENCY_FILE).read_text())
               ["steps"]] for d in (out, one.results_dir)]  # fmt: skip
    assert chosen[0] == chosen[1] and len(chosen[0]) == 4 * 7
    manifest = json.loads((out / "manifest.json").read_text())
    assert {"after_runs_s", "latency_timing_s"} <= set(manifest["timings_s"])
