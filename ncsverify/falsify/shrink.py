"""Shrinking a counterexample toward nominal while it stays one, under exact simulation.

Every step proposes candidates, simulates them (one batch per step, through the same engine as
the search) and accepts a proposal only if its run is still a counterexample (a target fails with
its assumptions held), so the result is a simulated counterexample, not an extrapolation:

1. **Delta debugging** (Zeller's ddmin) over the *events*: each channel's maximal runs of equal
   off-nominal messages (delay coordinate or loss), and each plant parameter off its nominal
   value. A subset of events is kept, the others reset to nominal; at granularity n the n chunks
   and their complements are tried in one batch. When no smaller subset violates, every kept
   event of several messages is cut in halves and ddmin runs again, down to single messages.
2. **Bisection toward nominal** of the kept values: first all together (the delays scaled by α on
   a grid of 7 points, twice: resolution 1/64), then each event alone (its value halved toward
   nominal, every event in one batch; the accepted halvings applied together if that still
   violates, else the best single one), for a few rounds.
3. **Merging adjacent events** of a channel: the later event takes the earlier's value (the
   sequence then has one segment fewer); batched and accepted like the halvings.

The number of simulations is capped (``budget``); the cost is reported.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ncsverify.falsify.objective import Evaluation, Problem
from ncsverify.falsify.space import Candidate

DEFAULT_SHRINK_BUDGET = 400
BISECTION_ROUNDS = 4
MERGE_ROUNDS = 3
_ALPHAS = np.arange(1, 8) / 8


@dataclass(frozen=True, slots=True, kw_only=True)
class Event:
    """An off-nominal part of a candidate: messages ``start:stop`` of ``channel`` (equal delay
    coordinate and loss flag), or (``channel = -1``) design dimension ``start``."""

    channel: int
    start: int
    stop: int


@dataclass(frozen=True, slots=True, kw_only=True)
class ShrinkResult:
    original: Evaluation
    shrunk: Evaluation
    simulations: int
    off_nominal_before: int
    off_nominal_after: int
    events_before: int
    events_after: int


class _Budget(Exception):
    pass


def normalised(problem: Problem, cand: Candidate, n_steps: int) -> Candidate:
    """The same run's candidate with what the run cannot see reset to nominal (messages beyond
    its horizon, loss flags of a channel that cannot lose), so events are only real ones."""
    space = problem.space
    delay = np.array(cand.delay_u)
    lost = np.array(cand.lost)
    delay[:, n_steps:] = 0.0
    lost[:, n_steps:] = False
    for c in range(2):
        if not space.support(cand.design_u, c).can_lose:
            lost[c] = False
    return cand.replace(delay_u=delay, lost=lost)


def events(problem: Problem, cand: Candidate) -> list[Event]:
    """The candidate's off-nominal events (see :class:`Event`), in a fixed order."""
    out = []
    for c in range(2):
        u, lost = cand.delay_u[c], cand.lost[c]
        off = (u > 0) | lost
        k, n = 0, u.size
        while k < n:
            if not off[k]:
                k += 1
                continue
            j = k + 1
            while j < n and off[j] and u[j] == u[k] and lost[j] == lost[k]:
                j += 1
            out.append(Event(channel=c, start=k, stop=j))
            k = j
    for i, d in enumerate(problem.space.dims):
        if d.nominal_u is not None and cand.design_u[i] != d.nominal_u:
            out.append(Event(channel=-1, start=i, stop=i + 1))
    return out


def _keep_only(problem: Problem, cand: Candidate, keep: Sequence[Event], all_: Sequence[Event]):
    kept = set(keep)
    delay, lost, design = np.array(cand.delay_u), np.array(cand.lost), np.array(cand.design_u)
    for e in all_:
        if e in kept:
            continue
        if e.channel < 0:
            design[e.start] = problem.space.dims[e.start].nominal_u
        else:
            delay[e.channel, e.start : e.stop] = 0.0
            lost[e.channel, e.start : e.stop] = False
    return cand.replace(design_u=design, delay_u=delay, lost=lost)


def _scaled(problem: Problem, cand: Candidate, alpha: float, only: Event | None = None):
    """Delay coordinates (and nominal-having design coordinates) moved to nominal + α·(value −
    nominal); loss flags unchanged. ``only``: just that event."""
    delay, design = np.array(cand.delay_u), np.array(cand.design_u)
    if only is None or only.channel >= 0:
        sl = (
            (slice(None), slice(None))
            if only is None
            else (only.channel, slice(only.start, only.stop))
        )
        delay[sl] = alpha * delay[sl]
    for i, d in enumerate(problem.space.dims):
        if d.nominal_u is not None and (only is None or (only.channel < 0 and only.start == i)):
            design[i] = d.nominal_u + alpha * (design[i] - d.nominal_u)
    return cand.replace(design_u=design, delay_u=delay)


def shrink(
    problem: Problem,
    found: Evaluation,
    *,
    next_index: Callable[[int], int],
    budget: int = DEFAULT_SHRINK_BUDGET,
) -> ShrinkResult:
    """Shrink ``found`` (a counterexample). ``next_index(n)`` reserves n run indices and returns
    the first."""
    from ncsverify.runner import n_steps as run_steps

    n_steps = run_steps(found.run)
    space = problem.space
    spent = 0
    current = found

    def test(cands: Sequence[Candidate]) -> list[Evaluation]:
        nonlocal spent
        if not cands:
            return []
        if spent + len(cands) > budget:
            raise _Budget
        spent += len(cands)
        return problem.evaluate(list(cands), next_index(len(cands)))

    start = normalised(problem, found.candidate, n_steps)
    if not (
        np.array_equal(start.delay_u, found.candidate.delay_u)
        and np.array_equal(start.lost, found.candidate.lost)
    ):
        (check,) = problem.evaluate([start], next_index(1))
        spent += 1
        if check.falsified:
            current = check
    before = events(problem, current.candidate)
    best = _Best(ev=current)
    try:
        _ddmin(problem, best, test)
        _bisect(problem, best, test)
        _merge(problem, best, test)
    except _Budget:
        pass  # best holds the last accepted counterexample
    current = best.ev
    return ShrinkResult(
        original=found, shrunk=current, simulations=spent,
        off_nominal_before=space.off_nominal(found.candidate, n_steps),
        off_nominal_after=space.off_nominal(current.candidate, n_steps),
        events_before=len(before), events_after=len(events(problem, current.candidate)),
    )  # fmt: skip


