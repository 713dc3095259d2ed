"""Falsification trials: optimise an encoding's coordinates until a counterexample appears or
the budget of simulations is spent, then shrink it.

Trial t of a falsification draws everything from ``SeedSequence(seed, spawn_key=(2, t))``
(a stream the campaign's runs, ``(1, i)``, and design, ``(0,)``, never use). With the
``segments`` encoding the budget is split evenly over the levels 4 → 8 → … → 64 segments, each
level's optimiser started from the previous level's best point (CMA-ES: its mean; the
cross-entropy method: its laws, repeated). Every generation is one batch of ``population``
simulations. A trial stops at its first counterexample: the simulations it took are the ARCH
"simulations to falsify".
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ncsverify._validation import check_choice, check_int
from ncsverify.falsify.encoding import ENCODINGS, SEGMENT_LEVELS, Bursts, Segments, iid
from ncsverify.falsify.objective import Evaluation, Problem
from ncsverify.falsify.optimize import OPTIMIZERS, CrossEntropy, make_optimizer
from ncsverify.falsify.shrink import DEFAULT_SHRINK_BUDGET, ShrinkResult, shrink

TRIALS_SPAWN_KEY = (2,)
DEFAULT_POPULATION = 16


@dataclass(slots=True, kw_only=True)
class TrialResult:
    """One trial: margin (score) against simulations, the best evaluation, and the shrinking."""

    trial: int
    history: list[tuple[int, float]] = field(default_factory=list)
    best: Evaluation | None = None
    simulations: int = 0
    falsified_at: int | None = None
    shrunk: ShrinkResult | None = None
    wall_per_generation_s: list[float] = field(default_factory=list)
    #: Simulations of the search that raised (evidence of nothing), and the first message.
    errored: int = 0
    first_error: str | None = None

    @property
    def falsified(self) -> bool:
        return self.falsified_at is not None


@dataclass(slots=True, kw_only=True)
class RunIndices:
    """Run indices, unique over a whole falsification (every simulation is a numbered run)."""

    next: int = 0

    def take(self, n: int) -> int:
        first = self.next
        self.next += n
        return first


def _levels(problem: Problem, encoding: str, optimizer: str) -> list[Segments | Bursts]:
    space = problem.space
    if optimizer == "random":
        return [iid(space)]
    if encoding == "bursts":
        return [Bursts(space=space)]
    return [Segments(space=space, segments=s) for s in SEGMENT_LEVELS if s <= space.n_messages]


def run_trial(
    problem: Problem,
    *,
    trial: int,
    seed: int,
    optimizer: str,
    encoding: str,
    budget: int,
    population: int = DEFAULT_POPULATION,
    indices: RunIndices,
    shrink_budget: int = DEFAULT_SHRINK_BUDGET,
    progress: Callable[[str], None] | None = None,
) -> TrialResult:
    """One trial (see the module docstring)."""
    import time

    check_choice("--optimizer", optimizer, OPTIMIZERS)
    check_choice("--encoding", encoding, ENCODINGS)
    check_int("--budget", budget, minimum=1)
    check_int("--population", population, minimum=2)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(*TRIALS_SPAWN_KEY, trial)))
    result = TrialResult(trial=trial)
    levels = _levels(problem, encoding, optimizer)
    per_level = [budget // len(levels)] * len(levels)
    per_level[-1] += budget - sum(per_level)
    opt = None
    best_z: np.ndarray | None = None
    found: Evaluation | None = None
    for level, (enc, allowance) in enumerate(zip(levels, per_level, strict=True)):
        if level > 0 and best_z is not None and isinstance(levels[level - 1], Segments):
            prev = levels[level - 1]
            assert isinstance(prev, Segments)
            _, best_z = prev.refine(best_z)
            if isinstance(opt, CrossEntropy):
                opt = opt.refined(lambda v, p=prev: p.refine(v)[1])
            else:
                opt = make_optimizer(
                    optimizer, dim=enc.dim, rng=rng, population=population, x0=best_z
                )
        else:
            opt = make_optimizer(optimizer, dim=enc.dim, rng=rng, population=population)
        spent = 0
        while spent < allowance and found is None:
            z = opt.ask()[: allowance - spent]
            t0 = time.perf_counter()
            evals = problem.evaluate([enc.decode(x) for x in z], indices.take(len(z)))
            result.wall_per_generation_s.append(time.perf_counter() - t0)
            scores = np.array([e.score for e in evals])
            for e in evals:
                if e.row.get("outcome") == "error":
                    result.errored += 1
                    if result.first_error is None:
                        lines = str(e.row.get("error") or "").strip().splitlines()
                        result.first_error = lines[-1] if lines else "unknown error"
            if len(z) == population:
                opt.tell(z, scores)
            spent += len(z)
            result.simulations += len(z)
            i = int(np.argmin(scores))
            if result.best is None or scores[i] < result.best.score:
                result.best, best_z = evals[i], z[i]
            result.history.append((result.simulations, result.best.score))
            hits = [e for e in evals if e.falsified]
            if hits:
                # The simulations to falsify: those up to the first counterexample in the batch.
                first = next(k for k, e in enumerate(evals) if e.falsified)
                result.falsified_at = result.simulations - len(z) + first + 1
                found = min(hits, key=lambda e: e.score)
                result.best = found
        if found is not None:
            break
        if progress is not None and result.best is not None:
            progress(
                f"trial {trial}: level {level + 1}/{len(levels)}, best {result.best.score:.4g}"
            )
    if found is not None:
        result.shrunk = shrink(problem, found, next_index=indices.take, budget=shrink_budget)
    return result


@dataclass(frozen=True, slots=True, kw_only=True)
class Summary:
    trials: int
    falsified: int
    simulations_to_falsify: tuple[int, ...]

    @property
    def rate(self) -> float:
        return self.falsified / self.trials

    @property
    def mean(self) -> float | None:
        s = self.simulations_to_falsify
        return statistics.fmean(s) if s else None

    @property
    def median(self) -> float | None:
        s = self.simulations_to_falsify
        return float(statistics.median(s)) if s else None


def summarise(results: list[TrialResult]) -> Summary:
    sims = tuple(r.falsified_at for r in results if r.falsified_at is not None)
    return Summary(trials=len(results), falsified=len(sims), simulations_to_falsify=sims)
