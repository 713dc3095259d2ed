"""The results folder of a campaign: its default place, the checks made before simulating
(flags, memory, writability, scheduler) and opening it for a new or resumed campaign."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from collections.abc import Iterator
from pathlib import Path

import pandas as pd

from ncsverify._preflight import (
    MAX_JOBS,
    available_memory_bytes,
    check_count,
    check_scheduler,
    check_writable_file,
    check_writable_folder,
    gib,
)
from ncsverify._validation import check_choice
from ncsverify.campaign import CampaignSpec, expand
from ncsverify.errors import ConfigError, Param
from ncsverify.plant.registry import PLANTS, dimensions
from ncsverify.results import (
    MANIFEST,
    chunk_files,
    finished_runs,
    is_results_folder,
    quarantine,
    read_chunk,
    remove_stale_temp_files,
    unreadable_chunks,
)
from ncsverify.runner.backends import BACKENDS
from ncsverify.runner.build import n_steps
from ncsverify.runner.progress import say
from ncsverify.sim.trace import CHUNK_MEMORY_BUDGET_BYTES, trace_bytes

__all__ = [
    "check_run_options",
    "default_results_dir",
    "hold_results_folder",
    "open_results_folder",
    "preflight",
]


def default_results_dir(name: str, parent: str | Path = "reports") -> Path:
    """``parent/name``, the default results folder of campaign ``name``, refused (ConfigError)
    unless it is a folder directly inside ``parent`` (``name`` is a label, not a path)."""
    root = Path(parent)
    folder = root / name
    inside = folder.resolve().parent == root.resolve()
    if not name or Path(name).name != name or name in (".", "..") or not inside:
        raise ConfigError(
            f"name = {name!r} cannot name a folder inside {str(root)!r}/ (the default results "
            "folder): use a plain name (letters, digits, '-', '_'), or give ", Param("out_dir"),
        )  # fmt: skip
    return folder


def check_resumable(out: Path, spec: CampaignSpec, table: pd.DataFrame) -> None:
    """Refuse to resume a folder holding another campaign's runs (or another number of runs,
    which changes a space-filling design): mixing them would report one campaign's evidence
    under another's hash. ``table``: the folder's readable chunks."""
    digest = spec.campaign_hash()
    done = table["run_index"] if len(table) else pd.Series([], dtype="int64")
    foreign = sorted(int(i) for i in done if i >= spec.runs)
    hashes = {json.loads(text)["campaign_hash"] for text in table.get("run_spec_json", [])}
    if foreign or hashes - {digest}:
        raise ConfigError(
            Param("resume", True), f": {out} holds runs of another campaign (hash "
            f"{sorted(hashes)[0][:12]}, this one {digest[:12]}, runs outside "
            f"0..{spec.runs - 1}: {foreign[:5]}); use the same campaign file and ", Param("runs"),
            ", or another ", Param("out_dir"), " folder",
        )  # fmt: skip


#: Memory the campaign's own process holds per run (its expanded spec, task dict and results
#: row): measured 4-11 kB per run for the shipped campaigns, rounded up for the table's copies.
_BOOKKEEPING_BYTES_PER_RUN = 16 * 2**10
#: Memory of a worker process before its chunk (the imported libraries, compiled kernels and
#: controller designs; ~320 MB measured for the drivetrain).
_WORKER_BASE_BYTES = 320 * 2**20


#: A campaign that cannot be expanded to one run (a grid) is expanded in full for the memory
#: estimate up to this many runs (~1 ms per run).
_EXPAND_FOR_ESTIMATE_MAX_RUNS = 10_000


def check_run_options(
    *, runs: int | None, n_jobs: int, chunk_runs: int | None, backend: str
) -> None:
    """Bounds of :func:`~ncsverify.runner.campaign.run_campaign`'s options, each error naming
    its parameter (:class:`~ncsverify.errors.Param`: ``n_jobs`` from Python, ``--jobs`` from the
    CLI)."""
    try:
        check_choice("backend", backend, BACKENDS)
    except ConfigError as exc:
        raise ConfigError(Param("backend"), str(exc).removeprefix("backend")) from None
    check_count("n_jobs", n_jobs, maximum=MAX_JOBS)
    check_count("runs", runs)
    check_count("chunk_runs", chunk_runs)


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
        return trace_bytes(n_steps(first), *dimensions(PLANTS[first.plant["kind"]],
                                                        first.plant.get("model")))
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
            f"runs = {spec.runs} with ", Param("n_jobs", n_jobs), f" and chunks of {chunk} runs "
            f"needs about {gib(table + work)} of memory ({gib(table)} for the runs' table, "
            f"{gib(work)} for the chunks in flight), {gib(available)} is available: lower runs "
            "(or ", Param("runs"), "), ", Param("chunk_runs"), " or ", Param("n_jobs"),
            ", or split the campaign",
        )  # fmt: skip
    named = Param("out_dir", str(out))
    if out.exists() and not out.is_dir():
        raise ConfigError(named, " is a file; give a results folder")
    if out.is_dir() and any(out.iterdir()) and not is_results_folder(out):
        raise ConfigError(
            named, f" exists and is not an ncsverify results folder (it has no {MANIFEST} and "
            "no chunks/); give a new or empty folder",
        )  # fmt: skip
    check_writable_folder(out, named)
    if junit is not None:
        check_writable_file(junit, Param("junit"))
    if backend == "dask":
        check_scheduler(scheduler)


@contextlib.contextmanager
def hold_results_folder(out: Path) -> Iterator[None]:
    """Hold ``out`` (created if missing) for one campaign: while held, another campaign on it,
    in this process or another, is refused with a ConfigError naming the folder.

    The hold is an exclusive ``flock`` on the folder itself, so it writes no lock file and ends
    with the process holding it (a killed campaign never leaves a stale lock behind). Without
    ``fcntl`` (Windows) nothing is held.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on POSIX
        yield
        return
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(
                Param("out_dir", str(out)), " is in use by another campaign that is still "
                "running (it holds the folder); wait for it to end, or choose another folder",
            ) from None  # fmt: skip
        try:
            yield
        finally:
            # Unlocked explicitly: forked workers share the descriptor and may outlive it.
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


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
            [f"; chunk {bad[0][0].name} cannot be read ({bad[0][1]}), which ",
             Param("resume", True), " repairs"]
            if bad
            else []
        )  # fmt: skip
        raise ConfigError(
            Param("out_dir", str(out)), " already holds results of this or another campaign "
            f"({len(chunk_files(out))} chunks)", *detail, "; use ", Param("resume", True),
            " to complete them, or choose another ", Param("out_dir"), " folder",
        )  # fmt: skip
    unreadable = {path for path, _ in bad}
    frames = [read_chunk(p) for p in chunk_files(out) if p not in unreadable]
    check_resumable(out, spec, pd.concat(frames, ignore_index=True) if frames else pd.DataFrame())
    for (path, reason), moved in zip(bad, quarantine(out, [p for p, _ in bad]), strict=True):
        say(f"resume: chunk {path.name} cannot be read ({reason}); moved to {moved}, its runs "
            "are simulated again")  # fmt: skip
    for stale in remove_stale_temp_files(out):
        say(f"resume: removed the unfinished temp file {stale}")
    return finished_runs(out)

