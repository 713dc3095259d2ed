"""Campaign orchestration: expanded runs -> chunks on the backend -> rows written as they finish
-> kept traces, design record, latency pass, summary and manifest.

Chunks are written atomically as they finish (``out/chunks``); a resumed campaign skips the runs
already written and ends with the table an uninterrupted one would have. Traces are kept only
for the runs a reviewer needs (the worst per invariant and a random sample), re-simulated at the
end from their seeds on the campaign's workers, which is exact because a run depends only on its
own seed stream.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ncsverify import _kernels
from ncsverify._pool import stop_workers
from ncsverify.campaign import CampaignSpec, RunSpec, expand
from ncsverify.ci_report import (
    CampaignSummary,
    campaign_summary,
    not_applicable,
    with_latency,
    write_junit,
    write_summary_json,
)
from ncsverify.errors import ConfigError
from ncsverify.results import (
    DESIGN_FILE,
    MANIFEST,
    TEMP_SUFFIX,
    chunk_files,
    chunk_id,
    git_state,
    make_row,
    package_versions,
    read_manifest,
    read_results,
    results_frame,
    utc_now,
    write_chunk,
    write_manifest,
)
from ncsverify.runner import backends
from ncsverify.runner.backends import (
    DEFAULT_CHUNK_RUNS,
    execute,
    make_chunks,
    tagged_call,
    trace_chunk,
)
from ncsverify.runner.batch import invariant_options
from ncsverify.runner.folder import (
    check_run_options,
    hold_results_folder,
    open_results_folder,
    preflight,
)
from ncsverify.runner.latency import (
    LATENCY_FILE,
    RecordedRun,
    latency_plan,
    record_runs,
    record_runs_pickled,
    time_recorded,
)
from ncsverify.runner.progress import Progress, say
from ncsverify.runner.records import (
    DELAY_FEATURES_FILE,
    delay_feature_table,
    design_record,
)
from ncsverify.stats import campaign_stats

__all__ = [
    "CampaignOutcome", "keep_traces", "kept_runs", "reuse_complete_results", "run_campaign",
]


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
    """Error rows for the runs of a chunk whose worker died twice (``on_lost`` of execute)."""
    run_dicts, _ = task
    error = f"the worker simulating this run's chunk died: {cause}"
    return [make_row(RunSpec.from_dict(d), {}, error=error) for d in run_dicts]


def _lost_traces(task: tuple, cause: str) -> list[tuple[int, bytes]]:
    run_dicts, _ = task
    say(f"warning: no full trace kept for runs {[d['index'] for d in run_dicts]}: {cause}")
    return []


def kept_runs(spec: CampaignSpec, table: pd.DataFrame) -> list[int]:
    """The runs whose full traces are kept: the K worst runs per invariant and N random runs
    (``spec.keep``), in run order."""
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
    return sorted(set(chosen))


def _trace_tasks(
    spec: CampaignSpec, table: pd.DataFrame, chosen: Sequence[int], n_tasks: int
) -> list[tuple]:
    """``trace_chunk`` arguments for the ``chosen`` runs, dealt round-robin into at most
    ``n_tasks`` tasks."""
    specs = table.set_index("run_index")["run_spec_json"]
    dicts = [json.loads(specs.loc[i]) for i in chosen]
    options = invariant_options(spec)
    n = max(1, n_tasks)
    return [(dicts[i::n], options) for i in range(n) if dicts[i::n]]


def _write_trace(folder: Path, index: int, data: bytes) -> None:
    target = folder / f"run_{index:06d}.parquet"
    tmp = target.with_name(f".{target.name}{TEMP_SUFFIX}")
    tmp.write_bytes(data)
    os.replace(tmp, target)


def keep_traces(
    spec: CampaignSpec, table: pd.DataFrame, out: Path, pool: Mapping[str, Any]
) -> list[int]:
    """Write full traces of the K worst runs per invariant and N random runs
    (:func:`kept_runs`), re-simulated on the campaign's workers (``pool``: the keyword
    arguments of :func:`~ncsverify.runner.backends.execute`)."""
    chosen = kept_runs(spec, table)
    if not chosen:
        return []
    tasks = _trace_tasks(spec, table, chosen, int(pool["n_jobs"]))
    folder = out / "traces"
    folder.mkdir(parents=True, exist_ok=True)
    say(f"re-simulating the {len(chosen)} kept runs for their full traces")
    for traces in execute(trace_chunk, tasks, on_lost=_lost_traces, **pool):
        for index, data in traces:
            _write_trace(folder, index, data)
    return chosen


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class _AfterRuns:
    """What :func:`_after_runs` produced besides the trace files."""

    kept: list[int]
    latency: list[RecordedRun] | None
    design: dict[str, Any]
    delays: pd.DataFrame


def _lost_tagged(task: tuple, cause: str) -> tuple[Any, None]:
    """``on_lost`` of :func:`_after_runs`: the task's tag and no result (made good by the
    caller, except a kept trace, which is only warned about)."""
    tag = task[0]
    if tag[0] == "kept":
        _lost_traces(task[2:], cause)
    return tag, None


def _after_runs(
    spec: CampaignSpec, table: pd.DataFrame, out: Path, pool: Mapping[str, Any]
) -> _AfterRuns:
    """Everything after the runs that needs no timing, as one batch of tasks on the campaign's
    workers, longest first: the latency pass's re-simulations (:func:`record_runs`; only the
    timing, :func:`time_recorded`, is left for afterwards), the design record and the delay
    features (on local workers; on dask, which may not see the campaign's files, here), and
    the kept traces, written as they come. Each result equals what this process would compute
    (they are functions of the run specs); a task whose worker died is done here instead."""
    plan = latency_plan(spec, table)
    chosen = kept_runs(spec, table)
    # The run specs go to the workers as their JSON text (pickled ~10x faster than the dicts).
    texts = table["run_spec_json"].tolist()
    tasks: list[tuple] = [(("latency",), record_runs_pickled, plan)] if plan else []
    if pool["backend"] != "dask":
        tasks.append((("design",), _design_record_json, texts, spec))
    tasks += [(("kept",), trace_chunk, *args)
              for args in _trace_tasks(spec, table, chosen, 2 * int(pool["n_jobs"]))]  # fmt: skip
    if pool["backend"] != "dask":
        tasks.append((("delays",), _delay_features_json, texts))
    folder = out / "traces"
    if chosen:
        folder.mkdir(parents=True, exist_ok=True)
    parts = [f"the {len(chosen)} kept runs for their full traces"] if chosen else []
    parts += [f"the {len(plan)} runs the latency pass times"] if plan else []
    if parts:
        say(f"re-simulating {' and '.join(parts)}")
    results: dict[str, Any] = {}
    for tag, value in execute(tagged_call, tasks, on_lost=_lost_tagged, **pool):
        if tag[0] == "kept":
            for index, data in value or ():
                _write_trace(folder, index, data)
        elif value is not None:
            results[tag[0]] = value
    recorded: list[RecordedRun] | None = None
    if plan is not None:  # a lost or unpicklable record is made here
        recorded = pickle.loads(results["latency"]) if "latency" in results else record_runs(plan)
    return _AfterRuns(
        kept=chosen,
        latency=recorded,
        design=results["design"] if "design" in results else _design_record_json(texts, spec),
        delays=results["delays"] if "delays" in results else _delay_features_json(texts),
    )


def _design_record_json(texts: Sequence[str], spec: CampaignSpec) -> dict[str, Any]:
    """:func:`~ncsverify.runner.records.design_record` of the run specs' JSON texts."""
    return design_record([json.loads(t) for t in texts], spec)


def _delay_features_json(texts: Sequence[str]) -> pd.DataFrame:
    """:func:`~ncsverify.runner.records.delay_feature_table` of the run specs' JSON texts."""
    return delay_feature_table([json.loads(t) for t in texts])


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

    ``runs`` overrides the campaign's number of runs (with sequential stopping: the most runs it
    may use). ``until_decided`` switches the campaign to sequential stopping
    (``statistics.stopping = "sequential"``): runs are added ``statistics.batch_runs`` at a time
    until every gate is decided. ``chunk_runs=None`` (default) sizes chunks automatically
    (:func:`~ncsverify.runner.backends.auto_chunk_runs`). Chunks are written as they finish
    (``out_dir/chunks``); with ``resume`` the runs already written are skipped and the final
    table equals an uninterrupted run's. Without ``resume`` an existing results folder is
    refused rather than overwritten (no data is ever lost), unless it holds this campaign's
    complete results (:func:`reuse_complete_results`), and a folder another running campaign
    writes is refused (:func:`~ncsverify.runner.folder.hold_results_folder`). Everything that
    can fail before
    simulating is checked first (:func:`preflight`). With signal handling opted in (below), the
    first SIGINT or SIGTERM while simulating saves the chunks in flight, then raises
    KeyboardInterrupt. After the runs, the
    controller's latency is measured apart (:mod:`~ncsverify.runner.latency`: the chosen runs
    re-simulated on the workers with the kept traces, their steps timed here once the workers
    have stopped) and written beside the verdict.

    The calling process is left as it is unless it opted in with
    :func:`~ncsverify.runner.process.configure_process` (as the CLI does): without it the
    allocator is not tuned, local workers are spawned rather than forked, no signal handler is
    installed (a SIGINT raises KeyboardInterrupt where it lands; the chunks already written
    stay, and ``resume`` completes them), and the ``multiprocessing`` start method is never set.
    The table is the same either way.
    """
    check_run_options(runs=runs, n_jobs=n_jobs, chunk_runs=chunk_runs, backend=backend)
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
    with hold_results_folder(out):
        return _run_in_folder(
            spec, out, resume=resume, junit=junit, n_jobs=n_jobs, backend=backend,
            scheduler=scheduler, chunk_runs=chunk_runs, progress=progress,
            command_line=command_line,
        )  # fmt: skip


def _run_in_folder(
    spec: CampaignSpec,
    out: Path,
    *,
    resume: bool,
    junit: str | Path | None,
    n_jobs: int,
    backend: str,
    scheduler: str | None,
    chunk_runs: int | None,
    progress: bool | None,
    command_line: Sequence[str],
) -> CampaignOutcome:
    """:func:`run_campaign` after its checks, with ``out`` held (:func:`hold_results_folder`)."""
    if not resume and (reused := reuse_complete_results(spec, out, junit=junit)) is not None:
        return reused
    done = open_results_folder(out, spec, resume=resume)
    t_start, started_utc = time.perf_counter(), utc_now()
    invariants = invariant_options(spec)
    sampled = list(spec.sampled_paths())
    pool: dict[str, Any] = dict(n_jobs=n_jobs, backend=backend, scheduler=scheduler)
    sequential = spec.statistics.stopping == "sequential"
    step = spec.statistics.batch_runs if sequential else spec.runs
    bar = Progress(spec.runs - len(done) if not sequential else 0, progress)
    planned = 0
    try:
        while True:
            # Runs are a function of (campaign, index) alone, so the first n runs of a
            # sequential campaign are those of a fixed-size one, and a resume re-enters here.
            planned = min(spec.runs, planned + step)
            pending = expand(spec, [i for i in range(planned) if i not in done])
            if sequential:
                bar.total += len(pending)
            chunks = make_chunks(pending, chunk_runs, n_jobs=n_jobs)
            tasks = [([run.to_dict() for run in chunk], invariants) for chunk in chunks]
            # New chunks are numbered after the highest existing one (never reusing an id),
            # and write_chunk refuses to replace a finished chunk.
            next_id = 1 + max((chunk_id(p) for p in chunk_files(out)), default=-1)
            worker = backends.simulate_chunk  # looked up now: the seam tests replace
            backends.warm_before_fork(pending, invariants, n_tasks=len(tasks), **pool)
            for rows in execute(worker, tasks, on_lost=_lost_rows, tick=bar.tick, **pool):
                write_chunk(out, next_id, results_frame(
                    rows, sampled_paths=sampled,
                    invariants=tuple(inv.name for inv in spec.invariants)))  # fmt: skip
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
        after = _after_runs(spec, table, out, pool)
    finally:
        stop_workers()  # every chunk is on disk by now, or the campaign is being interrupted
    t_after = time.perf_counter()
    write_summary_json(out / DESIGN_FILE, after.design)
    after.delays.to_parquet(out / DELAY_FEATURES_FILE, index=False)
    # Timed only now, with the workers stopped: nothing else of the campaign runs meanwhile.
    say("measuring the controller's latency (wall time, reported beside the verdict)")
    t_latency = time.perf_counter()
    latency = time_recorded(spec, after.latency)
    t_latency = time.perf_counter() - t_latency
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
            "simulate_s": t_sim, "after_runs_s": t_after - t_start - t_sim,
            "latency_timing_s": t_latency,
            "total_s": time.perf_counter() - t_start,
        },
        extra={
            "runs": spec.runs, "runs_planned": planned, "stopping": spec.statistics.stopping,
            "n_jobs": n_jobs, "backend": backend, "chunk_runs": chunk_runs,
            "resumed_runs": len(done) - bar.done, "kept_traces": after.kept,
            "invariants": invariants,
        },
        started_utc=started_utc,
    )  # fmt: skip
    return CampaignOutcome(results_dir=out, table=table, summary=summary)


def _prefix(table: pd.DataFrame, n: int) -> pd.DataFrame:
    """The rows of runs 0..n−1 in run order (a sequential campaign's evidence so far)."""
    rows = table[table["run_index"] < n] if len(table) else table
    return rows.sort_values("run_index", kind="stable").reset_index(drop=True)

