"""Execution backends: chunks of runs on worker processes or a dask cluster.

``loky`` (the default name, kept for the CLI) runs chunks on the supervised local worker pool
(:mod:`ncsverify._pool`: forked on Linux after :func:`~ncsverify.runner.process.configure_process`,
spawned otherwise), or in the calling process for one job or one chunk; ``dask`` submits them to a
dask.distributed scheduler. The results do not depend on the backend, the worker count or the
chunking (docs/develop.md "Bit identity").

The worker entry points :func:`simulate_chunk` and :func:`trace_chunk` are module-level so the
pools and dask can pickle them; :func:`~ncsverify.runner.campaign.run_campaign` looks
:func:`simulate_chunk` up here when it runs, which makes it the seam a test replaces (a forked
worker inherits the replacement).
"""

from __future__ import annotations

import contextlib
import functools
import io
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from ncsverify._malloc import reuse_freed_memory
from ncsverify._pool import StopRequest, deferred_interrupts, local_pool, will_fork
from ncsverify._preflight import SCHEDULER_TIMEOUT_S, check_scheduler
from ncsverify.campaign import RunSpec
from ncsverify.errors import EnvironmentProblem, Param
from ncsverify.plant.registry import PLANTS, dimensions
from ncsverify.runner.batch import (
    check_group,
    compatible_groups,
    simulate_group,
    simulate_runs,
    trace_runs,
)
from ncsverify.runner.build import design_key, n_steps
from ncsverify.runner.process import process_settings
from ncsverify.sim.trace import CHUNK_MEMORY_BUDGET_BYTES, trace_bytes

__all__ = [
    "BACKENDS",
    "DEFAULT_CHUNK_RUNS",
    "auto_chunk_runs",
    "execute",
    "make_chunks",
    "simulate_chunk",
    "tagged_call",
    "trace_chunk",
    "warm_before_fork",
]

BACKENDS = ("loky", "dask")
DEFAULT_CHUNK_RUNS = None  # auto: see auto_chunk_runs


