"""Determinism of the batched loop: a run's trace does not depend on the batch it is simulated in.

Runs come from the smoke campaign (per-run k_s perturbation, both fidelities, paper delays) with
more runs and a shorter profile. Each fidelity's runs are simulated through the runner's own
group path (``ncsverify.runner.simulate_group``: seeds -> delays, per-run plants as a
``PlantBatch`` or a single plant) all together, split in two, and one by one; every recorded array
must be bit-identical (``np.array_equal``), except the measured solve times.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ncsverify.campaign import expand, parse_campaign
from ncsverify.invariants import INVARIANTS
from ncsverify.plant.batch import PlantBatch
from ncsverify.runner import batch_key, simulate_group, simulate_runs

ROOT = Path(__file__).resolve().parents[2]
N_RUNS = 8


def _runs_by_fidelity():
    mapping = tomllib.loads((ROOT / "campaigns" / "smoke.toml").read_text())
    mapping["runs"] = N_RUNS
    mapping["reference"].update(at_s=0.05, duration_s=0.25)
    groups: dict[tuple, list] = {}
    for run in expand(parse_campaign(mapping, source="smoke (determinism test)")):
        groups.setdefault(batch_key(run), []).append(run)
    return {key[1]: runs for key, runs in groups.items()}


GROUPS = _runs_by_fidelity()


def _assert_same(whole, part, rows: list[int]) -> None:
    assert whole.arrays.keys() == part.arrays.keys()
    for name, value in whole.arrays.items():  # no wall time is recorded: every array
        assert np.array_equal(value[rows], part.arrays[name], equal_nan=True), (
            f"{name} differs for runs {rows} simulated apart"
        )
    assert whole.wu == part.wu and whole.Ts_s == part.Ts_s and whole.fidelity == part.fidelity


def test_the_smoke_runs_cover_both_fidelities_and_per_run_plants():
    assert set(GROUPS) == {"sampled", "on-arrival"}
    assert all(len(runs) >= 3 for runs in GROUPS.values())


# This caught Propagator._flow taking its cached scipy-expm maps whenever every run of a call
# shared one duration (always so for a batch of one) and expm_batch otherwise: on-arrival runs
# (per-run segment remainders) then depended on their batch in the last bits (~4e-14 relative).
@pytest.mark.parametrize("fidelity", ["sampled", "on-arrival"])
def test_trace_is_bit_identical_whatever_the_batch(fidelity):
    runs = GROUPS[fidelity]
    whole, _, plants = simulate_group(runs)
    # Per-run parameters really differ, so the group path used a PlantBatch.
    k_s = [p.params.k_s for p in plants]
    assert len(set(k_s)) == len(runs)
    assert isinstance(PlantBatch(plants), PlantBatch)
    n = len(runs)
    # The delays differ between runs (each run has its own seed stream).
    assert not np.array_equal(whole.tau_ca_s[0], whole.tau_ca_s[1])
    for split in ([list(range(2)), list(range(2, n))], [[r] for r in range(n)]):
        for rows in split:
            part, _, _ = simulate_group([runs[r] for r in rows])
            _assert_same(whole, part, rows)
    # Reordering the batch does not change any run either.
    order = list(reversed(range(n)))
    rev, _, _ = simulate_group([runs[r] for r in order])
    for pos, r in enumerate(order):
        _assert_same(whole, rev.select([pos]), [r])


def test_on_arrival_batches_agree_to_rounding():
    """Independently of the bit-level check: batching never changes indices, pieces, statuses."""
    runs = GROUPS["on-arrival"]
    whole, _, _ = simulate_group(runs)
    for r in (0, len(runs) - 1):
        alone, _, _ = simulate_group([runs[r]])
        scale = np.abs(alone.X).max(axis=1, keepdims=True)
        assert np.all(np.abs(whole.X[[r]] - alone.X) <= 1e-12 * scale)
        for name in ("meas_index", "ctrl_index", "piece", "status", "fallback"):
            assert np.array_equal(whole.arrays[name][[r]], alone.arrays[name]), name


def test_same_seed_same_trace_twice():
    runs = GROUPS["on-arrival"][:2]
    first, _, _ = simulate_group(runs)
    second, _, _ = simulate_group(runs)
    _assert_same(first, second, [0, 1])


# Every controller kind on every plant kind: a run's trace and its results row (every margin,
# the work measure) are the same bits alone and in a batch of several. The baseline computes
# u_ss + K (x̂ − x_ss) through the ordered row products; through BLAS it differed by up to
# ~1e-13 between batch sizes.
_STEPS = {
    "drivetrain": {"kind": "step", "name": "d", "start": 10.0, "end": 15.0, "at_s": 0.05,
                   "duration_s": 0.25},
    "dc-servo": {"kind": "step", "name": "s", "start": 0.0, "end": 1.0, "at_s": 0.05,
                 "duration_s": 0.25},
    "double-integrator": {"kind": "step", "name": "i", "start": 0.0, "end": 1.0, "at_s": 0.05,
                          "duration_s": 0.25},
}  # fmt: skip


def _kind_runs(plant: str, controller: str) -> list:
    mapping = tomllib.loads((ROOT / "campaigns" / "smoke.toml").read_text())
    mapping.update(runs=5, reference=_STEPS[plant])
    mapping["controller"] = {"kind": controller}
    if controller == "mpc":
        mapping["controller"]["solver"] = "exact"
    mapping["plant"] = {"kind": plant, "gear": 1} if plant == "drivetrain" else {"kind": plant}
    if plant != "drivetrain":
        mapping["network"]["design_tau_max_s"] = 0.009
        for channel in ("sensor_to_controller", "controller_to_actuator"):
            mapping["network"][channel] = {"kind": "uniform", "tau_max_s": 0.009}
    return expand(parse_campaign(mapping, source=f"{plant}/{controller} (determinism test)"))


@pytest.mark.parametrize("controller", ["mpc", "baseline"])
@pytest.mark.parametrize("plant", ["drivetrain", "dc-servo", "double-integrator"])
def test_every_controller_and_plant_is_bit_identical_alone_and_in_a_batch(plant, controller):
    runs = _kind_runs(plant, controller)
    groups: dict[tuple, list] = {}
    for run in runs:
        groups.setdefault(batch_key(run), []).append(run)
    assert {key[1] for key in groups} == {"sampled", "on-arrival"}  # both fidelities
    for group in groups.values():
        whole, _, _ = simulate_group(group)
        assert np.abs(whole.u).max() > 0  # the loop really acts
        for r, run in enumerate(group):
            alone, _, _ = simulate_group([run])
            _assert_same(whole, alone, [r])
    options = {name: {} for name in INVARIANTS}  # every invariant, default options
    together = simulate_runs(runs, options)
    for run, row in zip(runs, together, strict=True):
        (alone,) = simulate_runs([run], options)
        assert row["error"] is None and alone["error"] is None, row["error"] or alone["error"]
        for key, value in row.items():  # every column
            other = alone[key]
            if value is pd.NA or other is pd.NA:  # not checked
                assert value is other, key
            else:
                assert value == other or (value != value and other != other), key
        if controller == "mpc":
            assert row["solver_work_max"] > 0 and row["solver_work_total"] >= row["solver_work_max"]
        else:
            assert row["solver_work_max"] == row["solver_work_total"] == 0
