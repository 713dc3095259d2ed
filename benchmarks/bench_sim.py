"""Closed-loop throughput of the batched engine (docs/develop.md "Performance shape").

Plain script: ``python benchmarks/bench_sim.py [--profile] [--quick]``. ``run()`` returns a list of
``{"name", "value", "unit"}`` records; ``main()`` prints them (and, with ``--profile``, the
cProfile breakdown of one configuration).

Workload: the 1st-gear drivetrain launching from rest towards 30 km/h (scenario 1: clutch open
at idle, piece switches and resets), the MPC with the exact Problem 2 solver designed for
τmax = 17 ms (3.4 Ts) on both channels, i.i.d. uniform delays on [0, 17 ms], Ts = 5 ms,
propagator sub-step 0.5 ms (the campaign default), 200 steps (1 s) per run. Measured: run-steps
per second (runs × steps / wall time of ``simulate``, the controller design excluded: it is
done once per campaign) for R = 1, 100 and 1000 runs in lockstep, sampled and on-arrival
actuators; medians of a few repeats.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

import numpy as np

from ncsverify.plant import Propagator, drivetrain
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.engine import LoopSettings, simulate
from ncsverify.sim.references import named_profile

TS_S = 0.005
TAU_MAX_S = 0.017
N_STEPS = 200
SUBSTEP_S = 5e-4
BATCHES = (1, 100, 1000)
REPEATS = {1: 5, 100: 3, 1000: 3}


def _setup():
    plant = drivetrain(gear=1)
    design = design_controller(
        plant, Ts_s=TS_S, design_reference=30.0, tau_max_sc_s=TAU_MAX_S, tau_max_ca_s=TAU_MAX_S,
        kind="mpc", solver="exact",
    )  # fmt: skip
    return plant, design


def _loop(plant, design, R: int, fidelity: str, seed: int):
    profile = named_profile("acceleration")
    start = plant.steady_state(profile.start_value)
    rng = np.random.default_rng(seed)
    kwargs = {
        "x0": np.tile(start.x_ss, (R, 1)),
        "u0": np.full(R, start.u_ss),
        "reference": np.tile(profile.sample(TS_S, N_STEPS), (R, 1)),
        "tau_sc_s": rng.uniform(0.0, TAU_MAX_S, (R, N_STEPS)),
        "tau_ca_s": rng.uniform(0.0, TAU_MAX_S, (R, N_STEPS)),
        "settings": LoopSettings(fidelity=fidelity, substep_s=SUBSTEP_S),
    }

    # One propagator per chunk (as the runner does), built outside the timed loop: its per-piece
    # sub-step maps are a setup cost (reported separately), not a per-step one.
    propagator = Propagator(plant, substep_s=SUBSTEP_S)

    def go():
        return simulate(design, propagator, **kwargs)

    return go


def run(*, batches=BATCHES, repeats=None) -> list[dict]:
    """Run-steps per second per batch size and fidelity (medians), plus per run-step time."""
    repeats = repeats or REPEATS
    plant, design = _setup()
    t0 = time.perf_counter()
    _setup()
    design_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    Propagator(plant, substep_s=SUBSTEP_S)
    setup_s = time.perf_counter() - t0
    records = [
        {"name": "controller_design", "value": design_s, "unit": "s"},
        {"name": "propagator_setup", "value": setup_s, "unit": "s"},
    ]
    for fidelity in ("sampled", "on-arrival"):  # warm-up: imports, caches, steady states
        _loop(plant, design, 2, fidelity, seed=0)()
    for fidelity in ("sampled", "on-arrival"):
        for R in batches:
            go = _loop(plant, design, R, fidelity, seed=R)
            times = []
            for _ in range(repeats.get(R, 3)):
                t = time.perf_counter()
                go()
                times.append(time.perf_counter() - t)
            med = float(np.median(times))
            tag = fidelity.replace("-", "_")
            records.append(
                {"name": f"{tag}_R{R}_run_steps_per_s", "value": R * N_STEPS / med, "unit": "1/s"}
            )
            records.append(
                {"name": f"{tag}_R{R}_per_run_step", "value": med / (R * N_STEPS) * 1e6,
                 "unit": "us"}
            )  # fmt: skip
    return records


# Where the time goes: the engine's stages are the calls ``simulate`` makes directly; the
# propagator's share is split further by what ``_substep`` calls.
_STAGES = {
    "prediction_inputs": "controller node: prediction_inputs (model, Wx box (11), W support)",
    "step": "controller: Problem 2 build + solve (OneStepMpc.step)",
    "feedback_box": "engine: true feedback box (11) from the history (I4)",
    "advance": "propagator: advance (sub-steps)",
    "record": "trace: record",
    "steady_table": "controller node: steady-state table",
}
_SUBSTAGES = {
    "_flow": "  of which exact flow (maps, expm_batch, products)",
    "_piece_of": "  of which plant.piece_of after each sub-step",
    "_settle": "  of which resets (29) and their piece re-checks",
}


def _cum_from(raw, callee: str, caller: str) -> float:
    """Cumulative time of ``callee`` when called from ``caller`` (both in ncsverify)."""
    total = 0.0
    for (file, _, name), (_, _, _, _, callers) in raw.items():
        if name != callee or "ncsverify" not in file:
            continue
        for (cfile, _, cname), (_, _, _, ct) in callers.items():
            if cname == caller and "ncsverify" in cfile:
                total += ct
    return total


def profile(*, R: int = 100, fidelity: str = "sampled", top: int = 25) -> str:
    """cProfile of one configuration: a stage table and the top functions by cumulative time."""
    plant, design = _setup()
    go = _loop(plant, design, R, fidelity, seed=R)
    go()  # warm caches (propagator maps, steady states)
    prof = cProfile.Profile()
    prof.enable()
    go()
    prof.disable()
    out = io.StringIO()
    stats = pstats.Stats(prof, stream=out)
    raw = stats.stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    sim = next(v for (f, _, n), v in raw.items() if n == "simulate" and "engine" in f)
    total = sim[3]
    lines = [f"profile: R={R}, {fidelity}, {N_STEPS} steps, simulate {total:.3f} s (profiled)"]
    accounted = 0.0
    for func, label in _STAGES.items():
        cum = _cum_from(raw, func, "simulate")
        accounted += cum
        lines.append(f"  {label:<66} {cum:7.3f} s {100 * cum / total:5.1f} %")
        if func == "advance":
            for sub, sub_label in _SUBSTAGES.items():
                cum = _cum_from(raw, sub, "_substep")
                lines.append(f"  {sub_label:<66} {cum:7.3f} s {100 * cum / total:5.1f} %")
    rest = total - accounted
    lines.append(f"  {'engine: own code (indexing, u^d, x^d, prediction error)':<66} "
                 f"{rest:7.3f} s {100 * rest / total:5.1f} %")  # fmt: skip
    stats.sort_stats("cumulative").print_stats(top)
    return "\n".join(lines) + "\n\n" + out.getvalue()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", action="store_true", help="also print a cProfile breakdown")
    parser.add_argument("--quick", action="store_true", help="R = 1 and 100 only, 1 repeat")
    args = parser.parse_args()
    kwargs = {"batches": (1, 100), "repeats": {1: 1, 100: 1}} if args.quick else {}
    for rec in run(**kwargs):
        print(f"{rec['name']:<40} {rec['value']:>14.4g} {rec['unit']}")
    if args.profile:
        for fidelity in ("sampled", "on-arrival"):
            print()
            print(profile(fidelity=fidelity))


if __name__ == "__main__":
    main()
