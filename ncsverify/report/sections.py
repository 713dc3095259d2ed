"""The campaign report's sections, each a plain mapping for its template block.

Every builder reads a :class:`ncsverify.report.data.ResultsSet` (and the kept traces) and
returns what its part of ``report.html.j2`` shows; none simulates, builds a design or re-validates
the campaign. Figures are :func:`ncsverify.report.figures.embed` results.
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.campaign.designs import DESIGNS
from ncsverify.ci_report import InvariantSummary, replay_command, worst_runs
from ncsverify.plant.base import Signals
from ncsverify.plant.registry import PLANTS
from ncsverify.registry import Registry
from ncsverify.report import figures as F
from ncsverify.report.data import (
    CHANNELS,
    MAX_LISTED_RUNS,
    InvariantInfo,
    ResultsSet,
    compact,
    fmt,
    invariant_info,
)
from ncsverify.results import INVARIANT_NAMES, SOLVER_WORK_COLUMNS, invariant_columns
from ncsverify.sim.controller_node import CONTROLLERS
from ncsverify.stats import GateRule, evidence_path, judged_violations

Frames = Mapping[int, pd.DataFrame]


def sentence(name: str, s: InvariantSummary, signals: Signals | None = None) -> str:
    """The plain-language reading of one invariant's evidence (margins in the units of the
    plant whose names and units are ``signals``)."""
    info = invariant_info(name, signals)
    if not s.enabled:
        return f"{name} is disabled in this campaign: nothing is claimed about it."
    conf = f"{s.confidence:.0%}"
    target = "0 (hard)" if s.target_p == 0 else fmt(s.target_p, 3)
    each = "each bound " if s.sided == "one-sided" else ""
    bounds = f"between {fmt(s.lower, 3)} and {fmt(s.upper, 3)} ({each}at {conf} confidence)"
    decision = s.decision
    if decision == "not-applicable":
        return f"{name} cannot apply to this campaign's controller: it does not gate the verdict."
    k, n = s.violations, s.checked
    if n == 0:
        text = f"No run was checked for {name}, so there is no evidence that {info.meaning}."
    elif k == 0:
        text = (
            f"On all {n} checked runs {info.meaning}. The probability that a run violates "
            f"{name} is {bounds}; target {target}."
        )
    else:
        worst = s.first_violating
        where = ""
        if worst is not None:
            at = "" if worst.t_worst_s is None else f" at t = {fmt(worst.t_worst_s, 4)} s"
            where = (f" (worst margin {fmt(worst.margin * info.scale)} {info.unit} in run "
                     f"{worst.run}{at})")  # fmt: skip
        text = (
            f"{k} of {n} checked runs violate {name}: it does not always hold that {info.meaning}"
            f"{where}. The violation probability is {bounds}; target {target}."
        )
    if s.hard and k:
        text += " It is declared hard, so one violation is a counterexample."
    if s.role == "assumption":
        text += (" It is an assumption of the method: the guarantees are judged on the runs "
                 "where it held.")
    elif s.excluded:
        text += (
            f" {s.excluded} runs are excluded from it because an assumption "
            f"({', '.join(s.depends_on)}) failed there; {s.violations_excluded} of them "
            "violate it, which says nothing about the method."
        )
    elif k and s.depends_on:
        text += " These violations are inside its assumptions: " + (
            "a finding about the method or a bug." if s.role == "guarantee"
            else "a performance requirement the method does not claim, not met."
        )  # fmt: skip
    more = s.more_runs_needed
    text += {
        "pass": " The gate passes.",
        "fail": " The gate fails.",
        "inconclusive": " The evidence does not decide the gate: INCONCLUSIVE"
        + (f"; {more} more clean runs would decide it." if more > 0 else "."),
        "errored": " Runs that raised an error could change the decision, so it is undecided.",
        "not-gated": " It does not gate the verdict.",
    }.get(decision, "")
    return text


def order_key(s: InvariantSummary) -> int:
    """Failed gates first, then undecided ones, then any invariant a run violated, then the
    undecided, passing, ungated, inapplicable and disabled ones."""
    decision = s.decision
    if decision in ("fail", "errored"):
        return 0 if decision == "fail" else 1
    if s.violations:
        return 2
    return 3 + ("inconclusive", "pass", "not-gated", "not-applicable", "disabled").index(decision)


def ordered(rs: ResultsSet) -> list[str]:
    """The summary's invariants in :func:`order_key` order."""
    invs = rs.summary.invariants
    return sorted(invs, key=lambda n: (order_key(invs[n]), n))


