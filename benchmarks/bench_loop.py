"""The whole closed loop against its solver and against the baseline, measured in one run.

Plain script: ``python benchmarks/bench_loop.py [--quick] [--profile R ...]``. ``run()``
returns a list of ``{"name", "value", "unit"}`` records.

The baseline is the source tree at :data:`BASE_COMMIT` (the start of the "whole loop within a
small factor of its solver" work), exported with ``git archive`` into a directory outside the
repository (``NCSVERIFY_BENCH_BASELINE_ROOT``, default ``$TMPDIR/ncsverify-baseline-<commit>``,
kept for the next run so its numba cache stays warm). Every figure is measured in both trees
in the same run, the two alternating so drifting load on a shared machine hits both; the
figures ``base_*`` are the baseline's, and ``baselines.json`` holds the values recorded at the
baseline commit for the ``--show`` comparison. The measurements inside a tree are those of
``benchmarks/_loop_child.py`` (the same code for both trees) and of
``bench_campaign.run_cli`` (the real command, peak memory of its process tree).

Figures (``--quick``: campaigns of 200 runs instead of 1,000, one pair, one repeat less):

* ``exact_solve_per_run_step_R1000``: the exact Problem 2 solve on 1,000 instances in one call,
  per run-step (median of repeats).
* ``exact_solve_campaign_per_run_step_R1000``: the same solver on the instances the campaign's
  loop solves (every step of its first 8 runs, recorded from the numpy loop, in calls of 1,000),
  and ``*_loop_over_exact_solve_campaign``: the whole loop ÷ that (the loop against its own
  solver; ``bench_control``'s trajectory, one 10 → 30 km/h step without delays, is easier).
* ``paper_1000_jobs2_wall``: ``paper-acceleration`` (1,000 runs x 10 s), ``--jobs 2``, median
  of ``PAIRS`` runs alternating with the baseline's; ``speedup_over_base_jobs2`` = baseline's
  median / HEAD's median (target ≥ 3).
* ``loop_per_run_step``: that wall time x 2 cores ÷ run-steps (2,000,000), and
  ``loop_over_exact_solve``: it ÷ the exact solve per run-step (target ≤ 3).
* ``paper_1000_jobs1_wall`` and ``speedup_jobs2_over_jobs1``: the ratio of the medians of 1-
  and 2-worker runs alternating in pairs (target ≥ 1.8), and the worst pair.
* ``*_jobs1_serial`` and ``*_jobs2_serial``: the command's wall time outside its simulation
  and after-runs phases (manifest ``timings_s``: start-up and imports, reading the results,
  the summary); from them Amdahl's ``*_speedup_jobs2_over_jobs1_bound`` (the most two workers
  could give if both phases halved) and ``*_loop_over_exact_solve_floor`` (the ratio if every
  run-step cost only its solve).
* ``batch32x2000_total``: the first 32 runs simulated and checked as one group in one process
  (target ≤ 0.25 s per core), split into ``_simulate`` (plants, delays, loop, verification
  vectors), ``_context`` (outputs, reachability I10) and ``_invariants`` (``check_invariants``);
  ``single2000_*`` the same for one run (target ≤ 0.1 s); ``invariants_per_run_step_R32``.
* ``peak_rss_10000x2s``: peak memory of the process tree of 10,000 runs x 2 s, ``--jobs 2``
  (target ≤ 2 GB).
* ``*_cpu*``: the same from CPU time (the command and its workers, user + system; one process's
  for the batches): on a machine other jobs share, wall time x cores counts their time too, so
  these are the figures that compare there (the 2-worker speed-up needs an idle machine).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.bench_campaign import campaign_text, run_cli

ROOT = Path(__file__).resolve().parents[1]
CHILD = Path(__file__).resolve().parent / "_loop_child.py"
#: The start of the issue: the tree every ``base_*`` figure is measured on.
BASE_COMMIT = "f2b6bc5"
ROOT_ENV = "NCSVERIFY_BENCH_BASELINE_ROOT"
PAIRS = 3  # alternating baseline / HEAD (and 1-/2-worker) campaign runs
K_PAPER = 2000  # steps of a paper-acceleration run (10 s at Ts = 5 ms)
CORES = 2


def baseline_root() -> Path:
    """The baseline's source tree: ``$NCSVERIFY_BENCH_BASELINE_ROOT`` or an export of
    :data:`BASE_COMMIT` (made once with ``git archive``)."""
    given = os.environ.get(ROOT_ENV)
    if given:
        root = Path(given)
        if not (root / "ncsverify").is_dir():
            raise RuntimeError(f"{ROOT_ENV}={given!r} holds no ncsverify/ source tree")
        return root
    root = Path(tempfile.gettempdir()) / f"ncsverify-baseline-{BASE_COMMIT}"
    if not (root / "ncsverify").is_dir():
        root.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "archive", BASE_COMMIT], cwd=ROOT, capture_output=True,
                                 check=True).stdout  # fmt: skip
        subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
    return root


def child(root: Path, mode: str, **args) -> dict:
    """One :mod:`benchmarks._loop_child` measurement in the tree ``root`` (fresh process)."""
    path = os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": path}
    proc = subprocess.run([sys.executable, str(CHILD), mode, json.dumps(args)], cwd=root, env=env,
                          capture_output=True, text=True)  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"{mode} in {root} failed:\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if Path(out["ncsverify"]) != (root / "ncsverify").resolve():
        raise RuntimeError(f"{mode} in {root} imported {out['ncsverify']}, not that tree's")
    return out


def _alternate(pairs: int, fn_base, fn_head) -> tuple[list, list]:
    """``fn_base()`` and ``fn_head()`` ``pairs`` times each, the first of each pair switching."""
    base, head = [], []
    for i in range(pairs):
        order = [(fn_base, base), (fn_head, head)]
        for fn, out in order if i % 2 == 0 else order[::-1]:
            out.append(fn())
    return base, head


def run(*, quick: bool = False) -> list[dict]:
    base_root = baseline_root()
    recs: list[dict] = []

    def add(name, value, unit, better=None):
        rec = {"name": name, "value": float(value), "unit": unit}
        if better:
            rec["better"] = better
        recs.append(rec)

    med = statistics.median
    # The solver's cost per run-step, batched as a campaign's chunk calls it.
    sb, sh = _alternate(1 if quick else 2, lambda: child(base_root, "solve", R=1000, repeats=7),
                        lambda: child(ROOT, "solve", R=1000, repeats=7))  # fmt: skip
    solve_head = med(r["exact_per_run_step_s"] for r in sh)
    solve_base = med(r["exact_per_run_step_s"] for r in sb)
    add("exact_solve_per_run_step_R1000", solve_head * 1e6, "us")
    add("base_exact_solve_per_run_step_R1000", solve_base * 1e6, "us")
    # The same solver on the instances the campaign's own loop solves (every step of 8 runs).
    own = dict(R=1000, runs=8, repeats=3)
    cb, ch = _alternate(1, lambda: child(base_root, "solve_campaign", **own),
                        lambda: child(ROOT, "solve_campaign", **own))  # fmt: skip
    own_head = ch[0]["exact_per_run_step_s"]
    own_base = cb[0]["exact_per_run_step_s"]
    add("exact_solve_campaign_per_run_step_R1000", own_head * 1e6, "us")
    add("base_exact_solve_campaign_per_run_step_R1000", own_base * 1e6, "us")

    # Small batches in one process (one core): 32 runs and 1 run of 2,000 steps.
    repeats = 2 if quick else 3
    for R, tag in ((32, "batch32x2000"), (1, "single2000")):
        bb, bh = _alternate(1, lambda R=R: child(base_root, "batch", R=R, repeats=repeats),
                            lambda R=R: child(ROOT, "batch", R=R, repeats=repeats))  # fmt: skip
        for prefix, res in (("", bh[0]), ("base_", bb[0])):
            for part in ("total", "simulate", "context", "invariants", "total_cpu"):
                add(f"{prefix}{tag}_{part}", res[f"{part}_s"], "s")
        add(f"{tag}_speedup_over_base", bb[0]["total_s"] / bh[0]["total_s"], "x")
        if R == 32:
            steps = R * bh[0]["K"]
            add("invariants_per_run_step_R32", bh[0]["invariants_s"] / steps * 1e6, "us")
            add("base_invariants_per_run_step_R32", bb[0]["invariants_s"] / steps * 1e6, "us")

    # The paper campaign: HEAD and baseline with 2 workers alternating, HEAD's 1 worker between.
    runs = 200 if quick else 1000
    tag = f"quick_paper_{runs}" if quick else f"paper_{runs}"
    pairs = 1 if quick else PAIRS
    walls: dict[str, list[float]] = {"base2": [], "head2": [], "head1": []}
    cpus: dict[str, list[float]] = {"base2": [], "head2": [], "head1": []}
    serial: dict[str, list[float]] = {"head2": [], "head1": []}

    def campaign(tree: Path, key: str, jobs: int) -> float:
        res = run_cli(campaign_text(runs=runs, root=tree), jobs=jobs, root=tree)
        walls[key].append(res["wall_s"])
        cpus[key].append(res["cpu_s"])
        phases = res["timings_s"]
        if key in serial and {"simulate_s", "after_runs_s"} <= phases.keys():
            # What the workers do not run: start-up, reading the results, the summary.
            serial[key].append(res["wall_s"] - phases["simulate_s"] - phases["after_runs_s"])
        return res["wall_s"]

    for i in range(pairs):
        order = [(base_root, "base2", 2), (ROOT, "head2", 2), (ROOT, "head1", 1)]
        for tree, key, jobs in order if i % 2 == 0 else order[::-1]:
            campaign(tree, key, jobs)
    w_base, w_head, w_one = (med(walls[k]) for k in ("base2", "head2", "head1"))
    add(f"{tag}_jobs2_wall", w_head, "s")
    add(f"base_{tag}_jobs2_wall", w_base, "s")
    add(f"{tag}_speedup_over_base_jobs2", w_base / w_head, "x")
    run_steps = runs * K_PAPER
    loop_head = w_head * CORES / run_steps
    loop_base = w_base * CORES / run_steps
    add(f"{tag}_loop_per_run_step", loop_head * 1e6, "us")
    add(f"base_{tag}_loop_per_run_step", loop_base * 1e6, "us")
    add(f"{tag}_loop_over_exact_solve", loop_head / solve_head, "x", "lower")
    add(f"base_{tag}_loop_over_exact_solve", loop_base / solve_base, "x", "lower")
    add(f"{tag}_loop_over_exact_solve_campaign", loop_head / own_head, "x", "lower")
    add(f"base_{tag}_loop_over_exact_solve_campaign", loop_base / own_base, "x", "lower")
    # The same from the CPU time of the command and its workers: what the run-steps cost on
    # cores the campaign had to itself, which wall x cores overstates on a loaded machine.
    c_base, c_head = med(cpus["base2"]), med(cpus["head2"])
    add(f"{tag}_jobs2_cpu", c_head, "s")
    add(f"base_{tag}_jobs2_cpu", c_base, "s")
    add(f"{tag}_cpu_speedup_over_base_jobs2", c_base / c_head, "x")
    add(f"{tag}_cpu_per_run_step", c_head / run_steps * 1e6, "us")
    add(f"base_{tag}_cpu_per_run_step", c_base / run_steps * 1e6, "us")
    add(f"{tag}_cpu_over_exact_solve", c_head / run_steps / solve_head, "x", "lower")
    add(f"base_{tag}_cpu_over_exact_solve", c_base / run_steps / solve_base, "x", "lower")
    add(f"{tag}_cpu_over_exact_solve_campaign", c_head / run_steps / own_head, "x", "lower")
    add(f"{tag}_jobs1_wall", w_one, "s")
    add(f"{tag}_jobs1_cpu", med(cpus["head1"]), "s")
    add(f"{tag}_speedup_jobs2_over_jobs1", w_one / w_head, "x")
    if pairs > 1:
        worst = min(a / b for a, b in zip(walls["head1"], walls["head2"], strict=True))
        add(f"{tag}_speedup_jobs2_over_jobs1_worst_pair", worst, "x")
    if serial["head1"] and serial["head2"]:
        # Amdahl's bounds from the serial part: the 2-worker speed-up if the simulation and
        # after-runs phases of the 1-worker run halved exactly (at most), and the loop ÷ solve
        # ratio if every run-step cost only its exact solve (at least).
        s1, s2 = med(serial["head1"]), med(serial["head2"])
        add(f"{tag}_jobs1_serial", s1, "s")
        add(f"{tag}_jobs2_serial", s2, "s")
        add(f"{tag}_speedup_jobs2_over_jobs1_bound", w_one / (s1 + (w_one - s1) / CORES), "x")
        add(f"{tag}_loop_over_exact_solve_floor", s2 * CORES / run_steps / solve_head + 1.0,
            "x", "lower")  # fmt: skip

    rss = run_cli(campaign_text(runs=10_000, duration_s=2.0), jobs=2)
    add("peak_rss_10000x2s", rss["peak_rss_bytes"] / 2**20, "MB")
    add("wall_10000x2s_jobs2", rss["wall_s"], "s")
    return recs


def _print_profile(res: dict, title: str) -> None:
    print(f"\n{title}: R = {res['R']} x {res['groups']} groups, {res['run_steps']} run-steps, "
          f"{res['total_us_per_run_step']:.2f} µs per run-step under cProfile")  # fmt: skip
    for label, us in res["stages_us_per_run_step"].items():
        print(f"  {label:<62} {us:9.3f} µs")
    print("  top functions by own time (µs per run-step, calls):")
    for row in res["top"][:15]:
        print(f"    {row['function']:<60} {row['tottime_us']:9.3f} {row['calls']:>9}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--profile", nargs="*", type=int, metavar="R",
                        help="only profile groups of R runs (64 runs each; default 1 32 1000)")
    parser.add_argument("--tree", choices=("head", "base", "both"), default="both")
    parser.add_argument("--json", type=Path, help="write the profiles as JSON here")
    args = parser.parse_args()
    if args.profile is not None:
        trees = {"head": [("HEAD", ROOT)], "base": [(BASE_COMMIT, baseline_root())]}
        chosen = trees["base"] + trees["head"] if args.tree == "both" else trees[args.tree]
        out = {}
        for R in args.profile or (1, 32, 1000):
            groups = max(1, 64 // R)
            for name, tree in chosen:
                res = child(tree, "profile", R=R, groups=groups)
                out[f"{name}:R{R}"] = res
                _print_profile(res, name)
        if args.json:
            args.json.write_text(json.dumps(out, indent=1) + "\n")
        return
    for rec in run(quick=args.quick):
        print(f"{rec['name']:<52} {rec['value']:>14.4g} {rec['unit']}")


if __name__ == "__main__":
    main()