def auto_chunk_runs(group: Sequence[RunSpec], n_jobs: int) -> int:
    """Runs per chunk when none is given: as few chunks as keep every worker busy, capped by
    :data:`CHUNK_MEMORY_BUDGET_BYTES` of trace memory per chunk.

    The engine's per-step Python cost is paid once per chunk, so large chunks are cheaper per
    run. Chunks are of equal size and their number a multiple of ``n_jobs`` (at least two per
    worker), so no worker is left with one extra chunk at the end.
    """
    try:
        steps = n_steps(group[0])
        n_x, n_u = dimensions(PLANTS[group[0].plant["kind"]], group[0].plant.get("model"))
    except Exception:
        return 1
    per_run = trace_bytes(steps, n_x, n_u)
    cap = max(1, CHUNK_MEMORY_BUDGET_BYTES // max(per_run, 1))
    jobs = max(1, n_jobs)
    n_chunks = max(-(-len(group) // cap), 2 * jobs)
    n_chunks = -(-n_chunks // jobs) * jobs
    return int(max(1, -(-len(group) // n_chunks)))


def make_chunks(
    runs: Sequence[RunSpec], size: int | None, *, n_jobs: int = 1
) -> list[list[RunSpec]]:
    """Chunks of compatible runs, in run order within each compatibility group.

    ``size=None`` picks each group's chunk size with :func:`auto_chunk_runs`.
    """
    out: list[list[RunSpec]] = []
    for group in compatible_groups(runs):
        step = size if size is not None else auto_chunk_runs(group, n_jobs)
        out.extend(group[i : i + step] for i in range(0, len(group), step))
    return out


def simulate_chunk(
    run_dicts: list[dict[str, Any]], invariants: dict[str, dict[str, Any]]
) -> list[dict[str, Any]]:
    """Worker entry point: the results rows of a chunk of runs given as plain dicts
    (:meth:`RunSpec.to_dict`), checked against ``invariants``."""
    return simulate_runs([RunSpec.from_dict(d) for d in run_dicts], invariants)


def trace_chunk(
    run_dicts: list[dict[str, Any]], invariants: Mapping[str, Mapping[str, Any]]
) -> list[tuple[int, bytes]]:
    """Worker entry point for kept traces: ``(run index, Parquet bytes)`` per run, serialised in
    the worker so the parent only writes files (``invariants``: the campaign's options, for the
    per-step margins the traces record)."""
    out: list[tuple[int, bytes]] = []
    for run, frame in trace_runs([RunSpec.from_dict(d) for d in run_dicts], invariants):
        buffer = io.BytesIO()
        frame.to_parquet(buffer, index=False)
        out.append((run.index, buffer.getvalue()))
    return out


_WARMED: set[str] = set()


def warm_before_fork(
    runs: Sequence[RunSpec], invariants: Mapping[str, Mapping[str, Any]], *, n_tasks: int,
    n_jobs: int, backend: str, scheduler: str | None = None,
) -> None:
    """Before :func:`execute` forks local workers for ``n_tasks`` tasks: simulate and check the
    first of ``runs`` here, once per controller design, so this process holds its design, the
    compiled kernels and I10's reach times (:mod:`ncsverify.sim.reachability`) and every
    forked worker inherits them instead of building them itself (~1 s of CPU per worker: the
    design, importing numba, loading the cached kernels).

    Nothing else is kept: the workers simulate every run themselves, and a design or kernel
    is the same object whichever process built it (they are pure functions of the run). Does
    nothing when the tasks run here, on dask, or on spawned workers (which inherit nothing),
    and when the first run fails to build or simulate (its worker records the error row).
    """
    del scheduler  # the keyword arguments are execute's
    if backend != "loky" or min(n_jobs, n_tasks) <= 1 or not runs:
        return
    if not will_fork(process_settings().fork_workers):
        return
    try:
        key = design_key(runs[0])
        if key in _WARMED:
            return
        _WARMED.add(key)
        first = [runs[0]]
        trace, design, plants = simulate_group(first)
        check_group(trace, design, plants, first, invariants)
    except Exception:  # a worker meets the same error and records it
        return


def tagged_call(tag: Any, fn: Callable[..., Any], *args: Any) -> tuple[Any, Any]:
    """Worker entry point for tasks of several kinds in one :func:`execute`: ``(tag,
    fn(*args))``, so the caller knows what each result (in completion order) is."""
    return tag, fn(*args)


def _in_worker(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a worker process, which keeps freed heap memory for the next chunk
    (:mod:`ncsverify._malloc`; a worker is the runner's own process, the caller's is not)."""
    reuse_freed_memory()
    return fn(*args)


def execute(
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

    With ``handle_signals`` (:func:`~ncsverify.runner.process.configure_process`) the first
    SIGINT/SIGTERM stops starting tasks: the running ones are still yielded (so the caller saves
    them), then KeyboardInterrupt is raised. A task whose local worker died twice yields
    ``on_lost(task, cause)`` (:mod:`ncsverify._pool`).
    """
    settings = process_settings()
    message = "finishing the chunks in flight, then stopping (a second signal stops at once)"
    interrupts: contextlib.AbstractContextManager[StopRequest] = (
        deferred_interrupts(message)
        if settings.handle_signals
        else contextlib.nullcontext(StopRequest())
    )
    in_worker = functools.partial(_in_worker, fn)
    with interrupts as stop:
        if backend == "dask":
            yield from _execute_dask(in_worker, tasks, scheduler, stop)
        elif n_jobs == 1 or len(tasks) <= 1:
            for task in tasks:
                if stop():
                    break
                yield fn(*task)
        else:
            yield from local_pool(n_jobs, fork=settings.fork_workers).imap_unordered(
                in_worker, tasks, on_lost=on_lost, stop=stop, tick=tick
            )
        if stop():
            raise KeyboardInterrupt


def _execute_dask(
    fn: Callable[..., Any], tasks: list[tuple], scheduler: str | None, stop: Callable[[], bool]
) -> Iterator[Any]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise EnvironmentProblem(
            Param("backend", "dask"), " needs the 'dask' extra: pip install 'ncsverify[dask]'"
        ) from exc
    check_scheduler(scheduler)
    try:
        client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise EnvironmentProblem(
            Param("scheduler", scheduler), f": cannot connect to the dask scheduler ({exc}); "
            "start it or give the right address"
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
