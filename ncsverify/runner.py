"""Running campaigns: expanded runs -> batched simulations -> checked rows, in parallel.

Data flows one way (ARCHITECTURE.md): a validated :class:`CampaignSpec` is expanded into plain-data
:class:`RunSpec` objects; compatible runs (same timing, horizon, fidelity and controller design) are
simulated in lockstep chunks; every run's trace is checked against I1–I9 and reduced to one results
row; rows are written chunk by chunk, atomically, as the chunks finish. Traces are kept only for the
runs a reviewer needs (the worst per invariant and a random sample), re-simulated at the end from
their seeds on the campaign's workers, which is exact because a run depends only on its own seed
stream.

Parallelism: local worker processes over chunks (:mod:`ncsverify._pool`: forked on Linux, loky
elsewhere), or a dask.distributed scheduler. The result table does not depend on the backend, the
worker count or the chunking (a test proves it); only measured times (wall time, solve times and
hence I7) vary between executions. Processes that run chunks keep freed heap memory for reuse
(:mod:`ncsverify._malloc`, a process-wide allocator setting, also applied by :func:`run_campaign`
to its caller's process).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import as_completed
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ncsverify import _kernels
from ncsverify._malloc import reuse_freed_memory
from ncsverify._pool import local_pool, stop_workers
from ncsverify.campaign import CampaignSpec, RunSpec, expand
from ncsverify.campaign.expand import absolute_overrides
from ncsverify.ci_report import campaign_summary, write_junit, write_summary_json
from ncsverify.errors import ConfigError, EnvironmentProblem
from ncsverify.invariants import InvariantContext, check_invariants
from ncsverify.network import delay_process_from_config
from ncsverify.plant import Propagator, dc_servo, double_integrator, load_drivetrain_params
from ncsverify.plant.base import Plant
from ncsverify.plant.batch import PlantBatch
from ncsverify.plant.drivetrain import Drivetrain
from ncsverify.results import (
    InvariantRecord,
    chunk_files,
    chunk_id,
    finished_runs,
    make_row,
    read_manifest,
    read_results,
    results_frame,
    write_chunk,
    write_manifest,
)
from ncsverify.sim.controller_node import ControllerDesign, design_controller
from ncsverify.sim.engine import LoopSettings, simulate
from ncsverify.sim.references import ReferenceProfile, profile_from_config
from ncsverify.sim.trace import BatchTrace

__all__ = [
    "BACKENDS",
    "CampaignOutcome",
    "build_plant",
    "controller_design",
    "design_key",
    "run_campaign",
    "simulate_runs",
]

BACKENDS = ("loky", "dask")
DEFAULT_CHUNK_RUNS = None  # auto: see _auto_chunk_runs
#: Trace memory one worker may hold for a chunk (bytes). A run's full trace takes ~530 bytes per
#: sample (drivetrain, n = 5): 1.1 MB for a 10 s run, so 256 runs of 10 s fit in ~270 MB.
CHUNK_MEMORY_BUDGET_BYTES = 300 * 2**20
_TRACE_BYTES_PER_STATE_STEP = 96  # 9 (R, K, n) float vectors + X, rounded up
_TRACE_BYTES_PER_STEP = 160  # the (R, K) scalars of BatchTrace, rounded up
DEFAULT_SUBSTEP_S = 5e-4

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
def _simulate_group(runs: Sequence[RunSpec]) -> tuple[BatchTrace, ControllerDesign, list[Plant]]:
    first = runs[0]
    design = _design(design_key(first))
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


def _context(trace: BatchTrace, design: ControllerDesign, plants, runs) -> InvariantContext:
    c = design.model.constraints
    tau = runs[0].network["design_tau_max_s"]
    output = np.stack([plant.output(trace.X[r]) for r, plant in enumerate(plants)])
    return InvariantContext(
        u_min=c.u_min, u_max=c.u_max, du_max=design.du_max, x_min=c.x_min, x_max=c.x_max,
        tau_max_sc_s=float(tau["sensor_to_controller"]),
        tau_max_ca_s=float(tau["controller_to_actuator"]), output=output,
    )  # fmt: skip


def _check(trace, design, plants, runs, invariants: Mapping[str, Mapping[str, Any]]):
    enabled = tuple(name for name, opts in invariants.items() if opts.get("enabled", True))
    results = check_invariants(
        trace, _context(trace, design, plants, runs), options=invariants, enabled=enabled
    )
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
            t0 = time.perf_counter()
            try:
                trace, design, plants = _simulate_group(attempt)
                results, enabled = _check(trace, design, plants, attempt, invariants)
            except Exception:
                if len(attempt) == 1:
                    rows[attempt[0].index] = make_row(attempt[0], {}, error=traceback.format_exc())
                continue
            wall = (time.perf_counter() - t0) / len(attempt)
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
                rows[run.index] = make_row(
                    run, records, wall_time_s=wall, solver_work=trace.solver_work[r]
                )
            if len(attempt) == len(group):
                break  # the whole group worked: no per-run retries
    return [rows[run.index] for run in runs]


def trace_runs(runs: Sequence[RunSpec]) -> list[tuple[RunSpec, pd.DataFrame]]:
    """Full per-step traces of ``runs`` (re-simulated from their seeds), one frame each."""
    out = []
    for group in _compatible_groups(runs):
        trace, _, plants = _simulate_group(group)
        for r, (run, plant) in enumerate(zip(group, plants, strict=True)):
            frame = trace.run_frame(
                r, output=plant.output, axle_wrap=getattr(plant, "axle_wrap", None),
                mode_of_piece=plant.mode_of_piece,
            )  # fmt: skip
            out.append((run, frame))
    return out


# ------------------------------------------------------------------------------------------
# Campaign execution.
@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class CampaignOutcome:
    """What :func:`run_campaign` produced: the results folder, table and CI summary."""

    results_dir: Path
    table: pd.DataFrame
    summary: dict[str, Any]

    @property
    def exit_code(self) -> int:
        return int(self.summary["exit_code"])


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
    per_run = n_steps * (_TRACE_BYTES_PER_STEP + _TRACE_BYTES_PER_STATE_STEP * n_x)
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


def _trace_work(run_dicts: list[dict[str, Any]]) -> list[tuple[int, bytes]]:
    """Worker entry point for kept traces: ``(run index, Parquet bytes)`` per run, serialised in
    the worker so the parent only writes files."""
    reuse_freed_memory()
    out = []
    for run, frame in trace_runs([RunSpec.from_dict(d) for d in run_dicts]):
        buffer = io.BytesIO()
        frame.to_parquet(buffer, index=False)
        out.append((run.index, buffer.getvalue()))
    return out


def _execute(
    fn: Callable[..., Any], tasks: list[tuple], *, n_jobs: int, backend: str, scheduler: str | None
) -> Iterator[Any]:
    """``fn(*task)`` for every task, on the chosen backend; results in completion order."""
    if backend == "dask":
        try:
            from distributed import Client
            from distributed import as_completed as dask_completed
        except ImportError as exc:  # pragma: no cover - depends on the installed extras
            raise EnvironmentProblem(
                "--backend dask needs the 'dask' extra: pip install 'ncsverify[dask]'"
            ) from exc
        if not scheduler:
            raise ConfigError("--backend dask needs --scheduler ADDRESS (e.g. tcp://host:8786)")
        with Client(scheduler) as client:
            futures = [client.submit(fn, *task, pure=False) for task in tasks]
            for future in dask_completed(futures):
                yield future.result()
        return
    if n_jobs == 1 or len(tasks) <= 1:
        for task in tasks:
            yield fn(*task)
        return
    futures = [local_pool(n_jobs).submit(fn, *task) for task in tasks]
    try:
        for future in as_completed(futures):
            yield future.result()
    finally:
        for future in futures:
            future.cancel()


class _Progress:
    """A one-line progress bar with ETA on a terminal; silent otherwise (CI, pipes)."""

    def __init__(self, total: int, enabled: bool | None) -> None:
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        if enabled is None:
            enabled = sys.stderr.isatty() and not os.environ.get("CI")
        self.enabled = enabled

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / self.done * (self.total - self.done) if self.done else float("nan")
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        sys.stderr.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} runs"
            f"  {elapsed:6.1f} s  ETA {eta:6.1f} s"
        )
        sys.stderr.flush()
        if self.done >= self.total:
            sys.stderr.write("\n")


def run_campaign(
    spec: CampaignSpec,
    *,
    out_dir: str | Path,
    runs: int | None = None,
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

    ``chunk_runs=None`` (default) sizes chunks automatically (:func:`_auto_chunk_runs`).
    Chunks are written as they finish (``out_dir/chunks``); with ``resume`` the runs already
    written are skipped and the final table equals an uninterrupted run's. Without ``resume`` an
    existing results folder is refused rather than overwritten (no data is ever lost).
    """
    if backend not in BACKENDS:
        raise ConfigError(f"--backend must be one of {list(BACKENDS)}, got {backend!r}")
    if n_jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {n_jobs}")
    # A bad NCSVERIFY_KERNELS is an environment error here, not an error row in every worker.
    _kernels.active()
    if runs is not None:
        if runs < 1:
            raise ConfigError(f"--runs must be >= 1, got {runs}")
        spec = dataclasses.replace(spec, runs=int(runs))
    out = Path(out_dir)
    done = finished_runs(out) if out.exists() else frozenset()
    if done and not resume:
        raise ConfigError(
            f"--out {out} already holds results of {len(done)} runs; use --resume to complete "
            "them or choose another folder"
        )
    t_start = time.perf_counter()
    reuse_freed_memory()  # chunks may run in this process (--jobs 1)
    all_runs = expand(spec)
    if done:
        _check_resumable(out, spec, done)
    pending = [run for run in all_runs if run.index not in done]
    invariants = invariant_options(spec)
    sampled = [path for path, _ in spec.dimensions()]
    # New chunks are numbered after the highest existing one (never reusing an id), and
    # write_chunk refuses to replace a finished chunk.
    next_id = 1 + max((chunk_id(p) for p in chunk_files(out)), default=-1)
    bar = _Progress(len(pending), progress)
    chunks = _chunks(pending, chunk_runs, n_jobs=n_jobs)
    tasks = [([run.to_dict() for run in chunk], invariants) for chunk in chunks]
    pool = dict(n_jobs=n_jobs, backend=backend, scheduler=scheduler)
    try:
        for rows in _execute(_work, tasks, **pool):
            write_chunk(out, next_id, results_frame(rows, sampled_paths=sampled))
            next_id += 1
            bar.update(len(rows))
        t_sim = time.perf_counter() - t_start
        table = read_results(out)
        kept = _keep_traces(spec, table, out, pool)
    finally:
        stop_workers()  # every chunk is on disk by now, or the campaign is being interrupted
    summary = campaign_summary(table, spec, results_dir=out)
    write_summary_json(out / "summary.json", summary)
    if junit is not None:
        write_junit(junit, summary)
    write_manifest(
        out,
        campaign_hash=spec.campaign_hash(),
        seed=spec.seed,
        campaign_text=spec.text,
        command_line=list(command_line),
        timings={"simulate_s": t_sim, "total_s": time.perf_counter() - t_start},
        extra={
            "runs": spec.runs, "n_jobs": n_jobs, "backend": backend, "chunk_runs": chunk_runs,
            "resumed_runs": len(done), "kept_traces": kept, "invariants": invariants,
        },
    )  # fmt: skip
    return CampaignOutcome(results_dir=out, table=table, summary=summary)


