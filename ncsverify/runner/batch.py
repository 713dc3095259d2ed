"""Simulating and checking a group of runs: compatible runs in lockstep, one results row each.

Runs that share a :func:`~ncsverify.runner.build.batch_key` are advanced together by the engine
(every array carries the run index first); their traces are checked against the invariants
(:mod:`ncsverify.invariants`) and reduced to one row per run (:func:`ncsverify.results.make_row`).
A run gives the same bits alone as inside a batch (docs/develop.md "Bit identity").
"""

from __future__ import annotations

import dataclasses
import traceback
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.campaign import CampaignSpec, RunSpec
from ncsverify.invariants import (
    SEGMENT_ASSUMPTION,
    InvariantContext,
    InvariantResult,
    check_invariants,
    reach_segment_s,
    resolve_options,
)
from ncsverify.plant.base import Plant, input_margin_scale, signals_of
from ncsverify.plant.propagate import shared_propagator
from ncsverify.results import InvariantRecord, make_row
from ncsverify.runner.build import (
    batch_key,
    build_plant,
    design_for_key,
    design_key,
    n_steps,
    reference_profile,
    run_delays,
    substep_s,
)
from ncsverify.sim.controller_node import ControllerDesign
from ncsverify.sim.engine import LoopSettings, simulate
from ncsverify.sim.reachability import segment_reach_times
from ncsverify.sim.trace import BatchTrace
from ncsverify.userinvariants import evaluate, load_user_invariant

__all__ = [
    "check_group",
    "compatible_groups",
    "invariant_context",
    "invariant_options",
    "simulate_group",
    "simulate_runs",
    "trace_runs",
]

#: Invariant options by name, as :func:`invariant_options` gives them and the manifest records.
InvariantOptions = Mapping[str, Mapping[str, Any]]


def invariant_options(spec: CampaignSpec) -> dict[str, dict[str, Any]]:
    """The campaign's invariant options by name (what :func:`simulate_runs` checks)."""
    return {inv.name: inv.to_config() for inv in spec.invariants}


def simulate_group(
    runs: Sequence[RunSpec], *, controller: Any = None
) -> tuple[BatchTrace, ControllerDesign, list[Plant]]:
    """Simulate compatible runs (equal :func:`~ncsverify.runner.build.batch_key`) in lockstep.

    Returns the batch trace (runs in the order given), the shared controller design and each
    run's plant. ``controller``: a wrapper of the design's controller to simulate with instead
    (e.g. the latency pass's recorder).
    """
    first = runs[0]
    design = design_for_key(design_key(first))
    if controller is not None:
        design = dataclasses.replace(design, controller=controller)
    K = n_steps(first)
    sim = first.simulation
    plants = [build_plant(run.plant) for run in runs]
    propagator = shared_propagator(plants, substep_s=substep_s(first))
    profiles = [reference_profile(run) for run in runs]
    reference = np.stack([p.sample(design.Ts_s, K) for p in profiles])
    starts = [plant.steady_state(p.start_value) for plant, p in zip(plants, profiles, strict=True)]
    delays = [run_delays(run, K) for run in runs]
    trace = simulate(
        design,
        propagator,
        x0=np.stack([s.x_ss for s in starts]),
        u0=np.array([s.u_ss for s in starts]),
        reference=reference,
        tau_sc_s=np.stack([d[0] for d in delays]),
        tau_ca_s=np.stack([d[1] for d in delays]),
        settings=LoopSettings(fidelity=sim["fidelity"], substep_s=propagator.substep_s),
    )
    return trace, design, plants


