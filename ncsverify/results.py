"""Results tables: one row per run, Parquet chunks written atomically, and the run manifest.

Layout of a results directory::

    OUT/manifest.json            versions, git commit, campaign hash, seed, file text, command line
    OUT/chunks/chunk-000000.parquet, chunk-000001.parquet, ...

Columns, in this fixed order (:func:`results_columns`):

* ``run_index`` (int64), ``seed_entropy`` (int64), ``seed_spawn_key`` (str, e.g. ``"1,17"``):
  ``np.random.SeedSequence(seed_entropy, spawn_key=(1, 17))`` rebuilds the run's stream;
* one column per sampled input, named by its key path (``plant.parameters.k_s``), float or str;
* per invariant ``I<n>_margin`` (float, signed: > 0 holds, < 0 violated, in the invariant's
  units; NaN if not checked), ``I<n>_t_worst_s`` (float, time of the smallest margin),
  ``I<n>_pass`` (nullable boolean; NA if not checked);
* ``outcome`` in {"pass", "fail", "error"}, ``error`` (text/traceback or None);
* ``run_spec_json``: the run's plain-data :class:`~ncsverify.campaign.RunSpec` as JSON, so any row
  can be replayed without re-expanding the campaign.

A chunk is written to a temporary file in the same directory and renamed with ``os.replace``
(atomic on POSIX and Windows), so a crash never leaves a partial ``chunk-*.parquet`` behind;
readers only look at ``chunk-*.parquet``.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import math
import os
import platform
import secrets
import shutil
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ncsverify._validation import check_choice, check_int
from ncsverify.errors import ConfigError
from ncsverify.invariants import INVARIANTS

INVARIANT_NAMES = INVARIANTS  # one registry: ncsverify.invariants.REGISTRY
OUTCOMES = ("pass", "fail", "error")
CHUNKS_DIR = "chunks"
MANIFEST = "manifest.json"
#: The designs and declared delay bounds of the runs, recorded at campaign time
#: (``ncsverify.runner.design_record``) so the report reads them instead of rebuilding them.
DESIGN_FILE = "design.json"
QUARANTINE_DIR = "quarantine"
TEMP_SUFFIX = ".tmp"
_HEAD = ("run_index", "seed_entropy", "seed_spawn_key")
#: The exact solver's deterministic work measure per run (``BatchTrace.solver_work``): the
#: largest per-step value, the first step attaining it, and the sum over the run.
SOLVER_WORK_COLUMNS = ("solver_work_max", "solver_work_max_step", "solver_work_total")
# No wall-time column: the table is evidence and must be bit-identical on any machine and load
# (timings go to the manifest, beside the verdict).
_TAIL = ("outcome", "error", *SOLVER_WORK_COLUMNS, "run_spec_json")


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantRecord:
    """One invariant's result on one run.

    Attributes
    ----------
    margin : float
        Smallest signed margin over the run (> 0 holds, < 0 violated), invariant's units.
    t_worst_s : float
        Time of that margin, seconds (NaN if not meaningful).
    passed : bool
        Whether the invariant held on the run (margin ≥ −tolerance, as the invariant decides).
    """

    margin: float
    t_worst_s: float
    passed: bool

    def __post_init__(self) -> None:
        if not isinstance(self.passed, bool | np.bool_):
            raise ConfigError(f"InvariantRecord.passed must be a bool, got {self.passed!r}")
        if math.isnan(float(self.margin)):
            raise ConfigError("InvariantRecord.margin must not be NaN for a checked invariant")


def invariant_columns(name: str) -> tuple[str, str, str]:
    """``(f"{name}_margin", f"{name}_t_worst_s", f"{name}_pass")``."""
    return f"{name}_margin", f"{name}_t_worst_s", f"{name}_pass"


def results_columns(
    sampled_paths: Sequence[str], invariants: Sequence[str] = INVARIANT_NAMES
) -> list[str]:
    """The fixed column order of a results table."""
    cols = [*_HEAD, *sampled_paths]
    for name in invariants:
        cols.extend(invariant_columns(name))
    return [*cols, *_TAIL]


def outcome_of(records: Mapping[str, InvariantRecord | None], error: str | None) -> str:
    """ "error" if the run raised, "fail" if any checked invariant failed, else "pass"."""
    if error is not None:
        return "error"
    return "fail" if any(r is not None and not r.passed for r in records.values()) else "pass"


def solver_work_columns(work: np.ndarray) -> dict[str, int]:
    """The :data:`SOLVER_WORK_COLUMNS` of one run from its per-step work (K,)."""
    work = np.asarray(work, dtype=np.int64)
    if work.size == 0:
        return dict.fromkeys(SOLVER_WORK_COLUMNS, 0)
    step = int(np.argmax(work))  # first occurrence of the maximum
    return {
        "solver_work_max": int(work[step]),
        "solver_work_max_step": step,
        "solver_work_total": int(work.sum()),
    }


def make_row(
    run: Any,
    records: Mapping[str, InvariantRecord | None],
    *,
    error: str | None = None,
    solver_work: np.ndarray | None = None,
) -> dict[str, Any]:
    """A results row for ``run`` (a RunSpec) from its invariant records (None = not checked).

    An errored run (``error`` given) has every invariant unchecked whatever ``records`` say.
    ``solver_work`` (K,) is the run's per-step solver work (``BatchTrace.solver_work``); without
    it (an errored run) the work columns are missing (NA).
    """
    row: dict[str, Any] = {
        "run_index": run.index,
        "seed_entropy": run.seed_entropy,
        "seed_spawn_key": ",".join(str(x) for x in run.seed_spawn_key),
        **run.sampled,
    }
    for name, record in records.items():
        if not name.isidentifier():  # a built-in or a user invariant's name
            check_choice("invariant", name, INVARIANT_NAMES)
        m, t, p = invariant_columns(name)
        if record is None or error is not None:
            row[m], row[t], row[p] = math.nan, math.nan, pd.NA
        else:
            row[m], row[t], row[p] = float(record.margin), float(record.t_worst_s), record.passed
    row["outcome"] = outcome_of(records, error)
    row["error"] = error
    if solver_work is not None and error is None:
        row.update(solver_work_columns(solver_work))
    row["run_spec_json"] = run.to_json()
    return row


def results_frame(
    rows: Iterable[Mapping[str, Any]],
    *,
    sampled_paths: Sequence[str],
    invariants: Sequence[str] = INVARIANT_NAMES,
) -> pd.DataFrame:
    """Rows -> DataFrame with the fixed column order and dtypes (missing cells become NA).

    Raises
    ------
    ConfigError
        On a key that is not a column, or an ``outcome`` outside {"pass", "fail", "error"}.
    """
    columns = results_columns(sampled_paths, invariants)
    rows = list(rows)
    for i, row in enumerate(rows):
        for key in row:
            if key not in columns:
                raise ConfigError(f"results row {i}: unknown column {key!r}")
        check_choice(f"results row {i} outcome", row.get("outcome"), OUTCOMES)
    data: dict[str, Any] = {}
    for col in columns:
        values = [row.get(col) for row in rows]
        if col in ("run_index", "seed_entropy"):
            data[col] = pd.array(values, dtype="int64")
        elif col in SOLVER_WORK_COLUMNS:
            data[col] = pd.array(values, dtype="Int64")
        elif col.endswith("_pass"):
            data[col] = pd.array([pd.NA if v is None else v for v in values], dtype="boolean")
        elif col.endswith(("_margin", "_t_worst_s")):
            data[col] = np.array([math.nan if v is None else v for v in values], dtype=float)
        elif col in ("seed_spawn_key", "outcome", "error", "run_spec_json"):
            data[col] = pd.array(values, dtype=object)
        else:  # a sampled input: float, or str for a choice of strings
            text = any(isinstance(v, str) for v in values)
            data[col] = (
                pd.array(values, dtype=object)
                if text
                else np.array([math.nan if v is None else v for v in values], dtype=float)
            )
    return pd.DataFrame(data, columns=columns)


def _chunks(out_dir: str | Path) -> Path:
    return Path(out_dir) / CHUNKS_DIR


def chunk_path(out_dir: str | Path, chunk_id: int) -> Path:
    """``OUT/chunks/chunk-<id:06d>.parquet``."""
    check_int("chunk_id", chunk_id, minimum=0)
    return _chunks(out_dir) / f"chunk-{chunk_id:06d}.parquet"


def _atomic_write_bytes(target: Path, write: Any, *, exclusive: bool = False) -> Path:
    """Write via ``write(tmp_path)`` to a hidden temp file next to ``target``, then rename.

    The temp file is created with mode 0666 minus the umask (like any file the user creates:
    0644 under the usual umask 022), so results can be shared. ``exclusive``: link instead of
    rename, so an existing ``target`` (e.g. written meanwhile by a concurrent resume) is never
    replaced: FileExistsError instead.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = target.parent / f".{target.name}.{secrets.token_hex(4)}{TEMP_SUFFIX}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:
            continue
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if exclusive:
            os.link(tmp, target)
            os.unlink(tmp)
        else:
            os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return target


