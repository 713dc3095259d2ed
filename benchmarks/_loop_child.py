"""The measurements ``bench_loop`` makes inside one source tree (HEAD or the baseline's).

Run as ``python benchmarks/_loop_child.py MODE JSON`` with the tree to measure first on
``PYTHONPATH`` and as the working directory (``bench_loop`` does that); it prints one JSON
object. Only the ncsverify API both trees have is used (the campaign loader, the runner's
``simulate_group``/``check_group``, the controller and solver of ``benchmarks/bench_control``),
so the same code measures the baseline and HEAD.

Modes:

* ``batch``: ``{"R": runs, "repeats": n}``: the first R runs of ``paper-acceleration`` (10 s,
  2,000 steps) simulated and checked as one group in this process (one core), timed ``repeats``
  times after a warm-up group of 2 runs (design, kernel loads), in a process that keeps freed
  memory as every simulating command of the CLI does (``configure_process``); medians of the
  simulation (``simulate_group``: plants, delays, the loop and its verification vectors), of
  the check (``check_group``: reachability and invariants) and of ``check_invariants`` alone,
  and the process's CPU time of the whole (what a shared machine's load does not inflate).
* ``solve``: ``{"R": runs, "repeats": n}``: the exact Problem 2 solve per run-step on ``R``
  Problem 2 instances taken from a closed-loop trajectory (``bench_control``'s), median.
* ``solve_campaign``: ``{"R": runs, "runs": n, "repeats": k}``: the same on every step of the
  first ``n`` runs of ``paper-acceleration`` (the instances the campaign's loop solves), in calls
  of ``R``.
* ``profile``: ``{"R": runs, "groups": g}``: cProfile of ``g`` groups of ``R`` runs (simulate
  and check), the time split into the loop's stages in µs per run-step.
"""

from __future__ import annotations

import cProfile
import json
import pstats
import statistics
import sys
import time
from pathlib import Path

CAMPAIGN = Path("campaigns") / "paper-acceleration.toml"


def _runs(n: int, offset: int = 0):
    from ncsverify.campaign.expand import expand
    from ncsverify.campaign.schema import load_campaign
    from ncsverify.runner.batch import invariant_options

    spec = load_campaign(CAMPAIGN)
    return list(expand(spec, range(offset, offset + n))), invariant_options(spec)


def _check_parts(trace, design, plants, runs, invariants):
    """``check_group``'s two parts, timed apart: the context (outputs, reachability I10) and
    ``check_invariants``; the results are ``check_group``'s (same calls, same order)."""
    from ncsverify.invariants import SEGMENT_ASSUMPTION, check_invariants
    from ncsverify.runner.batch import invariant_context

    enabled = tuple(
        n for n, o in invariants.items() if o.get("enabled", True) and not o.get("check")
    )
    reach = any(name in enabled for name in ("I10", *SEGMENT_ASSUMPTION))
    t0 = time.perf_counter()
    context = invariant_context(trace, design, plants, runs, reach=reach, options=invariants)
    t1 = time.perf_counter()
    builtin = {n: o for n, o in invariants.items() if not o.get("check")}
    check_invariants(trace, context, options=builtin, enabled=enabled)
    return t1 - t0, time.perf_counter() - t1