def tolerance_text(rs: ResultsSet, name: str, info: InvariantInfo) -> str:
    """The tolerance a margin is judged against (violated below −tolerance), in its unit."""
    return f"{fmt(rs.tolerance(name) * info.scale, 3)} {info.unit}"


def verdict_rows(rs: ResultsSet) -> list[dict[str, Any]]:
    rows = []
    for name in ordered(rs):
        s = rs.invariant(name)
        info = rs.info(name)
        worst = s.worst
        status = (
            "violations" if s.decision in ("not-gated", "pass") and s.violations > 0
            else s.decision
        )  # fmt: skip
        rows.append(
            {
                "name": name, "label": info.label, "unit": info.unit, "status": status,
                "gated": s.gated, "s": s,
                "worst_margin": None if worst is None else worst.margin,
                "worst_margin_text": "n/a" if worst is None else fmt(worst.margin * info.scale),
                "worst_run": None if worst is None else worst.run,
                "tolerance_text": tolerance_text(rs, name, info),
                "sentence": sentence(name, s, rs.signals),
            }
        )  # fmt: skip
    return rows


def failures(rs: ResultsSet, replay_dir: str) -> list[dict[str, Any]]:
    """Violating runs per invariant (gate failures first), each with its replay command."""
    out = []
    for name in ordered(rs):
        s = rs.invariant(name)
        if not s.enabled or not s.violations:
            continue
        info = rs.info(name)
        runs = [
            {
                "run": w.run, "margin": w.margin,
                "margin_text": fmt(w.margin * info.scale), "t_worst_s": w.t_worst_s,
                "replay": replay_command(replay_dir, w.run),
            }
            # The same selection as the summary's (ci_report.worst_runs), just more of them.
            for w in worst_runs(rs.table, name, MAX_LISTED_RUNS, violating_only=True)
        ]  # fmt: skip
        out.append(
            {
                "name": name, "label": info.label, "unit": info.unit,
                "tolerance_text": tolerance_text(rs, name, info),
                "gate_fail": s.decision == "fail", "violations": s.violations,
                "checked": s.checked, "runs": runs,
            }
        )  # fmt: skip
    return out


def errors(rs: ResultsSet, replay_dir: str) -> list[dict[str, Any]]:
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


def range_text(values: np.ndarray, scale: float = 1.0, unit: str = "") -> str:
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


def parameter_unit(path: str, rs: ResultsSet) -> str:
    if rs.campaign is not None:
        for p, dist in rs.campaign.dimensions:
            if p == path and dist.get("dist") == "uniform-relative":
                return "relative change"
    leaf = path.rsplit(".", 1)[-1].lower()
    for suffix, unit in _SUFFIX_UNITS:
        if leaf.endswith(suffix):
            return unit
    return "as sampled"


def sampled_columns(rs: ResultsSet) -> list[str]:
    """The table's columns of sampled inputs (the recorded dimensions, or every column that is
    neither bookkeeping nor an invariant's when the campaign is not recorded)."""
    if rs.campaign is not None:
        return [p for p, _ in rs.campaign.dimensions if p in rs.table.columns]
    fixed = {"run_index", "seed_entropy", "seed_spawn_key", "outcome", "error",
             "run_spec_json", *SOLVER_WORK_COLUMNS}  # fmt: skip
    inv = {c for n in (*INVARIANT_NAMES, *rs.invariant_names) for c in invariant_columns(n)}
    return [c for c in rs.table.columns if c not in fixed and c not in inv]


def is_text(series: pd.Series) -> bool:
    return series.dtype == object or pd.api.types.is_string_dtype(series.dtype)


def _observed(series: pd.Series) -> str:
    if is_text(series):
        counts = series.astype(str).value_counts(sort=False)
        return ", ".join(f"{k}: {v} runs" for k, v in sorted(counts.items()))
    return range_text(series.to_numpy(dtype=float))