def chunk_schema(df: pd.DataFrame) -> pa.Schema:
    """The Arrow schema of a results chunk: one type per column whatever its values, so every
    chunk of a folder has the same schema and ``OUT/chunks`` reads as one dataset.

    (Left to inference, a column of only missing values, e.g. ``error`` in a chunk without
    errors, would be typed null in that chunk and string in others.)
    """
    fields = []
    for col in df.columns:
        if col in ("run_index", "seed_entropy"):
            kind = pa.int64()
        elif col.endswith("_pass"):
            kind = pa.bool_()
        elif col in ("seed_spawn_key", "outcome", "error", "run_spec_json"):
            kind = pa.string()
        elif pd.api.types.is_numeric_dtype(df[col].dtype):
            kind = pa.float64()
        else:  # a sampled choice of strings
            kind = pa.string()
        fields.append(pa.field(col, kind))
    return pa.schema(fields)


def _write_parquet(df: pd.DataFrame, path: str | Path) -> None:
    table = pa.Table.from_pandas(df, schema=chunk_schema(df), preserve_index=False)
    pq.write_table(table, path)


def write_chunk(out_dir: str | Path, chunk_id: int, df: pd.DataFrame) -> Path:
    """Write one chunk of rows atomically as Parquet; returns its path.

    Raises
    ------
    ConfigError
        If the frame lacks ``run_index`` or repeats a run index.
    """
    if "run_index" not in df.columns:
        raise ConfigError("a results chunk needs a 'run_index' column")
    if df["run_index"].duplicated().any():
        raise ConfigError("a results chunk must not repeat a run_index")
    target = chunk_path(out_dir, chunk_id)
    if target.exists():
        raise ConfigError(f"{target} already exists: a finished chunk is never replaced")
    return _atomic_write_bytes(target, lambda tmp: _write_parquet(df, tmp), exclusive=True)


