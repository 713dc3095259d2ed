"""The objective of a falsification: the target invariant's margin on a candidate's run.

A candidate is evaluated by simulating its run with the campaign's engine and checking it with
the campaign's invariant options (``ncsverify.runner.simulate_runs``; a batch of candidates is
one lockstep simulation, and a run's row does not depend on the batch it is in). A guarantee or
requirement violated on a run where one of its assumptions (``DEPENDS_ON``: I9, the ages within
the design) failed says nothing about the method (docs/method.md §8), so it is no
counterexample: such a run scores ``ASSUMPTION_PENALTY`` plus the size of the assumption's
violation, worse than every run where the assumptions hold. A run that raised scores
``ERROR_SCORE``. With several targets (``gated``: every gated invariant) the objective is the
smallest of their scores; a run is a counterexample when a target fails its own check (margin
below −tolerance) with its assumptions held.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import pandas as pd

from ncsverify.campaign import CampaignSpec, RunSpec
from ncsverify.errors import ConfigError
from ncsverify.falsify.space import Candidate, SearchSpace
from ncsverify.invariants import DEPENDS_ON, INVARIANTS

ASSUMPTION_PENALTY = 1e3
ERROR_SCORE = 1e6


@dataclass(frozen=True, slots=True, kw_only=True)
class Evaluation:
    """One simulated candidate: its run, results row, score and whether it is a counterexample
    (``violated``: the targets that failed with their assumptions held)."""

    candidate: Candidate
    run: RunSpec
    row: dict[str, Any]
    score: float
    violated: tuple[str, ...]

    @property
    def falsified(self) -> bool:
        return bool(self.violated)


def resolve_targets(
    spec: CampaignSpec, invariants: Mapping[str, Mapping[str, Any]], name: str
) -> tuple[str, ...]:
    """The target invariants of ``--invariant NAME`` (``gated``: every enabled gated one)."""
    enabled = [n for n, o in invariants.items() if o.get("enabled", True)]
    if name == "gated":
        targets = tuple(n for n in enabled if spec.invariant(n).gated)
        if not targets:
            raise ConfigError("--invariant gated: the campaign gates no invariant")
        return targets
    if name not in INVARIANTS:
        raise ConfigError(f"--invariant must be one of {['gated', *INVARIANTS]}, got {name!r}")
    if name not in enabled:
        raise ConfigError(f"--invariant {name}: the campaign disables {name}")
    return (name,)


def _passed(row: Mapping[str, Any], name: str) -> bool | None:
    value = row.get(f"{name}_pass")
    if value is None or value is pd.NA:
        return None
    return bool(value)


def score_row(row: Mapping[str, Any], targets: Sequence[str]) -> tuple[float, tuple[str, ...]]:
    """``(score, violated targets)`` of one results row (see the module docstring)."""
    if row.get("outcome") == "error":
        return ERROR_SCORE, ()
    best, violated = math.inf, []
    for name in targets:
        margin = row.get(f"{name}_margin")
        if margin is None or (isinstance(margin, float) and math.isnan(margin)):
            continue  # not applicable on this run: no evidence either way
        broken = [a for a in DEPENDS_ON[name] if _passed(row, a) is False]
        if broken:
            worst = min(float(row[f"{a}_margin"]) for a in broken)
            best = min(best, ASSUMPTION_PENALTY + abs(worst))
            continue
        best = min(best, float(margin))
        if _passed(row, name) is False:
            violated.append(name)
    return (ERROR_SCORE if best == math.inf else best), tuple(violated)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Problem:
    """A campaign's search space, its invariant options and the targets."""

    space: SearchSpace
    invariants: Mapping[str, Mapping[str, Any]]
    targets: tuple[str, ...]

    def evaluate(self, candidates: Sequence[Candidate], first_index: int) -> list[Evaluation]:
        """Simulate ``candidates`` as one batch; run indices ``first_index, first_index + 1, …``."""
        from ncsverify.runner import simulate_runs

        runs = [self.space.to_run(c, first_index + i) for i, c in enumerate(candidates)]
        rows = simulate_runs(runs, self.invariants)
        out = []
        for cand, run, row in zip(candidates, runs, rows, strict=True):
            score, violated = score_row(row, self.targets)
            out.append(Evaluation(candidate=cand, run=run, row=row, score=score, violated=violated))
        return out