def invariant_context(
    trace: BatchTrace,
    design: ControllerDesign,
    plants: Sequence[Plant],
    runs: Sequence[RunSpec],
    *,
    reach: bool = True,
    options: InvariantOptions | None = None,
) -> InvariantContext:
    """What the invariants compare a group's trace against (bounds, τmax, outputs);
    ``reach``: also the segments' reachability (I10), with the invariant ``options``."""
    c = design.model.constraints
    tau = runs[0].network["design_tau_max_s"]
    output = np.stack([plant.output(trace.X[r]) for r, plant in enumerate(plants)])
    reach_time = None
    # I10 drives the plant open loop at an input bound; which corner of the box of several
    # inputs moves the output fastest is not derived (docs/method.md §6.1.2): not checked.
    if reach and design.model.n_u == 1:
        opts = resolve_options(options)
        reach_time = segment_reach_times(
            plants, trace.X, trace.reference,
            np.concatenate([trace.u0[:, None], trace.u[:, :-1]], axis=1),
            Ts_s=design.Ts_s, u_min=c.u_min, u_max=c.u_max, du_max=design.du_max,
            substep_s=substep_s(runs[0]),
            min_segment_steps=round(reach_segment_s(opts) / design.Ts_s),
            horizon_s=opts["I10"]["horizon_s"],
        )  # fmt: skip
    return InvariantContext(
        u_min=c.u_min, u_max=c.u_max, du_max=design.du_max, x_min=c.x_min, x_max=c.x_max,
        tau_max_sc_s=float(tau["sensor_to_controller"]),
        tau_max_ca_s=float(tau["controller_to_actuator"]), output=output,
        reach_time_s=reach_time,
        input_scale=input_margin_scale(signals_of(design.model), c),
    )  # fmt: skip


def check_group(
    trace: BatchTrace,
    design: ControllerDesign,
    plants: Sequence[Plant],
    runs: Sequence[RunSpec],
    invariants: InvariantOptions,
) -> tuple[dict[str, InvariantResult], tuple[str, ...]]:
    """Check a simulated group (:func:`simulate_group`'s output) against the ``invariants``:
    the per-invariant results (arrays over the group's runs) and the names enabled."""
    enabled = tuple(name for name, opts in invariants.items() if opts.get("enabled", True))
    # Reachability is simulated only when an invariant reads it (I10, and I6/I6_tracking skip
    # the segments it finds unreachable).
    reach = any(name in enabled for name in ("I10", *SEGMENT_ASSUMPTION))
    context = invariant_context(trace, design, plants, runs, reach=reach, options=invariants)
    # User invariants (a ``check`` reference, ncsverify.userinvariants) after the built-ins.
    users = {name: opts for name, opts in invariants.items() if opts.get("check")}
    builtin = {name: opts for name, opts in invariants.items() if name not in users}
    results = check_invariants(trace, context, options=builtin,
                               enabled=tuple(n for n in enabled if n not in users))  # fmt: skip
    for name in (n for n in enabled if n in users):
        opts = users[name]
        inv = load_user_invariant(f"invariants.{name}.check", name, str(opts["check"]))
        results[name] = evaluate(inv, trace, context, tolerance=opts.get("tolerance") or 0.0)
    return results, enabled


def compatible_groups(runs: Sequence[RunSpec]) -> list[list[RunSpec]]:
    """Runs that can be simulated in lockstep, grouped in run order. A run whose configuration
    cannot even be keyed gets a group of its own: simulating it raises, which the callers
    record (simulate_runs: an error row with the traceback)."""
    groups: dict[tuple, list[RunSpec]] = {}
    for run in runs:
        try:
            key = batch_key(run)
        except Exception:
            key = ("invalid", run.index)
        groups.setdefault(key, []).append(run)
    return list(groups.values())