def batch(R: int, repeats: int) -> dict:
    from ncsverify.runner import configure_process
    from ncsverify.runner.batch import simulate_group

    configure_process(fork_workers=False, handle_signals=False)  # as the CLI's commands do
    warm, invariants = _runs(2, offset=R)
    tr, design, plants = simulate_group(warm)
    _check_parts(tr, design, plants, warm, invariants)
    runs, _ = _runs(R)
    sim, ctx, inv, cpu = [], [], [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        trace, design, plants = simulate_group(runs)
        sim.append(time.perf_counter() - t0)
        c, i = _check_parts(trace, design, plants, runs, invariants)
        ctx.append(c)
        inv.append(i)
        cpu.append(time.process_time() - c0)
    K = trace.u.shape[1]
    total = [a + b + c for a, b, c in zip(sim, ctx, inv, strict=True)]
    return {
        "R": R, "K": K, "simulate_s": statistics.median(sim),
        "context_s": statistics.median(ctx), "invariants_s": statistics.median(inv),
        "total_s": statistics.median(total), "total_cpu_s": statistics.median(cpu),
    }  # fmt: skip


def exact_batched(bench_control, R: int, repeats: int) -> float:
    """Seconds per run-step of the exact solve on R instances in one call (median)."""
    from dataclasses import replace

    import numpy as np

    from ncsverify.control.base import ControllerState
    from ncsverify.control.problem2 import get_solver

    mpc, steps, _ = bench_control._trajectory()
    rng = np.random.default_rng(0)
    pick = rng.integers(0, len(steps), R)
    x_hat = np.vstack([steps[i][1].x_hat for i in pick]) * (1 + 1e-3 * rng.normal(size=(R, 5)))
    first = steps[0][1]
    state = ControllerState(
        u_prev=np.concatenate([steps[i][0].u_prev for i in pick]),
        lam_prev=np.concatenate([steps[i][0].lam_prev for i in pick]),
        k=np.concatenate([steps[i][0].k for i in pick]),
    )
    big = replace(
        first,
        x_hat=x_hat,
        meas_index=np.concatenate([steps[i][1].meas_index for i in pick]),
        reference=np.repeat(first.reference, R),
        x_ss=np.repeat(first.x_ss, R, 0),
        u_ss=np.repeat(first.u_ss, R),
        w_support=np.vstack([steps[i][1].w_support for i in pick]),
        reference_changed=np.concatenate([steps[i][1].reference_changed for i in pick]),
    )
    data = bench_control._data(mpc, state, big)
    exact = get_solver("exact")
    exact.solve(data)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        exact.solve(data)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / R


def solve(R: int, repeats: int) -> dict:
    from benchmarks import bench_control

    return {"R": R, "exact_per_run_step_s": exact_batched(bench_control, R, repeats)}


def solve_campaign(R: int, runs: int, repeats: int) -> dict:
    """Seconds per run-step of the exact solve on the campaign's own Problem 2 instances:
    every step of the first ``runs`` runs of ``paper-acceleration``, as the numpy loop builds
    them (a recording controller takes the loop off the compiled path), solved in calls of
    ``R`` instances; the median over repeats of the total ÷ the instances."""
    import dataclasses

    import numpy as np

    from ncsverify.control import problem2
    from ncsverify.runner.batch import simulate_group
    from ncsverify.runner.build import design_for_key, design_key
    from ncsverify.sim.latency import RecordingController

    group, _ = _runs(runs)
    seen = []
    exact = problem2.get_solver("exact")
    original = type(exact).solve

    def recording(self, data):
        seen.append(data)
        return original(self, data)

    type(exact).solve = recording
    try:
        simulate_group(group, controller=RecordingController(
            design_for_key(design_key(group[0])).controller))  # fmt: skip
    finally:
        type(exact).solve = original
    steps = [d for d in seen if d.vectors.shape[0] == runs]  # the loop's calls, not a warm-up
    per_run = ("vectors", "per_run", "w_support")
    stacked = {k: np.concatenate([getattr(d, k) for d in steps]) for k in per_run}
    n = len(stacked["vectors"])
    calls = []
    for i in range(0, n - R + 1, R):
        part = {k: np.ascontiguousarray(v[i : i + R]) for k, v in stacked.items()}
        calls.append(dataclasses.replace(steps[0], **part))
    for data in calls[:2]:
        exact.solve(data)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for data in calls:
            exact.solve(data)
        times.append(time.perf_counter() - t0)
    return {"R": R, "instances": len(calls) * R,
            "exact_per_run_step_s": statistics.median(times) / (len(calls) * R)}  # fmt: skip


#: Stages of a group, by the functions that do them: (label, function name, module path part,
#: caller name or None). A stage's time is the function's cumulative time (from that caller).
STAGES = (
    ("exact Problem 2 solve", "solve", "control/problem2", "step"),
    ("controller step besides the solve (build Problem 2, ...)", "step", "control/mpc", None),
    ("feedback box (11), controller's history", "feedback_box", "disturbance", "prediction_inputs"),
    ("support of W (12)", "w_support_pm", "disturbance", "prediction_inputs"),
    ("prediction_inputs besides (11) and (12)", "prediction_inputs", "controller_node", None),
    ("feedback box (11), true history (engine)", "feedback_box", "disturbance", "simulate_loop"),
    ("propagator advance (sub-steps, resets)", "advance", "plant/propagate", None),
    ("  of which expm (odd remainders)", "expm_batch", "", None),
    ("trace record + finish", "record", "sim/trace", None),
    ("", "finish", "sim/trace", None),
    ("verification pass (11) true history + (12) error", "add_verification", "verification",
     None),
    ("group setup (plants, delays, references, propagator)", "simulate_group", "runner/batch",
     None),
    ("invariant context (outputs, reachability I10)", "invariant_context", "runner/batch", None),
    ("check_invariants", "check_invariants", "invariants", None),
    ("  of which I8", "_i8", "invariants", None),
    ("  of which I4", "_i4", "invariants", None),
)  # fmt: skip


def _cum(raw, func: str, where: str, caller: str | None) -> float:
    total = 0.0
    for (file, _, name), (_, _, _, ct, callers) in raw.items():
        if name != func or (where and where not in file.replace("\\", "/")):
            continue
        if caller is None:
            total += ct
            continue
        for (_, _, cname), (_, _, _, cct) in callers.items():
            if cname == caller:
                total += cct
    return total


def profile(R: int, groups: int, top: int = 30) -> dict:
    from ncsverify.runner import configure_process
    from ncsverify.runner.batch import simulate_group

    configure_process(fork_workers=False, handle_signals=False)
    warm, invariants = _runs(2, offset=R * groups)
    tr, design, plants = simulate_group(warm)
    _check_parts(tr, design, plants, warm, invariants)
    all_runs, _ = _runs(R * groups)
    prof = cProfile.Profile()
    steps = 0
    t0 = time.perf_counter()
    for g in range(groups):
        runs = all_runs[g * R : (g + 1) * R]
        prof.enable()
        trace, design, plants = simulate_group(runs)
        _check_parts(trace, design, plants, runs, invariants)
        prof.disable()
        steps += trace.u.shape[0] * trace.u.shape[1]
    wall = time.perf_counter() - t0
    raw = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    us = 1e6 / steps
    stages = {}
    for label, func, where, caller in STAGES:
        key = label or f"(+ {func})"
        stages[key] = _cum(raw, func, where, caller) * us
    # Merge the trace's record and finish; derive the "besides" stages.
    stages["trace record + finish"] += stages.pop("(+ finish)")
    stages["controller step besides the solve (build Problem 2, ...)"] -= stages[
        "exact Problem 2 solve"
    ]
    stages["prediction_inputs besides (11) and (12)"] -= (
        stages["feedback box (11), controller's history"] + stages["support of W (12)"]
    )
    sim_loop = _cum(raw, "simulate_loop", "sim/engine", None) * us
    inside = sum(
        stages[k]
        for k in (
            "exact Problem 2 solve",
            "controller step besides the solve (build Problem 2, ...)",
            "feedback box (11), controller's history",
            "support of W (12)",
            "prediction_inputs besides (11) and (12)",
            "feedback box (11), true history (engine)",
            "propagator advance (sub-steps, resets)",
            "trace record + finish",
        )
    )
    stages["engine's own Python (simulate_loop besides the above)"] = sim_loop - inside
    stages["  total simulate_loop"] = sim_loop
    setup = stages["group setup (plants, delays, references, propagator)"]
    stages["group setup (plants, delays, references, propagator)"] = (
        setup - sim_loop - stages["verification pass (11) true history + (12) error"]
    )
    total = sum(ct for (_, _, n), (_, _, _, ct, _) in raw.items() if n in ("simulate_group",))
    total += _cum(raw, "invariant_context", "runner/batch", None)
    total += _cum(raw, "check_invariants", "invariants", None)
    rows = sorted(raw.items(), key=lambda kv: -kv[1][2])[:top]
    top_rows = [
        {"function": f"{Path(f).name}:{line}({n})", "tottime_us": v[2] * us, "calls": v[1]}
        for (f, line, n), v in rows
    ]
    return {
        "R": R, "groups": groups, "run_steps": steps, "profiled_wall_s": wall,
        "total_us_per_run_step": total * us, "stages_us_per_run_step": stages, "top": top_rows,
    }  # fmt: skip


def main() -> None:
    mode, args = sys.argv[1], json.loads(sys.argv[2])
    modes = {"batch": batch, "solve": solve, "solve_campaign": solve_campaign, "profile": profile}
    out = modes[mode](**args)
    import ncsverify

    out["ncsverify"] = str(Path(ncsverify.__file__).resolve().parent)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
