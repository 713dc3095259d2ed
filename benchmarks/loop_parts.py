"""Where the compiled loop's time goes, part by part (cProfile cannot see inside a kernel).

Plain script: ``python -m benchmarks.loop_parts [--runs R] [--rounds N]``. It records the
arguments and the outputs of one :func:`ncsverify.sim._loop_numba.run_loop` call (the first R
runs of ``paper-acceleration``, 2,000 steps), then times variants of the kernel that each leave
one part out and read that part's results from the recorded outputs instead, so every variant
follows the same trajectory (checked: each variant's outputs equal the full kernel's bit for
bit) and the difference to the full kernel is what that part costs in context:

* ``box (11)``: the controller's box over the history it holds;
* ``Problem 2 solve``: ``solve_run`` (the exact solve of the step's Problem 2);
* ``plant sub-steps``: the drivetrain's sub-steps, regions and resets over the sample.

The variants are compiled from the kernel's source with the part's statement replaced (an
error if the statement is not found: the script follows the kernel's text), into a temporary
folder, uncached. Parts overlap in the processor's pipeline, so the differences need not add
up to the whole. Medians of ``--rounds`` rounds, the variants interleaved in each round.
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
KERNEL = ROOT / "ncsverify" / "sim" / "_loop_numba.py"
CAMPAIGN = ROOT / "campaigns" / "paper-acceleration.toml"

#: (part, the kernel's statement, what the variant does instead: read the recorded result).
PARTS = (
    ("box (11)",
     "            _box(X[i], U[i], k, a_max, b_max, wu, sc_arrival[i], True,",
     "            if False: _box(X[i], U[i], k, a_max, b_max, wu, sc_arrival[i], True,"),
    ("Problem 2 solve",
     "            u, c, lm, lmw, st, fb, wk = solve_run(vec, pr, ws, P, px, rw, lw, lb, frac,\n"
     "                                                  max_rounds, L, nl, tmp)  # fmt: skip",
     "            u, c, lm, lmw = U[i, k + 1], cost[i, k], lam[i, k], lam_w[i, k]\n"
     "            st, fb, wk = status[i, k], fallback[i, k], work[i, k]"),
    ("plant sub-steps",
     "                pc = substeps_run(xs, ua, pc, n_sub, pA[t], pB[t], pf[t], reg)",
     "                pc = piece[i, k]\n"
     "                for q in range(n):\n"
     "                    xs[q] = X[i, k + 2, q]"),
)  # fmt: skip


def _recorded_call(runs: int) -> tuple[list, list]:
    """``run_loop``'s arguments before and after its call for the first ``runs`` runs."""
    from ncsverify import _kernels
    from ncsverify.campaign.expand import expand
    from ncsverify.campaign.schema import load_campaign
    from ncsverify.runner.batch import simulate_group

    module = _kernels.load("ncsverify.sim._loop_numba")
    kernel = module.run_loop
    seen: dict[str, list] = {}

    def recording(*args):
        seen["before"] = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
        result = kernel(*args)
        seen["after"] = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
        return result

    module.run_loop = recording
    try:
        simulate_group(list(expand(load_campaign(CAMPAIGN), range(runs))))
    finally:
        module.run_loop = kernel
    if "after" not in seen:
        raise RuntimeError("the campaign's loop did not take the compiled path")
    return seen["before"], seen["after"]


def _variants(folder: Path) -> dict:
    """The full kernel and one variant per part, compiled uncached from ``folder``."""
    source = KERNEL.read_text().replace("cache=True", "cache=False")
    texts = {"full kernel": source}
    for part, statement, instead in PARTS:
        if source.count(statement) != 1:
            raise RuntimeError(f"{part}: the kernel's statement was not found once:\n{statement}")
        texts[part] = source.replace(statement, instead)
    sys.path.insert(0, str(folder))
    modules = {}
    for i, (name, text) in enumerate(texts.items()):
        (folder / f"_loop_part_{i}.py").write_text(text)
        modules[name] = importlib.import_module(f"_loop_part_{i}")
    return modules


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    before, after = _recorded_call(args.runs)
    R, K = before[2].shape  # meas (R, K)
    with tempfile.TemporaryDirectory(prefix="ncsv-loop-parts-") as tmp:
        modules = _variants(Path(tmp))

        def call(module, start):
            data = [a.copy() if isinstance(a, np.ndarray) else a for a in start]
            t0 = time.perf_counter()
            module.run_loop(*data)
            return time.perf_counter() - t0, data

        # The full kernel starts from the inputs; a variant from the recorded outputs, which
        # hold the results of the part it leaves out.
        starts = {name: before if name == "full kernel" else after for name in modules}
        for name, module in modules.items():
            _, out = call(module, starts[name])
            same = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(out, after, strict=True)
                       if isinstance(a, np.ndarray))  # fmt: skip
            if not same:
                raise RuntimeError(f"{name}: the outputs differ from the full kernel's")
        times: dict[str, list[float]] = {name: [] for name in modules}
        for _ in range(args.rounds):
            for name, module in modules.items():
                times[name].append(call(module, starts[name])[0])
    us = {name: statistics.median(t) / (R * K) * 1e6 for name, t in times.items()}
    full = us["full kernel"]
    print(f"run_loop, R = {R} runs x {K} steps, µs per run-step (median of {args.rounds}):")
    print(f"  {'full kernel':<20} {full:7.3f}")
    for part, _, _ in PARTS:
        print(f"  {part:<20} {full - us[part]:7.3f}   (the kernel without it: {us[part]:.3f})")


if __name__ == "__main__":
    main()