def simulate_runs(runs: Sequence[RunSpec], invariants: InvariantOptions) -> list[dict[str, Any]]:
    """Simulate and check runs; one results row each, in the order given.

    Compatible runs are simulated together. A group that raises is retried run by run so a
    failing run is recorded as an ``error`` row with its traceback and the others still count.
    """
    rows: dict[int, dict[str, Any]] = {}
    for group in compatible_groups(runs):
        for attempt in [group] if len(group) == 1 else [group, *[[r] for r in group]]:
            try:
                trace, design, plants = simulate_group(attempt)
                results, enabled = check_group(trace, design, plants, attempt, invariants)
            except Exception:
                if len(attempt) == 1:
                    rows[attempt[0].index] = make_row(attempt[0], {}, error=traceback.format_exc())
                continue
            for r, run in enumerate(attempt):
                # An invariant that never applied to a run (e.g. I5 for the baseline, which has
                # no ramp) was not checked there: no evidence either way.
                records = {
                    name: InvariantRecord(
                        margin=float(results[name].margin[r]),
                        t_worst_s=float(results[name].t_worst_s[r]),
                        passed=bool(results[name].passed[r]),
                    )
                    if results[name].applies[r]
                    else None
                    for name in enabled
                }
                rows[run.index] = make_row(run, records, solver_work=trace.solver_work[r])
            if len(attempt) == len(group):
                break  # the whole group worked: no per-run retries
    return [rows[run.index] for run in runs]


def trace_runs(
    runs: Sequence[RunSpec], invariants: InvariantOptions | None = None
) -> list[tuple[RunSpec, pd.DataFrame]]:
    """Full per-step traces of ``runs`` (re-simulated from their seeds), one frame each.

    With ``invariants`` (the campaign's options) each frame also holds what the report draws a
    violation against (:func:`verification_columns`)."""
    out = []
    for group in compatible_groups(runs):
        trace, design, plants = simulate_group(group)
        results = check_group(trace, design, plants, group, invariants)[0] if invariants else None
        for r, (run, plant) in enumerate(zip(group, plants, strict=True)):
            frame = trace.run_frame(r, plant=plant)
            if results is not None:
                frame = pd.concat([frame, verification_columns(trace, design, results, r)],
                                  axis=1)  # fmt: skip
            out.append((run, frame))
    return out


def verification_columns(
    trace: BatchTrace, design: ControllerDesign, results: Mapping[str, InvariantResult], r: int
) -> pd.DataFrame:
    """Run ``r``'s per-step margin of every checked invariant (``margin_<name>``, as
    ``check_invariants`` computed it) and the bounds they are checked against: the input box
    (30), the state bounds (31)–(32), the half-width of Wu, the controller's own box Wx_k and
    prediction input vector of (12) (docs/method.md §8)."""
    c = design.model.constraints
    K = trace.n_steps
    data: dict[str, np.ndarray] = {
        f"margin_{name}": np.asarray(res.step_margin[r], dtype=float)
        for name, res in results.items()
    }
    if trace.n_u == 1:
        data["u_min"], data["u_max"] = np.full(K, float(c.u_min)), np.full(K, float(c.u_max))
        data["wu"] = np.full(K, float(trace.wu))
    else:  # one column per input j: u_min<j>, u_max<j>, wu<j>, Bd_hat<i>_<j>
        for j in range(trace.n_u):
            data[f"u_min{j + 1}"] = np.full(K, float(c.u_min[j]))
            data[f"u_max{j + 1}"] = np.full(K, float(c.u_max[j]))
            data[f"wu{j + 1}"] = np.full(K, float(trace.wu[j]))
    for i in range(trace.X.shape[2]):
        data[f"x_min{i + 1}"] = np.full(K, float(c.x_min[i]))
        data[f"x_max{i + 1}"] = np.full(K, float(c.x_max[i]))
        data[f"wxc_lo{i + 1}"] = trace.wxc_lo[r, :, i]
        data[f"wxc_hi{i + 1}"] = trace.wxc_hi[r, :, i]
        if trace.n_u == 1:
            data[f"Bd_hat{i + 1}"] = trace.Bd_hat[r, :, i]
        else:
            for j in range(trace.n_u):
                data[f"Bd_hat{i + 1}_{j + 1}"] = trace.Bd_hat[r, :, i, j]
    return pd.DataFrame(data)
