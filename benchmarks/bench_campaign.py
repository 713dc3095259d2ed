"""Campaign-level performance: wall time, worker scaling, run-count scaling, memory.

Plain script: ``python benchmarks/bench_campaign.py [--quick]``. ``run()`` returns a list of
``{"name", "value", "unit"}`` records.

Every figure runs the real command, ``python -m ncsverify run CAMPAIGN --no-report`` (all
invariants on, results written, kept traces re-simulated), in a fresh process, and measures its
wall time from the outside. Peak memory is the largest sum of resident set sizes over the command
and all its descendants (the loky workers), sampled from ``/proc`` every 50 ms (no psutil needed).
Campaign variants (run count, fidelity, simulated duration) are written as temporary copies of
``campaigns/paper-acceleration.toml`` with only those keys changed.

Figures (full mode):

* ``campaign_1000_sampled_jobs2_wall``: 1,000 runs x 10 s, sampled fidelity, ``--jobs 2``.
* ``campaign_1000_on_arrival_jobs2_wall`` and its ratio to the sampled one.
* ``campaign_1000_sampled_jobs1_wall`` and ``speedup_jobs2_over_jobs1``: 1 and 2 workers run
  alternately, ``PAIRS`` times each; walls are medians, the speed-up the ratio of the medians
  (``speedup_jobs2_over_jobs1_worst_pair``: the lowest ratio of one alternating pair).
* ``scaling_exponent_runs_100_to_10000``: slope of log(wall) against log(runs) over 100, 1,000
  and 10,000 runs, **2 s simulated each** (10 s runs would take ~5x longer for the 10,000
  point), ``--jobs 2``. The command's fixed cost (a 2-run campaign's wall time: start-up,
  per-worker design, loky) makes this slope < 1; ``scaling_exponent_runs_fixed_cost_subtracted``
  fits ``wall - fixed`` instead (1 = linear).
* ``campaign_10000_peak_rss``: peak memory of that 10,000-run campaign (summaries for all runs,
  traces for the kept ones).

Quick mode (``--quick``): 100 runs x 2 s sampled and on-arrival with ``--jobs 2``, and 1 vs 2
workers on 200 runs x 2 s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGN = ROOT / "campaigns" / "paper-acceleration.toml"
PAIRS = 5  # alternating 1-worker / 2-worker runs of the 1,000-run campaign


def campaign_text(
    *, runs: int, fidelity: str = "sampled", duration_s: float | None = None, root: Path = ROOT
) -> str:
    """The paper-acceleration campaign of the tree ``root`` with ``runs``, ``fidelity`` and
    optionally a duration."""
    text = (root / CAMPAIGN.relative_to(ROOT)).read_text()
    text, n1 = re.subn(r"(?m)^runs = \d+", f"runs = {int(runs)}", text)
    text, n2 = re.subn(r'(?m)^fidelity = "[^"]*"', f'fidelity = "{fidelity}"', text)
    if n1 != 1 or n2 != 1:
        raise RuntimeError(f"{CAMPAIGN} no longer has one 'runs =' and one 'fidelity =' line")
    if duration_s is not None:
        # The named acceleration (a 0 -> 30 km/h step at t = 0, 10 s) cut to duration_s: the
        # same reference samples; a simulation shorter than its reference is refused.
        named = '[reference]\nkind = "named"\nname = "acceleration"\n'
        if named not in text:
            raise RuntimeError(f"{CAMPAIGN} no longer uses the named acceleration reference")
        text = text.replace(
            named,
            '[reference]\nkind = "step"\nname = "acceleration"\nstart = 0.0\nend = 30.0\n'
            f"at_s = 0.0\nduration_s = {duration_s}\n",
        )
    return text


def _tree_rss_bytes(pid: int) -> int:
    """Resident set size of ``pid`` and all its descendants, from /proc (0 if gone)."""
    total, todo, seen = 0, [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) * 1024
                    break
            for task in Path(f"/proc/{p}/task").iterdir():
                children = (task / "children").read_text().split()
                todo.extend(int(c) for c in children)
        except (OSError, ValueError):
            continue
    return total


def run_cli(text: str, *, jobs: int, root: Path = ROOT) -> dict:
    """Run one campaign through the CLI; wall time (s), peak tree RSS (bytes), exit code, the
    CPU time (s, user + system) of the command and the workers it waited for, and the
    manifest's phase timings (``timings_s``; empty if the tree's manifest has none).

    ``root``: the source tree whose ncsverify runs (another one, e.g. a baseline's checkout, is
    put first on ``PYTHONPATH`` and made the working directory; this interpreter's packages)."""
    with tempfile.TemporaryDirectory(prefix="ncsv-bench-") as tmp:
        path = Path(tmp) / "campaign.toml"
        path.write_text(text)
        cmd = [sys.executable, "-m", "ncsverify", "run", str(path), "--jobs", str(jobs),
               "--out", str(Path(tmp) / "out"), "--no-report"]  # fmt: skip
        env = {**os.environ, "CI": "1"}  # no progress bar
        if root != ROOT:
            env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
        t0 = time.perf_counter()
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)  # fmt: skip
        peak = 0
        while proc.poll() is None:
            peak = max(peak, _tree_rss_bytes(proc.pid))
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        _, err = proc.communicate()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        if proc.returncode not in (0, 1):  # 1 = a gated invariant failed: a verdict
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{err.decode()}")
        try:
            manifest = json.loads((Path(tmp) / "out" / "manifest.json").read_text())
            timings = dict(manifest.get("timings_s") or {})
        except (OSError, ValueError):
            timings = {}
        return {"wall_s": wall, "peak_rss_bytes": peak, "exit_code": proc.returncode,
                "cpu_s": cpu, "timings_s": timings}  # fmt: skip


