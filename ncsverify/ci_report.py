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
from pathlib import Path
from typing import Any

import pandas as pd

from ncsverify.invariants import CLF_ONLY, DEPENDS_ON, LABELS, ROLES, margin_text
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


def worst_runs(df: pd.DataFrame, name: str, k: int, *, violating_only: bool) -> list[dict]:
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
        {
            "run": int(r["run_index"]),
            "margin": float(r[margin]),
            "t_worst_s": None if math.isnan(float(r[t_worst])) else float(r[t_worst]),
        }
        for _, r in sub.iterrows()
    ]


def error_messages(df: pd.DataFrame, limit: int = 5) -> list[dict[str, Any]]:
    """The first ``limit`` distinct messages of errored runs (the traceback's last line), each
    with how many runs raised it and the first of them."""
    if "outcome" not in df.columns or not len(df):
        return []
    bad = df[df["outcome"] == "error"].sort_values("run_index", kind="stable")
    out: dict[str, dict[str, Any]] = {}
    for index, text in zip(bad["run_index"], bad["error"], strict=True):
        lines = str(text or "").strip().splitlines()
        message = lines[-1] if lines else "(no message)"
        entry = out.setdefault(message, {"message": message, "runs": 0, "first_run": int(index)})
        entry["runs"] += 1
    return list(out.values())[:limit]


def not_applicable(spec: Any) -> frozenset[str]:
    """Invariants that cannot apply to any of the campaign's controllers (they do not gate).

    With compared controllers, the invariants about λ* apply when one of them has it; the
    runs of the others are not checked for them (``InvariantResult.applies``), so such a gate
    is judged on the runs where it applies."""
    if any(CONTROLLERS[kind].clf for kind in spec.controller.kinds):
        return frozenset()
    return CLF_ONLY


