"""Falsification benchmarks, ARCH-COMP style: per problem and optimiser, T trials at a budget of
simulations each; the falsification rate and the mean/median simulations to falsify.

Not part of ``python -m benchmarks`` (minutes to hours); run as::

    python -m benchmarks.bench_falsify                       # every case, 10 trials x 1500
    python -m benchmarks.bench_falsify --only known --trials 3 --budget 300
    python -m benchmarks.bench_falsify --json benchmarks/results/falsify.json

Cases (campaign files in ``benchmarks/falsify/``):

* ``hard``: ``servo-hard.toml``, the DC servo under the saturated LQR baseline, its actuator
  channel's delays i.i.d. uniform on [0, 1.5 Ts]: a message later than Ts makes the applied
  control 2 samples old, and the loop is unstable with a constant 2-sample delay (spectral
  radius 1.138) but stable with 1 (0.995), so only rare runs of late messages late in the run
  leave the tracking error outside its tolerance (I6_tracking). The tolerance is set so that
  uniform random runs violate it with probability ≈ 1e-4 (``--measure-hard N`` measures it with
  N fresh runs and prints the Clopper–Pearson interval).
* ``known``: the same loop with *constant* delays. Its delay margin follows from the phase margin
  and crossover of the discrete loop gain L(z) = −K (zI − A_d)⁻¹ B_d (computed here with scipy,
  and checked against the spectral radius of the delayed loop): d* = PM / ω_c samples; since the
  sampled loop sees ⌈τ/Ts⌉ samples of delay, it is stable for τ ≤ ⌊d*⌋ Ts and unstable beyond.
  ``servo-known-inside.toml`` has τ = ⌊d*⌋ Ts (no counterexample may be reported),
  ``servo-known-beyond.toml`` 1.1 × that (one must be found).
* ``paper``: ``campaigns/paper-acceleration.toml``, I4 (the shrinker's reduction is the figure)
  and I3 / I6 (a violation inside τmax would be a finding about the method).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CASES_DIR = HERE / "falsify"
OPTIMIZERS = ("cma", "cross-entropy", "random")


def delay_margin_samples(K: np.ndarray, Ad: np.ndarray, Bd: np.ndarray) -> dict[str, float]:
    """Phase margin, crossover (rad/sample) and delay margin d* = PM/ω_c of the discrete loop
    u = K x (negative-feedback loop gain L = −K (zI − A)⁻¹ B), single crossover assumed and
    checked."""
    from scipy import optimize

    n = Ad.shape[0]

    def loop(w: float) -> complex:
        z = np.exp(1j * w)
        return complex(-(K @ np.linalg.solve(z * np.eye(n) - Ad, Bd.reshape(n))))

    grid = np.linspace(1e-5, np.pi, 20001)
    mag = np.array([abs(loop(w)) for w in grid]) - 1.0
    cross = np.flatnonzero(np.diff(np.sign(mag)))
    if len(cross) != 1:
        raise RuntimeError(f"expected one gain crossover, found {len(cross)}")
    wc = optimize.brentq(lambda w: abs(loop(w)) - 1.0, grid[cross[0]], grid[cross[0] + 1])
    pm = math.pi + float(np.angle(loop(wc)))
    return {"crossover_rad_per_sample": wc, "phase_margin_deg": math.degrees(pm),
            "delay_margin_samples": pm / wc}  # fmt: skip


def spectral_radius(K: np.ndarray, Ad: np.ndarray, Bd: np.ndarray, d: int) -> float:
    """Spectral radius of x_{k+1} = A x_k + B u_{k−d}, u_k = K x_k (the independent check)."""
    n = Ad.shape[0]
    if d == 0:
        return float(max(abs(np.linalg.eigvals(Ad + np.outer(Bd, K)))))
    M = np.zeros((n + d, n + d))
    M[:n, :n] = Ad
    M[:n, n + d - 1] = Bd.reshape(n)
    M[n, :n] = K
    for j in range(1, d):
        M[n + j, n + j - 1] = 1.0
    return float(max(abs(np.linalg.eigvals(M))))


def servo_analysis() -> dict[str, Any]:
    """The known-answer case's analytic limit for the benchmark's servo loop."""
    from scipy import signal

    from ncsverify.campaign import expand, load_campaign
    from ncsverify.runner import controller_design

    spec = load_campaign(CASES_DIR / "servo-known-inside.toml")
    run = expand(spec, [0])[0]
    design = controller_design(run)
    K = np.asarray(design.controller.K)
    A = np.array([[0.0, 1.0], [0.0, -1.0]])
    B = np.array([[0.0], [1000.0]])
    Ts = float(run.simulation["Ts_s"])
    Ad, Bd, *_ = signal.cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), Ts, method="zoh")
    out = delay_margin_samples(K, Ad, Bd.reshape(2))
    out["spectral_radius_by_delay"] = [spectral_radius(K, Ad, Bd.reshape(2), d) for d in range(5)]
    out["limit_s"] = math.floor(out["delay_margin_samples"]) * Ts
    out["Ts_s"] = Ts
    return out


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    from scipy import stats

    a = 1 - confidence
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def measure_hard(n: int, seed: int) -> dict[str, Any]:
    """Violations of the hard case's I6_tracking in n uniform random runs (the campaign's own
    Monte Carlo with ``seed``), with the 95 % Clopper–Pearson interval."""
    import dataclasses

    from ncsverify.campaign import expand, load_campaign
    from ncsverify.runner import invariant_options, simulate_runs

    spec = load_campaign(CASES_DIR / "servo-hard.toml")
    spec = dataclasses.replace(spec, seed=seed, runs=n)
    inv = invariant_options(spec)
    k, t0 = 0, time.perf_counter()
    for i in range(0, n, 1000):
        rows = simulate_runs(expand(spec, range(i, min(n, i + 1000))), inv)
        k += sum(r["I6_tracking_pass"] is False and r["I9_pass"] is True for r in rows)
    lo, hi = clopper_pearson(k, n)
    return {"runs": n, "violations": k, "p_hat": k / n, "cp95": [lo, hi], "seed": seed,
            "wall_s": time.perf_counter() - t0}  # fmt: skip


def run_case(
    campaign: Path, invariant: str, optimizer: str, *, trials: int, budget: int, seed: int,
    shrink_budget: int = 400, population: int = 16,
) -> dict[str, Any]:  # fmt: skip
    from ncsverify.campaign import load_campaign
    from ncsverify.falsify.command import Settings, falsify
    from ncsverify.falsify.search import summarise

    spec = load_campaign(campaign)
    settings = Settings(
        invariant=invariant, budget=budget, optimizer=optimizer, trials=trials, seed=seed,
        population=population, shrink_budget=shrink_budget,
    )  # fmt: skip
    t0 = time.perf_counter()
    _, results = falsify(spec, settings)
    s = summarise(results)
    walls = [w for r in results for w in r.wall_per_generation_s]
    shrunk = [r.shrunk for r in results if r.shrunk is not None]
    return {
        "campaign": campaign.name, "invariant": invariant, "optimizer": optimizer,
        "trials": trials, "budget": budget, "falsified": s.falsified, "rate": s.rate,
        "mean_sims": s.mean, "median_sims": s.median,
        "best_score": min((r.best.score for r in results if r.best is not None), default=None),
        "wall_s": time.perf_counter() - t0,
        "wall_per_generation_median_s": statistics.median(walls) if walls else None,
        "off_nominal_before": [x.off_nominal_before for x in shrunk],
        "off_nominal_after": [x.off_nominal_after for x in shrunk],
        "shrink_sims": [x.simulations for x in shrunk],
    }  # fmt: skip


def generation_wall(populations: tuple[int, ...] = (16, 32), repeats: int = 3) -> dict[str, Any]:
    """Wall time of one generation (a batch of candidates, paper-acceleration: 2000 steps) per
    population, median of ``repeats`` after a warm-up, with the load average at the start."""
    import os

    from ncsverify.campaign import load_campaign
    from ncsverify.falsify.encoding import Segments
    from ncsverify.falsify.objective import Problem
    from ncsverify.falsify.space import SearchSpace
    from ncsverify.runner import invariant_options

    spec = load_campaign(ROOT / "campaigns" / "paper-acceleration.toml")
    space = SearchSpace.from_campaign(spec)
    problem = Problem(space=space, invariants=invariant_options(spec), targets=("I4",))
    enc = Segments(space=space, segments=16)
    rng = np.random.default_rng(0)
    problem.evaluate([enc.decode(rng.random(enc.dim))], 0)  # warm-up (compiled kernels)
    out: dict[str, Any] = {"load_average": os.getloadavg(), "steps": space.n_messages}
    for pop in populations:
        walls = []
        for _ in range(repeats):
            cands = [enc.decode(z) for z in rng.random((pop, enc.dim))]
            t0 = time.perf_counter()
            problem.evaluate(cands, 0)
            walls.append(time.perf_counter() - t0)
        out[f"population_{pop}_s"] = statistics.median(walls)
    return out


def _fmt(x: Any) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def table(rows: list[dict[str, Any]]) -> str:
    head = ("case", "inv", "optimizer", "trials", "budget", "falsified", "mean sims",
            "median sims", "gen wall (s)", "off-nominal before→after")  # fmt: skip
    lines = [" | ".join(head), " | ".join("---" for _ in head)]
    for r in rows:
        pairs = zip(r["off_nominal_before"], r["off_nominal_after"], strict=True)
        shrink = ", ".join(f"{a}→{b}" for a, b in pairs)
        lines.append(" | ".join([
            r["campaign"], r["invariant"], r["optimizer"], str(r["trials"]), str(r["budget"]),
            f"{r['falsified']}/{r['trials']}", _fmt(r["mean_sims"]), _fmt(r["median_sims"]),
            _fmt(r["wall_per_generation_median_s"]), shrink or "–",
        ]))  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", default="speed,known,hard,paper")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--budget", type=int, default=1500)
    p.add_argument("--paper-trials", type=int, default=10)
    p.add_argument("--paper-budget", type=int, default=1500)
    p.add_argument("--optimizers", default=",".join(OPTIMIZERS))
    p.add_argument("--paper-invariants", default="I4,I3,I6", help="of the paper scenario")
    p.add_argument("--shrink-budget", type=int, default=400)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--measure-hard", type=int, default=0, help="random runs for the hard case")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)
    only = set(args.only.split(","))
    optimizers = args.optimizers.split(",")
    out: dict[str, Any] = {"rows": []}
    rows = out["rows"]

    def emit(row: dict[str, Any]) -> None:
        rows.append(row)
        print(table([row]).splitlines()[-1], flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2))

    if "speed" in only:
        out["generation_wall"] = generation_wall()
        print(json.dumps(out["generation_wall"]), flush=True)
    if "known" in only:
        out["servo_analysis"] = servo_analysis()
        print(json.dumps(out["servo_analysis"]), flush=True)
        for name in ("servo-known-inside.toml", "servo-known-beyond.toml"):
            for opt in optimizers:
                emit(run_case(CASES_DIR / name, "I6_tracking", opt, trials=args.trials,
                              budget=args.budget, seed=args.seed,
                              shrink_budget=args.shrink_budget))  # fmt: skip
    if "hard" in only:
        if args.measure_hard:
            out["hard_random_rate"] = measure_hard(args.measure_hard, seed=10_000 + args.seed)
            print(json.dumps(out["hard_random_rate"]), flush=True)
        for opt in optimizers:
            emit(run_case(CASES_DIR / "servo-hard.toml", "I6_tracking", opt, trials=args.trials,
                          budget=args.budget, seed=args.seed,
                          shrink_budget=args.shrink_budget))  # fmt: skip
    if "paper" in only:
        paper = ROOT / "campaigns" / "paper-acceleration.toml"
        for inv in args.paper_invariants.split(","):
            for opt in optimizers:
                emit(run_case(paper, inv, opt, trials=args.paper_trials,
                              budget=args.paper_budget, seed=args.seed,
                              shrink_budget=args.shrink_budget))  # fmt: skip
    print()
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
