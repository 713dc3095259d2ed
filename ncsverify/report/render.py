"""The campaign report: one self-contained HTML file from a results folder.

:func:`render_report` reads a results folder (``chunks/*.parquet``, ``manifest.json``,
``summary.json``, ``traces/``) and writes one HTML file with inline CSS and inline SVG figures
(``data:`` URIs): no network request, no script, no external font, print CSS. Its sections, top to
bottom: the verdict per invariant with the failures first (each with the command that replays
it), what was sampled, the margin distributions, realised delays against the declared support,
λ* against the ramp (18), solve times against the budget, margins against each sampled parameter,
MPC against the baseline controller, a drill-down of the worst runs (the paper's Fig. 7/9 panels)
and the provenance. The verdict numbers are the JSON summary's (``ncsverify.ci_report``), also
embedded as a JSON block (``<script type="application/json" id="report-data">``, never executed)
and as ``data-`` attributes, so a machine can check the page against the summary.

:func:`render_comparison` writes the page comparing two result sets (tonight against last
night): what changed per invariant, new failures first, with the newly failing runs.

Every piece of user text (campaign name, description, file, paths) goes through jinja2's
autoescaping; figures are ``<img>`` elements (an SVG inside ``<img>`` cannot run script).
"""

from __future__ import annotations

import json
import math
import shlex
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jinja2
import numpy as np
import pandas as pd

from ncsverify.campaign import CampaignSpec, parse_campaign
from ncsverify.campaign.designs import DESIGNS
from ncsverify.campaign.distributions import UniformRelative
from ncsverify.ci_report import campaign_summary, replay_command, worst_runs
from ncsverify.errors import ConfigError, NcsVerifyError
from ncsverify.invariants import LABELS, MEANINGS, resolve_options, shown_margin, shown_unit
from ncsverify.plant.base import Signals, signals_of
from ncsverify.plant.registry import PLANTS, make_plant
from ncsverify.registry import Registry
from ncsverify.report import figures as F
from ncsverify.report.sensitivity_section import sensitivity_section
from ncsverify.results import (
    DESIGN_FILE,
    INVARIANT_NAMES,
    SOLVER_WORK_COLUMNS,
    invariant_columns,
    read_manifest,
    read_results,
)
from ncsverify.sim.controller_node import CONTROLLERS
from ncsverify.stats import GateRule, evidence_path, judged_violations

__all__ = [
    "InvariantInfo",
    "ResultsSet",
    "invariant_info",
    "load_results_set",
    "render_comparison",
    "render_report",
]

TEMPLATES = Path(__file__).with_name("templates")
CHANNELS = ("sensor_to_controller", "controller_to_actuator")
MAX_LISTED_RUNS = 20


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantInfo:
    """How the report names one invariant: the registry's label, shown unit and plain-language
    meaning for its sentences (``ncsverify.invariants.REGISTRY``).

    ``scale`` converts the stored margin to ``unit`` (1e3 for seconds shown in ms).
    """

    label: str
    meaning: str
    unit: str
    scale: float = 1.0


def invariant_info(name: str, plant: str | None = None) -> InvariantInfo:
    """The registry's label and shown unit of ``name`` on ``plant`` (a plant kind, if known)."""
    return InvariantInfo(
        label=LABELS[name], meaning=MEANINGS[name], unit=shown_unit(name, plant),
        scale=shown_margin(name, 1.0),
    )  # fmt: skip


def _plant_kind(rs: ResultsSet) -> str | None:
    """The campaign's plant kind (it names I2's unit), from the campaign or the first run."""
    if rs.spec is not None:
        return rs.spec.plant.kind
    return next((str(r["plant"].get("kind")) for r in rs.run_specs if r.get("plant")), None)


def _signals(rs: ResultsSet) -> Signals | None:
    """The names and units of the campaign's plant for the run panels (from its first run's
    plant table; None, the drivetrain's, when that plant cannot be built here)."""
    plant = next((r["plant"] for r in rs.run_specs if r.get("plant")), None)
    if plant is None:
        return None
    try:
        entry = PLANTS.get("plant.kind", plant.get("kind"))
        gear = None if plant.get("gear") is None else int(plant["gear"])
        return signals_of(make_plant(entry, gear, plant.get("model"), {}))
    except NcsVerifyError:
        return None


# ------------------------------------------------------------------------------------------
# Reading a results folder.
@dataclass(frozen=True, slots=True, kw_only=True)
class ResultsSet:
    """Everything the report reads from one results folder.

    Attributes
    ----------
    results_dir : Path
    table : DataFrame
        ``ncsverify.results.read_results`` (one row per run).
    manifest, summary : dict
        ``manifest.json`` and ``summary.json`` (the summary is recomputed from the table and the
        campaign text when the file is absent).
    spec : CampaignSpec or None
        The campaign re-validated from the manifest's text (None if that failed: ``spec_problem``).
    design : dict or None
        ``design.json`` (``ncsverify.runner.design_record``: the CLF certificates and declared
        τmax recorded at campaign time); None for a folder written before it was recorded.
    """

    results_dir: Path
    table: pd.DataFrame
    manifest: dict[str, Any]
    summary: dict[str, Any]
    spec: CampaignSpec | None
    spec_problem: str | None
    run_specs: tuple[dict[str, Any], ...] = field(repr=False)
    design: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def kept(self) -> tuple[int, ...]:
        """Run indices with a stored trace."""
        return tuple(int(i) for i in self.manifest.get("kept_traces") or ())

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


def _parse_spec(manifest: Mapping[str, Any], run_specs: Sequence[Mapping[str, Any]]):
    text = manifest.get("campaign_text") or ""
    if not text:
        return None, "the manifest holds no campaign text"
    base = next((r["network"].get("base_dir") for r in run_specs if r.get("network")), None)
    source = str(Path(base) / "campaign.toml") if base else "<mapping>"
    try:
        spec = parse_campaign(tomllib.loads(text), source=source, text=text)
    except (ConfigError, tomllib.TOMLDecodeError) as exc:
        return None, f"the campaign text no longer validates: {exc}"
    if manifest.get("campaign_hash") and spec.campaign_hash() != manifest["campaign_hash"]:
        return spec, (
            "the campaign text re-validates to a different hash than the manifest's "
            "(the schema's defaults changed since the run)"
        )
    return spec, None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            f"{str(path)!r} is not valid JSON ({type(exc).__name__}; truncated or "
            "hand-edited?): restore it, or run the campaign again with --resume (which "
            "rewrites it)"
        ) from None