def _check_resumable(out: Path, spec: CampaignSpec, done: frozenset[int]) -> None:
    """Refuse to resume a folder holding another campaign's runs (or another --runs count,
    which changes a space-filling design): mixing them would report one campaign's evidence
    under another's hash."""
    digest = spec.campaign_hash()
    foreign = sorted(i for i in done if i >= spec.runs)
    table = read_results(out)
    hashes = {json.loads(text)["campaign_hash"] for text in table["run_spec_json"].dropna()}
    if foreign or hashes - {digest}:
        raise ConfigError(
            f"--resume: {out} holds runs of another campaign (hash {sorted(hashes)[0][:12]}, "
            f"this one {digest[:12]}, runs outside 0..{spec.runs - 1}: {foreign[:5]}); "
            "use the same campaign file and --runs, or another --out folder"
        )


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
    tasks = [(dicts[i::n_jobs],) for i in range(n_jobs) if dicts[i::n_jobs]]
    folder = out / "traces"
    folder.mkdir(parents=True, exist_ok=True)
    for traces in _execute(_trace_work, tasks, **pool):
        for index, data in traces:
            target = folder / f"run_{index:06d}.parquet"
            tmp = target.with_suffix(".tmp")
            tmp.write_bytes(data)
            os.replace(tmp, target)
    return chosen