@dataclass(slots=True)
class _Best:
    """The last accepted (simulated) counterexample."""

    ev: Evaluation


def _split(items: Sequence[Event]) -> list[Event]:
    """Every message event of more than one message cut in two halves."""
    out = []
    for e in items:
        if e.channel >= 0 and e.stop - e.start > 1:
            mid = (e.start + e.stop) // 2
            out += [Event(channel=e.channel, start=e.start, stop=mid),
                    Event(channel=e.channel, start=mid, stop=e.stop)]  # fmt: skip
        else:
            out.append(e)
    return out


def _ddmin(problem: Problem, best: _Best, test) -> None:
    """ddmin over the events; when no subset of them still violates, over their halves (a
    burst shrinks to the messages that matter), down to single messages."""
    items = events(problem, best.ev.candidate)
    # Nothing kept: the nominal run itself may already violate.
    (nominal,) = test([_keep_only(problem, best.ev.candidate, [], items)])
    if nominal.falsified:
        best.ev = nominal
        return
    while items:
        items = _ddmin_level(problem, best, items, test)
        finer = _split(items)
        if len(finer) == len(items):
            return
        items = finer


def _ddmin_level(problem: Problem, best: _Best, items: list[Event], test) -> list[Event]:
    cand, all_items = best.ev.candidate, list(items)
    n = 2
    while len(items) >= 2:
        size = len(items)
        n = min(n, size)
        chunks = [items[(i * size) // n : ((i + 1) * size) // n] for i in range(n)]
        subsets = list(chunks)
        if n > 2:
            subsets += [[e for j, ch in enumerate(chunks) if j != i for e in ch] for i in range(n)]
        evals = test([_keep_only(problem, cand, s, all_items) for s in subsets])
        hit = next((i for i, ev in enumerate(evals) if ev.falsified), None)
        if hit is not None:
            items, best.ev = subsets[hit], evals[hit]
            n = 2 if hit < n else max(n - 1, 2)
            continue
        if n >= size:
            break
        n = min(2 * n, size)
    return items


def _accept_batch(problem: Problem, current: Evaluation, proposals, test) -> Evaluation | None:
    """Test proposals (candidates) one per event, then all successful ones combined."""
    if not proposals:
        return None
    evals = test([p for _, p in proposals])
    good = [(ev, apply) for ev, (apply, _) in zip(evals, proposals, strict=True) if ev.falsified]
    if not good:
        return None
    if len(good) > 1:
        combined = current.candidate
        for _, apply in good:
            combined = apply(combined)
        (ev,) = test([combined])
        if ev.falsified:
            return ev
    return min((ev for ev, _ in good), key=lambda e: e.score)


def _bisect(problem: Problem, best: _Best, test) -> None:
    # All values together: α on a grid of 7 points, then 7 points between the grid point
    # below the smallest violating α and it.
    evals = test([_scaled(problem, best.ev.candidate, a) for a in _ALPHAS])
    hit = next((i for i, ev in enumerate(evals) if ev.falsified), None)
    if hit is not None:
        best.ev, a1 = evals[hit], float(_ALPHAS[hit])
        finer = (a1 - 1 / 8 + _ALPHAS / 8) / a1
        evals = test([_scaled(problem, best.ev.candidate, r) for r in finer])
        hit = next((i for i, ev in enumerate(evals) if ev.falsified), None)
        if hit is not None:
            best.ev = evals[hit]
    for _ in range(BISECTION_ROUNDS):
        current = best.ev
        evs = events(problem, current.candidate)
        proposals = []
        for e in evs:
            if e.channel >= 0 and not np.any(current.candidate.delay_u[e.channel, e.start]):
                continue  # a pure loss event: nothing to bisect

            def apply(c: Candidate, e: Event = e) -> Candidate:
                return _scaled(problem, c, 0.5, only=e)

            proposals.append((apply, apply(current.candidate)))
        accepted = _accept_batch(problem, current, proposals, test)
        if accepted is None:
            break
        best.ev = accepted


def _merge(problem: Problem, best: _Best, test) -> None:
    for _ in range(MERGE_ROUNDS):
        current = best.ev
        evs = [e for e in events(problem, current.candidate) if e.channel >= 0]
        proposals = []
        for a, b in itertools.pairwise(evs):
            if a.channel != b.channel or a.stop != b.start:
                continue

            def apply(c: Candidate, a: Event = a, b: Event = b) -> Candidate:
                delay, lost = np.array(c.delay_u), np.array(c.lost)
                delay[b.channel, b.start : b.stop] = delay[a.channel, a.start]
                lost[b.channel, b.start : b.stop] = lost[a.channel, a.start]
                return c.replace(delay_u=delay, lost=lost)

            proposals.append((apply, apply(current.candidate)))
        accepted = _accept_batch(problem, current, proposals, test)
        if accepted is None:
            break
        best.ev = accepted