def load_results_set(results_dir: str | Path) -> ResultsSet:
    """Read a results folder (ConfigError if it is not one)."""
    folder = Path(results_dir)
    if not folder.is_dir():
        raise ConfigError(f"results folder {str(folder)!r} does not exist")
    manifest = read_manifest(folder)
    table = read_results(folder)
    if table.empty:
        raise ConfigError(f"{folder} holds no results (no chunks/*.parquet)")
    run_specs = tuple(json.loads(t) for t in table["run_spec_json"])
    spec, problem = _parse_spec(manifest, run_specs)
    summary_path = folder / "summary.json"
    if summary_path.is_file():
        summary = _read_json(summary_path)
    elif spec is not None:
        summary = campaign_summary(table, spec, results_dir=folder)
    else:
        raise ConfigError(f"{folder} has no summary.json and its campaign cannot be re-read")
    design_path = folder / DESIGN_FILE
    return ResultsSet(
        results_dir=folder, table=table, manifest=manifest, summary=summary, spec=spec,
        spec_problem=problem, run_specs=run_specs,
        design=_read_json(design_path) if design_path.is_file() else None,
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


def _compact(value: Any) -> str:
    """A plain-data value as a TOML-like inline table (the campaign file's own notation)."""
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {_compact(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_compact(v) for v in value) + "]"
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    return str(value)


def _passed(df: pd.DataFrame, name: str) -> np.ndarray:
    """1.0 held, 0.0 violated, NaN not checked, per row."""
    col = invariant_columns(name)[2]
    if col not in df.columns:
        return np.full(len(df), np.nan)
    flags = df[col].astype("boolean")
    return np.where(flags.isna().to_numpy(), np.nan, flags.fillna(False).to_numpy(dtype=float))


def _margin(df: pd.DataFrame, name: str) -> np.ndarray:
    col = invariant_columns(name)[0]
    return df[col].to_numpy(dtype=float) if col in df.columns else np.full(len(df), np.nan)


def _series(rs: ResultsSet, names: Sequence[str]) -> list[F.MarginSeries]:
    """Each invariant's margins with its shown unit and the campaign's tolerance."""
    out = []
    plant = _plant_kind(rs)
    for name in names:
        info = invariant_info(name, plant)
        out.append(
            F.MarginSeries(
                name=name, label=info.label, unit=info.unit, scale=info.scale,
                margin=_margin(rs.table, name), passed=_passed(rs.table, name),
                tolerance=float(_invariant_options(rs, name).get("tolerance", 0.0)),
            )
        )  # fmt: skip
    return out


def _invariant_options(rs: ResultsSet, name: str) -> dict[str, Any]:
    """The invariant's effective options: the campaign's ``[invariants]`` values over the
    invariants' defaults (``ncsverify.invariants.resolve_options``)."""
    stored = (rs.manifest.get("invariants") or {}).get(name) or {}
    if name in INVARIANT_NAMES:
        return resolve_options({name: stored})[name]
    # A user invariant (ncsverify.userinvariants): its tolerance defaults to 0.
    return {**stored, "tolerance": stored.get("tolerance") or 0.0}


# ------------------------------------------------------------------------------------------
# Sections.
def _sentence(name: str, s: Mapping[str, Any], plant: str | None = None) -> str:
    """The plain-language reading of one invariant's evidence."""
    info = invariant_info(name, plant)
    if not s["enabled"]:
        return f"{name} is disabled in this campaign: nothing is claimed about it."
    conf = f"{s['confidence']:.0%}"
    target = "0 (hard)" if s["target_p"] == 0 else fmt(s["target_p"], 3)
    each = "each bound " if s["sided"] == "one-sided" else ""
    bounds = f"between {fmt(s['lower'], 3)} and {fmt(s['upper'], 3)} ({each}at {conf} confidence)"
    decision = s["decision"]
    if decision == "not-applicable":
        return f"{name} cannot apply to this campaign's controller: it does not gate the verdict."
    k, n = s["violations"], s["checked"]
    if n == 0:
        text = f"No run was checked for {name}, so there is no evidence that {info.meaning}."
    elif k == 0:
        text = (
            f"On all {n} checked runs {info.meaning}. The probability that a run violates "
            f"{name} is {bounds}; target {target}."
        )
    else:
        worst = (s.get("violating_runs") or s.get("worst_runs") or [{}])[0]
        where = ""
        if "run" in worst:
            m = worst["margin"] * info.scale
            t = worst.get("t_worst_s")
            at = "" if t is None else f" at t = {fmt(t, 4)} s"
            where = f" (worst margin {fmt(m)} {info.unit} in run {worst['run']}{at})"
        text = (
            f"{k} of {n} checked runs violate {name}: it does not always hold that {info.meaning}"
            f"{where}. The violation probability is {bounds}; target {target}."
        )
    if s.get("hard") and k:
        text += " It is declared hard, so one violation is a counterexample."
    if s.get("role") == "assumption":
        text += (" It is an assumption of the method: the guarantees are judged on the runs "
                 "where it held.")
    elif s.get("excluded"):
        text += (
            f" {s['excluded']} runs are excluded from it because an assumption "
            f"({', '.join(s['depends_on'])}) failed there; {s['violations_excluded']} of them "
            "violate it, which says nothing about the method."
        )
    elif k and s.get("depends_on"):
        text += " These violations are inside its assumptions: " + (
            "a finding about the method or a bug." if s.get("role") == "guarantee"
            else "a performance requirement the method does not claim, not met."
        )  # fmt: skip
    more = s.get("more_runs_needed", 0)
    text += {
        "pass": " The gate passes.",
        "fail": " The gate fails.",
        "inconclusive": " The evidence does not decide the gate: INCONCLUSIVE"
        + (f"; {more} more clean runs would decide it." if more > 0 else "."),
        "errored": " Runs that raised an error could change the decision, so it is undecided.",
        "not-gated": " It does not gate the verdict.",
    }.get(decision, "")
    return text


def _order_key(s: Mapping[str, Any]) -> int:
    """Failed gates first, then undecided ones, then any invariant a run violated, then the
    undecided, passing, ungated, inapplicable and disabled ones."""
    decision = s["decision"]
    if decision in ("fail", "errored"):
        return 0 if decision == "fail" else 1
    if s["violations"]:
        return 2
    return 3 + ("inconclusive", "pass", "not-gated", "not-applicable", "disabled").index(decision)


def _verdict_rows(rs: ResultsSet) -> list[dict[str, Any]]:
    rows = []
    invs = rs.summary["invariants"]
    for name in sorted(invs, key=lambda n: (_order_key(invs[n]), n)):
        s = invs[name]
        info = invariant_info(name, _plant_kind(rs))
        worst = s["worst_runs"][0] if s.get("worst_runs") else None
        status = (
            "violations" if s["decision"] in ("not-gated", "pass") and s["violations"] > 0
            else s["decision"]
        )  # fmt: skip
        rows.append(
            {
                "name": name, "label": info.label, "unit": info.unit, "status": status,
                "gated": bool(s["gated"]), "s": s,
                "worst_margin": None if worst is None else worst["margin"],
                "worst_margin_text": "n/a" if worst is None else fmt(worst["margin"] * info.scale),
                "worst_run": None if worst is None else worst["run"],
                "tolerance_text": _tolerance_text(rs, name, info),
                "sentence": _sentence(name, s, _plant_kind(rs)),
            }
        )  # fmt: skip
    return rows


def _tolerance_text(rs: ResultsSet, name: str, info: InvariantInfo) -> str:
    """The tolerance a margin is judged against (violated below −tolerance), in its unit."""
    tolerance = float(_invariant_options(rs, name).get("tolerance", 0.0))
    return f"{fmt(tolerance * info.scale, 3)} {info.unit}"


def _failures(rs: ResultsSet, replay_dir: str) -> list[dict[str, Any]]:
    """Violating runs per invariant (gate failures first), each with its replay command."""
    invs = rs.summary["invariants"]
    out = []
    for name in sorted(invs, key=lambda n: (_order_key(invs[n]), n)):
        s = invs[name]
        if not s["enabled"] or not s["violations"]:
            continue
        info = invariant_info(name, _plant_kind(rs))
        runs = [
            {
                "run": w["run"], "margin": w["margin"],
                "margin_text": fmt(w["margin"] * info.scale), "t_worst_s": w["t_worst_s"],
                "replay": replay_command(replay_dir, w["run"]),
            }
            # The same selection as the summary's (ci_report.worst_runs), just more of them.
            for w in worst_runs(rs.table, name, MAX_LISTED_RUNS, violating_only=True)
        ]  # fmt: skip
        out.append(
            {
                "name": name, "label": info.label, "unit": info.unit,
                "tolerance_text": _tolerance_text(rs, name, info),
                "gate_fail": s["decision"] == "fail", "violations": s["violations"],
                "checked": s["checked"], "runs": runs,
            }
        )  # fmt: skip
    return out


def _errors(rs: ResultsSet, replay_dir: str) -> list[dict[str, Any]]:
    df = rs.table
    bad = df[df["outcome"] == "error"].head(MAX_LISTED_RUNS)
    out = []
    for _, row in bad.iterrows():
        text = str(row["error"] or "").strip().splitlines()
        out.append(
            {
                "run": int(row["run_index"]), "last_line": text[-1] if text else "(no message)",
                "replay": replay_command(replay_dir, int(row["run_index"])),
            }
        )  # fmt: skip
    return out


def _declared_tau(rs: ResultsSet) -> dict[str, np.ndarray]:
    """Per channel and table row, the declared τmax of the run's delay process as recorded at
    campaign time (NaN if unknown or not recorded)."""
    recorded = (rs.design or {}).get("declared_tau_max_s") or {}
    position = {int(r): k for k, r in enumerate(recorded.get("run_index") or ())}
    rows = [position.get(int(r)) for r in rs.table["run_index"]]
    out = {}
    for ch in CHANNELS:
        values = recorded.get(ch) or ()
        out[ch] = np.array(
            [math.nan if k is None or values[k] is None else values[k] for k in rows], dtype=float
        )
    return out


def _design_tau(run_specs: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    out = {}
    for ch in CHANNELS:
        vals = {
            float(r["network"]["design_tau_max_s"][ch])
            for r in run_specs
            if (r.get("network") or {}).get("design_tau_max_s")
        }
        out[ch] = max(vals) if vals else math.nan
    return out


def _range_text(values: np.ndarray, scale: float = 1.0, unit: str = "") -> str:
    v = values[np.isfinite(values)] * scale
    if v.size == 0:
        return "unknown"
    lo, hi = float(v.min()), float(v.max())
    u = f" {unit}" if unit else ""
    return f"{fmt(lo)}{u}" if lo == hi else f"{fmt(lo)} to {fmt(hi)}{u}"


_SUFFIX_UNITS = (
    ("_kgm2", "kg m²"), ("_kg", "kg"), ("_s", "s"), ("_nm", "Nm"), ("_m", "m"), ("_hz", "Hz"),
    ("_rad", "rad"), ("_kmh", "km/h"),
)  # fmt: skip


def _parameter_unit(path: str, rs: ResultsSet) -> str:
    if rs.spec is not None:
        for p, dist in rs.spec.dimensions():
            if p == path and isinstance(dist, UniformRelative):
                return "relative change"
    leaf = path.rsplit(".", 1)[-1].lower()
    for suffix, unit in _SUFFIX_UNITS:
        if leaf.endswith(suffix):
            return unit
    return "as sampled"


def _sampled_columns(rs: ResultsSet) -> list[str]:
    if rs.spec is not None:
        return [p for p in rs.spec.sampled_paths() if p in rs.table.columns]
    fixed = {"run_index", "seed_entropy", "seed_spawn_key", "outcome", "error",
             "run_spec_json", *SOLVER_WORK_COLUMNS}  # fmt: skip
    inv = {c for n in INVARIANT_NAMES for c in invariant_columns(n)}
    return [c for c in rs.table.columns if c not in fixed and c not in inv]


def _is_text(series: pd.Series) -> bool:
    return series.dtype == object or pd.api.types.is_string_dtype(series.dtype)


def _observed(series: pd.Series) -> str:
    if _is_text(series):
        counts = series.astype(str).value_counts(sort=False)
        return ", ".join(f"{k}: {v} runs" for k, v in sorted(counts.items()))
    return _range_text(series.to_numpy(dtype=float))


def kind_label(registry: Registry[Any], name: str) -> str:
    """``label (name)`` of a registered kind, as the report names it (the name alone if the
    kind is no longer registered)."""
    label = registry.label(name)
    return name if label == name else f"{label} ({name})"


def _sampled(rs: ResultsSet, declared: Mapping[str, np.ndarray]) -> dict[str, Any]:
    spec, m = rs.spec, rs.manifest
    runs = f"{rs.summary['runs_planned']} / {rs.summary['runs_done']}"
    overview = [("runs (planned / done)", runs), ("seed", str(rs.summary["seed"]))]
    channels, reference, controller, dims = [], None, None, []
    design = _design_tau(rs.run_specs)
    if spec is not None:
        overview += [
            ("sampling design", kind_label(DESIGNS, spec.design.kind)),
            ("plant", kind_label(PLANTS, spec.plant.kind)
             + (f", gear {spec.plant.gear}" if spec.plant.gear else "")),
            ("controller kind", ", ".join(kind_label(CONTROLLERS, k)
                                          for k in spec.controller.kinds)),
            ("controller", _compact(spec.controller.to_config())),
            ("simulation", _compact(spec.simulation.to_config())),
            ("statistics", f"{spec.statistics.confidence:.0%} confidence, {spec.statistics.sided}"),
        ]
        for ch in CHANNELS:
            channels.append(
                {
                    "channel": ch, "process": _compact(spec.network.channel(ch).to_config()),
                    "declared": _range_text(declared[ch], 1e3, "ms"),
                    "design": fmt(design[ch] * 1e3) + " ms",
                }
            )  # fmt: skip
        reference = _compact(spec.reference.to_config())
        for path, dist in spec.dimensions():
            col = rs.table[path] if path in rs.table.columns else None
            dims.append(
                {
                    "path": path, "distribution": _compact(dist.to_config()),
                    "unit": _parameter_unit(path, rs),
                    "observed": _observed(col) if col is not None else "not in the table",
                }
            )  # fmt: skip
    else:
        for ch in CHANNELS:
            kinds = sorted({str((r.get("network") or {}).get(ch, {}).get("kind"))
                            for r in rs.run_specs})  # fmt: skip
            channels.append(
                {
                    "channel": ch, "process": ", ".join(kinds),
                    "declared": _range_text(declared[ch], 1e3, "ms"),
                    "design": fmt(design[ch] * 1e3) + " ms",
                }
            )  # fmt: skip
        for path in _sampled_columns(rs):
            dims.append({"path": path, "distribution": "(campaign text unavailable)",
                         "unit": _parameter_unit(path, rs),
                         "observed": _observed(rs.table[path])})  # fmt: skip
    refs = sorted({_compact(r.get("reference")) for r in rs.run_specs})
    controller = sorted({_compact(r.get("controller")) for r in rs.run_specs})
    options = []
    for name in INVARIANT_NAMES:
        stored = (m.get("invariants") or {}).get(name)
        if stored is None:
            continue
        # The effective options (tolerance, windows): the campaign's over the defaults.
        extra = {k: v for k, v in {**stored, **_invariant_options(rs, name)}.items()
                 if k not in ("enabled", "gate", "target_p") and v is not None}  # fmt: skip
        options.append({"name": name, "enabled": stored.get("enabled"), "gate": stored.get("gate"),
                        "target_p": stored.get("target_p"),
                        "options": _compact(extra) if extra else "defaults"})  # fmt: skip
    return {
        "overview": overview, "channels": channels, "reference": reference,
        "realised_references": refs[:MAX_LISTED_RUNS], "n_references": len(refs),
        "controllers": controller, "dimensions": dims, "invariant_options": options,
    }  # fmt: skip


def _kept_frames(rs: ResultsSet) -> dict[int, pd.DataFrame]:
    frames = {}
    for run in rs.kept:
        frame = rs.trace(run)
        if frame is not None:
            frames[run] = frame
    return frames


def _delay_section(rs, frames, declared, design) -> dict[str, Any]:
    index = {int(i): k for k, i in enumerate(rs.table["run_index"])}
    delivered, notes = {}, []
    declared_kept = {}
    for ch, col in zip(CHANNELS, ("tau_sc_s", "tau_ca_s"), strict=True):
        parts, lost, beyond_design, beyond_declared, total = [], 0, 0, 0, 0
        decl = []
        for run, f in frames.items():
            if col not in f.columns:
                continue
            d = f[col].to_numpy(dtype=float)
            fin = d[np.isfinite(d)]
            total += d.size
            lost += int((~np.isfinite(d)).sum())
            parts.append(fin)
            beyond_design += int((fin > design[ch]).sum())
            own = declared[ch][index[run]] if run in index else math.nan
            if np.isfinite(own):
                decl.append(own)
                beyond_declared += int((fin > own).sum())
        delivered[ch] = np.concatenate(parts) if parts else np.array([])
        declared_kept[ch] = decl
        notes.append(
            {
                "channel": ch, "messages": total, "lost": lost,
                "max_ms": fmt(float(delivered[ch].max()) * 1e3) if delivered[ch].size else "n/a",
                "design_ms": fmt(design[ch] * 1e3), "beyond_design": beyond_design,
                "beyond_declared": beyond_declared,
                "declared_ms": _range_text(np.array(decl), 1e3, "ms") if decl else "unknown",
            }
        )  # fmt: skip
    fig = None
    if frames:
        fig = F.embed(
            F.plot_delay_histograms(
                delivered, design_tau_max_s=design, declared_tau_max_s=declared_kept,
                title="Realised delays of the kept runs against the declared support",
            ),
            key="delays", title="Realised delays against the declared support",
            alt="Histograms of the realised sensor-to-controller and controller-to-actuator "
            "delays in milliseconds, with the design and declared tau-max marked.",
            caption="Solid line: the τmax the controller is designed for; dashed: the delay "
            "processes' declared τmax. Lost messages are not delays and are not drawn.",
        )  # fmt: skip
    i9 = rs.summary["invariants"].get("I9", {})
    return {"figure": fig, "notes": notes, "i9": i9}


def _lambda_section(rs, frames) -> dict[str, Any]:
    usable = [f for f in frames.values() if {"lam", "ramp", "t_s"} <= set(f.columns)]
    if not usable:
        return {"figure": None}
    ratio = []
    for f in usable:
        ramp = f["ramp"].to_numpy(dtype=float)
        lam = f["lam"].to_numpy(dtype=float)
        ok = np.isfinite(lam) & (ramp > 0)
        ratio.append(np.max(lam[ok] / ramp[ok]) if ok.any() else np.nan)
    fig = F.embed(
        F.plot_lambda_ramp(usable, title="λ*_k against the ramp (18) across the kept runs"),
        key="lambda", title="λ* against the ramp",
        alt="Envelopes over time of the LP relaxation lambda-star and the ramp bound across the "
        "kept runs, and of their ratio against the bound 1.",
        caption="Per time bin, over the kept runs: the largest and median λ*_k, the smallest "
        "ramp (18), and the ratio λ*/ramp, which I5 requires to stay at or below 1.",
    )  # fmt: skip
    r = np.array(ratio)
    return {"figure": fig, "runs": len(usable),
            "max_ratio": fmt(np.nanmax(r)) if np.isfinite(r).any() else "n/a"}  # fmt: skip


def _latency_section(rs) -> dict[str, Any]:
    """The latency pass (``latency.json`` in the summary): wall time, apart from the evidence."""
    lat = rs.summary.get("latency") or {}
    steps = lat.get("steps") or []
    if not steps:
        return {"figure": None, "enabled": bool(lat.get("enabled")), "steps": 0}
    median = np.array([m["median_s"] for m in steps])
    budget = float(lat["budget_s"])
    fig = F.embed(
        F.plot_latency(median, np.array([m["work"] for m in steps]), budget_s=budget,
                       title="Controller step latency, measured after the runs"),
        key="latency", title="Controller latency against the budget",
        alt="Histogram of measured controller-step latencies in milliseconds with the budget "
        "marked, and each step's latency against its solver work.",
        caption=f"Each step re-solved unbatched {lat['repeats']} times; the median of the "
        "repeats. Steps chosen by the solver's deterministic work count and at random.",
    )  # fmt: skip
    machine = lat.get("machine") or {}
    return {
        "figure": fig, "enabled": True, "steps": len(steps), "budget_ms": fmt(budget * 1e3),
        "max_ms": fmt(float(median.max()) * 1e3),
        "median_ms": fmt(float(np.median(median)) * 1e3),
        "over": int((median > budget).sum()), "repeats": lat["repeats"],
        "decision": lat["decision"], "gate": lat["gate"],
        "machine": f"{machine.get('cpu', '?')}, {machine.get('cores', '?')} cores, host "
        f"{machine.get('host', '?')}, 1-min load {fmt(machine.get('load_1min'))}",
    }  # fmt: skip


def _decision_section(rs) -> dict[str, Any]:
    """Each gate's bounds (or sequential statistic) against the number of checked runs, on the
    runs the gate is judged on (inside its assumptions)."""
    summary = rs.summary
    proc = summary["procedure"]
    paths = []
    for name, s in summary["invariants"].items():
        if not s["gated"]:
            continue
        violated = judged_violations(rs.table, name, s.get("depends_on", ()))
        if not len(violated):
            continue
        rule = GateRule(
            target_p=s["target_p"], hard=s["hard"], confidence=s["confidence"], sided=s["sided"],
            stopping=summary["stopping"], beta=proc.get("beta", 0.05),
            indifference=proc.get("indifference", 4.0),
        )  # fmt: skip
        paths.append(F.DecisionPath(name=name, target_p=s["target_p"],
                                    **evidence_path(violated, rule)))  # fmt: skip
    if not paths:
        return {"figure": None}
    fig = F.embed(
        F.plot_decision_paths(paths, title="Evidence against the number of checked runs"),
        key="decision", title="Evidence against the run count",
        alt="Per gated invariant, the confidence bounds on the violation probability (or the "
        "sequential test's log likelihood ratio) against the number of checked runs, with the "
        "decision thresholds.",
        caption=summary["procedure"]["text"] + ".",
    )  # fmt: skip
    return {"figure": fig}


def _parameter_section(rs: ResultsSet, names: Sequence[str]) -> dict[str, Any]:
    """Per sampled input: a binned figure of every margin."""
    df = rs.table
    series = _series(rs, names)
    figures = []
    for path in _sampled_columns(rs):
        col = df[path]
        text = _is_text(col)
        unit = "choice" if text else _parameter_unit(path, rs)
        categories = sorted(col.astype(str).unique().tolist()) if text else None
        values = col.astype(str).to_numpy() if text else col.to_numpy(dtype=float)
        figures.append(
            F.embed(
                F.plot_margins_vs_parameter(path, unit, values, series, categories=categories),
                key=f"param-{path}", title=f"Margins against {path}",
                alt=f"Per invariant, the smallest and median worst margin of the runs in each "
                f"bin of {path}, with bins holding violations marked.",
                caption="Runs are grouped into quantile bins of the input (equal run counts) or "
                "by its value; a red point marks a bin holding a violating run.",
            )
        )  # fmt: skip
    return {"figures": figures}


def _controller_kinds(rs: ResultsSet) -> np.ndarray:
    if "controller.kind" in rs.table.columns:
        return rs.table["controller.kind"].astype(str).to_numpy()
    return np.array([str((r.get("controller") or {}).get("kind")) for r in rs.run_specs])


def _baseline_section(rs: ResultsSet, names: Sequence[str]) -> dict[str, Any]:
    kinds = _controller_kinds(rs)
    unique = sorted(set(kinds.tolist()))
    if len(unique) < 2:
        return {"present": False, "kinds": unique}
    rows = []
    for name in names:
        p = _passed(rs.table, name)
        info = invariant_info(name, _plant_kind(rs))
        m = _margin(rs.table, name) * info.scale
        cells = []
        for kind in unique:
            sel = (kinds == kind) & ~np.isnan(p)
            fm = m[sel & np.isfinite(m)]
            cells.append(
                {
                    "kind": kind, "checked": int(sel.sum()), "violations": int((p[sel] == 0).sum()),
                    "median": fmt(float(np.median(fm))) if fm.size else "n/a",
                    "worst": fmt(float(fm.min())) if fm.size else "n/a",
                }
            )  # fmt: skip
        rows.append({"name": name, "unit": info.unit, "cells": cells})
    return {"present": True, "kinds": unique, "rows": rows,
            "figure": _controller_figure(rs, unique, rows)}  # fmt: skip


def _controller_figure(rs: ResultsSet, kinds: Sequence[str], rows: Sequence[Mapping[str, Any]]):
    """The compared controllers in one figure: the peak |axle wrap| of every kept run over the
    whole run and over its second half (after the transients of a launch), paired by delay
    stream (the runs of one stream share its seed), and the violations per invariant."""
    streams = rs.table["seed_spawn_key"].astype(str).to_numpy()
    order = {s: i for i, s in enumerate(dict.fromkeys(streams.tolist()))}
    windows = ("whole run", "second half")
    peaks = {w: {k: np.full(len(order), np.nan) for k in kinds} for w in windows}
    kept = set(rs.kept)
    for run, kind, stream in zip(rs.table["run_index"], _controller_kinds(rs), streams,
                                 strict=True):  # fmt: skip
        frame = rs.trace(int(run)) if int(run) in kept else None
        if frame is None or "axle_wrap" not in frame.columns or not len(frame):
            continue
        wrap = np.abs(frame["axle_wrap"].to_numpy(dtype=float))
        t = frame["t_s"].to_numpy(dtype=float)
        peaks["whole run"][kind][order[stream]] = float(np.nanmax(wrap))
        peaks["second half"][kind][order[stream]] = float(np.nanmax(wrap[t >= t[-1] / 2]))
    traced = {w: {k: v for k, v in by.items() if np.isfinite(v).any()} for w, by in peaks.items()}
    violations = [
        (r["name"], {c["kind"]: (c["violations"], c["checked"]) for c in r["cells"]})
        for r in rows if any(c["checked"] for c in r["cells"])
    ]  # fmt: skip
    n = {k: int(np.isfinite(v).sum()) for k, v in traced["whole run"].items()}
    return F.embed(
        F.plot_controller_comparison(
            traced, violations, peak_label="peak |axle wrap| (rad/s)",
            title="Controllers compared on the same delay streams",
        ),
        key="controllers", title="Controllers side by side",
        alt="Left: peak absolute axle wrap of each kept run per controller, runs of the same "
        "delay stream joined by a line. Right: share of checked runs violating each invariant, "
        "one bar per controller.",
        caption="(a) The largest |ωe/(g_t g_f) − ωw| over each kept run and over its second "
        "half (kept runs: "
        + ", ".join(f"{k} {c}" for k, c in n.items())
        + "; a line joins the runs of one delay stream; black: median). (b) Violated / checked "
        "runs per invariant and controller; an invariant about λ* is not checked for a "
        "controller without it (n/a).",
    )  # fmt: skip


def _drilldown(rs: ResultsSet, frames, replay_dir: str) -> list[dict[str, Any]]:
    """One entry per distinct run that is the worst (or first violating) run of an enabled
    invariant: every invariant's run is shown (at most one per invariant, so no cap)."""
    invs = rs.summary["invariants"]
    chosen: dict[int, list[str]] = {}
    for name in sorted(invs, key=lambda n: (_order_key(invs[n]), n)):
        s = invs[name]
        if not s["enabled"]:
            continue
        pick = s.get("violating_runs") or s.get("worst_runs") or []
        if pick:
            run = int(pick[0]["run"])
            violated = bool(s["violations"] and s.get("violating_runs"))
            tag = f"{name} ({'violated' if violated else 'worst'})"
            chosen.setdefault(run, []).append(tag)
    df = rs.table.set_index("run_index")
    sampled = _sampled_columns(rs)
    signals = _signals(rs)
    out = []
    for run, tags in chosen.items():
        row = df.loc[run]
        margins = []
        for name in INVARIANT_NAMES:
            mcol, tcol, pcol = invariant_columns(name)
            if mcol not in df.columns:
                continue
            info = invariant_info(name, _plant_kind(rs))
            passed = row[pcol]
            margins.append(
                {
                    "name": name, "unit": info.unit, "margin": fmt(float(row[mcol]) * info.scale),
                    "t": fmt(row[tcol]),
                    "status": "n/a" if passed is pd.NA or passed is None
                    else ("holds" if bool(passed) else "violated"),
                }
            )  # fmt: skip
        fig = None
        if run in frames:
            fig = F.embed(
                F.plot_run_panels(frames[run], title=f"Run {run}", max_points=800,
                                  signals=signals),
                key=f"run-{run}", title=f"Run {run}: trajectories",
                alt=f"Run {run}: vehicle speed against the reference, engine torque computed "
                "and applied, axle wrap, lambda-star with its ramp bound, and the clutch mode "
                "over time.",
                caption="The paper's Fig. 7/9 panels for this run (re-simulated from its seed "
                "when the campaign kept its trace).",
            )  # fmt: skip
        out.append(
            {
                "run": run, "tags": tags, "outcome": str(row["outcome"]), "margins": margins,
                "inputs": [(p, str(row[p])) for p in sampled],
                "replay": replay_command(replay_dir, run), "figure": fig,
            }
        )  # fmt: skip
    return out


def _provenance(rs: ResultsSet) -> dict[str, Any]:
    m = rs.manifest
    cmd = m.get("command_line") or []
    git = m.get("git") or {}
    return {
        "versions": sorted((m.get("versions") or {}).items()),
        "python": m.get("python"), "platform": m.get("platform"),
        "commit": git.get("commit"), "dirty": git.get("dirty"),
        "started": m.get("started_utc"), "finished": m.get("finished_utc"),
        "host": (m.get("machine") or {}).get("host"), "cpu": (m.get("machine") or {}).get("cpu"),
        "cores": (m.get("machine") or {}).get("cores"),
        "campaign_hash": m.get("campaign_hash"), "summary_hash": rs.summary.get("campaign_hash"),
        "seed": m.get("seed"), "command": shlex.join(cmd) if cmd else None,
        "timings": sorted((m.get("timings_s") or {}).items()),
        "execution": [(k, m[k]) for k in ("n_jobs", "backend", "chunk_runs", "resumed_runs")
                      if k in m],
        "campaign_text": m.get("campaign_text") or "",
        "results_dir": str(rs.results_dir), "spec_problem": rs.spec_problem,
    }  # fmt: skip


#: At most this many distinct controller designs get a CLF certificate table.
_MAX_CERTIFIED_DESIGNS = 4


def _clf_certificates(rs: ResultsSet) -> list[dict[str, Any]] | None:
    """Per controller design of the campaign, ``ρ_V`` of its ``P`` on every PWA piece in closed
    loop with the design's ``K`` (docs/method.md §6.1), as recorded at campaign time: below 1 the
    piece is certified. Designs that could not be built are left out (their runs are error
    rows). None when the results folder holds no record (written before it was recorded)."""
    if rs.design is None:
        return None
    designs = rs.design.get("designs") or []
    out = []
    for d in designs[:_MAX_CERTIFIED_DESIGNS]:
        if "error" in d:
            continue
        info = json.loads(d["key"])
        rho = np.array([p["rho_v"] for p in d["pieces"]], dtype=float)
        out.append({
            "plant": info["plant"]["kind"] + (f", gear {info['plant']['gear']}"
                                              if info["plant"].get("gear") else ""),
            "controller": info["controller"].get("kind", "mpc"),
            "design_reference": info["design_reference"],
            "n_runs": len(d["runs"]),
            "rows": [
                {"index": p["index"], "name": p["name"], "rho": float(p["rho_v"]),
                 "certified": p["rho_v"] < 1, "design": p["index"] == d["design_piece"]}
                for p in d["pieces"]
            ],
            "n_certified": int((rho < 1).sum()),
        })  # fmt: skip
    if len(designs) > _MAX_CERTIFIED_DESIGNS:
        out.append({"more": len(designs) - _MAX_CERTIFIED_DESIGNS})
    return out


def _data_block(rs: ResultsSet, failures, errors) -> str:
    """The machine-readable verdict (JSON safe inside a <script type=application/json>)."""
    invs = {}
    for name, s in rs.summary["invariants"].items():
        worst = s["worst_runs"][0] if s.get("worst_runs") else None
        invs[name] = {
            k: s[k]
            for k in ("enabled", "gate", "gated", "decision", "checked", "violations", "upper",
                      "lower", "target_p", "hard", "confidence", "sided", "runs_needed",
                      "more_runs_needed")
        }  # fmt: skip
        invs[name]["worst_margin"] = None if worst is None else worst["margin"]
        invs[name]["worst_run"] = None if worst is None else worst["run"]
    data = {
        "format": 1,
        "campaign_hash": rs.summary["campaign_hash"],
        "verdict": rs.summary["verdict"],
        "exit_code": rs.summary["exit_code"],
        "runs_done": rs.summary["runs_done"],
        "runs_failed": rs.summary["runs_failed"],
        "runs_errored": rs.summary["runs_errored"],
        "invariants": invs,
        "failures": [
            {"invariant": f["name"], "run": r["run"], "margin": r["margin"], "replay": r["replay"]}
            for f in failures
            for r in f["runs"]
        ],
        "errored_runs": [e["run"] for e in errors],
    }
    return _json_for_script(data)


def _finite_or_none(value: Any) -> Any:
    """JSON has no NaN/inf: such numbers become null (as in summary.json)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    return value


def _json_for_script(data: Any) -> str:
    text = json.dumps(_finite_or_none(data), sort_keys=True, allow_nan=False, ensure_ascii=True)
    # Inside <script> only "</" could end the element; escape the characters HTML cares about.
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(TEMPLATES)),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["fmt"] = fmt
    env.filters["pct"] = lambda x: "n/a" if x is None else f"{float(x):.0%}"
    return env


def _write(path: str | Path, text: str) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out)
    return out


def _replay_dir(results_dir: str | Path) -> str:
    return str(results_dir)


def render_report(results_dir: str | Path, out_path: str | Path) -> Path:
    """Write the campaign report of ``results_dir`` to ``out_path`` (one HTML file).

    Parameters
    ----------
    results_dir : path
        A results folder written by ``ncsverify.runner.run_campaign``. Replay commands on the
        page name it as given here (``ncsverify.ci_report.replay_command``).
    out_path : path
        The HTML file to write (parent folders are created).

    Returns
    -------
    Path
        ``out_path``.
    """
    rs = load_results_set(results_dir)
    replay_dir = _replay_dir(results_dir)
    names = [n for n in INVARIANT_NAMES if n in rs.summary["invariants"]]
    enabled = [n for n in names if rs.summary["invariants"][n]["enabled"]]
    frames = _kept_frames(rs)
    declared = _declared_tau(rs)
    design = _design_tau(rs.run_specs)
    failures = _failures(rs, replay_dir)
    errors = _errors(rs, replay_dir)
    margins_fig = F.embed(
        F.plot_margin_histograms(_series(rs, enabled),
                                 title="Worst margin per run, per invariant"),
        key="margins", title="Distributions of the margins",
        alt="Histograms of every enabled invariant's worst margin per run, violating runs in "
        "red, zero marked.",
        caption="One count per run: its smallest margin over time. Red: runs violating the "
        "invariant (margin below its tolerance); the black line is a zero margin.",
    )  # fmt: skip
    nonfinite, degenerate = [], []
    for s in _series(rs, enabled):
        m = np.asarray(s.margin, dtype=float) * s.scale
        v = m[np.isfinite(m) & ~np.isnan(np.asarray(s.passed, dtype=float))]
        if v.size and F.degenerate(v):
            degenerate.append(f"{s.name}: {F.degenerate_text(v, s)}; drawn as this sentence, "
                              "since a histogram of one value says nothing more.")  # fmt: skip
    for name in enabled:
        m = _margin(rs.table, name)
        checked = ~np.isnan(_passed(rs.table, name))
        n_inf = int((np.isinf(m) & checked).sum())
        if n_inf:
            nonfinite.append({"name": name, "count": n_inf})
    context = {
        "campaign": rs.summary["campaign"],
        "description": rs.spec.description if rs.spec is not None else "",
        "summary": rs.summary,
        "verdict_rows": _verdict_rows(rs),
        "failures": failures,
        "errors": errors,
        "sampled": _sampled(rs, declared),
        "margins_figure": margins_fig,
        "nonfinite": nonfinite,
        "degenerate": degenerate,
        "kept": sorted(frames),
        "delays": _delay_section(rs, frames, declared, design),
        "lam": _lambda_section(rs, frames),
        "latency": _latency_section(rs),
        "decision": _decision_section(rs),
        "parameters": _parameter_section(rs, enabled),
        "sensitivity": sensitivity_section(rs, enabled),
        "baseline": _baseline_section(rs, enabled),
        "drilldown": _drilldown(rs, frames, replay_dir),
        "drilldown_invariants": sum(
            1 for s in rs.summary["invariants"].values()
            if s["enabled"] and (s.get("violating_runs") or s.get("worst_runs"))
        ),
        "provenance": _provenance(rs),
        "certificates": _clf_certificates(rs),
        "design_file": DESIGN_FILE,
        "design_recorded": rs.design is not None,
        "data_json": _data_block(rs, failures, errors),
        "replay_dir": replay_dir,
        "version": (rs.manifest.get("versions") or {}).get("ncsverify"),
    }
    html = _environment().get_template("report.html.j2").render(**context)
    return _write(out_path, html)


# ------------------------------------------------------------------------------------------
# Comparison of two result sets.
_CHANGE_ORDER = ("new failure", "worse", "still failing", "better", "fixed", "clean", "disabled")


def _change(old: Mapping[str, Any] | None, new: Mapping[str, Any]) -> str:
    if not new["enabled"]:
        return "disabled"
    nv = new["violations"]
    new_fails = new["decision"] == "fail"
    if old is None or not old["enabled"] or not old["checked"]:
        return "new failure" if nv or new_fails else "clean"
    ov = old["violations"]
    if (nv and not ov) or (new_fails and old["decision"] != "fail"):
        return "new failure"
    if ov and not nv and not new_fails:
        return "fixed"
    if not ov and not nv:
        return "clean"
    old_rate = ov / old["checked"]
    new_rate = nv / new["checked"] if new["checked"] else 1.0
    if new_rate > old_rate:
        return "worse"
    if new_rate < old_rate:
        return "better"
    return "still failing"


def _run_changes(old: ResultsSet, new: ResultsSet, name: str, replay_dir: str) -> dict[str, Any]:
    """Runs (matched by index: same campaign) whose verdict on ``name`` changed."""
    a = old.table[["run_index"]].assign(
        p_old=_passed(old.table, name), m_old=_margin(old.table, name)
    )
    b = new.table[["run_index"]].assign(
        p_new=_passed(new.table, name), m_new=_margin(new.table, name)
    )
    j = a.merge(b, on="run_index", how="inner")
    scale = invariant_info(name, _plant_kind(new)).scale
    newly = j[(j["p_old"] == 1) & (j["p_new"] == 0)].sort_values(["m_new", "run_index"])
    fixed = j[(j["p_old"] == 0) & (j["p_new"] == 1)].sort_values("run_index")

    def rows(sub):
        return [
            {"run": int(r.run_index), "old": fmt(r.m_old * scale), "new": fmt(r.m_new * scale),
             "replay": replay_command(replay_dir, int(r.run_index))}
            for r in sub.head(MAX_LISTED_RUNS).itertuples()
        ]  # fmt: skip

    return {"newly_failing": rows(newly), "n_newly_failing": len(newly),
            "fixed": rows(fixed), "n_fixed": len(fixed)}  # fmt: skip


def render_comparison(old_dir: str | Path, new_dir: str | Path, out_path: str | Path) -> Path:
    """Write the page comparing result set ``new_dir`` against ``old_dir`` (new failures first).

    Runs are matched by run index when both sets come from the same campaign (equal campaign
    hash: the same inputs per run); otherwise only per-invariant statistics are compared.
    """
    old, new = load_results_set(old_dir), load_results_set(new_dir)
    replay_dir = _replay_dir(new_dir)
    same = old.summary["campaign_hash"] == new.summary["campaign_hash"]
    rows = []
    for name in INVARIANT_NAMES:
        if name not in new.summary["invariants"]:
            continue
        s_new = new.summary["invariants"][name]
        s_old = old.summary["invariants"].get(name)
        info = invariant_info(name, _plant_kind(new))
        change = _change(s_old, s_new)

        def side(s, info=info):
            if s is None:
                return None
            w = s["worst_runs"][0] if s.get("worst_runs") else None
            return {"checked": s["checked"], "violations": s["violations"], "upper": s["upper"],
                    "decision": s["decision"], "enabled": s["enabled"],
                    "worst": "n/a" if w is None else fmt(w["margin"] * info.scale)}  # fmt: skip

        runs = _run_changes(old, new, name, replay_dir) if same else None
        rows.append(
            {
                "name": name, "label": info.label, "unit": info.unit, "change": change,
                "old": side(s_old), "new": side(s_new), "runs": runs,
                "sentence": _change_sentence(name, change, s_old, s_new),
            }
        )  # fmt: skip
    rows.sort(key=lambda r: (_CHANGE_ORDER.index(r["change"]), r["name"]))
    names = [n for n in INVARIANT_NAMES if new.summary["invariants"].get(n, {}).get("enabled")]
    fig = F.embed(
        F.plot_margin_comparison(_series(old, names), _series(new, names),
                                 title="Worst margin per run: old against new"),
        key="compare", title="Margin distributions, old against new",
        alt="Per invariant, step histograms of the worst margin per run of the old and the new "
        "result set, zero marked.",
    )  # fmt: skip
    v_old = old.manifest.get("versions") or {}
    v_new = new.manifest.get("versions") or {}
    version_rows = [(k, v_old.get(k), v_new.get(k)) for k in sorted(set(v_old) | set(v_new))]
    data = {
        "format": 1, "same_campaign": same,
        "old": {"verdict": old.summary["verdict"], "campaign_hash": old.summary["campaign_hash"]},
        "new": {"verdict": new.summary["verdict"], "campaign_hash": new.summary["campaign_hash"]},
        "changes": [
            {"invariant": r["name"], "change": r["change"],
             "newly_failing_runs": [x["run"] for x in r["runs"]["newly_failing"]] if r["runs"]
             else None}
            for r in rows
        ],
    }  # fmt: skip
    context = {
        "old": old, "new": new, "old_dir": str(old_dir), "new_dir": str(new_dir), "same": same,
        "rows": rows, "figure": fig, "version_rows": version_rows,
        "old_git": old.manifest.get("git") or {}, "new_git": new.manifest.get("git") or {},
        "data_json": _json_for_script(data),
        "version": (new.manifest.get("versions") or {}).get("ncsverify"),
    }  # fmt: skip
    html = _environment().get_template("compare.html.j2").render(**context)
    return _write(out_path, html)


def _change_sentence(name: str, change: str, old: Mapping | None, new: Mapping) -> str:
    def frac(s):
        return "not checked" if s is None or not s["checked"] else (
            f"{s['violations']} of {s['checked']} runs violated it")  # fmt: skip

    was, now = frac(old), frac(new)
    return {
        "new failure": f"New failure: {name} held before ({was}); now {now}.",
        "worse": f"Worse: {was} before; now {now}.",
        "still failing": f"Still failing at the same rate: {was} before; now {now}.",
        "better": f"Better but still failing: {was} before; now {now}.",
        "fixed": f"Fixed: {was} before; now {now}.",
        "clean": f"Clean in both: {was} before; now {now}." if old else f"Clean: now {now}.",
        "disabled": f"{name} is disabled in the new campaign.",
    }[change]
