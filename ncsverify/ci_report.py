"""CI outputs of a campaign: a JSON summary and a JUnit XML file, both from the results table.

Each gated invariant gets a decision (``ncsverify.stats``): ``pass``, ``fail``, ``inconclusive``
or ``errored`` (the runs that raised could change it). The campaign verdict is ``fail`` if any
gate fails, ``error`` if errored runs decide a gate or planned runs are missing,
``inconclusive`` if any gate is undecided, else ``pass``; exit codes 1, 4, 3, 0 (``EXIT_CODES``).

JUnit: one ``testsuite`` per campaign, one ``testcase`` per invariant. A failed gate gets a
``failure`` naming its worst runs with the command that replays each; an inconclusive gate, a
disabled invariant and one that cannot apply to the controller are ``skipped`` with the reason;
a gate decided by errored runs is an ``error``; an invariant that does not gate passes and its
evidence is written to the suite's ``system-out``. Runs that raised appear as one extra
testcase ``runs`` with an ``error`` listing their first distinct messages. The document
validates against both the Jenkins xunit-plugin ``junit-10.xsd`` and the stricter Windy Road
``JUnit.xsd`` (both shipped in tests/data/).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import shlex
import socket
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import pandas as pd

from ncsverify.invariants import CLF_ONLY, DEPENDS_ON, LABELS, ROLES, margin_text, shown_unit
from ncsverify.plant.base import Signals, signals_of
from ncsverify.results import invariant_columns, write_text_atomic
from ncsverify.sim.controller_node import CONTROLLERS
from ncsverify.stats import (
    DECISIONS,
    EXIT_CODES,
    InvariantStats,
    campaign_decision,
    campaign_stats,
)


def replay_command(results_dir: str | Path, run: int) -> str:
    """The shell command that replays run ``run`` of a results directory."""
    return f"python -m ncsverify replay {shlex.quote(str(results_dir))} --run {int(run)}"


def _field_names(obj: Any) -> tuple[str, ...]:
    return tuple(f.name for f in fields(obj))


def _float(value: Any) -> float:
    """A JSON number back to a float (null, written for a non-finite value, reads as NaN)."""
    return math.nan if value is None else float(value)


@dataclass(frozen=True, slots=True, kw_only=True)
class WorstRun:
    """One run's worst margin of an invariant and its time (``t_worst_s`` None: never applied).

    A non-finite margin is written to JSON as null and reads back as NaN."""

    run: int
    margin: float
    t_worst_s: float | None

    def to_json(self) -> dict[str, Any]:
        return {"run": self.run, "margin": self.margin, "t_worst_s": self.t_worst_s}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> WorstRun:
        t = data.get("t_worst_s")
        return cls(run=int(data["run"]), margin=_float(data["margin"]),
                   t_worst_s=None if t is None else float(t))  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class ErrorMessage:
    """A distinct message of errored runs (the traceback's last line), how many runs raised it
    and the first of them."""

    message: str
    runs: int
    first_run: int

    def to_json(self) -> dict[str, Any]:
        return {"message": self.message, "runs": self.runs, "first_run": self.first_run}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> ErrorMessage:
        return cls(message=str(data["message"]), runs=int(data["runs"]),
                   first_run=int(data["first_run"]))  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class Procedure:
    """The decision procedure and its parameters, as the report and README state them
    (``beta``, ``indifference``, ``batch_runs``: the sequential test's only)."""

    name: str
    alpha: float
    text: str
    beta: float | None = None
    indifference: float | None = None
    batch_runs: int | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "alpha": self.alpha, "text": self.text}
        for key in ("beta", "indifference", "batch_runs"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Procedure:
        return cls(
            name=str(data["name"]), alpha=float(data["alpha"]), text=str(data["text"]),
            beta=data.get("beta"), indifference=data.get("indifference"),
            batch_runs=data.get("batch_runs"),
        )  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantSummary:
    """One invariant's evidence (:class:`ncsverify.stats.InvariantStats`), its worst and its
    worst violating runs (up to ``keep.worst_per_invariant`` each), its role, assumptions,
    label, how a reviewer reads it and the unit its margins are shown in on the campaign's
    plant (``ncsverify.invariants.shown_unit``; "" in a summary written without it)."""

    name: str
    enabled: bool
    gate: bool
    applicable: bool
    gated: bool
    hard: bool
    target_p: float
    checked: int
    violations: int
    errored: int
    p_hat: float
    lower: float
    upper: float
    confidence: float
    sided: str
    runs_needed: int
    more_runs_needed: int
    decision: str
    decided_at: int | None
    procedure: str
    excluded: int
    violations_excluded: int
    worst_runs: tuple[WorstRun, ...]
    violating_runs: tuple[WorstRun, ...]
    role: str
    depends_on: tuple[str, ...]
    label: str
    reading: str
    unit: str = ""

    @property
    def worst(self) -> WorstRun | None:
        """The run with the smallest margin (None if nothing was checked)."""
        return self.worst_runs[0] if self.worst_runs else None

    @property
    def first_violating(self) -> WorstRun | None:
        """The violating run with the smallest margin, else the worst run."""
        return (self.violating_runs or self.worst_runs or (None,))[0]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in _field_names(self):
            value = getattr(self, name)
            if name in ("worst_runs", "violating_runs"):
                value = [w.to_json() for w in value]
            elif name == "depends_on":
                value = list(value)
            elif name == "p_hat" and math.isnan(value):
                value = None
            out[name] = value
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> InvariantSummary:
        kwargs: dict[str, Any] = {
            name: data[name] for name in _field_names(cls)
            if name not in ("worst_runs", "violating_runs", "depends_on", "p_hat")
            and (name != "unit" or name in data)
        }  # fmt: skip
        for name in ("lower", "upper", "target_p", "confidence"):
            kwargs[name] = _float(kwargs[name])
        return cls(
            **kwargs, p_hat=_float(data["p_hat"]), depends_on=tuple(data["depends_on"]),
            worst_runs=tuple(WorstRun.from_json(w) for w in data["worst_runs"]),
            violating_runs=tuple(WorstRun.from_json(w) for w in data["violating_runs"]),
        )  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class CampaignSummary:
    """The verdict of a campaign's results table (``summary.json``).

    ``invariants`` is in the results table's order; ``latency`` is the latency pass's record
    (``latency.json``, :func:`with_latency`) or None. ``to_json``/``from_json`` read and write
    the file's format (non-finite numbers become null).
    """

    campaign: str
    campaign_hash: str
    seed: int
    plant: str | None
    runs_planned: int
    runs_max: int
    runs_done: int
    complete: bool
    runs_failed: int
    runs_errored: int
    errored_runs: tuple[int, ...]
    error_messages: tuple[ErrorMessage, ...]
    confidence: float
    sided: str
    stopping: str
    procedure: Procedure
    results_dir: str
    invariants: Mapping[str, InvariantSummary]
    failed_gates: tuple[str, ...]
    inconclusive_gates: tuple[str, ...]
    errored_gates: tuple[str, ...]
    not_applicable: tuple[str, ...]
    verdict: str
    exit_code: int
    latency: Mapping[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in _field_names(self):
            value = getattr(self, name)
            if name == "invariants":
                value = {k: v.to_json() for k, v in value.items()}
            elif name == "error_messages":
                value = [m.to_json() for m in value]
            elif name == "procedure":
                value = value.to_json()
            elif name == "latency":
                if value is None:
                    continue
                value = dict(value)
            elif isinstance(value, tuple):
                value = list(value)
            out[name] = value
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> CampaignSummary:
        tuples = ("errored_runs", "failed_gates", "inconclusive_gates", "errored_gates",
                  "not_applicable")  # fmt: skip
        special = ("invariants", "error_messages", "procedure", "latency", *tuples)
        kwargs: dict[str, Any] = {n: data[n] for n in _field_names(cls) if n not in special}
        kwargs.update({n: tuple(data[n]) for n in tuples})
        return cls(
            **kwargs,
            invariants={k: InvariantSummary.from_json(v) for k, v in data["invariants"].items()},
            error_messages=tuple(ErrorMessage.from_json(m) for m in data["error_messages"]),
            procedure=Procedure.from_json(data["procedure"]), latency=data.get("latency"),
        )  # fmt: skip


def worst_runs(df: pd.DataFrame, name: str, k: int, *, violating_only: bool) -> list[WorstRun]:
    """The ``k`` checked runs with the smallest ``<name>_margin`` (optionally only violations)."""
    margin, t_worst, passed = invariant_columns(name)
    if margin not in df.columns or len(df) == 0:
        return []
    flags = df[passed].astype("boolean")
    mask = ~flags.isna()
    if violating_only:
        mask &= ~flags.fillna(True)
    sub = df[mask.to_numpy(dtype=bool)].sort_values([margin, "run_index"], kind="stable").head(k)
    return [
        WorstRun(
            run=int(r["run_index"]), margin=float(r[margin]),
            t_worst_s=None if math.isnan(float(r[t_worst])) else float(r[t_worst]),
        )
        for _, r in sub.iterrows()
    ]


def error_messages(df: pd.DataFrame, limit: int = 5) -> list[ErrorMessage]:
    """The first ``limit`` distinct messages of errored runs (the traceback's last line), each
    with how many runs raised it and the first of them."""
    if "outcome" not in df.columns or not len(df):
        return []
    bad = df[df["outcome"] == "error"].sort_values("run_index", kind="stable")
    counts: dict[str, list[int]] = {}
    for index, text in zip(bad["run_index"], bad["error"], strict=True):
        lines = str(text or "").strip().splitlines()
        message = lines[-1] if lines else "(no message)"
        entry = counts.setdefault(message, [0, int(index)])
        entry[0] += 1
    return [ErrorMessage(message=m, runs=n, first_run=first)
            for m, (n, first) in list(counts.items())[:limit]]  # fmt: skip


def not_applicable(spec: Any) -> frozenset[str]:
    """Invariants that cannot apply to any of the campaign's controllers (they do not gate).

    With compared controllers, the invariants about λ* apply when one of them has it; the
    runs of the others are not checked for them (``InvariantResult.applies``), so such a gate
    is judged on the runs where it applies."""
    if any(CONTROLLERS[kind].clf for kind in spec.controller.kinds):
        return frozenset()
    return CLF_ONLY


def campaign_signals(spec: Any) -> Signals | None:
    """The names and units of the campaign's nominal plant (they name the units of the
    margins, ``ncsverify.invariants.shown_unit``); None when the plant cannot be built (its
    runs are errors then)."""
    from ncsverify.plant.registry import PLANTS, make_plant

    try:
        entry = PLANTS.get("plant.kind", spec.plant.kind)
        return signals_of(make_plant(entry, spec.plant.gear, spec.plant.model_table, {}))
    except Exception:  # an unbuildable plant is reported by its runs, not here
        return None


def campaign_summary(
    df: pd.DataFrame, spec: Any, *, results_dir: str | Path, runs_planned: int | None = None
) -> CampaignSummary:
    """The summary of a campaign's results table.

    Parameters
    ----------
    df : DataFrame
        ``ncsverify.results.read_results(results_dir)``.
    spec : CampaignSpec
        The campaign (invariant options, statistics settings, keep.worst_per_invariant).
    runs_planned : int, optional
        The runs the evidence must consist of (runs 0..runs_planned − 1); default
        ``spec.runs``. A sequential campaign that stopped early plans the runs it stopped at.
    """
    st = spec.statistics
    stats = campaign_stats(
        df, spec.invariants, statistics=st, not_applicable=not_applicable(spec),
        depends_on=DEPENDS_ON,
    )  # fmt: skip
    signals = campaign_signals(spec)
    planned = spec.runs if runs_planned is None else int(runs_planned)
    k = max(1, spec.keep.worst_per_invariant)
    outcome = df["outcome"] if "outcome" in df.columns else pd.Series([], dtype=object)
    errored = df[outcome == "error"] if len(df) else df
    invariants = {}
    for s in stats:
        entry = s.to_dict()
        entry["p_hat"] = s.p_hat
        invariants[s.name] = InvariantSummary(
            **entry,
            worst_runs=tuple(worst_runs(df, s.name, k, violating_only=False)),
            violating_runs=tuple(worst_runs(df, s.name, k, violating_only=True)),
            role=ROLES[s.name], depends_on=tuple(DEPENDS_ON[s.name]), label=LABELS[s.name],
            reading=_reading(s), unit=shown_unit(s.name, signals),
        )  # fmt: skip
    n_errors = len(errored)
    # Evidence must be complete: exactly the planned runs 0..planned-1, each once.
    indices = set(df["run_index"].astype(int)) if len(df) else set()
    complete = indices == set(range(planned))
    verdict = campaign_decision(stats, complete=complete)
    gates = {d: tuple(s.name for s in stats if s.gated and s.decision == d) for d in DECISIONS}
    return CampaignSummary(
        campaign=spec.name,
        campaign_hash=spec.campaign_hash(),
        seed=spec.seed,
        plant=spec.plant.kind,
        runs_planned=planned,
        runs_max=spec.runs,
        runs_done=len(df),
        complete=complete,
        runs_failed=int((outcome == "fail").sum()),
        runs_errored=n_errors,
        errored_runs=tuple(int(i) for i in errored["run_index"].head(20)) if n_errors else (),
        error_messages=tuple(error_messages(df)),
        confidence=st.confidence,
        sided=st.sided,
        stopping=st.stopping,
        procedure=_procedure(st),
        results_dir=str(results_dir),
        invariants=invariants,
        failed_gates=gates["fail"],
        inconclusive_gates=gates["inconclusive"],
        errored_gates=gates["errored"],
        not_applicable=tuple(sorted(s.name for s in stats if s.decision == "not-applicable")),
        verdict=verdict,
        exit_code=EXIT_CODES[verdict],
    )


def _reading(s: InvariantStats) -> str:
    """How a reviewer reads an invariant's violations against its role and assumptions."""
    if not s.enabled:
        return "disabled"
    role = ROLES[s.name]
    if role == "assumption":
        return (f"the assumption was violated in {s.violations} of {s.checked} runs" if s.violations
                else f"the assumption held in all {s.checked} checked runs")  # fmt: skip
    outside = (
        f"; {s.excluded} runs excluded because an assumption ({', '.join(DEPENDS_ON[s.name])}) "
        f"failed there, {s.violations_excluded} of them violating it"
        if s.excluded else ""
    )  # fmt: skip
    if s.violations:
        inside = f"violated in {s.violations} of {s.checked} runs inside its assumptions"
        what = ("a finding about the method or a bug" if role == "guarantee"
                else "a performance requirement not met")
        return f"{inside} ({what}){outside}"
    return f"held whenever its assumptions held ({s.checked} runs){outside}"


def _procedure(st: Any) -> Procedure:
    """The decision procedure and its parameters, as the report and README state them."""
    alpha = 1.0 - st.confidence
    if st.stopping == "sequential":
        return Procedure(
            name="sprt", alpha=alpha, beta=st.beta, indifference=st.indifference,
            batch_runs=st.batch_runs,
            text=(
                f"Wald's SPRT per gate: p ≥ target against p ≤ target/{st.indifference:g}; "
                f"PASS wrong with probability ≤ {alpha:.3g}, FAIL wrong with probability ≤ "
                f"{st.beta:.3g}, at any stopping time (Ville's inequality); runs added "
                f"{st.batch_runs} at a time"
            ),
        )  # fmt: skip
    return Procedure(
        name="clopper-pearson", alpha=alpha,
        text=(
            f"fixed n, Clopper–Pearson ({st.sided}) at {st.confidence:.0%}: PASS when the upper "
            "bound is below the target, FAIL when the lower bound is above it (or on any "
            "violation of a hard invariant), else INCONCLUSIVE"
        ),
    )  # fmt: skip


def _json_safe(value: Any) -> Any:
    """JSON has no NaN or infinity: non-finite numbers become null (an infinite margin is an
    invariant with no finite bound, e.g. I2 without state bounds, or a violation of unknown size;
    the results table keeps the exact value)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_summary_json(path: str | Path, summary: CampaignSummary | Mapping[str, Any]) -> Path:
    """Write a summary (or any JSON-ready mapping) as indented JSON, atomically (non-finite
    numbers are null)."""
    data = summary.to_json() if isinstance(summary, CampaignSummary) else summary
    text = json.dumps(_json_safe(data), indent=2, sort_keys=True, allow_nan=False) + "\n"
    return write_text_atomic(Path(path), text)


def with_latency(summary: CampaignSummary, latency: Mapping[str, Any]) -> CampaignSummary:
    """The summary with the latency measurement beside the verdict. Wall time decides the
    verdict only when its gate is declared (``I7_latency = {gate = true}``): then a median step
    latency above the budget fails the campaign."""
    if latency.get("decision") != "fail":
        return replace(summary, latency=latency)
    return replace(
        summary, latency=latency, failed_gates=(*summary.failed_gates, "I7_latency"),
        verdict="fail", exit_code=EXIT_CODES["fail"],
    )  # fmt: skip


def _fmt_p(x: float) -> str:
    return f"{x:.3g}"


def _describe(s: InvariantSummary) -> str:
    target = "hard (any violation fails)" if s.target_p == 0 else _fmt_p(s.target_p)
    return (
        f"{s.name}: {s.violations} of {s.checked} checked runs violate; "
        f"bounds [{_fmt_p(s.lower)}, {_fmt_p(s.upper)}] at {s.confidence:.0%} "
        f"({s.sided}), target {target}{' (hard)' if s.hard and s.target_p else ''}"
    )


def junit_xml(
    summary: CampaignSummary,
    *,
    timestamp: _dt.datetime | None = None,
    hostname: str | None = None,
    time_s: float = 0.0,
) -> str:
    """The JUnit XML document (a ``testsuites`` root holding one ``testsuite``) as text."""
    results_dir = summary.results_dir
    invs = summary.invariants
    stamp = (timestamp or _dt.datetime.now()).replace(microsecond=0, tzinfo=None)
    host = hostname or socket.gethostname() or "localhost"
    decisions = [s.decision for s in invs.values()]
    failures = decisions.count("fail")
    skipped = sum(d in ("disabled", "not-applicable", "inconclusive") for d in decisions)
    errors = 1 if summary.runs_errored else 0
    root = ET.Element("testsuites")
    suite = ET.SubElement(
        root,
        "testsuite",
        {
            "name": summary.campaign,
            "package": "ncsverify.campaigns",
            "id": "0",
            "hostname": host,
            "timestamp": stamp.isoformat(timespec="seconds"),
            "tests": str(len(invs) + errors),
            "failures": str(failures),
            "errors": str(errors + decisions.count("errored")),
            "skipped": str(skipped),
            "time": f"{max(0.0, time_s):.3f}",
        },
    )
    props = ET.SubElement(suite, "properties")
    for key in (
        "campaign_hash",
        "seed",
        "runs_planned",
        "runs_done",
        "runs_errored",
        "stopping",
        "confidence",
        "sided",
        "verdict",
    ):
        ET.SubElement(props, "property", {"name": key, "value": str(getattr(summary, key))})
    classname = f"ncsverify.{summary.campaign}"
    lines = []
    for name, s in invs.items():
        case = ET.SubElement(suite, "testcase", {"name": name, "classname": classname, "time": "0"})
        decision = s.decision
        if decision == "disabled":
            ET.SubElement(case, "skipped", {"message": "disabled in the campaign"})
            lines.append(f"{name}: disabled")
            continue
        if decision == "not-applicable":
            ET.SubElement(
                case, "skipped", {"message": f"{name} cannot apply to the campaign's controller"}
            )
            lines.append(f"{name}: not applicable")
            continue
        lines.append(f"{_describe(s)}: {decision}")
        if decision == "inconclusive":
            more = s.more_runs_needed
            reason = (
                f"{more} more clean runs would decide it" if more > 0
                else "no number of clean runs can pass it (hard invariant)" if more < 0
                else "the sequential test has not decided it"
            )  # fmt: skip
            ET.SubElement(case, "skipped", {"message": f"inconclusive: {_describe(s)}; {reason}"})
        elif decision == "errored":
            ET.SubElement(
                case, "error",
                {"type": "EvidenceIncomplete",
                 "message": f"{summary.runs_errored} errored runs could change this gate's "
                 f"decision: {_describe(s)}"},
            )  # fmt: skip
        elif decision == "fail":
            failure = ET.SubElement(
                case,
                "failure",
                {"type": "GateFailed", "message": _describe(s)},
            )
            worst = s.violating_runs or s.worst_runs
            failure.text = (
                "\n".join(
                    f"run {w.run}: margin "
                    f"{margin_text(name, w.margin, unit=s.unit, digits=6)} "
                    f"at t = {w.t_worst_s} s; "
                    f"replay: {replay_command(results_dir, w.run)}"
                    for w in worst
                )
                or "no checked runs"
            )
    if errors:
        case = ET.SubElement(
            suite, "testcase", {"name": "runs", "classname": classname, "time": "0"}
        )
        err = ET.SubElement(
            case,
            "error",
            {
                "type": "RunError",
                "message": f"{summary.runs_errored} runs raised an error"
                + "".join(f"; {m.runs}× {m.message}" for m in summary.error_messages),
            },
        )
        err.text = "\n".join(
            f"run {i}: {replay_command(results_dir, i)}" for i in summary.errored_runs
        )
    lines.append(f"verdict: {summary.verdict}")
    ET.SubElement(suite, "system-out").text = "\n".join(lines)
    ET.SubElement(suite, "system-err").text = ""
    ET.indent(root)
    return ET.tostring(root, encoding="unicode", xml_declaration=False) + "\n"


def write_junit(path: str | Path, summary: CampaignSummary, **kwargs: Any) -> Path:
    """Write :func:`junit_xml` to ``path`` (UTF-8, with an XML declaration)."""
    text = '<?xml version="1.0" encoding="UTF-8"?>\n' + junit_xml(summary, **kwargs)
    return write_text_atomic(Path(path), text)


__all__ = [
    "CampaignSummary",
    "ErrorMessage",
    "InvariantStats",
    "InvariantSummary",
    "Procedure",
    "WorstRun",
    "campaign_summary",
    "junit_xml",
    "replay_command",
    "with_latency",
    "worst_runs",
    "write_junit",
    "write_summary_json",
]
