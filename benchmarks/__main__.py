"""Run every benchmark and print each figure, its recorded baseline, the ratio and the target.

Usage::

    python -m benchmarks                 # everything (the campaign figures take several minutes)
    python -m benchmarks --quick         # a subset: solver, engine, small campaigns (~2 min)
    python -m benchmarks --only control  # some modules only (control, network, sim, startup,
                                         # campaign, verdicts, estimate, loop)
    python -m benchmarks --record        # also write this run as the baselines (baselines.json)
    python -m benchmarks --json out.json # also write the figures as JSON
    python -m benchmarks --show out.json # print a saved run against the baselines (no run)

Every module ``benchmarks/bench_<name>.py`` has ``run(...) -> list[{"name", "value", "unit"}]``.
Baselines live in ``benchmarks/baselines.json`` with the machine they were measured on (CPU
model, core count, Python and numpy versions, commit). A ratio is ``value / baseline``: below 1
is faster for times, above 1 is better for speedups and throughputs (the column ``better`` says
which). ``met`` says whether this run meets a figure's target (``TARGETS``).
Timings are medians of several repeats where a module repeats; on a shared machine they vary
with the load (the load average at the start is printed).
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import inspect
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
BASELINES = HERE / "baselines.json"
MODULES = ("control", "network", "sim", "startup", "campaign", "verdicts", "estimate", "loop")

#: Targets: figure -> (comparison, bound). The quick mode's 1-/2-worker ratio (200 runs of
#: 2 s, a few seconds each) is printed without one: its fixed start-up cost dominates; the
#: target is judged on the 1,000-run campaign.
TARGETS: dict[str, tuple[str, float]] = {
    "control:speedup_cvxpy_over_exact_median": (">=", 300.0),
    "control:exact_step_R1_median": ("<", 50.0),
    "campaign:campaign_1000_sampled_jobs2_wall": ("<=", 60.0),
    "campaign:on_arrival_over_sampled": ("<=", 3.0),
    "campaign:speedup_jobs2_over_jobs1": (">=", 1.7),
    "campaign:scaling_exponent_runs_100_to_10000": ("<=", 1.1),
    "campaign:scaling_exponent_runs_fixed_cost_subtracted": ("<=", 1.1),
    "campaign:campaign_10000x2s_peak_rss": ("<=", 2048.0),
    "campaign:quick_on_arrival_over_sampled": ("<=", 3.0),
    "startup:numba_cold_compile": ("<=", 60.0),
    # The whole loop against its solver and the baseline (bench_loop: both trees in one run).
    "loop:paper_1000_loop_over_exact_solve": ("<=", 3.0),
    "loop:paper_1000_loop_over_exact_solve_campaign": ("<=", 3.0),
    "loop:paper_1000_speedup_over_base_jobs2": (">=", 3.0),
    "loop:paper_1000_speedup_jobs2_over_jobs1": (">=", 1.8),
    "loop:batch32x2000_total": ("<=", 0.25),
    "loop:batch32x2000_simulate": ("<=", 0.25),
    "loop:single2000_total": ("<=", 0.1),
    "loop:single2000_simulate": ("<=", 0.1),
    "loop:peak_rss_10000x2s": ("<=", 2048.0),
    # The same targets from CPU time, what a shared machine can measure (bench_loop docstring).
    "loop:paper_1000_cpu_over_exact_solve": ("<=", 3.0),
    "loop:paper_1000_cpu_over_exact_solve_campaign": ("<=", 3.0),
    "loop:paper_1000_cpu_speedup_over_base_jobs2": (">=", 3.0),
    "loop:batch32x2000_total_cpu": ("<=", 0.25),
    "loop:single2000_total_cpu": ("<=", 0.1),
    # The sequential gate's error rates must stay within the declared α = β = 0.05 (exactly, by
    # dynamic programming; the simulated rates' intervals must cover the exact ones).
    "verdicts:exact_wrong_decision_at_p0": ("<=", 0.05),
    "verdicts:exact_wrong_decision_at_4p0": ("<=", 0.05),
    "verdicts:exact_wrong_decision_at_p0_over_4": ("<=", 0.05),
    "verdicts:sprt_wrong_decision_ci_covers_exact_at_p0": (">=", 1.0),
    "verdicts:sprt_wrong_decision_ci_covers_exact_at_4p0": (">=", 1.0),
    "verdicts:sprt_wrong_decision_ci_covers_exact_at_p0_over_4": (">=", 1.0),
    # Rare events: at p = 1e-6 (closed form) a CoV of 0.3 within 2×10^4 simulations, where crude
    # Monte Carlo needs ~1.1×10^7 runs; the reported 95 % intervals cover the true p.
    "estimate:p1e-6_ce_exponential_empirical_cov": ("<=", 0.3),
    "estimate:p1e-6_ce_exponential_simulations": ("<=", 20_000),
    "estimate:p1e-6_ce_normal_empirical_cov": ("<=", 0.3),
    "estimate:p1e-6_subset_empirical_cov": ("<=", 0.3),
    "estimate:p1e-6_subset_simulations": ("<=", 20_000),
    "estimate:p1e-6_ce_exponential_coverage_95": (">=", 0.85),
    "estimate:p1e-6_ce_normal_coverage_95": (">=", 0.85),
    "estimate:p1e-6_subset_coverage_95": (">=", 0.85),
}

_LOWER_IS_BETTER_UNITS = ("s", "ms", "us", "MB")


def machine() -> dict:
    """The machine description stored with the baselines."""
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy

    try:
        import numba

        numba_version = numba.__version__
    except ImportError:
        numba_version = None
    return {
        "cpu_model": cpu,
        "nproc": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "numba": numba_version,
    }


def _commit() -> str | None:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True,
            check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None


def _better(rec: dict) -> str:
    """Which direction is an improvement: a record's own ``better`` key, else by its unit
    (times and memory lower, speedups ``x`` and rates ``…/s`` higher, others not rated)."""
    if "better" in rec:
        return rec["better"]
    unit = rec["unit"]
    if unit in _LOWER_IS_BETTER_UNITS:
        return "lower"
    if unit == "x" or unit.endswith("/s"):
        return "higher"
    return ""


def _met(key: str, value: float) -> str:
    if key not in TARGETS:
        return ""
    op, bound = TARGETS[key]
    ok = {"<": value < bound, "<=": value <= bound, ">=": value >= bound}[op]
    return f"{'yes' if ok else 'NO'} ({op} {bound:g})"


def _run_module(name: str, quick: bool) -> list[dict]:
    mod = importlib.import_module(f"benchmarks.bench_{name}")
    params = inspect.signature(mod.run).parameters
    kwargs = {}
    if quick and "quick" in params:
        kwargs["quick"] = True
    elif quick and name == "sim":  # bench_sim's quick subset (see its main())
        kwargs = {"batches": (1, 100), "repeats": {1: 3, 100: 1}}
    elif quick and name == "network" and "repeats" in params:
        kwargs = {"repeats": 3}
    return mod.run(**kwargs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--quick", action="store_true", help="a subset (a couple of minutes)")
    parser.add_argument("--only", nargs="+", choices=MODULES, help="run these modules only")
    parser.add_argument("--record", action="store_true", help="write this run as the baselines")
    parser.add_argument("--json", type=Path, help="also write the figures as JSON here")
    parser.add_argument("--show", type=Path, help="print a saved --json run, run nothing")
    args = parser.parse_args(argv)
    if args.show:
        saved = json.loads(args.show.read_text())
        args.only = [m for m in MODULES if any(k.startswith(m + ":") for k in saved["figures"])]
    modules = args.only or list(MODULES)
    baselines = json.loads(BASELINES.read_text()) if BASELINES.exists() else {}
    base_figs = baselines.get("figures", {})
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {machine()}")
    print(f"baselines: {baselines.get('description', 'none recorded')} "
          f"(commit {baselines.get('commit')}, {baselines.get('recorded_at')})")  # fmt: skip
    print(f"load average at start: {load:.2f}\n")
    header = f"{'figure':<52} {'value':>11} {'unit':<6} {'baseline':>11} {'ratio':>8} " \
             f"{'better':<6}  target"  # fmt: skip
    print(header)
    print("-" * len(header))
    results: dict[str, dict] = {}
    if args.show:
        when, load_then = saved.get("recorded_at"), saved.get("load_average_at_start")
        print(f"(saved run {args.show}: commit {saved.get('commit')}, {when}, load {load_then})")
    for name in modules:
        t0 = time.perf_counter()
        try:
            if args.show:
                records = [
                    {"name": key.split(":", 1)[1], **fig}
                    for key, fig in saved["figures"].items()
                    if key.startswith(name + ":")
                ]
            else:
                records = _run_module(name, args.quick)
        except Exception as exc:  # a broken module must not hide the others' figures
            print(f"{name}: FAILED ({type(exc).__name__}: {exc})")
            continue
        for rec in records:
            key = f"{name}:{rec['name']}"
            value = float(rec["value"])
            base = base_figs.get(key, {}).get("value")
            ratio = f"{value / base:8.3g}" if base not in (None, 0) else f"{'-':>8}"
            base_s = f"{base:11.4g}" if base is not None else f"{'-':>11}"
            print(f"{key:<52} {value:11.4g} {rec['unit']:<6} {base_s} {ratio} "
                  f"{_better(rec):<6}  {_met(key, value)}")  # fmt: skip
            results[key] = {"value": value, "unit": rec["unit"]}
        print(f"{'':<52} ({name}: {time.perf_counter() - t0:.0f} s)")
    payload = {
        "description": "figures of python -m benchmarks" + (" --quick" if args.quick else ""),
        "recorded_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "commit": _commit(),
        "machine": machine(),
        "load_average_at_start": load,
        "figures": results,
    }
    if args.show:
        return 0
    if args.json:
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
    if args.record:
        merged = {**base_figs, **results}
        BASELINES.write_text(json.dumps({**payload, "figures": merged}, indent=2) + "\n")
        print(f"\nbaselines written to {BASELINES}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
