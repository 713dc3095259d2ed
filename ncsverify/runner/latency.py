"""The controller's per-step latency, measured apart from the evidence (docs/method.md §8.2)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.campaign import CampaignSpec, RunSpec
from ncsverify.runner.batch import simulate_group
from ncsverify.runner.build import design_for_key, design_key
from ncsverify.sim.latency import RecordingController, machine_description, time_steps

__all__ = ["LATENCY_FILE", "measure_latency"]

LATENCY_FILE = "latency.json"


def measure_latency(spec: CampaignSpec, table: pd.DataFrame) -> dict[str, Any]:
    """The controller's per-step latency on this machine (``spec.latency``), as plain data.

    Runs and steps are chosen from deterministic data only: the runs with the largest
    ``solver_work_max`` and a seeded random sample of runs; in each, the steps with the largest
    ``solver_work`` and a seeded random sample of steps. Only the measured times vary between
    executions.
    """
    lat = spec.latency
    result: dict[str, Any] = {"enabled": lat.enabled, "gate": lat.gate, "budget_s": lat.budget_s}
    ok = table[table["outcome"] != "error"] if len(table) else table
    if not lat.enabled or not len(ok):
        return {**result, "steps": [], "decision": "disabled" if not lat.enabled else "none"}
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(3,)))
    ranked = ok.sort_values(["solver_work_max", "run_index"], ascending=[False, True])
    chosen = [int(i) for i in ranked["run_index"].head(lat.worst_runs)]
    rest = np.setdiff1d(ok["run_index"].to_numpy(), chosen)
    n_picks = min(lat.random_runs, len(rest))
    picks: Any = rng.choice(rest, n_picks, replace=False) if len(rest) else []
    chosen += [int(i) for i in picks]
    specs = ok.set_index("run_index")["run_spec_json"]
    measured = []
    for index in chosen:
        run = RunSpec.from_dict(json.loads(specs.loc[index]))
        recorder = RecordingController(design_for_key(design_key(run)).controller)
        trace, _, _ = simulate_group([run], controller=recorder)
        work = trace.solver_work[0]
        order = np.lexsort((np.arange(len(work)), -work))  # largest work, then earliest
        steps = [(int(k), int(work[k]), "largest work") for k in order[: lat.worst_steps]]
        others = np.setdiff1d(np.arange(len(work)), [k for k, _, _ in steps])
        n_random = min(lat.random_steps, len(others))
        steps += [(int(k), int(work[k]), "random")
                  for k in np.sort(rng.choice(others, n_random, replace=False))]  # fmt: skip
        measured += time_steps(recorder.inner, recorder.calls, steps, run=index,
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