def campaign_summary(
    df: pd.DataFrame, spec: Any, *, results_dir: str | Path, runs_planned: int | None = None
) -> dict[str, Any]:
    """The JSON-ready summary of a campaign's results table.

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
    planned = spec.runs if runs_planned is None else int(runs_planned)
    k = max(1, spec.keep.worst_per_invariant)
    outcome = df["outcome"] if "outcome" in df.columns else pd.Series([], dtype=object)
    errored = df[outcome == "error"] if len(df) else df
    invariants = {}
    for s in stats:
        entry = s.to_dict()
        entry["worst_runs"] = worst_runs(df, s.name, k, violating_only=False)
        entry["violating_runs"] = worst_runs(df, s.name, k, violating_only=True)
        entry.update(role=ROLES[s.name], depends_on=list(DEPENDS_ON[s.name]),
                     label=LABELS[s.name], reading=_reading(s))  # fmt: skip
        invariants[s.name] = entry
    n_errors = len(errored)
    # Evidence must be complete: exactly the planned runs 0..planned-1, each once.
    indices = set(df["run_index"].astype(int)) if len(df) else set()
    complete = indices == set(range(planned))
    verdict = campaign_decision(stats, complete=complete)
    gates = {d: [s.name for s in stats if s.gated and s.decision == d] for d in DECISIONS}
    return {
        "campaign": spec.name,
        "campaign_hash": spec.campaign_hash(),
        "seed": spec.seed,
        "plant": spec.plant.kind,  # names the unit of I2's margin (ncsverify.invariants)
        "runs_planned": planned,
        "runs_max": spec.runs,
        "runs_done": len(df),
        "complete": complete,
        "runs_failed": int((outcome == "fail").sum()),
        "runs_errored": n_errors,
        "errored_runs": [int(i) for i in errored["run_index"].head(20)] if n_errors else [],
        "error_messages": error_messages(df),
        "confidence": st.confidence,
        "sided": st.sided,
        "stopping": st.stopping,
        "procedure": _procedure(st),
        "results_dir": str(results_dir),
        "invariants": invariants,
        "failed_gates": gates["fail"],
        "inconclusive_gates": gates["inconclusive"],
        "errored_gates": gates["errored"],
        "not_applicable": sorted(s.name for s in stats if s.decision == "not-applicable"),
        "verdict": verdict,
        "exit_code": EXIT_CODES[verdict],
    }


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


def _procedure(st: Any) -> dict[str, Any]:
    """The decision procedure and its parameters, as the report and README state them."""
    alpha = 1.0 - st.confidence
    if st.stopping == "sequential":
        return {
            "name": "sprt", "alpha": alpha, "beta": st.beta, "indifference": st.indifference,
            "batch_runs": st.batch_runs,
            "text": (
                f"Wald's SPRT per gate: p ≥ target against p ≤ target/{st.indifference:g}; "
                f"PASS wrong with probability ≤ {alpha:.3g}, FAIL wrong with probability ≤ "
                f"{st.beta:.3g}, at any stopping time (Ville's inequality); runs added "
                f"{st.batch_runs} at a time"
            ),
        }  # fmt: skip
    return {
        "name": "clopper-pearson", "alpha": alpha,
        "text": (
            f"fixed n, Clopper–Pearson ({st.sided}) at {st.confidence:.0%}: PASS when the upper "
            "bound is below the target, FAIL when the lower bound is above it (or on any "
            "violation of a hard invariant), else INCONCLUSIVE"
        ),
    }  # fmt: skip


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


def write_summary_json(path: str | Path, summary: dict[str, Any]) -> Path:
    """Write a summary (or any JSON-ready mapping) as indented JSON, atomically (non-finite
    numbers are null)."""
    text = json.dumps(_json_safe(summary), indent=2, sort_keys=True, allow_nan=False) + "\n"
    return write_text_atomic(Path(path), text)


def with_latency(summary: dict[str, Any], latency: dict[str, Any]) -> dict[str, Any]:
    """The summary with the latency measurement beside the verdict. Wall time decides the
    verdict only when its gate is declared (``I7_latency = {gate = true}``): then a median step
    latency above the budget fails the campaign."""
    out = {**summary, "latency": latency}
    if latency.get("decision") == "fail":
        out["failed_gates"] = [*summary["failed_gates"], "I7_latency"]
        out["verdict"] = "fail"
        out["exit_code"] = EXIT_CODES["fail"]
    return out


def _fmt_p(x: float) -> str:
    return f"{x:.3g}"


def _describe(s: dict[str, Any]) -> str:
    target = "hard (any violation fails)" if s["target_p"] == 0 else _fmt_p(s["target_p"])
    return (
        f"{s['name']}: {s['violations']} of {s['checked']} checked runs violate; "
        f"bounds [{_fmt_p(s['lower'])}, {_fmt_p(s['upper'])}] at {s['confidence']:.0%} "
        f"({s['sided']}), target {target}{' (hard)' if s['hard'] and s['target_p'] else ''}"
    )


def junit_xml(
    summary: dict[str, Any],
    *,
    timestamp: _dt.datetime | None = None,
    hostname: str | None = None,
    time_s: float = 0.0,
) -> str:
    """The JUnit XML document (a ``testsuites`` root holding one ``testsuite``) as text."""
    results_dir = summary["results_dir"]
    invs: dict[str, dict[str, Any]] = summary["invariants"]
    stamp = (timestamp or _dt.datetime.now()).replace(microsecond=0, tzinfo=None)
    host = hostname or socket.gethostname() or "localhost"
    decisions = [s["decision"] for s in invs.values()]
    failures = decisions.count("fail")
    skipped = sum(d in ("disabled", "not-applicable", "inconclusive") for d in decisions)
    errors = 1 if summary["runs_errored"] else 0
    root = ET.Element("testsuites")
    suite = ET.SubElement(
        root,
        "testsuite",
        {
            "name": summary["campaign"],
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
        ET.SubElement(props, "property", {"name": key, "value": str(summary[key])})
    classname = f"ncsverify.{summary['campaign']}"
    lines = []
    for name, s in invs.items():
        case = ET.SubElement(suite, "testcase", {"name": name, "classname": classname, "time": "0"})
        decision = s["decision"]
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
            more = s["more_runs_needed"]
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
                 "message": f"{summary['runs_errored']} errored runs could change this gate's "
                 f"decision: {_describe(s)}"},
            )  # fmt: skip
        elif decision == "fail":
            failure = ET.SubElement(
                case,
                "failure",
                {"type": "GateFailed", "message": _describe(s)},
            )
            worst = s["violating_runs"] or s["worst_runs"]
            failure.text = (
                "\n".join(
                    f"run {w['run']}: margin "
                    f"{margin_text(name, w['margin'], plant=summary.get('plant'), digits=6)} "
                    f"at t = {w['t_worst_s']} s; "
                    f"replay: {replay_command(results_dir, w['run'])}"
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
                "message": f"{summary['runs_errored']} runs raised an error"
                + "".join(f"; {m['runs']}× {m['message']}" for m in summary["error_messages"]),
            },
        )
        err.text = "\n".join(
            f"run {i}: {replay_command(results_dir, i)}" for i in summary["errored_runs"]
        )
    lines.append(f"verdict: {summary['verdict']}")
    ET.SubElement(suite, "system-out").text = "\n".join(lines)
    ET.SubElement(suite, "system-err").text = ""
    ET.indent(root)
    return ET.tostring(root, encoding="unicode", xml_declaration=False) + "\n"


def write_junit(path: str | Path, summary: dict[str, Any], **kwargs: Any) -> Path:
    """Write :func:`junit_xml` to ``path`` (UTF-8, with an XML declaration)."""
    text = '<?xml version="1.0" encoding="UTF-8"?>\n' + junit_xml(summary, **kwargs)
    return write_text_atomic(Path(path), text)


__all__ = [
    "InvariantStats",
    "campaign_summary",
    "junit_xml",
    "replay_command",
    "with_latency",
    "worst_runs",
    "write_junit",
    "write_summary_json",
]
