"""The campaign report: one self-contained HTML file from a results folder.

:func:`render_report` reads a results folder (:mod:`ncsverify.report.data`) and writes one HTML
file with inline CSS and inline SVG figures (``data:`` URIs): no network request, no script, no
external font, print CSS. Its sections, top to bottom: the verdict per invariant with the
failures first (each with the command that replays it), a diagnosis of every violated invariant
(:mod:`ncsverify.report.diagnosis`: when and where it fails, with the violated quantity against
its bound and the CLF certificate), what was sampled, the margin distributions, realised delays
against the declared support, λ* against the ramp (18), solve times against the budget, margins
against each sampled parameter, MPC against the baseline controller, a drill-down of every
invariant's worst run, the optional sections (:data:`OPTIONAL_SECTIONS`) and the provenance. The
verdict numbers are the summary's (``summary.json``, :class:`ncsverify.ci_report.CampaignSummary`),
also embedded as a JSON block (``<script type="application/json" id="report-data">``, never
executed) and as ``data-`` attributes, so a machine can check the page against the summary.

Nothing is recomputed from today's code: the verdict, the certificates, the declared τmax and
the validated campaign are read as recorded at campaign time. The comparison page is
:mod:`ncsverify.report.compare`.

Every piece of user text (campaign name, description, file, paths) goes through jinja2's
autoescaping; figures are ``<img>`` elements (an SVG inside ``<img>`` cannot run script).
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.report import figures as F
from ncsverify.report import sections as S
from ncsverify.report.compare import render_comparison
from ncsverify.report.data import ResultsSet, load_results_set
from ncsverify.report.diagnosis import diagnoses, drilldown
from ncsverify.report.page import environment, json_for_script, write_page
from ncsverify.report.paper_section import paper_section
from ncsverify.report.sensitivity_section import sensitivity_section
from ncsverify.results import DESIGN_FILE

__all__ = [
    "GENERIC_TEMPLATE",
    "OPTIONAL_SECTIONS",
    "OptionalSection",
    "render_comparison",
    "render_report",
]


#: The template of an optional section that brings none of its own.
GENERIC_TEMPLATE = "_optional.html.j2"


@dataclass(frozen=True, slots=True, kw_only=True)
class OptionalSection:
    """A section a separate module adds to the report (before the provenance).

    ``template`` names a file under ``ncsverify/report/templates/`` that renders the section's
    body from ``context`` (available to it as ``section``); the default,
    :data:`GENERIC_TEMPLATE`, draws ``context``'s ``paragraphs`` (texts), ``tables``
    (``{"caption", "head", "rows"}``) and ``figures`` (``figures.embed`` results). ``key`` is
    its HTML id.
    """

    key: str
    title: str
    context: Mapping[str, Any]
    template: str = GENERIC_TEMPLATE


SectionBuilder = Callable[[ResultsSet, Mapping[int, pd.DataFrame]], OptionalSection | None]
#: Builders of optional sections, called in order with the results set and the kept traces;
#: each returns an :class:`OptionalSection`, or None to leave it out of this report. A module
#: that adds a section lists its builder here (imported above); the section reads only the
#: results set, like every other.
OPTIONAL_SECTIONS: tuple[SectionBuilder, ...] = (paper_section,)


def _data_block(rs: ResultsSet, failures: Sequence[Mapping[str, Any]],
                errors: Sequence[Mapping[str, Any]]) -> str:  # fmt: skip
    """The machine-readable verdict (JSON safe inside a <script type=application/json>)."""
    invs = {}
    keys = ("enabled", "gate", "gated", "decision", "checked", "violations", "upper", "lower",
            "target_p", "hard", "confidence", "sided", "runs_needed", "more_runs_needed")
    for name, s in rs.summary.invariants.items():
        entry: dict[str, Any] = {k: getattr(s, k) for k in keys}
        worst = s.worst
        entry["worst_margin"] = None if worst is None else worst.margin
        entry["worst_run"] = None if worst is None else worst.run
        invs[name] = entry
    data = {
        "format": 1,
        "campaign_hash": rs.summary.campaign_hash,
        "verdict": rs.summary.verdict,
        "exit_code": rs.summary.exit_code,
        "runs_done": rs.summary.runs_done,
        "runs_failed": rs.summary.runs_failed,
        "runs_errored": rs.summary.runs_errored,
        "invariants": invs,
        "failures": [
            {"invariant": f["name"], "run": r["run"], "margin": r["margin"], "replay": r["replay"]}
            for f in failures
            for r in f["runs"]
        ],
        "errored_runs": [e["run"] for e in errors],
    }
    return json_for_script(data)


def _description(rs: ResultsSet) -> str:
    """The campaign's description as recorded (the record, else the campaign file's text)."""
    if rs.campaign is not None:
        return rs.campaign.description
    try:
        return str(tomllib.loads(rs.manifest.get("campaign_text") or "").get("description") or "")
    except tomllib.TOMLDecodeError:
        return ""


def _margin_notes(rs: ResultsSet, enabled: Sequence[str]) -> tuple[list[str], list[dict]]:
    """Degenerate distributions (drawn as a sentence) and infinite margins (not drawn)."""
    nonfinite, degenerate = [], []
    for s in rs.series(enabled):
        m = np.asarray(s.margin, dtype=float) * s.scale
        v = m[np.isfinite(m) & ~np.isnan(np.asarray(s.passed, dtype=float))]
        if v.size and F.degenerate(v):
            degenerate.append(f"{s.name}: {F.degenerate_text(v, s)}; drawn as this sentence, "
                              "since a histogram of one value says nothing more.")  # fmt: skip
    for name in enabled:
        m = rs.margin(name)
        checked = ~np.isnan(rs.passed(name))
        n_inf = int((np.isinf(m) & checked).sum())
        if n_inf:
            nonfinite.append({"name": name, "count": n_inf})
    return degenerate, nonfinite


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
    replay_dir = str(results_dir)
    enabled = [n for n in rs.invariant_names if rs.summary.invariants[n].enabled]
    frames = rs.kept_frames()
    declared = rs.declared_tau()
    failures = S.failures(rs, replay_dir)
    errors = S.errors(rs, replay_dir)
    margins_fig = F.embed(
        F.plot_margin_histograms(rs.series(enabled),
                                 title="Worst margin per run, per invariant"),
        key="margins", title="Distributions of the margins",
        alt="Histograms of every enabled invariant's worst margin per run, violating runs in "
        "red, zero marked.",
        caption="One count per run: its smallest margin over time. Red: runs violating the "
        "invariant (margin below its tolerance); the black line is a zero margin.",
    )  # fmt: skip
    degenerate, nonfinite = _margin_notes(rs, enabled)
    extras = [s for s in (build(rs, frames) for build in OPTIONAL_SECTIONS) if s is not None]
    drill = drilldown(rs, frames, replay_dir)
    context = {
        "campaign": rs.summary.campaign,
        "description": _description(rs),
        "summary": rs.summary,
        "verdict_rows": S.verdict_rows(rs),
        "failures": failures,
        "errors": errors,
        "diagnoses": {d.name: d for d in diagnoses(rs, frames)},
        "sampled": S.sampled(rs, declared),
        "campaign_recorded": rs.campaign is not None,
        "margins_figure": margins_fig,
        "nonfinite": nonfinite,
        "degenerate": degenerate,
        "kept": sorted(frames),
        "delays": S.delay_section(rs, frames, declared, rs.design_tau()),
        "lam": S.lambda_section(rs, frames),
        "latency": S.latency_section(rs),
        "decision": S.decision_section(rs),
        "parameters": S.parameter_section(rs, enabled),
        "sensitivity": sensitivity_section(rs, enabled),
        "baseline": S.baseline_section(rs, enabled),
        "drilldown": drill,
        "drilldown_invariants": sum(
            1 for s in rs.summary.invariants.values() if s.enabled and s.first_violating
        ),
        "extras": extras,
        "provenance": S.provenance(rs),
        "certificates": S.clf_certificates(rs),
        "design_file": DESIGN_FILE,
        "design_recorded": rs.design is not None,
        "data_json": _data_block(rs, failures, errors),
        "replay_dir": replay_dir,
        "version": (rs.manifest.get("versions") or {}).get("ncsverify"),
    }
    html = environment().get_template("report.html.j2").render(**context)
    return write_page(out_path, html)