def sampled(rs: ResultsSet, declared: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """What was sampled: the recorded campaign's sections, the delay processes with their
    declared and design τmax, the realised references and controllers, the invariant options."""
    m = rs.manifest
    runs = f"{rs.summary.runs_planned} / {rs.summary.runs_done}"
    overview = [("runs (planned / done)", runs), ("seed", str(rs.summary.seed))]
    channels, reference, dims = [], None, []
    design = rs.design_tau()
    rec = rs.campaign
    if rec is not None:
        plant = rec.section("plant")
        stats = rec.section("statistics")
        overview += [
            ("sampling design", kind_label(DESIGNS, str(rec.section("design").get("kind")))),
            ("plant", kind_label(PLANTS, str(plant.get("kind")))
             + (f", gear {plant['gear']}" if plant.get("gear") else "")),
            ("controller kind", ", ".join(kind_label(CONTROLLERS, k)
                                          for k in sorted(set(_controller_kinds(rs).tolist())))),
            ("controller", compact(rec.section("controller"))),
            ("simulation", compact(rec.section("simulation"))),
            ("statistics", f"{float(stats.get('confidence', math.nan)):.0%} confidence, "
                           f"{stats.get('sided')}"),
        ]  # fmt: skip
        network = rec.section("network")
        for ch in CHANNELS:
            channels.append(
                {
                    "channel": ch, "process": compact(network.get(ch)),
                    "declared": range_text(declared[ch], 1e3, "ms"),
                    "design": fmt(design[ch] * 1e3) + " ms",
                }
            )  # fmt: skip
        reference = compact(rec.section("reference"))
        for path, dist in rec.dimensions:
            col = rs.table[path] if path in rs.table.columns else None
            dims.append(
                {
                    "path": path, "distribution": compact(dist),
                    "unit": parameter_unit(path, rs),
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
                    "declared": range_text(declared[ch], 1e3, "ms"),
                    "design": fmt(design[ch] * 1e3) + " ms",
                }
            )  # fmt: skip
        for path in sampled_columns(rs):
            dims.append({"path": path, "distribution": "(campaign not recorded)",
                         "unit": parameter_unit(path, rs),
                         "observed": _observed(rs.table[path])})  # fmt: skip
    refs = sorted({compact(r.get("reference")) for r in rs.run_specs})
    controller = sorted({compact(r.get("controller")) for r in rs.run_specs})
    options = []
    for name in INVARIANT_NAMES:
        stored = (m.get("invariants") or {}).get(name)
        if stored is None:
            continue
        # The effective options (tolerance, windows): the campaign's over the defaults.
        extra = {k: v for k, v in {**stored, **rs.options(name)}.items()
                 if k not in ("enabled", "gate", "target_p") and v is not None}  # fmt: skip
        options.append({"name": name, "enabled": stored.get("enabled"), "gate": stored.get("gate"),
                        "target_p": stored.get("target_p"),
                        "options": compact(extra) if extra else "defaults"})  # fmt: skip
    return {
        "overview": overview, "channels": channels, "reference": reference,
        "realised_references": refs[:MAX_LISTED_RUNS], "n_references": len(refs),
        "controllers": controller, "dimensions": dims, "invariant_options": options,
    }  # fmt: skip


def delay_section(
    rs: ResultsSet, frames: Frames, declared: Mapping[str, np.ndarray],
    design: Mapping[str, float],
) -> dict[str, Any]:  # fmt: skip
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
                "declared_ms": range_text(np.array(decl), 1e3, "ms") if decl else "unknown",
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
    return {"figure": fig, "notes": notes, "i9": rs.summary.invariants.get("I9")}


def lambda_section(rs: ResultsSet, frames: Frames) -> dict[str, Any]:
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


def latency_section(rs: ResultsSet) -> dict[str, Any]:
    """The latency pass (``latency.json`` in the summary): wall time, apart from the evidence."""
    lat = rs.summary.latency or {}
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


def decision_section(rs: ResultsSet) -> dict[str, Any]:
    """Each gate's bounds (or sequential statistic) against the number of checked runs, on the
    runs the gate is judged on (inside its assumptions)."""
    summary = rs.summary
    proc = summary.procedure
    paths = []
    for name, s in summary.invariants.items():
        if not s.gated:
            continue
        violated = judged_violations(rs.table, name, s.depends_on)
        if not len(violated):
            continue
        rule = GateRule(
            target_p=s.target_p, hard=s.hard, confidence=s.confidence, sided=s.sided,
            stopping=summary.stopping,
            beta=0.05 if proc.beta is None else proc.beta,
            indifference=4.0 if proc.indifference is None else proc.indifference,
        )  # fmt: skip
        paths.append(F.DecisionPath(name=name, target_p=s.target_p,
                                    **evidence_path(violated, rule)))  # fmt: skip
    if not paths:
        return {"figure": None}
    fig = F.embed(
        F.plot_decision_paths(paths, title="Evidence against the number of checked runs"),
        key="decision", title="Evidence against the run count",
        alt="Per gated invariant, the confidence bounds on the violation probability (or the "
        "sequential test's log likelihood ratio) against the number of checked runs, with the "
        "decision thresholds.",
        caption=proc.text + ".",
    )  # fmt: skip
    return {"figure": fig}


def parameter_section(rs: ResultsSet, names: Sequence[str]) -> dict[str, Any]:
    """Per sampled input: a binned figure of every margin."""
    df = rs.table
    series = rs.series(names)
    figures = []
    for path in sampled_columns(rs):
        col = df[path]
        text = is_text(col)
        unit = "choice" if text else parameter_unit(path, rs)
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


def baseline_section(rs: ResultsSet, names: Sequence[str]) -> dict[str, Any]:
    kinds = _controller_kinds(rs)
    unique = sorted(set(kinds.tolist()))
    if len(unique) < 2:
        return {"present": False, "kinds": unique}
    rows = []
    for name in names:
        p = rs.passed(name)
        info = rs.info(name)
        m = rs.margin(name) * info.scale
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


def kind_label(registry: Registry[Any], name: str) -> str:
    """``label (name)`` of a registered kind, as the report names it (the name alone if the
    kind is no longer registered)."""
    label = registry.label(name)
    return name if label == name else f"{label} ({name})"


def _controller_figure(
    rs: ResultsSet, kinds: Sequence[str], rows: Sequence[Mapping[str, Any]]
) -> F.EmbeddedFigure:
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


def provenance(rs: ResultsSet) -> dict[str, Any]:
    m = rs.manifest
    cmd = m.get("command_line") or []
    git = m.get("git") or {}
    machine = m.get("machine") or {}
    return {
        "versions": sorted((m.get("versions") or {}).items()),
        "python": m.get("python"), "platform": m.get("platform"),
        "commit": git.get("commit"), "dirty": git.get("dirty"),
        "started": m.get("started_utc"), "finished": m.get("finished_utc"),
        "host": machine.get("host"), "cpu": machine.get("cpu"), "cores": machine.get("cores"),
        "campaign_hash": m.get("campaign_hash"), "summary_hash": rs.summary.campaign_hash,
        "seed": m.get("seed"), "command": shlex.join(cmd) if cmd else None,
        "timings": sorted((m.get("timings_s") or {}).items()),
        "execution": [(k, m[k]) for k in ("n_jobs", "backend", "chunk_runs", "resumed_runs")
                      if k in m],
        "campaign_text": m.get("campaign_text") or "",
        "results_dir": str(rs.results_dir),
    }  # fmt: skip


#: At most this many distinct controller designs get a CLF certificate table.
MAX_CERTIFIED_DESIGNS = 4


def clf_certificates(rs: ResultsSet) -> list[dict[str, Any]] | None:
    """Per controller design of the campaign, ``ρ_V`` of its ``P`` on every PWA piece in closed
    loop with the design's ``K`` (docs/method.md §6.1), as recorded at campaign time: below 1 the
    piece is certified. Designs that could not be built are left out (their runs are error
    rows). None when the results folder holds no record (written before it was recorded)."""
    if rs.design is None:
        return None
    designs = rs.design.get("designs") or []
    out: list[dict[str, Any]] = []
    for d in designs[:MAX_CERTIFIED_DESIGNS]:
        if "error" in d:
            continue
        info = json.loads(d["key"])
        rho = np.array([p["rho_v"] for p in d["pieces"]], dtype=float)
        out.append({
            "plant": info["plant"]["kind"] + (f", gear {info['plant']['gear']}"
                                              if info["plant"].get("gear") else ""),
            "controller": info["controller"].get("kind", "mpc"),
            "design_reference": info["design_reference"],
            "n_runs": len(d["runs"]), "runs": frozenset(int(r) for r in d["runs"]),
            "rows": [
                {"index": p["index"], "name": p["name"], "rho": float(p["rho_v"]),
                 "certified": p["rho_v"] < 1, "design": p["index"] == d["design_piece"]}
                for p in d["pieces"]
            ],
            "n_certified": int((rho < 1).sum()),
        })  # fmt: skip
    if len(designs) > MAX_CERTIFIED_DESIGNS:
        out.append({"more": len(designs) - MAX_CERTIFIED_DESIGNS})
    return out
