"""``python -m ncsverify falsify``: run the trials, write the folder, print the outcome.

Exit codes: 0 no counterexample found (not a proof), 1 a counterexample found, 2 bad input,
4 no counterexample found but some simulated runs raised (the search is incomplete).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ncsverify._preflight import check_writable_file, check_writable_folder
from ncsverify._validation import check_choice, check_int
from ncsverify.campaign import CampaignSpec
from ncsverify.errors import ConfigError
from ncsverify.falsify.encoding import ENCODINGS
from ncsverify.falsify.objective import Problem, resolve_targets
from ncsverify.falsify.optimize import OPTIMIZERS
from ncsverify.falsify.output import (
    junit_text,
    summary_record,
    terminal_text,
    write_folder,
)
from ncsverify.falsify.search import (
    DEFAULT_POPULATION,
    RunIndices,
    TrialResult,
    run_trial,
    summarise,
)
from ncsverify.falsify.shrink import DEFAULT_SHRINK_BUDGET
from ncsverify.falsify.space import SearchSpace
from ncsverify.results import utc_now, write_text_atomic

DEFAULT_BUDGET = 1500
DEFAULT_TRIALS = 10
#: Bounds on the flags (a typo such as --budget 15000000 is refused before any work).
MAX_BUDGET = 10**6
MAX_TRIALS = 1000


@dataclass(frozen=True, slots=True, kw_only=True)
class Settings:
    invariant: str = "gated"
    budget: int = DEFAULT_BUDGET
    optimizer: str = "cma"
    encoding: str = "segments"
    trials: int = DEFAULT_TRIALS
    seed: int | None = None
    population: int = DEFAULT_POPULATION
    shrink_budget: int = DEFAULT_SHRINK_BUDGET

    def __post_init__(self) -> None:
        check_choice("--optimizer", self.optimizer, OPTIMIZERS)
        check_choice("--encoding", self.encoding, ENCODINGS)
        for flag, value, top in (
            ("--budget", self.budget, MAX_BUDGET),
            ("--trials", self.trials, MAX_TRIALS),
            ("--population", self.population, 4096),
            ("--shrink-budget", self.shrink_budget, MAX_BUDGET),
        ):
            check_int(flag, value, minimum=1)
            if value > top:
                raise ConfigError(f"{flag} must be <= {top}, got {value}")
        if self.population < 2:
            raise ConfigError(f"--population must be >= 2, got {self.population}")
        if self.seed is not None:
            check_int("--seed", self.seed, minimum=0)


def default_out(spec: CampaignSpec, settings: Settings) -> Path:
    from ncsverify.runner import default_results_dir

    return default_results_dir(f"{spec.name}-falsify-{settings.invariant}")


def check_out(out: Path, junit: str | None) -> None:
    """Refuse an existing non-empty ``--out`` (results are never overwritten) or an unwritable
    place, before anything is simulated."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(
            f"--out {str(out)!r} exists and is not empty; remove it or give another --out"
        )
    check_writable_folder(out, f"--out {str(out)!r}")
    if junit:
        check_writable_file(junit, "--junit")


def falsify(
    spec: CampaignSpec,
    settings: Settings,
    *,
    progress: Callable[[str], None] | None = None,
) -> tuple[Problem, list[TrialResult]]:
    """Run every trial of a falsification."""
    from ncsverify.runner import invariant_options

    invariants = invariant_options(spec)
    targets = resolve_targets(spec, invariants, settings.invariant)
    problem = Problem(space=SearchSpace.from_campaign(spec), invariants=invariants, targets=targets)
    seed = spec.seed if settings.seed is None else settings.seed
    indices = RunIndices()
    results = []
    for trial in range(settings.trials):
        r = run_trial(
            problem, trial=trial, seed=seed, optimizer=settings.optimizer,
            encoding=settings.encoding, budget=settings.budget,
            population=settings.population, indices=indices,
            shrink_budget=settings.shrink_budget,
        )  # fmt: skip
        results.append(r)
        if progress is not None:
            state = f"falsified at {r.falsified_at}" if r.falsified else "not falsified"
            progress(f"trial {trial + 1}/{settings.trials}: {state} ({r.simulations} simulations)")
    return problem, results


def main(
    spec: CampaignSpec,
    settings: Settings,
    *,
    out: Path | None,
    junit: str | None,
    command_line: Sequence[str],
) -> int:
    """The command: exit 1 when a counterexample was found, else 0."""
    out = default_out(spec, settings) if out is None else out
    check_out(out, junit)
    started = utc_now()

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    problem, results = falsify(spec, settings, progress=say)
    summary = summarise(results)
    record = summary_record(
        problem, results, summary,
        {"invariant": settings.invariant, "budget": settings.budget,
         "optimizer": settings.optimizer, "encoding": settings.encoding,
         "trials": settings.trials, "seed": spec.seed if settings.seed is None else settings.seed,
         "population": settings.population, "shrink_budget": settings.shrink_budget},
    )  # fmt: skip
    write_folder(
        out, spec=spec, problem=problem, results=results, record=record,
        command_line=command_line, started_utc=started,
    )  # fmt: skip
    if junit:
        write_text_atomic(Path(junit), junit_text(problem, results, summary, out))
    print(terminal_text(problem, results, summary, out))
    if summary.falsified:
        return 1
    errored = [r for r in results if r.errored]
    if errored:
        total = sum(r.errored for r in errored)
        first = errored[0].first_error
        print(f"ncsverify falsify: {total} simulated runs raised (first: {first}); the search "
              "is incomplete", file=sys.stderr)  # fmt: skip
        return 4
    return 0
