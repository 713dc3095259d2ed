"""The report's "what drives failures" section: ranked charts of ``ncsverify.sensitivity``.

:func:`sensitivity_section` returns the context of ``templates/_sensitivity.html.j2``: per
analysed invariant one figure (:func:`plot_rsa`: the two splits side by side, horizontal bars
sorted by distance, bootstrap whiskers, each factor's noise level as a tick) with the numbers in
a table, and a sentence in place of a figure when too few runs say anything; for a Saltelli
design also the Sobol' indices (:func:`plot_sobol`).

Invariants analysed: the gated ones and the assumptions (their failures explain the others').
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.campaign.designs import DESIGNS
from ncsverify.invariants import ROLES
from ncsverify.report import figures as F
from ncsverify.runner.records import DELAY_FEATURES, DELAY_FEATURES_FILE, NEAR_TAU_MAX
from ncsverify.sensitivity import (
    CONFIDENCE,
    MIN_GROUP,
    MIN_RUNS,
    RESAMPLES,
    WORST_SHARE,
    RsaAnalysis,
    SampledDesign,
    SobolAnalysis,
    sensitivity,
    sobol_indices,
)

#: Bars shown per panel: every factor above its noise level, and at least this many.
MIN_SHOWN = 6
_CHANNEL = {"sensor_to_controller": "sc", "controller_to_actuator": "ca"}
_OPTION = re.compile(r"^network\.(\w+?)\.options\[(\d+)\]\.(.+)$")


def short_label(key: str, label: str) -> str:
    """A compact axis label for a factor key (``plant.parameters.k_s`` -> ``k_s``)."""
    if key.startswith("plant.parameters."):
        return key.removeprefix("plant.parameters.")
    m = _OPTION.match(key)
    if m and m.group(1) in _CHANNEL:
        return f"{_CHANNEL[m.group(1)]} option {m.group(2)}: {m.group(3)}"
    if key.startswith("network."):
        channel, _, param = key.removeprefix("network.").partition(".")
        if channel in _CHANNEL:
            return f"{_CHANNEL[channel]} {param}" if param else f"{_CHANNEL[channel]} delay process"
    if key.startswith("simulation."):
        return key.removeprefix("simulation.")
    return label


def _shown(analysis: RsaAnalysis) -> list:
    effects = list(analysis.effects)
    above = sum(e.above_noise for e in effects)
    return effects[: max(above, MIN_SHOWN)]


def _panel(ax, analysis: RsaAnalysis) -> None:
    effects = _shown(analysis)
    y = np.arange(len(effects))[::-1]
    d = np.array([e.distance for e in effects])
    lo = np.array([e.low for e in effects])
    hi = np.array([e.high for e in effects])
    colors = [F._FAIL if e.above_noise else "#b0b0b0" for e in effects]
    ax.barh(y, d, color=colors, height=0.62, zorder=2)
    ax.errorbar(d, y, xerr=[np.maximum(d - lo, 0), np.maximum(hi - d, 0)], fmt="none",
                ecolor="#222222", elinewidth=0.9, capsize=2.5, zorder=3)  # fmt: skip
    ax.scatter([e.noise for e in effects], y, marker="|", s=120, color="#111111", zorder=4)
    ax.set_yticks(y, [short_label(e.key, e.label) for e in effects])
    ax.set_xlim(0, 1)
    hidden = len(analysis.effects) - len(effects)
    more = f" ({hidden} more below their noise level)" if hidden else ""
    ax.set_xlabel(f"distance between the groups{more}")
    ax.grid(axis="y", visible=False)


def _title(a: RsaAnalysis) -> str:
    if a.split == "pass/fail":
        return f"{a.invariant}: {a.n_group} violating vs {a.n - a.n_group} holding runs"
    return f"{a.invariant}: {a.n_group} smallest margins vs the other {a.n - a.n_group}"


_WIDTH_IN = 10.0
_CHAR_IN = 0.062  # average glyph width at the report's 8.5 pt tick labels


@F._styled  # the report's rcParams, which apply at creation
def plot_rsa(analyses: Sequence[RsaAnalysis], *, title: str) -> Any:
    """One invariant's two splits side by side (a split without a ranking says why in its
    place), each panel wide enough for its own factor labels."""
    rows = max(len(_shown(a)) for a in analyses if a.effects)
    height = 1.25 + 0.22 * rows
    fig = F.new_figure(_WIDTH_IN, height)
    half = _WIDTH_IN / 2
    bottom, top = 0.5 / height, 1 - 0.7 / height
    for i, a in enumerate(analyses):
        labels = [short_label(e.key, e.label) for e in _shown(a)] or [""]
        left_in = i * half + 0.15 + _CHAR_IN * max(len(t) for t in labels)
        ax = fig.add_axes((left_in / _WIDTH_IN, bottom,
                           ((i + 1) * half - 0.25) / _WIDTH_IN - left_in / _WIDTH_IN,
                           top - bottom))  # fmt: skip
        heading = _title(a) if a.effects else f"{a.invariant} {a.split}: no ranking"
        fig.text((i * half + 0.1) / _WIDTH_IN, top + 0.12 / height, heading, fontsize=8.5,
                 ha="left", va="bottom")  # fmt: skip
        if a.effects:
            _panel(ax, a)
        else:
            ax.set_axis_off()
            ax.text(0.0, 0.9, f"{_short_reason(a)}: see the text", fontsize=7.5,
                    color=F._REF, transform=ax.transAxes, wrap=True)  # fmt: skip
    fig.suptitle(title, x=0.01, ha="left", fontsize=9)
    return fig


def _short_reason(a: RsaAnalysis) -> str:
    if a.split == "pass/fail":
        return f"{a.n_group} of {a.n} runs violate it"
    return f"{a.n_group} of {a.n} runs in the smallest-margin group"


@F._styled
def plot_sobol(analysis: SobolAnalysis, *, title: str) -> Any:
    """First-order and total Sobol' indices per factor, sorted by the total index."""
    order = np.argsort(-np.asarray(analysis.st), kind="stable")
    names = [short_label(analysis.factors[i], analysis.factors[i]) for i in order]
    s1 = np.asarray(analysis.s1)[order]
    st = np.asarray(analysis.st)[order]
    c1 = np.asarray(analysis.s1_conf)[order]
    ct = np.asarray(analysis.st_conf)[order]
    y = np.arange(len(order))[::-1]
    height = 1.1 + 0.32 * len(order)
    fig = F.new_figure(_WIDTH_IN, height)
    left = (0.2 + _CHAR_IN * max(len(t) for t in names)) / _WIDTH_IN
    ax = fig.add_axes((left, 0.55 / height, 0.7 - left, 1 - 1.0 / height))
    ax.barh(y + 0.18, st, height=0.34, color=F._FAIL, label="total (ST)", zorder=2)
    ax.barh(y - 0.18, s1, height=0.34, color=F._PASS, label="first order (S1)", zorder=2)
    ax.errorbar(st, y + 0.18, xerr=ct, fmt="none", ecolor="#222222", capsize=2.5, zorder=3)
    ax.errorbar(s1, y - 0.18, xerr=c1, fmt="none", ecolor="#222222", capsize=2.5, zorder=3)
    ax.set_yticks(y, names)
    ax.axvline(0, color=F._REF, lw=0.8)
    ax.set_xlabel(f"Sobol' index (share of the variance of the {analysis.target})")
    fig.suptitle(title, x=0.01, ha="left", fontsize=9)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax.grid(axis="y", visible=False)
    return fig


