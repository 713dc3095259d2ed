"""The controller's per-step latency, measured apart from the evidence (docs/method.md §8.2).

Three parts, so the campaign can record on its workers and time alone (:mod:`.campaign`):
:func:`latency_plan` chooses the runs and the random draws from deterministic data;
:func:`record_runs` re-simulates the chosen runs with a recording controller and keeps the
inputs of their chosen steps (untimed, on any process); :func:`time_recorded` re-solves those
steps and times them (in the process that reports, with nothing else running).
:func:`measure_latency` does all three here.
"""

from __future__ import annotations

import json
import math
import pickle
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.campaign import CampaignSpec, RunSpec
from ncsverify.control.base import ControllerState, StepInput
from ncsverify.runner.batch import compatible_groups, simulate_group
from ncsverify.runner.build import design_for_key, design_key, n_steps
from ncsverify.sim.latency import RecordingController, machine_description, time_steps

__all__ = [
    "LATENCY_FILE",
    "LatencyTask",
    "RecordedRun",
    "latency_plan",
    "measure_latency",
    "record_runs",
    "record_runs_pickled",
    "time_recorded",
]

LATENCY_FILE = "latency.json"


@dataclass(frozen=True, slots=True, kw_only=True)
class LatencyTask:
    """One chosen run: its spec (plain data), how many largest-work steps to take, and which
    of its other steps the seeded sample took (positions among them, ascending step order)."""

    run: dict[str, Any]
    worst_steps: int
    random_positions: tuple[int, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordedRun:
    """A chosen run's chosen steps, ``(step, work, why chosen)``, and the controller's
    ``(state, inputs)`` at each of them, as the loop passed them."""

    index: int
    design_key: str
    steps: tuple[tuple[int, int, str], ...]
    calls: Mapping[int, tuple[ControllerState, StepInput]]


def latency_plan(spec: CampaignSpec, table: pd.DataFrame) -> list[LatencyTask] | None:
    """The runs to measure and the seeded part of the step choice, from deterministic data
    only: the runs with the largest ``solver_work_max`` and a seeded random sample of runs; in
    each, :func:`record_runs` takes the steps with the largest ``solver_work`` and the seeded
    sample drawn here of the other steps. None when the measurement is off or no run is ok.

    One generator makes every draw, in this order: the random runs, then each chosen run's
    random steps. A run's draw depends only on how many steps it has besides its largest-work
    ones (``n_steps`` less ``worst_steps``), which is known before re-simulating it, so the
    draws are made here and the recording can run anywhere.
    """
    lat = spec.latency
    ok = table[table["outcome"] != "error"] if len(table) else table
    if not lat.enabled or not len(ok):
        return None
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(3,)))
    ranked = ok.sort_values(["solver_work_max", "run_index"], ascending=[False, True])
    chosen = [int(i) for i in ranked["run_index"].head(lat.worst_runs)]
    rest = np.setdiff1d(ok["run_index"].to_numpy(), chosen)
    n_picks = min(lat.random_runs, len(rest))
    picks: Any = rng.choice(rest, n_picks, replace=False) if len(rest) else []
    chosen += [int(i) for i in picks]
    specs = ok.set_index("run_index")["run_spec_json"]
    tasks = []
    for index in chosen:
        data = json.loads(specs.loc[index])
        k = n_steps(RunSpec.from_dict(data))
        n_others = k - min(lat.worst_steps, k)
        # rng.choice(others, n, replace=False) is others[rng.choice(len(others), n, ...)]:
        # the same draws, so the positions index the steps the recording finds.
        positions = rng.choice(n_others, min(lat.random_steps, n_others), replace=False)
        tasks.append(LatencyTask(run=data, worst_steps=lat.worst_steps,
                                 random_positions=tuple(int(p) for p in positions)))  # fmt: skip
    return tasks


#: The per-run fields of a :class:`StepInput` (``(R, ...)`` arrays, or None); the others are
#: the same for every run.
_PER_RUN_INPUTS = ("x_hat", "meas_index", "reference", "reference_changed", "x_ss", "u_ss",
                   "Ad", "Bd", "fd", "w_support", "w_vertices")  # fmt: skip


def _run_call(
    call: tuple[ControllerState, StepInput], r: int
) -> tuple[ControllerState, StepInput] | None:
    """Run ``r``'s own ``(state, inputs)`` out of a batched step, as a loop of that run alone
    passes them (a run gives the same bits alone as in a batch, docs/develop.md "Bit
    identity"); None when the state is not the simulator's own :class:`ControllerState` (a user
    controller's memory, which cannot be split by run)."""
    state, inputs = call
    if type(state) is not ControllerState or type(inputs) is not StepInput:
        return None
    one = ControllerState(u_prev=state.u_prev[r : r + 1].copy(),
                          lam_prev=state.lam_prev[r : r + 1].copy(), k=state.k[r : r + 1].copy())
    per_run: dict[str, Any] = {}
    for name in _PER_RUN_INPUTS:
        value = getattr(inputs, name)
        per_run[name] = None if value is None else value[r : r + 1].copy()
    return one, replace(inputs, **per_run)


