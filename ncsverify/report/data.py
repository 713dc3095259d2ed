"""What the report reads from a results folder, as typed objects (nothing is rebuilt).

A results folder holds ``chunks/*.parquet`` (one row per run), ``manifest.json``,
``summary.json`` (the verdict, :class:`ncsverify.ci_report.CampaignSummary`), ``design.json``
(``ncsverify.results.DESIGN_FILE``: the CLF certificates, the declared τmax of every run's delay
processes and the validated campaign, all recorded at campaign time) and ``traces/`` (the kept
runs' per-step traces). :func:`load_results_set` reads them into a :class:`ResultsSet`; the
report's sections read only that, so a page depends on what was recorded, not on today's code.
A folder written before a record existed renders with a note where the record is missing.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.ci_report import CampaignSummary, InvariantSummary
from ncsverify.errors import ConfigError
from ncsverify.invariants import LABELS, MEANINGS, resolve_options, shown_margin, shown_unit
from ncsverify.plant.base import Signals
from ncsverify.report import figures as F
from ncsverify.results import DESIGN_FILE, INVARIANT_NAMES, invariant_columns, read_manifest
from ncsverify.results import read_results as _read_results

__all__ = [
    "CHANNELS",
    "MAX_LISTED_RUNS",
    "CampaignRecord",
    "InvariantInfo",
    "ResultsSet",
    "fmt",
    "invariant_info",
    "load_results_set",
]

CHANNELS = ("sensor_to_controller", "controller_to_actuator")
#: Runs listed per table (the page says how many more there are).
MAX_LISTED_RUNS = 20


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantInfo:
    """How the report names one invariant: the registry's label and shown unit
    (``ncsverify.invariants.REGISTRY``) and a plain-language meaning for its sentences.

    ``scale`` converts the stored margin to ``unit`` (1e3 for seconds shown in ms).
    """

    label: str
    meaning: str
    unit: str
    scale: float = 1.0


def invariant_info(name: str, signals: Signals | None = None) -> InvariantInfo:
    """The registry's label and shown unit of ``name`` on the plant whose names and units are
    ``signals`` (if known)."""
    return InvariantInfo(
        label=LABELS[name], meaning=MEANINGS[name], unit=shown_unit(name, signals),
        scale=shown_margin(name, 1.0),
    )  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class CampaignRecord:
    """The validated campaign as recorded at campaign time (``design.json``'s ``campaign``).

    Attributes
    ----------
    config : dict
        ``CampaignSpec.to_config()``: every section with its defaults filled in.
    dimensions : tuple of (path, distribution config)
        The sampled inputs (``CampaignSpec.dimensions()``), in the campaign's order.
    """

    config: Mapping[str, Any]
    dimensions: tuple[tuple[str, Mapping[str, Any]], ...]

    @property
    def description(self) -> str:
        return str(self.config.get("description") or "")

    def section(self, name: str) -> Mapping[str, Any]:
        value = self.config.get(name)
        return value if isinstance(value, Mapping) else {}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> CampaignRecord:
        return cls(
            config=dict(data["config"]),
            dimensions=tuple((str(d["path"]), dict(d["distribution"])) for d in data["dimensions"]),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class ResultsSet:
    """Everything the report reads from one results folder.

    Attributes
    ----------
    results_dir : Path
    table : DataFrame
        ``ncsverify.results.read_results`` (one row per run).
    manifest : dict
        ``manifest.json``.
    summary : CampaignSummary
        ``summary.json``.
    run_specs : tuple of dict
        Each row's ``run_spec_json`` (the run as simulated).
    design : dict or None
        ``design.json`` (the CLF certificates and declared τmax); None for a folder written
        before it was recorded.
    campaign : CampaignRecord or None
        The validated campaign from ``design.json``; None when not recorded.
    """

    results_dir: Path
    table: pd.DataFrame
    manifest: dict[str, Any]
    summary: CampaignSummary
    run_specs: tuple[dict[str, Any], ...] = field(repr=False)
    design: dict[str, Any] | None = field(default=None, repr=False)
    campaign: CampaignRecord | None = None

    @property
    def kept(self) -> tuple[int, ...]:
        """Run indices with a stored trace."""
        return tuple(int(i) for i in self.manifest.get("kept_traces") or ())

    @property
    def signals(self) -> Signals | None:
        """The names and units of the campaign's plant for the run panels, as recorded at
        campaign time (``design.json``; None, the drivetrain's, when not recorded)."""
        recorded = (self.design or {}).get("signals")
        if not isinstance(recorded, Mapping):
            return None
        return Signals(**{**recorded, "mode_names": tuple(
            (int(m), str(n)) for m, n in recorded.get("mode_names") or ())})  # fmt: skip

    @property
    def invariant_names(self) -> tuple[str, ...]:
        """Every invariant of the campaign in the results table's order: the built-in ones,
        then the user's (``ncsverify.userinvariants``)."""
        return tuple(self.summary.invariants)

    def invariant(self, name: str) -> InvariantSummary:
        return self.summary.invariants[name]

    def info(self, name: str) -> InvariantInfo:
        return invariant_info(name, self.signals)

    def trace_path(self, run: int) -> Path:
        return self.results_dir / "traces" / f"run_{int(run):06d}.parquet"

    def trace(self, run: int) -> pd.DataFrame | None:
        path = self.trace_path(run)
        if not path.is_file():
            return None
        try:
            return pd.read_parquet(path)
        except (OSError, ValueError) as exc:  # ArrowInvalid is a ValueError
            raise ConfigError(
                f"kept trace {str(path)!r} cannot be read ({type(exc).__name__}): run the "
                f"campaign again with --out {str(self.results_dir)!r} --resume, which writes "
                "the kept traces again"
            ) from None

    def kept_frames(self) -> dict[int, pd.DataFrame]:
        """The kept traces that exist, by run index."""
        frames = {}
        for run in self.kept:
            frame = self.trace(run)
            if frame is not None:
                frames[run] = frame
        return frames

    def options(self, name: str) -> dict[str, Any]:
        """The invariant's effective options: the campaign's ``[invariants]`` values over the
        invariants' defaults (``ncsverify.invariants.resolve_options``)."""
        stored = (self.manifest.get("invariants") or {}).get(name) or {}
        if name in INVARIANT_NAMES:
            return resolve_options({name: stored})[name]
        # A user invariant (ncsverify.userinvariants): its tolerance defaults to 0.
        return {**stored, "tolerance": stored.get("tolerance") or 0.0}

    def tolerance(self, name: str) -> float:
        return float(self.options(name).get("tolerance", 0.0))

    def passed(self, name: str) -> np.ndarray:
        return passed(self.table, name)

    def margin(self, name: str) -> np.ndarray:
        return margin(self.table, name)

    def series(self, names: Sequence[str]) -> list[F.MarginSeries]:
        """Each invariant's margins with its shown unit and the campaign's tolerance."""
        out = []
        for name in names:
            info = self.info(name)
            out.append(
                F.MarginSeries(
                    name=name, label=info.label, unit=info.unit, scale=info.scale,
                    margin=self.margin(name), passed=self.passed(name),
                    tolerance=self.tolerance(name),
                )
            )  # fmt: skip
        return out

    def design_tau(self) -> dict[str, float]:
        """Per channel, the τmax the controllers are designed for (the largest over the runs)."""
        out = {}
        for ch in CHANNELS:
            vals = {
                float(r["network"]["design_tau_max_s"][ch])
                for r in self.run_specs
                if (r.get("network") or {}).get("design_tau_max_s")
            }
            out[ch] = max(vals) if vals else math.nan
        return out

    def declared_tau(self) -> dict[str, np.ndarray]:
        """Per channel and table row, the declared τmax of the run's delay process as recorded
        at campaign time (NaN if unknown or not recorded)."""
        recorded = (self.design or {}).get("declared_tau_max_s") or {}
        position = {int(r): k for k, r in enumerate(recorded.get("run_index") or ())}
        rows = [position.get(int(r)) for r in self.table["run_index"]]
        out = {}
        for ch in CHANNELS:
            values = recorded.get(ch) or ()
            out[ch] = np.array(
                [math.nan if k is None or values[k] is None else values[k] for k in rows],
                dtype=float,
            )
        return out


def passed(df: pd.DataFrame, name: str) -> np.ndarray:
    """1.0 held, 0.0 violated, NaN not checked, per row."""
    col = invariant_columns(name)[2]
    if col not in df.columns:
        return np.full(len(df), np.nan)
    flags = df[col].astype("boolean")
    return np.where(flags.isna().to_numpy(), np.nan, flags.fillna(False).to_numpy(dtype=float))


def margin(df: pd.DataFrame, name: str) -> np.ndarray:
    """Each row's worst margin of ``name`` as stored (NaN when the column is absent)."""
    col = invariant_columns(name)[0]
    return df[col].to_numpy(dtype=float) if col in df.columns else np.full(len(df), np.nan)


def read_json(path: Path) -> dict[str, Any]:
    """A JSON file of the results folder (ConfigError naming it when it does not parse)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            f"{str(path)!r} is not valid JSON ({type(exc).__name__}; truncated or "
            "hand-edited?): restore it, or run the campaign again with --resume (which "
            "rewrites it)"
        ) from None
    if not isinstance(data, dict):
        raise ConfigError(f"{str(path)!r} holds no JSON object: restore it, or run the campaign "
                          "again with --resume (which rewrites it)")  # fmt: skip
    return data


def load_results_set(results_dir: str | Path) -> ResultsSet:
    """Read a results folder (ConfigError if it is not one, or lacks its summary)."""
    folder = Path(results_dir)
    if not folder.is_dir():
        raise ConfigError(f"results folder {str(folder)!r} does not exist")
    manifest = read_manifest(folder)
    table = _read_results(folder)
    if table.empty:
        raise ConfigError(f"{folder} holds no results (no chunks/*.parquet)")
    summary_path = folder / "summary.json"
    if not summary_path.is_file():
        raise ConfigError(
            f"{folder} has no summary.json (the verdict is written there at campaign time and "
            f"never recomputed by the report): run the campaign again with --out {str(folder)!r} "
            "--resume, which rewrites it"
        )
    summary_data = read_json(summary_path)
    try:
        summary = CampaignSummary.from_json(summary_data)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(
            f"{str(summary_path)!r} is not a campaign summary this version reads ({exc!r} "
            "missing or malformed): run the campaign again with --resume, which rewrites it"
        ) from None
    run_specs = tuple(json.loads(t) for t in table["run_spec_json"])
    design_path = folder / DESIGN_FILE
    design = read_json(design_path) if design_path.is_file() else None
    campaign = None
    if design is not None and isinstance(design.get("campaign"), Mapping):
        try:
            campaign = CampaignRecord.from_json(design["campaign"])
        except (KeyError, TypeError) as exc:
            raise ConfigError(
                f"{str(design_path)!r}: its campaign record is malformed ({exc!r}): run the "
                "campaign again with --resume, which rewrites it"
            ) from None
    return ResultsSet(
        results_dir=folder, table=table, manifest=manifest, summary=summary,
        run_specs=run_specs, design=design, campaign=campaign,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------
# Formatting.
def fmt(x: Any, digits: int = 4) -> str:
    """A number for the page: ints exactly, floats to ``digits`` significant digits."""
    if x is None or x is pd.NA:
        return "n/a"
    if isinstance(x, bool | np.bool_):
        return "yes" if x else "no"
    if isinstance(x, int | np.integer):
        return str(int(x))
    x = float(x)
    if math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.{digits}g}"


def compact(value: Any) -> str:
    """A plain-data value as a TOML-like inline table (the campaign file's own notation)."""
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {compact(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(compact(v) for v in value) + "]"
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    return str(value)
