"""The page comparing two result sets (tonight against last night).

What changed per invariant, new failures first, with the newly failing runs when both sets come
from the same campaign (runs matched by index); read from the two folders' records only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from ncsverify.ci_report import InvariantSummary, replay_command
from ncsverify.report import figures as F
from ncsverify.report.data import (
    MAX_LISTED_RUNS,
    InvariantInfo,
    ResultsSet,
    fmt,
    load_results_set,
)
from ncsverify.report.page import environment, json_for_script, write_page
from ncsverify.results import INVARIANT_NAMES

__all__ = ["render_comparison"]

_CHANGE_ORDER = ("new failure", "worse", "still failing", "better", "fixed", "clean", "disabled")


def _change(old: InvariantSummary | None, new: InvariantSummary) -> str:
    if not new.enabled:
        return "disabled"
    nv = new.violations
    new_fails = new.decision == "fail"
    if old is None or not old.enabled or not old.checked:
        return "new failure" if nv or new_fails else "clean"
    ov = old.violations
    if (nv and not ov) or (new_fails and old.decision != "fail"):
        return "new failure"
    if ov and not nv and not new_fails:
        return "fixed"
    if not ov and not nv:
        return "clean"
    old_rate = ov / old.checked
    new_rate = nv / new.checked if new.checked else 1.0
    if new_rate > old_rate:
        return "worse"
    if new_rate < old_rate:
        return "better"
    return "still failing"


def _run_changes(old: ResultsSet, new: ResultsSet, name: str, replay_dir: str) -> dict[str, Any]:
    """Runs (matched by index: same campaign) whose verdict on ``name`` changed."""
    a = old.table[["run_index"]].assign(p_old=old.passed(name), m_old=old.margin(name))
    b = new.table[["run_index"]].assign(p_new=new.passed(name), m_new=new.margin(name))
    j = a.merge(b, on="run_index", how="inner")
    scale = new.info(name).scale
    newly = j[(j["p_old"] == 1) & (j["p_new"] == 0)].sort_values(["m_new", "run_index"])
    fixed = j[(j["p_old"] == 0) & (j["p_new"] == 1)].sort_values("run_index")

    def rows(sub: pd.DataFrame) -> list[dict[str, Any]]:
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
    replay_dir = str(new_dir)
    same = old.summary.campaign_hash == new.summary.campaign_hash
    rows: list[dict[str, Any]] = []
    for name in INVARIANT_NAMES:
        if name not in new.summary.invariants:
            continue
        s_new = new.summary.invariants[name]
        s_old = old.summary.invariants.get(name)
        info = new.info(name)
        change = _change(s_old, s_new)

        def side(s: InvariantSummary | None, info: InvariantInfo = info) -> dict[str, Any] | None:
            if s is None:
                return None
            w = s.worst
            return {"checked": s.checked, "violations": s.violations, "upper": s.upper,
                    "decision": s.decision, "enabled": s.enabled,
                    "worst": "n/a" if w is None else fmt(w.margin * info.scale)}  # fmt: skip

        runs = _run_changes(old, new, name, replay_dir) if same else None
        rows.append(
            {
                "name": name, "label": info.label, "unit": info.unit, "change": change,
                "old": side(s_old), "new": side(s_new), "runs": runs,
                "sentence": _change_sentence(name, change, s_old, s_new),
            }
        )  # fmt: skip
    rows.sort(key=lambda r: (_CHANGE_ORDER.index(r["change"]), r["name"]))
    names = [n for n in INVARIANT_NAMES
             if n in new.summary.invariants and new.summary.invariants[n].enabled]  # fmt: skip
    fig = F.embed(
        F.plot_margin_comparison(old.series(names), new.series(names),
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
        "old": {"verdict": old.summary.verdict, "campaign_hash": old.summary.campaign_hash},
        "new": {"verdict": new.summary.verdict, "campaign_hash": new.summary.campaign_hash},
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
        "data_json": json_for_script(data),
        "version": (new.manifest.get("versions") or {}).get("ncsverify"),
    }  # fmt: skip
    html = environment().get_template("compare.html.j2").render(**context)
    return write_page(out_path, html)


def _change_sentence(
    name: str, change: str, old: InvariantSummary | None, new: InvariantSummary
) -> str:
    def frac(s: InvariantSummary | None) -> str:
        return "not checked" if s is None or not s.checked else (
            f"{s.violations} of {s.checked} runs violated it")  # fmt: skip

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
