"""CI outputs of a campaign: a JUnit XML file and a JSON summary, both from the results table.

JUnit: one ``testsuite`` per campaign, one ``testcase`` per invariant I1..I9. A gated invariant
whose gate fails (METHOD.md §8; ``ncsverify.stats.gate_passes``) gets a ``failure`` naming its
worst runs (run index, margin) with the command that replays each; a disabled invariant is
``skipped``; an invariant that does not gate passes and its evidence is written to the suite's
``system-out``. Runs that raised appear as one extra testcase ``runs`` with an ``error``. The
document validates against both the Jenkins xunit-plugin ``junit-10.xsd`` and the stricter
Windy Road ``JUnit.xsd`` (both shipped in tests/data/).

Verdict: "pass" when every gated invariant's gate passes and no run errored; otherwise "fail"
(exit code 1): an errored run is missing evidence, never silently dropped.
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

from ncsverify.results import invariant_columns, write_text_atomic
from ncsverify.stats import InvariantStats, campaign_stats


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


def campaign_summary(df: pd.DataFrame, spec: Any, *, results_dir: str | Path) -> dict[str, Any]:
    """The JSON-ready summary of a campaign's results table.

    Parameters
    ----------
    df : DataFrame
        ``ncsverify.results.read_results(results_dir)``.
    spec : CampaignSpec
        The campaign (invariant options, statistics settings, keep.worst_per_invariant).
    """
    conf, sided = spec.statistics.confidence, spec.statistics.sided
    stats = campaign_stats(df, spec.invariants, confidence=conf, sided=sided)
    k = max(1, spec.keep.worst_per_invariant)
    outcome = df["outcome"] if "outcome" in df.columns else pd.Series([], dtype=object)
    errored = df[outcome == "error"] if len(df) else df
    invariants = {}
    for s in stats:
        entry = s.to_dict()
        entry["worst_runs"] = worst_runs(df, s.name, k, violating_only=False)
        entry["violating_runs"] = worst_runs(df, s.name, k, violating_only=True)
        invariants[s.name] = entry
    gates_ok = all(s.gate_pass is not False for s in stats)
    n_errors = len(errored)
    # Evidence must be complete: exactly the planned runs 0..runs-1, each once.
    indices = set(df["run_index"].astype(int)) if len(df) else set()
    complete = indices == set(range(spec.runs))
    verdict = "pass" if gates_ok and n_errors == 0 and complete else "fail"
    return {
        "campaign": spec.name,
        "campaign_hash": spec.campaign_hash(),
        "seed": spec.seed,
        "runs_planned": spec.runs,
        "runs_done": len(df),
        "complete": complete,
        "runs_failed": int((outcome == "fail").sum()),
        "runs_errored": n_errors,
        "errored_runs": [int(i) for i in errored["run_index"].head(20)] if n_errors else [],
        "confidence": conf,
        "sided": sided,
        "results_dir": str(results_dir),
        "invariants": invariants,
        "failed_gates": [s.name for s in stats if s.gate_pass is False],
        "verdict": verdict,
        "exit_code": 0 if verdict == "pass" else 1,
    }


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
    """Write the summary as indented JSON (non-finite numbers are null)."""
    text = json.dumps(_json_safe(summary), indent=2, sort_keys=True, allow_nan=False) + "\n"
    return write_text_atomic(Path(path), text)


def _fmt_p(x: float) -> str:
    return f"{x:.3g}"


def _describe(s: dict[str, Any]) -> str:
    return (
        f"{s['name']}: {s['violations']} of {s['checked']} checked runs violate; "
        f"upper bound {_fmt_p(s['upper'])} at {s['confidence']:.0%} ({s['sided']}), "
        f"target {_fmt_p(s['target_p'])}"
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
    failures = sum(1 for s in invs.values() if s["gate_pass"] is False)
    skipped = sum(1 for s in invs.values() if not s["enabled"])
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
            "errors": str(errors),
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
        "confidence",
        "sided",
        "verdict",
    ):
        ET.SubElement(props, "property", {"name": key, "value": str(summary[key])})
    classname = f"ncsverify.{summary['campaign']}"
    lines = []
    for name, s in invs.items():
        case = ET.SubElement(suite, "testcase", {"name": name, "classname": classname, "time": "0"})
        if not s["enabled"]:
            ET.SubElement(case, "skipped", {"message": "disabled in the campaign"})
            lines.append(f"{name}: disabled")
            continue
        lines.append(_describe(s) + ("" if s["gate"] else " (not gated)"))
        if s["gate_pass"] is False:
            failure = ET.SubElement(
                case,
                "failure",
                {
                    "type": "GateFailed",
                    "message": _describe(s) if s["checked"] else f"{name}: no run was checked",
                },
            )
            worst = s["violating_runs"] or s["worst_runs"]
            failure.text = (
                "\n".join(
                    f"run {w['run']}: margin {w['margin']:.6g} at t = {w['t_worst_s']} s; "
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
                "message": f"{summary['runs_errored']} runs raised an error",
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
    "worst_runs",
    "write_junit",
    "write_summary_json",
]