def _fit_exponent(xs, ys) -> float:
    lx = [math.log(x) for x in xs]
    ly = [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly, strict=True)) / sum(
        (a - mx) ** 2 for a in lx
    )


def run(*, quick: bool = False) -> list[dict]:
    recs: list[dict] = []

    def add(name, value, unit, better=None):
        rec = {"name": name, "value": float(value), "unit": unit}
        if better:
            rec["better"] = better
        recs.append(rec)

    if quick:
        s = run_cli(campaign_text(runs=100, duration_s=2.0), jobs=2)
        o = run_cli(campaign_text(runs=100, fidelity="on-arrival", duration_s=2.0), jobs=2)
        add("quick_campaign_100x2s_sampled_jobs2_wall", s["wall_s"], "s")
        add("quick_campaign_100x2s_on_arrival_jobs2_wall", o["wall_s"], "s")
        add("quick_on_arrival_over_sampled", o["wall_s"] / s["wall_s"], "x", "lower")
        one = run_cli(campaign_text(runs=200, duration_s=2.0), jobs=1)
        two = run_cli(campaign_text(runs=200, duration_s=2.0), jobs=2)
        add("quick_speedup_jobs2_over_jobs1_200x2s", one["wall_s"] / two["wall_s"], "x")
        return recs

    # 1 and 2 workers alternate, PAIRS times, so drifting load on the shared machine hits both;
    # the figures are the medians and the speed-up is the ratio of the medians.
    ones, twos = [], []
    for _ in range(PAIRS):
        ones.append(run_cli(campaign_text(runs=1000), jobs=1))
        twos.append(run_cli(campaign_text(runs=1000), jobs=2))
    s1 = statistics.median(r["wall_s"] for r in ones)
    s2 = statistics.median(r["wall_s"] for r in twos)
    add("campaign_1000_sampled_jobs2_wall", s2, "s")
    add("campaign_1000_sampled_jobs2_peak_rss",
        max(r["peak_rss_bytes"] for r in twos) / 2**20, "MB")  # fmt: skip
    add("campaign_1000_sampled_jobs1_wall", s1, "s")
    add("speedup_jobs2_over_jobs1", s1 / s2, "x")
    pair_ratios = [a["wall_s"] / b["wall_s"] for a, b in zip(ones, twos, strict=True)]
    add("speedup_jobs2_over_jobs1_worst_pair", min(pair_ratios), "x")
    o2 = run_cli(campaign_text(runs=1000, fidelity="on-arrival"), jobs=2)
    add("campaign_1000_on_arrival_jobs2_wall", o2["wall_s"], "s")
    add("on_arrival_over_sampled", o2["wall_s"] / s2, "x", "lower")
    # The command's fixed cost (start-up, controller design per worker, loky, kept traces of a
    # tiny campaign): subtracted for the second exponent, which measures how the work grows.
    fixed = run_cli(campaign_text(runs=2, duration_s=2.0), jobs=2)["wall_s"]
    add("campaign_2x2s_jobs2_wall_fixed_cost", fixed, "s")
    sizes = (100, 1000, 10000)
    walls = []
    for n in sizes:
        res = run_cli(campaign_text(runs=n, duration_s=2.0), jobs=2)
        walls.append(res["wall_s"])
        add(f"scaling_{n}x2s_jobs2_wall", res["wall_s"], "s")
        if n == 10000:
            add("campaign_10000x2s_peak_rss", res["peak_rss_bytes"] / 2**20, "MB")
    add("scaling_exponent_runs_100_to_10000", _fit_exponent(sizes, walls), "1", "lower")
    if all(w > fixed for w in walls):
        add("scaling_exponent_runs_fixed_cost_subtracted",
            _fit_exponent(sizes, [w - fixed for w in walls]), "1")  # fmt: skip
    # Per-run cost at scale (the fixed start-up of the command excluded by the two largest).
    add("scaling_marginal_ms_per_run_2s", (walls[2] - walls[1]) / (sizes[2] - sizes[1]) * 1e3,
        "ms")  # fmt: skip
    return recs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    for rec in run(quick=args.quick):
        print(f"{rec['name']:<44} {rec['value']:>14.4g} {rec['unit']}")


if __name__ == "__main__":
    main()