def write_text_atomic(target: Path, text: str) -> Path:
    """Write a UTF-8 text file atomically (readers see the old file or the new, never half)."""
    return _atomic_write_bytes(target, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def chunk_id(path: str | Path) -> int:
    """The id of a chunk file written by :func:`write_chunk`."""
    return int(Path(path).stem.split("-")[-1])


def chunk_files(out_dir: str | Path) -> list[Path]:
    """Finished chunk files (temporary files are ignored), sorted by name."""
    folder = _chunks(out_dir)
    return sorted(folder.glob("chunk-*.parquet")) if folder.is_dir() else []


def read_chunk(path: str | Path, columns: Sequence[str] | None = None) -> pd.DataFrame:
    """One chunk file; ConfigError naming it and the fix if it cannot be read (truncated,
    overwritten, not Parquet, no ``run_index``)."""
    path = Path(path)
    try:
        df = pd.read_parquet(path, engine="pyarrow", columns=None if columns is None else columns)
        if "run_index" not in df.columns:
            raise ValueError("no run_index column")
    except (OSError, ValueError, pa.ArrowException) as exc:
        folder = path.parent.parent
        raise ConfigError(
            f"results chunk {str(path)!r} cannot be read ({_first_line(exc)}): run the campaign "
            f"again with --out {str(folder)!r} --resume, which moves it to "
            f"{str(folder / QUARANTINE_DIR)!r} and simulates its runs again"
        ) from exc
    return df


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def read_results(out_dir: str | Path) -> pd.DataFrame:
    """All chunks concatenated and sorted by run index (empty frame if there are none).

    Raises
    ------
    ConfigError
        If a chunk cannot be read (:func:`read_chunk`), or two chunks hold the same run (a
        resume bug that would double-count evidence).
    """
    files = chunk_files(out_dir)
    if not files:
        return pd.DataFrame()
    frames = [read_chunk(f) for f in files]
    df = pd.concat(frames, ignore_index=True)
    dup = df["run_index"][df["run_index"].duplicated()]
    if len(dup):
        raise ConfigError(f"{out_dir}: runs {sorted(set(dup.tolist()))[:10]} appear in two chunks")
    return df.sort_values("run_index", kind="stable").reset_index(drop=True)


def finished_runs(out_dir: str | Path) -> frozenset[int]:
    """Run indices already in a finished chunk (for resume; any outcome counts)."""
    done: set[int] = set()
    for f in chunk_files(out_dir):
        done.update(int(i) for i in read_chunk(f, columns=["run_index"])["run_index"])
    return frozenset(done)


def unreadable_chunks(out_dir: str | Path) -> list[tuple[Path, str]]:
    """``(chunk file, reason)`` for every chunk that cannot be read in full."""
    bad = []
    for f in chunk_files(out_dir):
        try:
            read_chunk(f)
        except ConfigError as exc:
            bad.append((f, _first_line(exc.__cause__ or exc)))
    return bad


def quarantine(out_dir: str | Path, files: Iterable[Path]) -> list[Path]:
    """Move ``files`` into ``OUT/quarantine/`` (never deleting data: an existing name gets a
    numbered suffix); returns their new paths."""
    folder = Path(out_dir) / QUARANTINE_DIR
    moved = []
    for f in files:
        folder.mkdir(parents=True, exist_ok=True)
        target, n = folder / f.name, 1
        while target.exists():
            target, n = folder / f"{f.name}.{n}", n + 1
        shutil.move(str(f), target)
        moved.append(target)
    return moved


def remove_stale_temp_files(out_dir: str | Path) -> list[Path]:
    """Delete the hidden temp files of writers that were killed before renaming them (only
    ever partial copies of files that were not published); returns them."""
    out = Path(out_dir)
    stale: list[Path] = []
    for folder in (out, out / CHUNKS_DIR, out / "traces"):
        if folder.is_dir():
            stale.extend(p for p in folder.glob(f".*{TEMP_SUFFIX}") if p.is_file())
            stale.extend(p for p in folder.glob(f"*{TEMP_SUFFIX}") if p.is_file())
    for p in set(stale):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    return sorted(set(stale))


def is_results_folder(out_dir: str | Path) -> bool:
    """Whether ``out_dir`` looks like a folder written by the runner (a manifest or chunks)."""
    out = Path(out_dir)
    return (out / MANIFEST).is_file() or (out / CHUNKS_DIR).is_dir()


# ----------------------------------------------------------------------------------- manifest
_PACKAGES = (
    "numpy", "scipy", "cvxpy", "clarabel", "pandas", "pyarrow", "joblib", "numba", "ncsverify",
)  # fmt: skip


def package_versions(names: Sequence[str] = _PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution (None if not installed)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_state(cwd: str | Path | None = None) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the checkout at ``cwd``; no raise."""

    def run(*args: str) -> str | None:
        try:
            res = subprocess.run(
                ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10, check=False
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return res.stdout.strip() if res.returncode == 0 else None

    commit = run("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = run("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def utc_now() -> str:
    """The current time, UTC, ISO 8601 to the second with a ``Z`` (as the manifest records it)."""
    import datetime

    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def write_manifest(
    out_dir: str | Path,
    *,
    campaign_hash: str,
    seed: int,
    campaign_text: str,
    command_line: Sequence[str],
    timings: Mapping[str, float] | None = None,
    extra: Mapping[str, Any] | None = None,
    cwd: str | Path | None = None,
    started_utc: str | None = None,
) -> Path:
    """Write ``OUT/manifest.json`` atomically; returns its path.

    Besides the arguments it records where and when: ``started_utc`` (given, ISO 8601) and
    ``finished_utc`` (now), the machine (``ncsverify.sim.latency.machine_description``: host,
    CPU model, cores, load), the package versions and the git commit with its dirty flag.

    Parameters
    ----------
    campaign_hash, seed, campaign_text :
        From the CampaignSpec (``campaign_hash()``, ``seed``, ``text``).
    command_line : sequence of str
        The exact argv (e.g. ``sys.argv``).
    timings : mapping
        Named durations in seconds (e.g. ``{"expand_s": ..., "simulate_s": ...}``).
    extra : mapping
        Anything else JSON-serialisable (n_jobs, backend, ...).
    started_utc : str, optional
        When the work began (UTC, ISO 8601 with a ``Z``); ``finished_utc`` is the time of writing.
    """
    from ncsverify.sim.latency import machine_description

    manifest = {
        "format": 1,
        "campaign_hash": campaign_hash,
        "seed": seed,
        "campaign_text": campaign_text,
        "command_line": list(command_line),
        "timings_s": dict(timings or {}),
        "versions": package_versions(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "git": git_state(cwd),
        "started_utc": started_utc,
        "finished_utc": utc_now(),
        "machine": machine_description(),
        **dict(extra or {}),
    }
    text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False)
    target = Path(out_dir) / MANIFEST
    return _atomic_write_bytes(target, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


#: Manifest keys every reader may rely on, with their types; optional keys checked if present.
_MANIFEST_REQUIRED = {"format": int, "campaign_hash": str, "seed": int, "campaign_text": str}
_MANIFEST_OPTIONAL = {
    "runs": int, "invariants": dict, "kept_traces": list, "versions": dict, "git": dict,
    "command_line": list, "timings_s": dict,
}  # fmt: skip
_MANIFEST_FIX = "restore it, or run the campaign again with --resume (which rewrites it)"


def read_manifest(out_dir: str | Path) -> dict[str, Any]:
    """The manifest written by :func:`write_manifest`.

    Raises
    ------
    ConfigError
        If it is missing, not valid JSON, or lacks a key (or has a key of the wrong type) that
        readers rely on; the message names the file, the key and the fix.
    """
    path = Path(out_dir) / MANIFEST
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise ConfigError(
            f"no manifest at {str(path)!r}: {str(out_dir)!r} is not a results folder (give a "
            "folder written by `ncsverify run`)"
        ) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(
            f"{str(path)!r} cannot be read ({_first_line(exc)}): {_MANIFEST_FIX}"
        ) from None
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(
            f"{str(path)!r} is not valid JSON ({exc.msg} at line {exc.lineno} column "
            f"{exc.colno}; truncated or hand-edited?): {_MANIFEST_FIX}"
        ) from None
    if not isinstance(manifest, dict):
        raise ConfigError(f"{str(path)!r} must hold a JSON object: {_MANIFEST_FIX}")
    for key, kind in {**_MANIFEST_REQUIRED, **_MANIFEST_OPTIONAL}.items():
        if key not in manifest:
            if key in _MANIFEST_REQUIRED:
                raise ConfigError(f"{str(path)!r} has no key {key!r}: {_MANIFEST_FIX}")
            continue
        value = manifest[key]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ConfigError(
                f"{str(path)!r}: key {key!r} must be a JSON {kind.__name__}, got "
                f"{json.dumps(value)[:60]}: {_MANIFEST_FIX}"
            )
    if manifest["format"] != 1:
        raise ConfigError(f"{str(path)!r}: unknown format {manifest['format']!r} (expected 1)")
    return manifest