def replay(results_dir: str | Path, run_index: int) -> tuple[RunSpec, dict[str, Any], pd.DataFrame]:
    """Re-simulate one run of a results folder from its seed.

    Returns the run, its recomputed results row and its full trace. The row equals the stored
    one except measured times (wall time, solve times and I7).
    """
    table = read_results(results_dir)
    match = table[table["run_index"] == run_index]
    if match.empty:
        raise ConfigError(
            f"--run {run_index} is not in {results_dir} (runs {int(table['run_index'].min())}.."
            f"{int(table['run_index'].max())})"
        )
    run = RunSpec.from_dict(json.loads(match.iloc[0]["run_spec_json"]))
    if not (Path(results_dir) / "manifest.json").exists():
        raise ConfigError(f"{results_dir} has no manifest.json: not a complete results folder")
    manifest = read_manifest(results_dir)
    if run.campaign_hash != manifest["campaign_hash"]:
        raise ConfigError(
            f"run {run_index} of {results_dir} belongs to campaign {run.campaign_hash[:12]}, "
            f"the folder's manifest to {manifest['campaign_hash'][:12]}: not a consistent folder"
        )
    invariants = manifest["invariants"]
    row = simulate_runs([run], invariants)[0]
    ((_, frame),) = trace_runs([run])
    return run, row, frame
