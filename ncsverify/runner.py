"""Running campaigns: expanded runs -> batched simulations -> checked rows, in parallel.

Data flows one way (docs/develop.md): a validated :class:`CampaignSpec` is expanded into plain-data
:class:`RunSpec` objects; compatible runs (same timing, horizon, fidelity and controller design) are
simulated in lockstep chunks; every run's trace is checked against the invariants and reduced to
one results row; rows are written chunk by chunk, atomically, as the chunks finish. Traces are kept
only for the runs a reviewer needs (the worst per invariant and a random sample), re-simulated at
the end from their seeds on the campaign's workers, which is exact because a run depends only on
its own seed stream.

Parallelism: supervised local worker processes over chunks (:mod:`ncsverify._pool`: forked on
Linux, spawned elsewhere), or a dask.distributed scheduler. The result table does not depend on
the backend, the worker count or the chunking (a test proves it); only measured times (wall
time, solve times and hence I7) vary between executions. Processes that run chunks keep freed
heap memory for reuse (:mod:`ncsverify._malloc`, a process-wide allocator setting, also applied
by :func:`run_campaign` to its caller's process).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ncsverify import _kernels
from ncsverify._malloc import reuse_freed_memory
from ncsverify._pool import deferred_interrupts, local_pool, stop_workers
from ncsverify._preflight import (
    MAX_JOBS,
    SCHEDULER_TIMEOUT_S,
    available_memory_bytes,
    check_count,
    check_scheduler,
    check_writable_file,
    check_writable_folder,
    gib,
)
from ncsverify._validation import check_choice
from ncsverify.campaign import CampaignSpec, RunSpec, expand
from ncsverify.campaign.expand import absolute_overrides
from ncsverify.ci_report import (
    CampaignSummary,
    campaign_summary,
    not_applicable,
    with_latency,
    write_junit,
    write_summary_json,
)
from ncsverify.errors import ConfigError, EnvironmentProblem
from ncsverify.invariants import (
    SEGMENT_ASSUMPTION,
    InvariantContext,
    check_invariants,
    reach_segment_s,
    resolve_options,
)
from ncsverify.network import delay_process_from_config
from ncsverify.plant import Propagator, dc_servo, double_integrator, load_drivetrain_params
from ncsverify.plant.base import Plant
from ncsverify.plant.batch import PlantBatch
from ncsverify.plant.drivetrain import Drivetrain
from ncsverify.results import (
    DESIGN_FILE,
    MANIFEST,
    TEMP_SUFFIX,
    InvariantRecord,
    chunk_files,
    chunk_id,
    finished_runs,
    git_state,
    is_results_folder,
    make_row,
    package_versions,
    quarantine,
    read_chunk,
    read_manifest,
    read_results,
    remove_stale_temp_files,
    results_frame,
    unreadable_chunks,
    utc_now,
    write_chunk,
    write_manifest,
)
from ncsverify.sim.controller_node import ControllerDesign, design_controller
from ncsverify.sim.engine import LoopSettings, simulate
from ncsverify.sim.latency import RecordingController, machine_description, time_steps
from ncsverify.sim.reachability import segment_reach_times
from ncsverify.sim.references import ReferenceProfile, profile_from_config
from ncsverify.sim.trace import CHUNK_MEMORY_BUDGET_BYTES, BatchTrace, trace_bytes
from ncsverify.stats import campaign_stats

__all__ = [
    "BACKENDS",
    "CampaignOutcome",
    "build_plant",
    "controller_design",
    "default_results_dir",
    "design_key",
    "design_record",
    "run_campaign",
    "simulate_runs",
]

BACKENDS = ("loky", "dask")
DEFAULT_CHUNK_RUNS = None  # auto: see _auto_chunk_runs
DEFAULT_SUBSTEP_S = 5e-4
#: Seconds between progress log lines when stderr is not a terminal.
PROGRESS_LOG_INTERVAL_S = 10.0

_LINEAR_PLANTS: dict[str, Callable[[], Plant]] = {
    "dc-servo": dc_servo,
    "double-integrator": double_integrator,
}


# ------------------------------------------------------------------------------------------
# Building one run's objects from its plain data.
def build_plant(plant: Mapping[str, Any], *, nominal: bool = False) -> Plant:
    """The simulated plant of a run (``nominal=True``: without the run's perturbations).

    Plants are frozen, so equal configurations share one object (building a drivetrain
    validates its parameters and pieces: ~2 ms, paid once instead of once per run).
    """
    return _build_plant_cached(json.dumps(dict(plant), sort_keys=True, default=str), nominal)


@functools.lru_cache(maxsize=4096)
def _build_plant_cached(key: str, nominal: bool) -> Plant:
    return _build_plant(json.loads(key), nominal=nominal)


def _build_plant(plant: Mapping[str, Any], *, nominal: bool = False) -> Plant:
    kind = plant["kind"]
    if kind == "drivetrain":
        params = load_drivetrain_params(gear=int(plant["gear"]))
        overrides = {} if nominal else absolute_overrides(plant, params)
        gear = int(plant["gear"])
        return Drivetrain(params=load_drivetrain_params(gear=gear, overrides=overrides))
    if kind in _LINEAR_PLANTS:
        if not nominal and (plant.get("overrides") or plant.get("relative")):
            raise ConfigError(f"plant.parameters are not supported for plant.kind={kind!r}")
        return _LINEAR_PLANTS[kind]()
    raise ConfigError(f"plant.kind must be one of {['drivetrain', *_LINEAR_PLANTS]}, got {kind!r}")


def _profile(run: RunSpec) -> ReferenceProfile:
    return profile_from_config(dict(run.reference))


def _n_steps(run: RunSpec) -> int:
    duration = run.simulation.get("duration_s") or _profile(run).duration_s
    return round(float(duration) / float(run.simulation["Ts_s"]))


def design_key(run: RunSpec) -> str:
    """Runs with the same key share one controller design (nominal model, P, Wu): JSON of the
    plant kind and gear, the controller table, the design τmax, Ts and the design reference."""
    design_tau = run.network["design_tau_max_s"]
    return json.dumps(
        {
            "plant": {"kind": run.plant["kind"], "gear": run.plant.get("gear")},
            "controller": run.controller,
            "tau": [design_tau["sensor_to_controller"], design_tau["controller_to_actuator"]],
            "Ts_s": run.simulation["Ts_s"],
            "design_reference": max(_profile(run).values),
        },
        sort_keys=True,
    )


def controller_design(run: RunSpec) -> ControllerDesign:
    """The controller design ``run`` is simulated with (built once per :func:`design_key`)."""
    return _design(design_key(run))


@functools.lru_cache(maxsize=16)
def _design(key: str) -> ControllerDesign:
    spec = json.loads(key)
    tau_sc, tau_ca = spec["tau"]
    return design_controller(
        build_plant({"kind": spec["plant"]["kind"], "gear": spec["plant"]["gear"]}, nominal=True),
        Ts_s=spec["Ts_s"],
        design_reference=spec["design_reference"],
        tau_max_sc_s=tau_sc,
        tau_max_ca_s=tau_ca,
        kind=spec["controller"]["kind"],
        solver=spec["controller"]["solver"],
        settings=spec["controller"].get("settings") or None,
    )


def _batch_key(run: RunSpec) -> tuple:
    """Runs with the same key can be simulated in lockstep."""
    sim = run.simulation
    return (
        design_key(run), sim["fidelity"], float(sim["Ts_s"]),
        float(sim.get("substep_s") or DEFAULT_SUBSTEP_S), _n_steps(run),
    )  # fmt: skip


def _delays(run: RunSpec, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Both channels' delays of one run from its own seed stream (order fixed: sc then ca)."""
    rng = run.rng()
    base = run.network.get("base_dir")
    out = []
    for channel in ("sensor_to_controller", "controller_to_actuator"):
        process = delay_process_from_config(
            run.network[channel], where=f"network.{channel}", base_dir=base
        )
        out.append(process.sample(rng, 1, n_steps)[0])
    return out[0], out[1]


# ------------------------------------------------------------------------------------------
# Simulating and checking a group of runs.
def _simulate_group(
    runs: Sequence[RunSpec], *, controller: Any = None
) -> tuple[BatchTrace, ControllerDesign, list[Plant]]:
    """Simulate compatible runs in lockstep (``controller``: a wrapper of the design's
    controller to simulate with instead, e.g. the latency pass's recorder)."""
    first = runs[0]
    design = _design(design_key(first))
    if controller is not None:
        design = dataclasses.replace(design, controller=controller)
    K = _n_steps(first)
    sim = first.simulation
    plants = [build_plant(run.plant) for run in runs]
    target = plants[0] if all(r.plant == first.plant for r in runs) else PlantBatch(plants)
    propagator = Propagator(target, substep_s=float(sim.get("substep_s") or DEFAULT_SUBSTEP_S))
    profiles = [_profile(run) for run in runs]
    reference = np.stack([p.sample(design.Ts_s, K) for p in profiles])
    starts = [plant.steady_state(p.start_value) for plant, p in zip(plants, profiles, strict=True)]
    delays = [_delays(run, K) for run in runs]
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


def _context(
    trace: BatchTrace, design: ControllerDesign, plants, runs, *, reach: bool = True,
    options: Mapping[str, Mapping[str, Any]] | None = None,
) -> InvariantContext:
    """What the invariants compare against; ``reach``: also the segments' reachability (I10)."""
    c = design.model.constraints
    tau = runs[0].network["design_tau_max_s"]
    output = np.stack([plant.output(trace.X[r]) for r, plant in enumerate(plants)])
    reach_time = None
    if reach:
        opts = resolve_options(options)
        reach_time = segment_reach_times(
            plants, trace.X, trace.reference,
            np.concatenate([trace.u0[:, None], trace.u[:, :-1]], axis=1),
            Ts_s=design.Ts_s, u_min=c.u_min, u_max=c.u_max, du_max=design.du_max,
            substep_s=float(runs[0].simulation.get("substep_s") or DEFAULT_SUBSTEP_S),
            min_segment_steps=round(reach_segment_s(opts) / design.Ts_s),
            horizon_s=opts["I10"]["horizon_s"],
        )  # fmt: skip
    return InvariantContext(
        u_min=c.u_min, u_max=c.u_max, du_max=design.du_max, x_min=c.x_min, x_max=c.x_max,
        tau_max_sc_s=float(tau["sensor_to_controller"]),
        tau_max_ca_s=float(tau["controller_to_actuator"]), output=output,
        reach_time_s=reach_time,
    )  # fmt: skip


def _check(trace, design, plants, runs, invariants: Mapping[str, Mapping[str, Any]]):
    enabled = tuple(name for name, opts in invariants.items() if opts.get("enabled", True))
    # Reachability is simulated only when an invariant reads it (I10, and I6/I6_tracking skip
    # the segments it finds unreachable).
    reach = any(name in enabled for name in ("I10", *SEGMENT_ASSUMPTION))
    context = _context(trace, design, plants, runs, reach=reach, options=invariants)
    results = check_invariants(trace, context, options=invariants, enabled=enabled)
    return results, enabled


def _compatible_groups(runs: Sequence[RunSpec]) -> list[list[RunSpec]]:
    """Runs that can be simulated in lockstep, grouped in run order. A run whose configuration
    cannot even be keyed gets a group of its own: simulating it raises, which the callers
    record (simulate_runs: an error row with the traceback)."""
    groups: dict[tuple, list[RunSpec]] = {}
    for run in runs:
        try:
            key = _batch_key(run)
        except Exception:
            key = ("invalid", run.index)
        groups.setdefault(key, []).append(run)
    return list(groups.values())


def simulate_runs(
    runs: Sequence[RunSpec], invariants: Mapping[str, Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """Simulate and check runs; one results row each, in the order given.

    Compatible runs are simulated together. A group that raises is retried run by run so a
    failing run is recorded as an ``error`` row with its traceback and the others still count.
    """
    rows: dict[int, dict[str, Any]] = {}
    for group in _compatible_groups(runs):
        for attempt in [group] if len(group) == 1 else [group, *[[r] for r in group]]:
            try:
                trace, design, plants = _simulate_group(attempt)
                results, enabled = _check(trace, design, plants, attempt, invariants)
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
    runs: Sequence[RunSpec], invariants: Mapping[str, Mapping[str, Any]] | None = None
) -> list[tuple[RunSpec, pd.DataFrame]]:
    """Full per-step traces of ``runs`` (re-simulated from their seeds), one frame each.

    With ``invariants`` (the campaign's options) each frame also holds what the report draws a
    violation against (:func:`_verification_columns`)."""
    out = []
    for group in _compatible_groups(runs):
        trace, design, plants = _simulate_group(group)
        results = _check(trace, design, plants, group, invariants)[0] if invariants else None
        for r, (run, plant) in enumerate(zip(group, plants, strict=True)):
            frame = trace.run_frame(
                r, output=plant.output, axle_wrap=getattr(plant, "axle_wrap", None),
                mode_of_piece=plant.mode_of_piece,
            )  # fmt: skip
            if results is not None:
                frame = pd.concat([frame, _verification_columns(trace, design, results, r)],
                                  axis=1)  # fmt: skip
            out.append((run, frame))
    return out


def _verification_columns(
    trace: BatchTrace, design: ControllerDesign, results: Mapping[str, Any], r: int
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
    data["u_min"], data["u_max"] = np.full(K, float(c.u_min)), np.full(K, float(c.u_max))
    data["wu"] = np.full(K, float(trace.wu))
    for i in range(trace.X.shape[2]):
        data[f"x_min{i + 1}"] = np.full(K, float(c.x_min[i]))
        data[f"x_max{i + 1}"] = np.full(K, float(c.x_max[i]))
        for name in ("wxc_lo", "wxc_hi", "Bd_hat"):
            data[f"{name}{i + 1}"] = trace.arrays[name][r, :, i]
    return pd.DataFrame(data)


# ------------------------------------------------------------------------------------------
# Campaign execution.
@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class CampaignOutcome:
    """What :func:`run_campaign` produced: the results folder, table and CI summary."""

    results_dir: Path
    table: pd.DataFrame
    summary: CampaignSummary
    #: True if the folder already held these complete results and nothing was simulated.
    reused: bool = False

    @property
    def exit_code(self) -> int:
        return self.summary.exit_code


def invariant_options(spec: CampaignSpec) -> dict[str, dict[str, Any]]:
    return {inv.name: inv.to_config() for inv in spec.invariants}


def _auto_chunk_runs(group: Sequence[RunSpec], n_jobs: int) -> int:
    """Runs per chunk when none is given: as few chunks as keep every worker busy, capped by
    :data:`CHUNK_MEMORY_BUDGET_BYTES` of trace memory per chunk.

    The engine's per-step Python cost is paid once per chunk, so large chunks are cheaper per
    run. Chunks are of equal size and their number a multiple of ``n_jobs`` (at least two per
    worker), so no worker is left with one extra chunk at the end.
    """
    try:
        n_steps = _n_steps(group[0])
        n_x = 5 if group[0].plant.get("kind") == "drivetrain" else 2
    except Exception:
        return 1
    per_run = trace_bytes(n_steps, n_x)
    cap = max(1, CHUNK_MEMORY_BUDGET_BYTES // max(per_run, 1))
    jobs = max(1, n_jobs)
    n_chunks = max(-(-len(group) // cap), 2 * jobs)
    n_chunks = -(-n_chunks // jobs) * jobs
    return int(max(1, -(-len(group) // n_chunks)))


def _chunks(runs: Sequence[RunSpec], size: int | None, *, n_jobs: int = 1) -> list[list[RunSpec]]:
    """Chunks of compatible runs, in run order within each compatibility group.

    ``size=None`` picks each group's chunk size with :func:`_auto_chunk_runs`.
    """
    out = []
    for group in _compatible_groups(runs):
        step = size if size is not None else _auto_chunk_runs(group, n_jobs)
        out.extend(group[i : i + step] for i in range(0, len(group), step))
    return out


def _work(run_dicts: list[dict[str, Any]], invariants: dict[str, dict[str, Any]]) -> list[dict]:
    """Worker entry point (top level, so the pools and dask can pickle it)."""
    reuse_freed_memory()
    return simulate_runs([RunSpec.from_dict(d) for d in run_dicts], invariants)


def _trace_work(
    run_dicts: list[dict[str, Any]], invariants: Mapping[str, Mapping[str, Any]]
) -> list[tuple[int, bytes]]:
    """Worker entry point for kept traces: ``(run index, Parquet bytes)`` per run, serialised in
    the worker so the parent only writes files."""
    reuse_freed_memory()
    out: list[tuple[int, bytes]] = []
    for run, frame in trace_runs([RunSpec.from_dict(d) for d in run_dicts], invariants):
        buffer = io.BytesIO()
        frame.to_parquet(buffer, index=False)
        out.append((run.index, buffer.getvalue()))
    return out


def _execute(
    fn: Callable[..., Any],
    tasks: list[tuple],
    *,
    n_jobs: int,
    backend: str,
    scheduler: str | None,
    on_lost: Callable[[tuple, str], Any] | None = None,
    tick: Callable[[], None] | None = None,
) -> Iterator[Any]:
    """``fn(*task)`` for every task, on the chosen backend; results in completion order.

    The first SIGINT/SIGTERM stops starting tasks: the running ones are still yielded (so the
    caller saves them), then KeyboardInterrupt is raised. A task whose local worker died twice
    yields ``on_lost(task, cause)`` (:mod:`ncsverify._pool`).
    """
    message = "finishing the chunks in flight, then stopping (a second signal stops at once)"
    with deferred_interrupts(message) as stop:
        if backend == "dask":
            yield from _execute_dask(fn, tasks, scheduler, stop)
        elif n_jobs == 1 or len(tasks) <= 1:
            for task in tasks:
                if stop():
                    break
                yield fn(*task)
        else:
            yield from local_pool(n_jobs).imap_unordered(
                fn, tasks, on_lost=on_lost, stop=stop, tick=tick
            )
        if stop():
            raise KeyboardInterrupt


def _execute_dask(fn, tasks, scheduler: str | None, stop: Callable[[], bool]) -> Iterator[Any]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise EnvironmentProblem(
            "--backend dask needs the 'dask' extra: pip install 'ncsverify[dask]'"
        ) from exc
    check_scheduler(scheduler)
    try:
        client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise EnvironmentProblem(
            f"--scheduler {scheduler}: cannot connect to the dask scheduler ({exc}); start it "
            "or give the right address"
        ) from exc
    with client:
        futures = [client.submit(fn, *task, pure=False) for task in tasks]
        yielded = set()
        try:
            for future in dask_completed(futures):
                if stop():
                    break
                yielded.add(future.key)
                yield future.result()
            # Stopping: the chunks that finished meanwhile are still saved.
            for future in futures:
                if stop() and future.key not in yielded and future.status == "finished":
                    yield future.result()
        finally:
            client.cancel([f for f in futures if not f.done()])


class _Progress:
    """Progress on stderr: a one-line bar with ETA on a terminal; elsewhere (CI logs, make,
    pipes) a log line every :data:`PROGRESS_LOG_INTERVAL_S` seconds and at every tenth of the
    runs. ``enabled=False`` is silent."""

    def __init__(self, total: int, enabled: bool | None) -> None:
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        self.enabled = enabled is not False
        self.bar = bool(enabled) or (
            enabled is None and sys.stderr.isatty() and not os.environ.get("CI")
        )
        self._last_log, self._last_tenth = self.t0, 0

    def _rate_eta(self) -> tuple[float, float, float]:
        elapsed = time.perf_counter() - self.t0
        rate = self.done / elapsed if elapsed > 0 else float("nan")
        eta = (self.total - self.done) / rate if self.done else float("nan")
        return elapsed, rate, eta

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        if not self.bar:
            tenth = 10 * self.done // max(self.total, 1)
            if tenth > self._last_tenth or self.done >= self.total:
                self._last_tenth = tenth
                self.log()
            return
        elapsed, _, eta = self._rate_eta()
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        sys.stderr.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} runs"
            f"  {elapsed:6.1f} s  ETA {eta:6.1f} s"
        )
        sys.stderr.flush()
        if self.done >= self.total:
            sys.stderr.write("\n")

    def tick(self) -> None:
        """Called while waiting for chunks: a log line if none was printed for a while."""
        now = time.perf_counter()
        if self.enabled and not self.bar and now - self._last_log >= PROGRESS_LOG_INTERVAL_S:
            self.log()

    def log(self) -> None:
        self._last_log = time.perf_counter()
        elapsed, rate, eta = self._rate_eta()
        eta_text = f"ETA {eta:.0f} s" if eta == eta else "ETA unknown until a chunk finishes"
        rate_text = f"{rate:.2f} runs/s" if self.done else "first chunks running"
        say(
            f"progress: {self.done}/{self.total} runs ({100 * self.done / max(self.total, 1):.0f}"
            f" %), {elapsed:.0f} s, {rate_text}, {eta_text}"
        )


def say(message: str) -> None:
    """A status line on stderr (stdout carries the verdict)."""
    print(message, file=sys.stderr, flush=True)


def run_campaign(
    spec: CampaignSpec,
    *,
    out_dir: str | Path,
    runs: int | None = None,
    until_decided: bool = False,
    n_jobs: int = 1,
    backend: str = "loky",
    scheduler: str | None = None,
    resume: bool = False,
    chunk_runs: int | None = DEFAULT_CHUNK_RUNS,
    junit: str | Path | None = None,
    progress: bool | None = None,
    command_line: Sequence[str] = (),
) -> CampaignOutcome:
    """Run a campaign into ``out_dir`` and return its table and CI summary.

    ``runs`` overrides the campaign's number of runs (with sequential stopping: the most runs
    it may use). ``until_decided`` switches the campaign to sequential stopping
    (``statistics.stopping = "sequential"``): runs are added ``statistics.batch_runs`` at a time
    until every gate is decided. ``chunk_runs=None`` (default) sizes chunks automatically
    (:func:`_auto_chunk_runs`). Chunks are written as they finish (``out_dir/chunks``); with
    ``resume`` the runs already written are skipped and the final table equals an
    uninterrupted run's. Without ``resume`` an existing results folder is refused rather than
    overwritten (no data is ever lost), unless it holds this campaign's complete results
    (:func:`reuse_complete_results`). Everything that can fail before simulating is checked
    first (:func:`preflight`). The first SIGINT or SIGTERM while simulating saves the chunks in
    flight, then raises KeyboardInterrupt. After the runs, the controller's latency is measured
    apart (:func:`measure_latency`) and written beside the verdict.
    """
    check_flags(runs=runs, n_jobs=n_jobs, chunk_runs=chunk_runs, backend=backend)
    if until_decided:
        spec = dataclasses.replace(
            spec, statistics=dataclasses.replace(spec.statistics, stopping="sequential")
        )
    # A bad NCSVERIFY_KERNELS is an environment error here, not an error row in every worker.
    _kernels.active()
    if runs is not None:
        spec = dataclasses.replace(spec, runs=int(runs))
    out = Path(out_dir)
    preflight(spec, out=out, n_jobs=n_jobs, chunk_runs=chunk_runs, backend=backend,
              scheduler=scheduler, junit=junit)  # fmt: skip
    if not resume and (reused := reuse_complete_results(spec, out, junit=junit)) is not None:
        return reused
    done = open_results_folder(out, spec, resume=resume)
    t_start, started_utc = time.perf_counter(), utc_now()
    reuse_freed_memory()  # chunks may run in this process (--jobs 1)
    invariants = invariant_options(spec)
    sampled = [path for path, _ in spec.dimensions()]
    pool = dict(n_jobs=n_jobs, backend=backend, scheduler=scheduler)
    sequential = spec.statistics.stopping == "sequential"
    step = spec.statistics.batch_runs if sequential else spec.runs
    bar = _Progress(spec.runs - len(done) if not sequential else 0, progress)
    planned = 0
    try:
        while True:
            # Runs are a function of (campaign, index) alone, so the first n runs of a
            # sequential campaign are those of a fixed-size one, and a resume re-enters here.
            planned = min(spec.runs, planned + step)
            pending = expand(spec, [i for i in range(planned) if i not in done])
            if sequential:
                bar.total += len(pending)
            chunks = _chunks(pending, chunk_runs, n_jobs=n_jobs)
            tasks = [([run.to_dict() for run in chunk], invariants) for chunk in chunks]
            # New chunks are numbered after the highest existing one (never reusing an id),
            # and write_chunk refuses to replace a finished chunk.
            next_id = 1 + max((chunk_id(p) for p in chunk_files(out)), default=-1)
            for rows in _execute(_work, tasks, on_lost=_lost_rows, tick=bar.tick, **pool):
                write_chunk(out, next_id, results_frame(rows, sampled_paths=sampled))
                next_id += 1
                bar.update(len(rows))
            done = done | {run.index for run in pending}
            if planned >= spec.runs:
                break
            stats = campaign_stats(
                _prefix(read_results(out), planned), spec.invariants,
                statistics=spec.statistics, not_applicable=not_applicable(spec),
            )  # fmt: skip
            if all(s.decision in ("pass", "fail") for s in stats if s.gated):
                break
        t_sim = time.perf_counter() - t_start
        table = _prefix(read_results(out), planned)
        kept = _keep_traces(spec, table, out, pool)
    finally:
        stop_workers()  # every chunk is on disk by now, or the campaign is being interrupted
    write_summary_json(out / DESIGN_FILE, design_record(_recorded_runs(table), spec))
    t_latency = time.perf_counter()
    say("measuring the controller's latency (wall time, reported beside the verdict)")
    latency = measure_latency(spec, table)
    write_summary_json(out / LATENCY_FILE, latency)
    say(f"writing {out / 'summary.json'} and {out / MANIFEST}")
    summary = campaign_summary(table, spec, results_dir=out, runs_planned=planned)
    summary = with_latency(summary, latency)
    write_summary_json(out / "summary.json", summary)
    if junit is not None:
        write_junit(junit, summary)
    write_manifest(
        out,
        campaign_hash=spec.campaign_hash(),
        seed=spec.seed,
        campaign_text=spec.text,
        command_line=list(command_line),
        timings={
            "simulate_s": t_sim, "latency_pass_s": time.perf_counter() - t_latency,
            "total_s": time.perf_counter() - t_start,
        },
        extra={
            "runs": spec.runs, "runs_planned": planned, "stopping": spec.statistics.stopping,
            "n_jobs": n_jobs, "backend": backend, "chunk_runs": chunk_runs,
            "resumed_runs": len(done) - bar.done, "kept_traces": kept, "invariants": invariants,
        },
        started_utc=started_utc,
    )  # fmt: skip
    return CampaignOutcome(results_dir=out, table=table, summary=summary)


def _prefix(table: pd.DataFrame, n: int) -> pd.DataFrame:
    """The rows of runs 0..n−1 in run order (a sequential campaign's evidence so far)."""
    rows = table[table["run_index"] < n] if len(table) else table
    return rows.sort_values("run_index", kind="stable").reset_index(drop=True)


# ------------------------------------------------------------------------------------------
# What the report shows of the designs and delay processes, recorded with the results.
_CHANNELS = ("sensor_to_controller", "controller_to_actuator")


def _recorded_runs(table: pd.DataFrame) -> list[dict[str, Any]]:
    """The run specs as recorded in the table's ``run_spec_json`` (run order)."""
    return [json.loads(t) for t in table["run_spec_json"]]


def _piece_certificates(design: ControllerDesign, design_reference: float) -> dict[str, Any]:
    rho = design.rho_v_pieces
    return {
        "design_piece": int(design.model.steady_state(design_reference).piece),
        "pieces": [
            {"index": p, "name": piece.name, "rho_v": float(rho[p])}
            for p, piece in enumerate(design.model.pieces)
        ],
    }


def design_record(
    run_specs: Sequence[Mapping[str, Any]], spec: CampaignSpec | None = None
) -> dict[str, Any]:
    """The CLF certificate of every controller design and the declared τmax of every run's delay
    processes, as plain data (``DESIGN_FILE`` beside the results, read by the report).

    ``designs``: one entry per :func:`design_key` (ordered by first run), with its runs and
    ``ρ_V`` of the design's ``P`` on every PWA piece in closed loop with its ``K``
    (docs/method.md §6.1; below 1 the piece is certified), or ``error`` when the design cannot
    be built (its runs are error rows). ``declared_tau_max_s``: per channel, aligned with
    ``run_index``, the ``tau_max_s`` of the run's delay process (null when it cannot be built,
    e.g. a moved trace file). Each design and each distinct process is built once. With
    ``spec``, ``campaign``: the validated campaign (``config``, its canonical plain data, and
    ``dimensions``, the sampled inputs with their distributions), so the report never
    re-validates the campaign text with today's schema.
    """
    groups: dict[str, list[int]] = {}
    for data in run_specs:
        try:
            run = RunSpec.from_dict(data)
            key = design_key(run)
        except Exception:  # an unkeyable run is an error row already
            continue
        groups.setdefault(key, []).append(run.index)
    designs = []
    for key in sorted(groups, key=lambda k: groups[k][0]):
        info = json.loads(key)
        entry = {"key": key, "runs": groups[key]}
        try:
            entry |= _piece_certificates(_design(key), info["design_reference"])
        except Exception as exc:  # its runs are error rows already
            entry["error"] = f"{type(exc).__name__}: {exc}"
        designs.append(entry)
    cache: dict[str, float] = {}
    declared: dict[str, list[float]] = {ch: [] for ch in _CHANNELS}
    for data in run_specs:
        net = data.get("network") or {}
        for ch in _CHANNELS:
            cfg = net.get(ch)
            if cfg is None:
                declared[ch].append(math.nan)
                continue
            key = json.dumps([cfg, net.get("base_dir")], sort_keys=True)
            if key not in cache:
                try:
                    process = delay_process_from_config(
                        cfg, where=f"network.{ch}", base_dir=net.get("base_dir")
                    )
                    cache[key] = float(process.tau_max_s)
                except Exception:  # a moved trace file: the bound is then unknown, not fatal
                    cache[key] = math.nan
            declared[ch].append(cache[key])
    record: dict[str, Any] = {} if spec is None else {"campaign": {
        "config": spec.to_config(),
        "dimensions": [{"path": path, "distribution": dist.to_config()}
                       for path, dist in spec.dimensions()],
    }}  # fmt: skip
    return {
        **record,
        "format": 1,
        "designs": designs,
        "declared_tau_max_s": {"run_index": [int(d["index"]) for d in run_specs], **declared},
    }


# ------------------------------------------------------------------------------------------
# Latency, measured apart from the evidence.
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
    picks = rng.choice(rest, min(lat.random_runs, len(rest)), replace=False) if len(rest) else []
    chosen += [int(i) for i in picks]
    specs = ok.set_index("run_index")["run_spec_json"]
    measured = []
    for index in chosen:
        run = RunSpec.from_dict(json.loads(specs.loc[index]))
        recorder = RecordingController(_design(design_key(run)).controller)
        trace, _, _ = _simulate_group([run], controller=recorder)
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


def default_results_dir(name: str, parent: str | Path = "reports") -> Path:
    """``parent/name``, the default results folder of campaign ``name``, refused (ConfigError)
    unless it is a folder directly inside ``parent`` (``name`` is a label, not a path)."""
    root = Path(parent)
    folder = root / name
    inside = folder.resolve().parent == root.resolve()
    if not name or Path(name).name != name or name in (".", "..") or not inside:
        raise ConfigError(
            f"name = {name!r} cannot name a folder inside {str(root)!r}/ (the default results "
            "folder): use a plain name (letters, digits, '-', '_'), or give --out DIR"
        )
    return folder


def _check_resumable(out: Path, spec: CampaignSpec, table: pd.DataFrame) -> None:
    """Refuse to resume a folder holding another campaign's runs (or another --runs count,
    which changes a space-filling design): mixing them would report one campaign's evidence
    under another's hash. ``table``: the folder's readable chunks."""
    digest = spec.campaign_hash()
    done = table["run_index"] if len(table) else pd.Series([], dtype="int64")
    foreign = sorted(int(i) for i in done if i >= spec.runs)
    hashes = {json.loads(text)["campaign_hash"] for text in table.get("run_spec_json", [])}
    if foreign or hashes - {digest}:
        raise ConfigError(
            f"--resume: {out} holds runs of another campaign (hash {sorted(hashes)[0][:12]}, "
            f"this one {digest[:12]}, runs outside 0..{spec.runs - 1}: {foreign[:5]}); "
            "use the same campaign file and --runs, or another --out folder"
        )


#: Memory the campaign's own process holds per run (its expanded spec, task dict and results
#: row): measured 4-11 kB per run for the shipped campaigns, rounded up for the table's copies.
_BOOKKEEPING_BYTES_PER_RUN = 16 * 2**10
#: Memory of a worker process before its chunk (the imported libraries, compiled kernels and
#: controller designs; ~320 MB measured for the drivetrain).
_WORKER_BASE_BYTES = 320 * 2**20


#: A campaign that cannot be expanded to one run (a grid) is expanded in full for the memory
#: estimate up to this many runs (~1 ms per run).
_EXPAND_FOR_ESTIMATE_MAX_RUNS = 10_000


def check_flags(*, runs: int | None, n_jobs: int, chunk_runs: int | None, backend: str) -> None:
    """Bounds of the run options, each error naming its flag (``--runs 0``, ``--jobs -1``)."""
    check_choice("--backend", backend, BACKENDS)
    check_count("--jobs", n_jobs, maximum=MAX_JOBS)
    check_count("--runs", runs)
    check_count("--chunk-runs", chunk_runs)


def _trace_bytes_per_run(spec: CampaignSpec) -> int:
    """Trace memory of one of the campaign's runs (of its first run; 0 if that cannot be
    built: the run then fails as an error row, not for lack of memory)."""
    try:
        try:
            (first,) = expand(dataclasses.replace(spec, runs=1))
        except ConfigError:  # a grid's runs are its levels' product
            if spec.runs > _EXPAND_FOR_ESTIMATE_MAX_RUNS:
                return 0
            first = expand(spec)[0]
        n_x = 5 if first.plant.get("kind") == "drivetrain" else 2
        return trace_bytes(_n_steps(first), n_x)
    except Exception:  # an estimate only
        return 0


def preflight(
    spec: CampaignSpec,
    *,
    out: Path,
    n_jobs: int,
    chunk_runs: int | None,
    backend: str,
    scheduler: str | None,
    junit: str | Path | None,
) -> None:
    """Everything that can fail before simulating, checked before simulating: the memory the
    campaign needs against the memory available, ``out`` (not a file, not a foreign folder,
    writable), the ``junit`` file's folder (writable) and the dask scheduler (reachable).
    Writes nothing (probe files are removed)."""
    per_run = _trace_bytes_per_run(spec)
    chunk = chunk_runs or max(1, CHUNK_MEMORY_BUDGET_BYTES // max(per_run, 1))
    chunk = min(chunk, -(-spec.runs // n_jobs))
    local = backend != "dask"
    work = (n_jobs if local else 1) * (chunk * per_run + (_WORKER_BASE_BYTES if local else 0))
    table = spec.runs * _BOOKKEEPING_BYTES_PER_RUN
    available = available_memory_bytes()
    if available is not None and table + work > available:
        raise ConfigError(
            f"runs = {spec.runs} with --jobs {n_jobs} and chunks of {chunk} runs needs about "
            f"{gib(table + work)} of memory ({gib(table)} for the runs' table, {gib(work)} for "
            f"the chunks in flight), {gib(available)} is available: lower runs (or --runs), "
            "--chunk-runs or --jobs, or split the campaign"
        )
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a file; give a results folder")
    if out.is_dir() and any(out.iterdir()) and not is_results_folder(out):
        raise ConfigError(
            f"--out {str(out)!r} exists and is not an ncsverify results folder (it has no "
            f"{MANIFEST} and no chunks/); give a new or empty folder"
        )
    check_writable_folder(out, f"--out {str(out)!r}")
    if junit is not None:
        check_writable_file(junit, "--junit")
    if backend == "dask":
        check_scheduler(scheduler)


def open_results_folder(out: Path, spec: CampaignSpec, *, resume: bool) -> frozenset[int]:
    """The runs already in ``out``, after refusing a folder that must not be written to.

    Without ``resume`` a folder holding results is refused (no data is ever lost). With it,
    the folder must hold this campaign's runs; then unreadable chunks are moved to
    ``out/quarantine/`` (their runs are simulated again) and stale temp files are removed.
    """
    if not is_results_folder(out):
        return frozenset()
    bad = unreadable_chunks(out)
    if not resume:
        detail = (
            f"; chunk {bad[0][0].name} cannot be read ({bad[0][1]}), which --resume repairs"
            if bad
            else ""
        )
        raise ConfigError(
            f"--out {str(out)!r} already holds results of this or another campaign "
            f"({len(chunk_files(out))} chunks){detail}; use --resume to complete them, or "
            "choose another --out folder"
        )
    unreadable = {path for path, _ in bad}
    frames = [read_chunk(p) for p in chunk_files(out) if p not in unreadable]
    _check_resumable(out, spec, pd.concat(frames, ignore_index=True) if frames else pd.DataFrame())
    for (path, reason), moved in zip(bad, quarantine(out, [p for p, _ in bad]), strict=True):
        say(f"resume: chunk {path.name} cannot be read ({reason}); moved to {moved}, its runs "
            "are simulated again")  # fmt: skip
    for stale in remove_stale_temp_files(out):
        say(f"resume: removed the unfinished temp file {stale}")
    return finished_runs(out)


def reuse_complete_results(
    spec: CampaignSpec, out: Path, *, junit: str | Path | None
) -> CampaignOutcome | None:
    """The outcome of ``out`` when it already holds the complete results of this campaign (same
    campaign hash and runs, every run present, made by the same code: package versions and git
    commit, no uncommitted changes), so running it again only reports; else None.

    Nothing in ``out`` is changed (the caller re-renders the report); ``junit`` is written.
    """
    if not (out / MANIFEST).is_file() or not (out / "summary.json").is_file():
        return None
    try:
        manifest = read_manifest(out)
        table = read_results(out)
    except ConfigError:
        return None  # open_results_folder explains what is wrong with it
    now_git = git_state()
    same_code = (
        manifest.get("versions") == package_versions()
        and (manifest.get("git") or {}).get("commit") == now_git["commit"]
        and not (manifest.get("git") or {}).get("dirty")
        and not now_git["dirty"]
    )
    complete = len(table) == spec.runs and set(table["run_index"]) == set(range(spec.runs))
    if not (manifest["campaign_hash"] == spec.campaign_hash() and complete):
        return None
    if not same_code:
        say(f"{out} holds the complete results of this campaign, but made by other code or with "
            "uncommitted changes (package versions or git commit differ): not reused")  # fmt: skip
        return None
    say(
        f"{out} already holds the complete results of this campaign (hash "
        f"{spec.campaign_hash()[:12]}, {spec.runs} runs, same code): reusing them; remove the "
        "folder or give another --out to simulate again"
    )
    summary = campaign_summary(table, spec, results_dir=out)
    if (out / LATENCY_FILE).is_file():  # measured when the results were made: keep it
        summary = with_latency(summary, json.loads((out / LATENCY_FILE).read_text()))
    if junit is not None:
        write_junit(junit, summary)
    return CampaignOutcome(results_dir=out, table=table, summary=summary, reused=True)


def _lost_rows(task: tuple, cause: str) -> list[dict[str, Any]]:
    """Error rows for the runs of a chunk whose worker died twice (``on_lost`` of _execute)."""
    run_dicts, _ = task
    error = f"the worker simulating this run's chunk died: {cause}"
    return [make_row(RunSpec.from_dict(d), {}, error=error) for d in run_dicts]


def _lost_traces(task: tuple, cause: str) -> list[tuple[int, bytes]]:
    run_dicts, _ = task
    say(f"warning: no full trace kept for runs {[d['index'] for d in run_dicts]}: {cause}")
    return []


def _keep_traces(
    spec: CampaignSpec, table: pd.DataFrame, out: Path, pool: Mapping[str, Any]
) -> list[int]:
    """Write full traces of the K worst runs per invariant and N random runs, re-simulated on
    the campaign's workers (``pool``: the keyword arguments of :func:`_execute`)."""
    ok = table[table["outcome"] != "error"]
    chosen: list[int] = []
    for inv in spec.invariants:
        column = f"{inv.name}_margin"
        if inv.enabled and column in ok and spec.keep.worst_per_invariant:
            worst = ok.nsmallest(spec.keep.worst_per_invariant, column, keep="first")
            chosen.extend(int(i) for i in worst["run_index"])
    if spec.keep.random_sample and len(ok):
        rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(2,)))
        n = min(spec.keep.random_sample, len(ok))
        chosen.extend(int(i) for i in rng.choice(ok["run_index"].to_numpy(), n, replace=False))
    chosen = sorted(set(chosen))
    if not chosen:
        return []
    specs = ok.set_index("run_index")["run_spec_json"]
    dicts = [json.loads(specs.loc[i]) for i in chosen]
    n_jobs = max(1, int(pool["n_jobs"]))
    options = invariant_options(spec)
    tasks = [(dicts[i::n_jobs], options) for i in range(n_jobs) if dicts[i::n_jobs]]
    folder = out / "traces"
    folder.mkdir(parents=True, exist_ok=True)
    say(f"re-simulating the {len(chosen)} kept runs for their full traces")
    for traces in _execute(_trace_work, tasks, on_lost=_lost_traces, **pool):
        for index, data in traces:
            target = folder / f"run_{index:06d}.parquet"
            tmp = target.with_name(f".{target.name}{TEMP_SUFFIX}")
            tmp.write_bytes(data)
            os.replace(tmp, target)
    return chosen


def replay(results_dir: str | Path, run_index: int) -> tuple[RunSpec, dict[str, Any], pd.DataFrame]:
    """Re-simulate one run of a results folder from its seed.

    Returns the run, its recomputed results row and its full trace. The row equals the stored
    one except measured times (wall time, solve times and I7).
    """
    manifest = read_manifest(results_dir)
    table = read_results(results_dir)
    if table.empty:
        raise ConfigError(f"{results_dir} holds no results (no chunks/*.parquet)")
    match = table[table["run_index"] == run_index]
    if match.empty:
        raise ConfigError(
            f"--run {run_index} is not in {results_dir} (runs {int(table['run_index'].min())}.."
            f"{int(table['run_index'].max())})"
        )
    run = RunSpec.from_dict(json.loads(match.iloc[0]["run_spec_json"]))
    if run.campaign_hash != manifest["campaign_hash"]:
        raise ConfigError(
            f"run {run_index} of {results_dir} belongs to campaign {run.campaign_hash[:12]}, "
            f"the folder's manifest to {manifest['campaign_hash'][:12]}: not a consistent folder"
        )
    if "invariants" not in manifest:
        raise ConfigError(
            f"{Path(results_dir) / MANIFEST} has no key 'invariants': restore it, or run the "
            "campaign again with --resume (which rewrites it)"
        )
    invariants = manifest["invariants"]
    row = simulate_runs([run], invariants)[0]
    ((_, frame),) = trace_runs([run])
    return run, row, frame