def _rows(a: RsaAnalysis) -> list[dict[str, str]]:
    return [
        {"factor": short_label(e.key, e.label), "key": e.key, "distance": f"{e.distance:.2f}",
         "interval": f"{e.low:.2f}–{e.high:.2f}", "noise": f"{e.noise:.2f}",
         "above": "yes" if e.above_noise else "no"}
        for e in a.effects
    ]  # fmt: skip


def analysed_invariants(summary: Any, enabled: Sequence[str]) -> list[str]:
    """The gated invariants and the assumptions, in the page's order."""
    inv = summary.invariants
    return [n for n in enabled
            if (n in inv and inv[n].gated) or ROLES.get(n) == "assumption"]  # fmt: skip


def sensitivity_section(rs: Any, enabled: Sequence[str]) -> dict[str, Any]:
    """The context of ``_sensitivity.html.j2`` for the results set ``rs`` (a
    ``ncsverify.report.render.ResultsSet``) and its enabled invariants."""
    names = analysed_invariants(rs.summary, enabled)
    rec = rs.campaign  # the campaign as recorded at campaign time (None: not recorded)
    dims = [p for p, _ in rec.dimensions] if rec is not None else []
    seed = int(rec.config["seed"]) if rec is not None else 0
    kind = str(rec.section("design").get("kind") or DESIGNS.default) if rec is not None else ""
    design = None
    if rec is not None and kind in DESIGNS and DESIGNS[kind].variance_based:
        design = SampledDesign(kind=kind, paths=tuple(dims), runs=int(rec.config["runs"]),
                               seed=seed)  # fmt: skip
    path = rs.results_dir / DELAY_FEATURES_FILE
    features = pd.read_parquet(path) if path.is_file() else None
    factors, results = sensitivity(rs.table, dims, names, seed=seed, features=features)
    blocks, few = [], []
    for name, (pf, mg) in zip(names, results, strict=True):
        reasons = [f"{a.split}: {a.reason}" for a in (pf, mg) if a.reason]
        fig = None
        if pf.effects or mg.effects:
            fig = F.embed(
                plot_rsa((pf, mg), title=f"What drives {name}"), key=f"sensitivity-{name}",
                title=f"What drives {name}",
                alt=f"Per factor, the distance between its distribution in two groups of "
                f"{name}'s checked runs, sorted, with bootstrap intervals and noise levels.",
                caption=f"n = {pf.n} checked runs. Bars: distance (red: above the factor's "
                f"noise level, the black tick; grey: not); whiskers: {CONFIDENCE:.0%} "
                f"bootstrap interval ({RESAMPLES} resamples of each group).",
            )  # fmt: skip
        elif pf.n < MIN_RUNS:
            few.append(name)
            continue
        blocks.append({"name": name, "figure": fig, "reasons": reasons,
                       "tables": [{"title": _title(a), "rows": _rows(a)}
                                  for a in (pf, mg) if a.effects]})  # fmt: skip
    sobol = []
    if design is not None:
        for s in sobol_indices(design, rs.table, names):
            label = f"{s.invariant}: Sobol' indices of the {s.target}"
            fig = None
            if s.reason is None:
                fig = F.embed(
                    plot_sobol(s, title=label), key=f"sobol-{s.invariant}-{s.target}",
                    title=label,
                    alt=f"First-order and total Sobol' indices of {s.invariant}'s {s.target} "
                    "per sampled input, with intervals.",
                    caption=f"Saltelli design, N = {s.n_base} base points ({design.runs} runs). "
                    f"Whiskers: ±{CONFIDENCE:.0%} bootstrap interval half-width "
                    f"({s.resamples} resamples, SALib).",
                )  # fmt: skip
            sobol.append({"label": label, "figure": fig, "reason": s.reason})
    n_checked = len(rs.table)
    return {
        "names": names, "blocks": blocks, "few": few, "sobol_figures": sobol,
        "variance_based": design is not None,
        "n": n_checked, "min_runs": MIN_RUNS, "min_group": MIN_GROUP,
        "n_factors": len(factors.keys), "n_dims": len(dims), "near": f"{NEAR_TAU_MAX:g}",
        "features": list(DELAY_FEATURES.values()), "delay_problem": factors.problem,
        "confidence": f"{CONFIDENCE:.0%}", "resamples": RESAMPLES, "worst": f"{WORST_SHARE:.0%}",
    }  # fmt: skip
