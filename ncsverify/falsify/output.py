"""A falsification's results folder, terminal text, JUnit file and HTML page.

The folder is laid out like a campaign's (``ncsverify.results``): ``manifest.json`` (the
campaign's hash and text, the invariant options, the falsification's settings) and
``chunks/chunk-000000.parquet`` with one results row per kept run: for every trial its best run
(the first counterexample when it found one) and, when falsified, the shrunk counterexample.
Each row's ``run_spec_json`` holds the run's delay sequences explicitly, so ``python -m ncsverify
replay DIR --run N`` re-simulates it exactly. ``falsify.json`` holds the summary (margin against
simulations per trial, rate, simulations to falsify, shrinking), ``index.html`` the page with
before/after plots of the delays and of the violated invariant's per-step margin.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import socket
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ncsverify.campaign import CampaignSpec, RunSpec
from ncsverify.falsify.objective import Evaluation, Problem
from ncsverify.falsify.search import Summary, TrialResult
from ncsverify.invariants import LABELS, shown_unit
from ncsverify.plant.base import signals_of
from ncsverify.results import (
    results_frame,
    write_chunk,
    write_manifest,
    write_text_atomic,
)

SUMMARY_FILE = "falsify.json"
PAGE_FILE = "index.html"
VALIDITY = (
    "Every candidate stays inside the campaign's declared support (delays within each "
    "channel's bounds, losses only where the process loses messages, parameters within their "
    "ranges), so a counterexample is valid under the campaign's own assumptions."
)


def _unit(name: str, run: RunSpec) -> str:
    """The unit of ``name``'s margin on the run's plant (``ncsverify.invariants.shown_unit``)."""
    from ncsverify.runner import build_plant

    return shown_unit(name, signals_of(build_plant(run.plant)))


def no_counterexample_text(simulations: int) -> str:
    return (
        f"no counterexample found in {simulations} simulations (not a proof: the search is "
        "not exhaustive)"
    )


def _kept(results: Sequence[TrialResult]) -> list[Evaluation]:
    out: list[Evaluation] = []
    for r in results:
        if r.best is not None:
            out.append(r.best)
        if r.shrunk is not None and r.shrunk.shrunk is not r.best:
            out.append(r.shrunk.shrunk)
    return out


def _trial_record(problem: Problem, r: TrialResult) -> dict[str, Any]:
    rec: dict[str, Any] = {
        "trial": r.trial,
        "simulations": r.simulations,
        "falsified": r.falsified,
        "simulations_to_falsify": r.falsified_at,
        "history": [[n, _finite(s)] for n, s in r.history],
        "best_run": None if r.best is None else r.best.run.index,
        "best_score": None if r.best is None else _finite(r.best.score),
        "violated": [] if r.best is None else list(r.best.violated),
        "wall_per_generation_s": r.wall_per_generation_s,
        "errored": r.errored,
        "first_error": r.first_error,
    }
    if r.shrunk is not None:
        s = r.shrunk
        rec["shrunk"] = {
            "run": s.shrunk.run.index,
            "score": _finite(s.shrunk.score),
            "violated": list(s.shrunk.violated),
            "simulations": s.simulations,
            "off_nominal_before": s.off_nominal_before,
            "off_nominal_after": s.off_nominal_after,
            "events_before": s.events_before,
            "events_after": s.events_after,
        }
    return rec


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def summary_record(
    problem: Problem, results: Sequence[TrialResult], summary: Summary, settings: Mapping[str, Any]
) -> dict[str, Any]:
    return {
        "targets": list(problem.targets),
        "settings": dict(settings),
        "validity": VALIDITY,
        "trials": summary.trials,
        "falsified": summary.falsified,
        "rate": summary.rate,
        "mean_simulations_to_falsify": summary.mean,
        "median_simulations_to_falsify": summary.median,
        "per_trial": [_trial_record(problem, r) for r in results],
    }


def write_folder(
    out: Path,
    *,
    spec: CampaignSpec,
    problem: Problem,
    results: Sequence[TrialResult],
    record: Mapping[str, Any],
    command_line: Sequence[str],
    started_utc: str,
) -> Path:
    """Write the results folder (see the module docstring); returns its path."""
    out.mkdir(parents=True, exist_ok=True)
    kept = _kept(results)
    rows = [e.row for e in kept]
    paths: list[str] = []
    for e in kept:
        for p in e.run.sampled:
            if p not in paths:
                paths.append(p)
    if rows:
        write_chunk(out, 0, results_frame(rows, sampled_paths=paths))
    write_manifest(
        out, campaign_hash=spec.campaign_hash(), seed=spec.seed, campaign_text=spec.text,
        command_line=command_line, started_utc=started_utc,
        extra={"kind": "falsification", "invariants": dict(problem.invariants), "runs": len(rows),
               "falsify": dict(record["settings"])},
    )  # fmt: skip
    write_text_atomic(out / SUMMARY_FILE, json.dumps(record, indent=2, allow_nan=False))
    write_text_atomic(out / PAGE_FILE, render_page(spec, problem, results, record, out))
    return out


def best_counterexample(results: Sequence[TrialResult]) -> TrialResult | None:
    """The falsified trial whose shrunk counterexample has the fewest off-nominal messages."""
    found = [r for r in results if r.shrunk is not None]
    if not found:
        return None
    return min(found, key=lambda r: (r.shrunk.off_nominal_after, r.trial))  # type: ignore[union-attr]


def terminal_text(
    problem: Problem, results: Sequence[TrialResult], summary: Summary, out: Path
) -> str:
    lines = [f"falsify {', '.join(problem.targets)}: {summary.falsified}/{summary.trials} trials "
             f"falsified"]  # fmt: skip
    if summary.falsified:
        lines.append(
            f"  simulations to falsify: mean {summary.mean:.1f}, median {summary.median:.1f}"
        )
    for r in results:
        curve = ", ".join(f"{n}:{s:.4g}" for n, s in r.history[:: max(1, len(r.history) // 8)])
        status = f"falsified at {r.falsified_at}" if r.falsified else "not falsified"
        lines.append(f"  trial {r.trial}: {status} ({r.simulations} sims); margin vs sims {curve}")
    best = best_counterexample(results)
    if best is None:
        total = sum(r.simulations for r in results)
        lines.append(no_counterexample_text(total))
    else:
        s = best.shrunk
        assert s is not None
        o, m = s.original, s.shrunk
        lines.append(
            f"best counterexample: trial {best.trial}, run {o.run.index} "
            f"({', '.join(o.violated)} margin {_margins(o)}); shrunk: run {m.run.index} "
            f"({', '.join(m.violated)} margin {_margins(m)})"
        )
        lines.append(
            f"  off-nominal messages {s.off_nominal_before} -> {s.off_nominal_after}, events "
            f"{s.events_before} -> {s.events_after}, shrinking cost {s.simulations} simulations"
        )
        lines.append(f"  replay: python -m ncsverify replay {out} --run {m.run.index}")
    lines.append(VALIDITY)
    lines.append(f"results: {out}")
    return "\n".join(lines)


def _margins(e: Evaluation) -> str:
    return ", ".join(f"{e.row[f'{n}_margin']:.6g}" for n in e.violated)


def junit_text(
    problem: Problem, results: Sequence[TrialResult], summary: Summary, out: Path
) -> str:
    """One test case per target invariant: a failure when a trial falsified it."""
    root = ET.Element("testsuites")
    suite = ET.SubElement(
        root, "testsuite", name="ncsverify falsify", hostname=socket.gethostname()
    )
    failures = 0
    total = sum(r.simulations for r in results)
    for name in problem.targets:
        case = ET.SubElement(suite, "testcase", classname="ncsverify.falsify", name=name)
        hits = [r for r in results if r.shrunk is not None and name in r.shrunk.original.violated]
        if hits:
            failures += 1
            r = min(hits, key=lambda t: t.shrunk.off_nominal_after)  # type: ignore[union-attr]
            s = r.shrunk
            assert s is not None
            ET.SubElement(
                case, "failure", type="counterexample",
                message=f"{name} falsified in {len(hits)}/{summary.trials} trials; shrunk "
                f"counterexample: run {s.shrunk.run.index} of {out}",
            ).text = (
                f"{LABELS[name]}\nrun {s.original.run.index}: margin "
                f"{s.original.row[f'{name}_margin']:.6g} {_unit(name, s.original.run)}\nshrunk run "
                f"{s.shrunk.run.index} ({s.off_nominal_after} off-nominal messages, was "
                f"{s.off_nominal_before})\nreplay: python -m ncsverify replay {out} --run "
                f"{s.shrunk.run.index}\n{VALIDITY}"
            )  # fmt: skip
        else:
            ET.SubElement(case, "system-out").text = no_counterexample_text(total)
    suite.set("tests", str(len(problem.targets)))
    suite.set("failures", str(failures))
    suite.set("errors", "0")
    root.set("tests", str(len(problem.targets)))
    root.set("failures", str(failures))
    return ET.tostring(root, encoding="unicode", xml_declaration=True)


# ------------------------------------------------------------------------------- the HTML page
def step_margins(runs: Sequence[RunSpec], invariants: Mapping[str, Any], name: str) -> np.ndarray:
    """Per-step margins (R, K) of invariant ``name`` on ``runs`` (one compatible group)."""
    from ncsverify.runner import check_group, simulate_group

    trace, design, plants = simulate_group(list(runs))
    results, _ = check_group(trace, design, plants, list(runs), invariants)
    return np.asarray(results[name].step_margin)


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _plots(problem: Problem, trial: TrialResult) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ncsverify.runner import n_steps

    s = trial.shrunk
    assert s is not None
    pair = [("original", s.original), ("shrunk", s.shrunk)]
    name = s.shrunk.violated[0]
    out = []
    fig, axes = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
    for ax, channel, title in zip(axes, range(2), ("sensor → controller", "controller → "
                                                  "actuator"), strict=True):  # fmt: skip
        for label, ev in pair:
            n = n_steps(ev.run)
            d = problem.space.delays(ev.candidate, n)[channel]
            Ts = float(ev.run.simulation["Ts_s"])
            t = np.arange(n) * Ts
            finite = np.where(np.isfinite(d), d, np.nan) * 1e3
            ax.step(t, finite, where="post", label=label, lw=0.8)
            lost = ~np.isfinite(d)
            if lost.any():
                ax.plot(t[lost], np.full(lost.sum(), np.nanmax(finite) if np.isfinite(
                    finite).any() else 1.0), "x", label=f"{label}: lost")  # fmt: skip
        ax.set_ylabel("delay (ms)")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    out.append(("Delays before and after shrinking", _png(fig)))
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 3))
    for label, ev in pair:
        m = step_margins([ev.run], problem.invariants, name)[0]
        Ts = float(ev.run.simulation["Ts_s"])
        ax.plot(np.arange(m.size) * Ts, m, lw=0.8, label=label)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"{name} margin ({_unit(name, pair[0][1].run)})")
    ax.legend(fontsize=7)
    out.append((f"{name} per-step margin (< 0: violated): {LABELS[name]}", _png(fig)))
    plt.close(fig)
    return out


def render_page(
    spec: CampaignSpec,
    problem: Problem,
    results: Sequence[TrialResult],
    record: Mapping[str, Any],
    out: Path,
) -> str:
    """A self-contained HTML page (plots embedded as PNG data)."""
    esc = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>falsify {esc(spec.name)}</title>",
        "<style>body{font-family:sans-serif;max-width:60em;margin:2em auto}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}</style>",
        f"</head><body><h1>Falsification of {esc(spec.name)}: {esc(', '.join(problem.targets))}"
        "</h1>",
        f"<p>{esc(VALIDITY)}</p>",
        f"<p>{record['falsified']}/{record['trials']} trials falsified",
    ]
    if record["falsified"]:
        parts.append(
            f"; simulations to falsify: mean {record['mean_simulations_to_falsify']:.1f}, "
            f"median {record['median_simulations_to_falsify']:.1f}"
        )
    parts.append(". Settings: " + esc(json.dumps(record["settings"])) + "</p>")
    parts.append(
        "<table><tr><th>trial</th><th>simulations</th><th>falsified at</th><th>best score</th>"
        "<th>shrunk run</th><th>off-nominal before → after</th><th>shrinking sims</th></tr>"
    )
    for t in record["per_trial"]:
        sh = t.get("shrunk") or {}
        parts.append(
            f"<tr><td>{t['trial']}</td><td>{t['simulations']}</td>"
            f"<td>{t['simulations_to_falsify'] or '–'}</td><td>{t['best_score']}</td>"
            f"<td>{sh.get('run', '–')}</td>"
            f"<td>{sh.get('off_nominal_before', '–')} → {sh.get('off_nominal_after', '–')}</td>"
            f"<td>{sh.get('simulations', '–')}</td></tr>"
        )
    parts.append("</table>")
    best = best_counterexample(results)
    if best is None:
        total = sum(r.simulations for r in results)
        parts.append(f"<p><b>{esc(no_counterexample_text(total))}</b></p>")
    else:
        s = best.shrunk
        assert s is not None
        parts.append(
            f"<h2>Best counterexample (trial {best.trial})</h2><p>original run "
            f"{s.original.run.index}, shrunk run {s.shrunk.run.index}; replay: "
            f"<code>python -m ncsverify replay {esc(str(out))} --run {s.shrunk.run.index}"
            "</code></p>"
        )
        for title, png in _plots(problem, best):
            parts.append(f"<h3>{esc(title)}</h3><img alt='{esc(title)}' "
                         f"src='data:image/png;base64,{png}'>")  # fmt: skip
    parts.append("</body></html>")
    return "\n".join(parts)
