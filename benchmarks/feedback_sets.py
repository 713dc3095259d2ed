"""The paper's feedback box (11) against the one sound across switches, on the paper's scenarios.

Usage::

    python -m benchmarks.feedback_sets paper-acceleration [--runs 1000] [--chunk 250]

simulates the first ``--runs`` runs of ``campaigns/<name>.toml`` and ``campaigns/<name>-pwa.toml``
(the same runs: same seeds and delays, ``controller.feedback_set`` "paper" and "pwa",
docs/method.md §5.1) through the runner's own group simulation and invariant check, and prints
per set: runs violating I4 and I6, infeasible steps and fallbacks (docs/method.md §6.4), time
to 29 km/h (from the last reference change), peak axle wrap, λ* at the end, and, for the pwa
runs, how much wider than (11) their box is (the (11) box recomputed on the same trace). The
figures go to ``benchmarks/results/feedback_sets_<name>.json``; docs/method.md §5.1 and the
README quote them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from ncsverify.campaign import expand, load_campaign
from ncsverify.control.problem2 import Fallback, Status
from ncsverify.disturbance_pwa import FEEDBACK_SETS
from ncsverify.runner import invariant_options
from ncsverify.runner.batch import check_group, simulate_group
from ncsverify.sim.verification import add_verification

ROOT = Path(__file__).resolve().parents[1]
TARGET_KMH = 29.0


def _figures(trace, design, plant) -> dict[str, np.ndarray]:
    """Per run: time to 29 km/h after the last reference change, peak |axle wrap|, final λ*,
    infeasible steps, fallbacks."""
    R = trace.u.shape[0]
    ref = trace.reference
    last_change = np.array([np.flatnonzero(np.diff(r) != 0)[-1] + 1 if np.any(np.diff(r))
                            else 0 for r in ref])  # fmt: skip
    speed = np.stack([plant.output(trace.X[r, 1:]) for r in range(R)])  # state at t_{k+1}
    t_reach = np.full(R, np.nan)
    for r in range(R):
        hit = np.flatnonzero(speed[r, last_change[r]:] >= TARGET_KMH)
        if hit.size:
            t_reach[r] = (hit[0] + 1) * design.Ts_s
    wrap = np.stack([np.abs(plant.axle_wrap(trace.X[r])) for r in range(R)]).max(axis=1)
    return {
        "t_to_29_s": t_reach,
        "peak_axle_wrap_rad_s": wrap,
        "lambda_end": trace.lam[:, -1],
        "infeasible_steps": (trace.status != Status.OPTIMAL).sum(axis=1).astype(float),
        "fallbacks": (trace.fallback != Fallback.NONE).sum(axis=1).astype(float),
    }


def _widths(trace, design) -> dict[str, float]:
    """How much wider the pwa box is than (11) on the same trace (the I4 boxes)."""
    wide = trace.wx_hi - trace.wx_lo
    paper = dataclasses.replace(design, feedback_set="paper", switching=None)
    copy = dataclasses.replace(trace)
    add_verification(copy, paper)
    narrow = copy.wx_hi - copy.wx_lo
    differs = np.any(wide != narrow, axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(narrow > 0, wide / narrow, np.nan)
    out = {"share_of_steps_widened": float(differs.mean())}
    for q in range(wide.shape[2]):
        r = ratio[..., q][differs]
        r = r[np.isfinite(r)]
        out[f"x{q + 1}_median_ratio_where_widened"] = float(np.median(r)) if r.size else 1.0
        out[f"x{q + 1}_max_ratio"] = float(r.max()) if r.size else 1.0
        out[f"x{q + 1}_mean_ratio_all_steps"] = float(np.nanmean(ratio[..., q]))
    return out


def measure(name: str, runs: int, chunk: int, sets: tuple[str, ...] = ("paper", "pwa")) -> dict:
    out = {}
    for feedback in sets:
        campaign = name if feedback == "paper" else f"{name}-pwa"
        spec = load_campaign(ROOT / "campaigns" / f"{campaign}.toml")
        options = invariant_options(spec)
        start = time.perf_counter()
        per_run: dict[str, list[np.ndarray]] = {}
        widths = []
        for first in range(0, runs, chunk):
            group = expand(spec, range(first, min(runs, first + chunk)))
            trace, design, plants = simulate_group(group)
            assert design.feedback_set == feedback
            results, _ = check_group(trace, design, plants, group, options)
            figures = _figures(trace, design, plants[0])
            for inv in ("I4", "I6", "I8"):
                figures[f"{inv}_violated"] = (~results[inv].passed).astype(float)
            for key, value in figures.items():
                per_run.setdefault(key, []).append(value)
            if feedback == "pwa":
                widths.append((len(group), _widths(trace, design)))
        values = {k: np.concatenate(v) for k, v in per_run.items()}
        summary = {
            "runs": runs,
            "wall_s": time.perf_counter() - start,
            "I4_violations": int(values["I4_violated"].sum()),
            "I6_violations": int(values["I6_violated"].sum()),
            "I8_violations": int(values["I8_violated"].sum()),
            "runs_with_infeasible_steps": int((values["infeasible_steps"] > 0).sum()),
            "infeasible_steps_total": int(values["infeasible_steps"].sum()),
            "fallbacks_total": int(values["fallbacks"].sum()),
            "runs_reaching_29": int(np.isfinite(values["t_to_29_s"]).sum()),
        }
        for key in ("t_to_29_s", "peak_axle_wrap_rad_s", "lambda_end"):
            v = values[key][np.isfinite(values[key])]
            summary[key] = {"median": float(np.median(v)), "p5": float(np.percentile(v, 5)),
                            "p95": float(np.percentile(v, 95)), "max": float(v.max()),
                            "min": float(v.min())} if v.size else None  # fmt: skip
        if widths:
            total = sum(n for n, _ in widths)
            summary["width"] = {k: sum(n * w[k] for n, w in widths) / total
                                for k in widths[0][1]}  # fmt: skip
        out[feedback] = summary
        print(campaign, json.dumps(summary, indent=1), flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("campaign", help="paper-acceleration or paper-tip-in-out")
    parser.add_argument("--runs", type=int, default=1000)
    parser.add_argument("--chunk", type=int, default=250)
    parser.add_argument("--sets", nargs="+", default=["paper", "pwa"], choices=list(FEEDBACK_SETS))
    args = parser.parse_args()
    result = measure(args.campaign, args.runs, args.chunk, tuple(args.sets))
    tag = "" if len(args.sets) == 2 else "_" + "_".join(args.sets)
    path = ROOT / "benchmarks" / "results" / f"feedback_sets_{args.campaign}_{args.runs}{tag}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