def _chosen_steps(work: np.ndarray, task: LatencyTask) -> list[tuple[int, int, str]]:
    """The ``worst_steps`` largest ``solver_work`` (ties: the earliest first), then the sampled
    others in step order."""
    order = np.lexsort((np.arange(len(work)), -work))  # largest work, then earliest
    steps = [(int(k), int(work[k]), "largest work") for k in order[: task.worst_steps]]
    others = np.setdiff1d(np.arange(len(work)), [k for k, _, _ in steps])
    picked = np.sort(others[np.asarray(task.random_positions, dtype=np.int64)])
    return steps + [(int(k), int(work[k]), "random") for k in picked]


def record_runs(tasks: Sequence[LatencyTask]) -> list[RecordedRun]:
    """Re-simulate the chosen runs with a recording controller (untimed) and keep each run's
    chosen steps (:func:`latency_plan`), in the order of ``tasks``.

    Compatible runs are re-simulated together (the Python loop's per-step cost is paid once
    per batch, not per run) and each run's inputs split out of the batch; a controller whose
    state cannot be split is re-simulated one run at a time."""
    runs = [RunSpec.from_dict(task.run) for task in tasks]
    by_index = {run.index: task for run, task in zip(runs, tasks, strict=True)}
    out: dict[int, RecordedRun] = {}
    for group in compatible_groups(runs):
        pending = [group]
        while pending:
            batch = pending.pop()
            key = design_key(batch[0])
            recorder = RecordingController(design_for_key(key).controller)
            trace, _, _ = simulate_group(batch, controller=recorder)
            done = {}
            for r, run in enumerate(batch):
                work = trace.solver_work[r]
                if len(work) != n_steps(run):  # latency_plan drew for n_steps(run) steps
                    raise RuntimeError(f"run {run.index}: {len(work)} steps simulated, "
                                       f"{n_steps(run)} planned")  # fmt: skip
                steps = _chosen_steps(work, by_index[run.index])
                calls = {k: _run_call(recorder.calls[k], r) if len(batch) > 1
                         else recorder.calls[k] for k, _, _ in steps}  # fmt: skip
                done[run.index] = (steps, calls)
            if any(c is None for _, calls in done.values() for c in calls.values()):
                pending += [[run] for run in batch]  # not splittable: one run at a time
                continue
            for index, (steps, calls) in done.items():
                out[index] = RecordedRun(
                    index=index, design_key=key, steps=tuple(steps),
                    calls={k: c for k, c in calls.items() if c is not None},
                )  # fmt: skip
    return [out[run.index] for run in runs]


def record_runs_pickled(tasks: Sequence[LatencyTask]) -> bytes | None:
    """:func:`record_runs` for a worker process: the records pickled, or None when the
    controller's state cannot be pickled (a user controller's memory; the caller then records
    the runs itself)."""
    recorded = record_runs(tasks)
    try:
        return pickle.dumps(recorded)
    except Exception:
        return None


def time_recorded(
    spec: CampaignSpec, recorded: Sequence[RecordedRun] | None
) -> dict[str, Any]:
    """The controller's per-step latency on this machine (``spec.latency``), as plain data:
    every recorded step re-solved, unbatched, ``repeats`` times after one warm call, with the
    design's own controller (:func:`~ncsverify.sim.latency.time_steps`); ``recorded`` None:
    nothing to measure (:func:`latency_plan`). Only the measured times vary between
    executions."""
    lat = spec.latency
    result: dict[str, Any] = {"enabled": lat.enabled, "gate": lat.gate, "budget_s": lat.budget_s}
    if not lat.enabled or recorded is None:
        return {**result, "steps": [], "decision": "disabled" if not lat.enabled else "none"}
    measured = []
    for rec in recorded:
        controller = design_for_key(rec.design_key).controller
        measured += time_steps(controller, rec.calls, list(rec.steps), run=rec.index,
                               repeats=lat.repeats)  # fmt: skip
    worst = max((m.median_s for m in measured), default=math.nan)
    decision = ("pass" if worst <= lat.budget_s else "fail") if lat.gate else "not-gated"
    return {
        **result, "repeats": lat.repeats, "statistic": "median of repeats",
        "steps": [m.to_dict() for m in measured], "max_median_s": worst,
        "median_of_medians_s": float(np.median([m.median_s for m in measured])),
        "within_budget": sum(m.median_s <= lat.budget_s for m in measured),
        "decision": decision, "machine": machine_description(),
    }  # fmt: skip


def measure_latency(spec: CampaignSpec, table: pd.DataFrame) -> dict[str, Any]:
    """The controller's per-step latency on this machine (``spec.latency``), as plain data:
    :func:`latency_plan`, :func:`record_run` and :func:`time_recorded` in this process."""
    plan = latency_plan(spec, table)
    return time_recorded(spec, None if plan is None else record_runs(plan))
