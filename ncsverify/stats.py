"""Statistics over runs: Clopper–Pearson bounds on each invariant's violation probability.

Each checked run is a Bernoulli trial (violated or not) of the invariant under the campaign's
sampling distribution, so k violations in n checked runs bound the violation probability p with
the exact (Clopper–Pearson) interval (docs/method.md §8):

* one-sided (the default, the claim "p < target" is one-sided): upper bound
  ``beta.ppf(conf, k + 1, n − k)`` (1 when k = n), lower bound 0;
* two-sided: ``[beta.ppf(α/2, k, n − k + 1), beta.ppf(1 − α/2, k + 1, n − k)]`` with α = 1 − conf
  (equal to ``scipy.stats.binomtest(k, n).proportion_ci(conf, method="exact")``).

The number of runs needed to claim p < target is the smallest n whose upper bound, with the
observed k violations, is strictly below the target; for k = 0 one-sided it is the smallest
integer n > ln(1 − conf)/ln(1 − target) (the "rule of three" for conf = 0.95 is n ≈ 3/target).

Decisions (docs/method.md §8.1): a gate is PASS when the upper bound is below its target, FAIL
when the (one-sided) lower bound :func:`lower_bound` is above it or a hard invariant was violated,
else INCONCLUSIVE (:func:`fixed_decision`); with sequential stopping it is Wald's SPRT
(:class:`Sprt`), valid at any stopping time. Runs that raised are counted both ways and a gate
they could change is ``errored``; a guarantee is judged on the runs where its assumptions held
(:func:`campaign_stats`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.special import betaincinv  # the beta quantile; scipy.stats costs ~0.5 s to import

from ncsverify._validation import check_choice, check_in_range, check_int
from ncsverify.errors import ConfigError

SIDED = ("one-sided", "two-sided")


def _check(k: int, n: int, confidence: float, sided: str) -> None:
    check_int("n", n, minimum=0)
    check_int("k", k, minimum=0)
    if k > n:
        raise ConfigError(f"k must be <= n = {n}, got {k}")
    check_in_range("confidence", confidence, 0.0, 1.0, closed=False)
    check_choice("sided", sided, SIDED)


def clopper_pearson(
    k: int, n: int, *, confidence: float = 0.95, sided: str = "one-sided"
) -> tuple[float, float]:
    """Exact binomial confidence bounds ``(low, high)`` on p from k successes in n trials.

    ``n = 0`` gives the vacuous ``(0, 1)``. For ``sided = "one-sided"`` the interval is
    ``[0, high]`` with ``P(high ≥ p) ≥ confidence``.
    """
    _check(k, n, confidence, sided)
    if n == 0:
        return 0.0, 1.0
    alpha = 1.0 - confidence
    tail = alpha if sided == "one-sided" else alpha / 2.0
    high = 1.0 if k == n else float(betaincinv(k + 1, n - k, 1.0 - tail))
    if sided == "one-sided":
        return 0.0, high
    low = 0.0 if k == 0 else float(betaincinv(k, n - k + 1, tail))
    return low, high


def upper_bound(k: int, n: int, *, confidence: float = 0.95, sided: str = "one-sided") -> float:
    """The Clopper–Pearson upper bound on p (see :func:`clopper_pearson`)."""
    return clopper_pearson(k, n, confidence=confidence, sided=sided)[1]


def runs_needed(
    target_p: float, *, confidence: float = 0.95, failures: int = 0, sided: str = "one-sided"
) -> int:
    """Smallest n with ``upper_bound(failures, n) < target_p``.

    Parameters
    ----------
    target_p : float in (0, 1)
        The violation probability to be claimed below.
    failures : int
        Violations observed (or assumed); the remaining n − failures runs are clean.
    """
    check_in_range("target_p", target_p, 0.0, 1.0, closed=False)
    check_int("failures", failures, minimum=0)
    check_in_range("confidence", confidence, 0.0, 1.0, closed=False)
    check_choice("sided", sided, SIDED)

    def below(n: int) -> bool:
        return upper_bound(failures, n, confidence=confidence, sided=sided) < target_p

    # The upper bound decreases strictly in n for fixed k, so below() is False up to some n and
    # True from there on: bracket (lo False, hi True) and bisect.
    lo = failures  # upper_bound(k, k) = 1 >= target_p
    if failures == 0 and sided == "one-sided":
        # Closed form: 1 - (1 - conf)^(1/n) < p  <=>  n > ln(1 - conf)/ln(1 - p); a start only.
        hi = math.floor(math.log(1.0 - confidence) / math.log1p(-target_p)) + 1
        if hi - 1 > lo and not below(hi - 1):
            lo = hi - 1
    else:
        hi = 2 * failures + 1
    while not below(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if below(mid):
            hi = mid
        else:
            lo = mid
    return hi


def lower_bound(k: int, n: int, *, confidence: float = 0.95) -> float:
    """One-sided Clopper–Pearson lower bound: ``P(low ≤ p) ≥ confidence`` (0 when k = 0)."""
    _check(k, n, confidence, "one-sided")
    if k == 0 or n == 0:
        return 0.0
    return float(betaincinv(k, n - k + 1, 1.0 - confidence))


# ------------------------------------------------------------------------------- decisions
#: A gate's decision. ``errored``: the runs that raised could change it (counted as clean runs
#: it is one decision, as violations another), so the evidence does not decide the gate.
DECISIONS = ("pass", "fail", "inconclusive", "errored", "not-applicable", "not-gated", "disabled")
STOPPING = ("fixed", "sequential")


@dataclass(frozen=True, slots=True, kw_only=True)
class GateRule:
    """How one invariant's evidence becomes a decision.

    Attributes
    ----------
    target_p : float in [0, 1)
        The claim is "violation probability < target_p". 0 declares the invariant *hard*.
    hard : bool
        Any violation is a counterexample: the gate fails on the first one (implied by
        ``target_p = 0``, which can then never pass: no number of runs proves p = 0).
    confidence : float
        Fixed n: each one-sided Clopper–Pearson bound holds with this probability, so a PASS
        is wrong with probability ≤ 1 − confidence, and so is a FAIL. Sequential: α = 1 − confidence
        (the bound on a wrong PASS).
    sided : {"one-sided", "two-sided"}
        Fixed n: "two-sided" decides on the two-sided interval (each tail (1 − confidence)/2).
    stopping : {"fixed", "sequential"}
    beta : float
        Sequential: the probability of a FAIL when ``p ≤ target_p / indifference``.
    indifference : float > 1
        Sequential: the alternative is ``p1 = target_p / indifference``; between p1 and
        target_p either decision may be taken.
    """

    target_p: float
    hard: bool = False
    confidence: float = 0.95
    sided: str = "one-sided"
    stopping: str = "fixed"
    beta: float = 0.05
    indifference: float = 4.0

    def __post_init__(self) -> None:
        if self.target_p != 0.0:
            check_in_range("target_p", self.target_p, 0.0, 1.0, closed=False)
        check_in_range("confidence", self.confidence, 0.0, 1.0, closed=False)
        check_choice("sided", self.sided, SIDED)
        check_choice("stopping", self.stopping, STOPPING)
        check_in_range("beta", self.beta, 0.0, 1.0, closed=False)
        if not self.indifference > 1.0:
            raise ConfigError(f"indifference must be > 1, got {self.indifference!r}")

    @property
    def is_hard(self) -> bool:
        return self.hard or self.target_p == 0.0

    @property
    def alpha(self) -> float:
        return 1.0 - self.confidence


def decision_bounds(k: int, n: int, rule: GateRule) -> tuple[float, float]:
    """``(lower, upper)``: the bounds a fixed-n decision is taken on. One-sided, each holds with
    probability ``rule.confidence``; two-sided, the interval at ``rule.confidence``."""
    low, high = clopper_pearson(k, n, confidence=rule.confidence, sided=rule.sided)
    if rule.sided == "one-sided":
        low = lower_bound(k, n, confidence=rule.confidence)
    return low, high


def fixed_decision(k: int, n: int, rule: GateRule) -> str:
    """The three-valued decision from k violations in n checked runs (fixed sample size).

    PASS when the upper bound is below the target; FAIL when the lower bound is above it, or on
    any violation of a hard invariant; otherwise (and always when n = 0) INCONCLUSIVE.
    """
    if n == 0:
        return "inconclusive"
    if k and rule.is_hard:
        return "fail"
    low, high = decision_bounds(k, n, rule)
    if high < rule.target_p:
        return "pass"
    if low > rule.target_p:
        return "fail"
    return "inconclusive"


@dataclass(frozen=True, slots=True, kw_only=True)
class Sprt:
    """Wald's sequential probability ratio test of ``p ≥ p0`` against ``p ≤ p1 = p0/ρ``.

    ``log_lr[n]`` is the log likelihood ratio of p1 against p0 after the first n checked runs.
    Under any p ≥ p0 the ratio is a nonnegative supermartingale of mean ≤ 1, so by Ville's
    inequality it ever reaches 1/α with probability ≤ α: PASS there is wrong with probability ≤ α
    at *any* stopping time. Symmetrically, its inverse under p ≤ p1 ever reaches 1/β with
    probability ≤ β: FAIL at ``log_lr ≤ log β``. The decision is the first crossing.
    """

    p0: float
    p1: float
    alpha: float
    beta: float

    @classmethod
    def of(cls, rule: GateRule) -> Sprt:
        return cls(
            p0=rule.target_p, p1=rule.target_p / rule.indifference, alpha=rule.alpha,
            beta=rule.beta,
        )  # fmt: skip

    @property
    def pass_level(self) -> float:
        return math.log(1.0 / self.alpha)

    @property
    def fail_level(self) -> float:
        return math.log(self.beta)

    def log_lr(self, violated: np.ndarray) -> np.ndarray:
        """Cumulative log ratio after 0, 1, ..., n runs: shape (n + 1,)."""
        clean = math.log1p(-self.p1) - math.log1p(-self.p0)
        bad = math.log(self.p1 / self.p0)
        steps = np.where(np.asarray(violated, dtype=bool), bad, clean)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def decide(self, violated: np.ndarray) -> tuple[str, int | None]:
        """``(decision, n at decision)`` at the first crossing; undecided: inconclusive."""
        path = self.log_lr(violated)[1:]
        hits = np.flatnonzero((path >= self.pass_level) | (path <= self.fail_level))
        if not len(hits):
            return "inconclusive", None
        first = int(hits[0])
        return ("pass" if path[first] >= self.pass_level else "fail"), first + 1


def sequential_decision(violated: np.ndarray, rule: GateRule) -> tuple[str, int | None]:
    """The sequential decision over checked runs in run order: ``(decision, n at decision)``.

    A hard invariant fails at its first violation; a hard one with ``target_p = 0`` can never
    pass. Otherwise :class:`Sprt`.
    """
    v = np.asarray(violated, dtype=bool)
    if rule.is_hard and v.any():
        return "fail", int(np.argmax(v)) + 1
    if rule.target_p == 0.0:
        return "inconclusive", None
    return Sprt.of(rule).decide(v)


def decide(violated: np.ndarray, rule: GateRule) -> tuple[str, int | None]:
    """The decision of ``rule`` on the checked runs' violation flags (in run order)."""
    v = np.asarray(violated, dtype=bool)
    if rule.stopping == "sequential":
        return sequential_decision(v, rule)
    return fixed_decision(int(v.sum()), len(v), rule), None


def more_runs_to_decide(k: int, n: int, rule: GateRule) -> int:
    """Further clean runs after which the fixed-n decision would be PASS (0 if decided;
    -1 if no number of clean runs can make it pass: a hard invariant with a violation or
    ``target_p = 0``)."""
    if fixed_decision(k, n, rule) != "inconclusive":
        return 0
    if rule.target_p == 0.0:
        return -1
    return max(0, runs_needed(rule.target_p, confidence=rule.confidence, failures=k,
                              sided=rule.sided) - n)  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantStats:
    """Evidence about one invariant over a campaign's runs.

    Attributes
    ----------
    checked : int
        Runs where the invariant was evaluated (errored runs and runs where it does not apply
        are excluded).
    violations : int
        Checked runs where it failed.
    errored : int
        Runs that raised: evidence of nothing, counted neither way.
    p_hat : float
        violations / checked (NaN if nothing was checked).
    lower, upper : float
        Clopper–Pearson bounds: one-sided, each holds with probability ``confidence`` (the
        lower one is what a FAIL is decided on); two-sided, the interval at ``confidence``.
    runs_needed, more_runs_needed : int
        Smallest total number of checked runs with the observed violations (the rest clean)
        whose upper bound is below ``target_p``, and how many clean runs that still is.
    decision : str
        One of :data:`DECISIONS`. Only ``gated`` invariants (enabled, ``gate = true`` and
        applicable to the campaign's controller) decide the verdict.
    decided_at : int or None
        Sequential stopping: the number of checked runs at which the decision was reached.
    procedure : str
        ``"clopper-pearson"`` (fixed n) or ``"sprt"`` (sequential).
    excluded, violations_excluded : int
        Runs left out because one of the invariant's assumptions failed there, and how many of
        them violated it (:func:`campaign_stats`): evidence about the method only inside its
        assumptions.
    """

    name: str
    enabled: bool
    gate: bool
    applicable: bool
    hard: bool
    target_p: float
    checked: int
    violations: int
    errored: int
    p_hat: float
    lower: float
    upper: float
    confidence: float
    sided: str
    runs_needed: int
    more_runs_needed: int
    decision: str
    decided_at: int | None
    procedure: str
    excluded: int = 0
    violations_excluded: int = 0

    @property
    def gated(self) -> bool:
        return self.enabled and self.gate and self.applicable

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["p_hat"] = None if math.isnan(self.p_hat) else self.p_hat
        out["gated"] = self.gated
        return out


def invariant_stats(
    name: str,
    passed: Any,
    *,
    rule: GateRule,
    errored: int = 0,
    enabled: bool = True,
    gate: bool = True,
    applicable: bool = True,
) -> InvariantStats:
    """Statistics of one invariant from its per-run pass flags in run order (True/False, NA =
    not checked) and the number of runs that raised.

    The decision is taken twice, with the errored runs appended as clean runs and as
    violations; when the two differ the gate is ``errored``: those runs decide it.
    """
    flags = pd.array(passed, dtype="boolean")
    violated = ~flags[~flags.isna()].to_numpy(dtype=bool)
    checked, violations = len(violated), int(violated.sum())
    low, high = decision_bounds(violations, checked, rule)
    needed = (
        runs_needed(rule.target_p, confidence=rule.confidence, failures=violations,
                    sided=rule.sided)
        if rule.target_p else -1
    )  # fmt: skip
    decided_at = None
    if not enabled:
        decision = "disabled"
    elif not applicable:
        decision = "not-applicable"
    elif not gate:
        decision = "not-gated"
    else:
        best = decide(np.concatenate([violated, np.zeros(errored, bool)]), rule)
        worst = decide(np.concatenate([violated, np.ones(errored, bool)]), rule)
        decision = best[0] if best[0] == worst[0] else "errored"
        decided_at = best[1] if best == worst else None
    return InvariantStats(
        name=name, enabled=enabled, gate=gate, applicable=applicable, hard=rule.is_hard,
        target_p=rule.target_p, checked=checked, violations=violations, errored=errored,
        p_hat=violations / checked if checked else math.nan, lower=low, upper=high,
        confidence=rule.confidence, sided=rule.sided, runs_needed=needed,
        more_runs_needed=more_runs_to_decide(violations, checked, rule),
        decision=decision, decided_at=decided_at,
        procedure="sprt" if rule.stopping == "sequential" else "clopper-pearson",
    )  # fmt: skip


def campaign_stats(
    df: pd.DataFrame,
    invariants: Any,
    *,
    statistics: Any = None,
    not_applicable: frozenset[str] = frozenset(),
    depends_on: Mapping[str, tuple[str, ...]] | None = None,
) -> tuple[InvariantStats, ...]:
    """Per-invariant statistics from a results table (column ``<name>_pass`` per invariant).

    Parameters
    ----------
    df : DataFrame
        One row per run (``ncsverify.results``); rows are taken in ``run_index`` order, a
        missing ``<name>_pass`` column counts as "never checked", and rows with
        ``outcome == "error"`` as errored runs.
    invariants : iterable of InvariantSpec-like objects or mapping name -> options
        Each with ``name``, ``enabled``, ``gate``, ``target_p`` and optionally ``hard``.
    statistics : StatisticsSpec-like, optional
        ``confidence``, ``sided``, ``stopping``, ``beta``, ``indifference`` (defaults of
        :class:`GateRule` where absent).
    not_applicable : set of names
        Invariants that cannot apply to the campaign's controller: they do not gate.
    depends_on : mapping name -> assumptions
        A guarantee is claimed only under its assumptions, so it is judged on the runs where
        none of them was violated; the others are *excluded* from it (counted in
        ``excluded``, with the violations seen there in ``violations_excluded``). A run where
        an assumption was not checked is not excluded.
    """
    if "run_index" in df.columns:
        df = df.sort_values("run_index", kind="stable")
    errored = int((df["outcome"] == "error").sum()) if "outcome" in df.columns else 0
    settings = {
        key: getattr(statistics, key)
        for key in ("confidence", "sided", "stopping", "beta", "indifference")
        if statistics is not None and hasattr(statistics, key)
    }
    items = list(invariants.values() if isinstance(invariants, Mapping) else invariants)
    enabled = {inv.name for inv in items if inv.enabled}
    out = []
    for inv in items:
        flags = _flags(df, inv.name) if inv.enabled else _flags(df, "")
        assumptions = [a for a in (depends_on or {}).get(inv.name, ()) if a in enabled]
        outside = assumptions_failed(df, assumptions)
        violated_outside = int(((flags == False).fillna(False).to_numpy(bool) & outside).sum())  # noqa: E712
        rule = GateRule(target_p=inv.target_p, hard=bool(getattr(inv, "hard", False)), **settings)
        stats = invariant_stats(
            inv.name, flags.mask(outside), rule=rule, errored=errored, enabled=inv.enabled,
            gate=inv.gate, applicable=inv.name not in not_applicable,
        )  # fmt: skip
        out.append(dataclasses.replace(
            stats, excluded=int((outside & flags.notna().to_numpy(bool)).sum()),
            violations_excluded=violated_outside,
        ))  # fmt: skip
    return tuple(out)


def assumptions_failed(df: pd.DataFrame, assumptions: Sequence[str]) -> np.ndarray:
    """(runs,) bool, in the table's row order: some of ``assumptions`` was violated on the run
    (a run where an assumption was not checked does not count)."""
    out = np.zeros(len(df), dtype=bool)
    for name in assumptions:
        out |= (_flags(df, name) == False).fillna(False).to_numpy(bool)  # noqa: E712
    return out


def judged_violations(df: pd.DataFrame, name: str, assumptions: Sequence[str]) -> np.ndarray:
    """The violation flags a gate is judged on, in run order: the checked runs of ``name``
    where none of ``assumptions`` failed (as :func:`campaign_stats` judges them)."""
    if "run_index" in df.columns:
        df = df.sort_values("run_index", kind="stable")
    flags = _flags(df, name).mask(assumptions_failed(df, assumptions))
    return ~flags[~flags.isna()].to_numpy(dtype=bool)


def evidence_path(violated: np.ndarray, rule: GateRule, *, points: int = 200) -> dict[str, Any]:
    """The evidence after the first n checked runs, at up to ``points`` log-spaced n: the
    fixed-n bounds (``lower``, ``upper``) or, for a sequential rule, the SPRT's ``log_lr`` with
    its ``pass_level`` and ``fail_level``."""
    v = np.asarray(violated, dtype=bool)
    n = np.unique(np.geomspace(1, max(len(v), 1), points).round().astype(int))
    if rule.stopping == "sequential" and rule.target_p > 0:
        sprt = Sprt.of(rule)
        return {"n": n, "log_lr": sprt.log_lr(v)[n], "pass_level": sprt.pass_level,
                "fail_level": sprt.fail_level}  # fmt: skip
    k = np.cumsum(v)[n - 1]
    bounds = np.array([decision_bounds(int(a), int(b), rule) for a, b in zip(k, n, strict=True)])
    return {"n": n, "lower": bounds[:, 0], "upper": bounds[:, 1]}


def _flags(df: pd.DataFrame, name: str) -> pd.Series:
    """The nullable pass flags of ``name`` (all NA when the column is absent)."""
    column = f"{name}_pass"
    if column in df.columns:
        return df[column].astype("boolean").reset_index(drop=True)
    return pd.Series(pd.array([pd.NA] * len(df), dtype="boolean"))


def campaign_decision(stats: Sequence[InvariantStats], *, complete: bool = True) -> str:
    """The campaign verdict: ``fail`` if any gate fails; ``error`` if errored runs decide a
    gate or planned runs are missing; ``inconclusive`` if any gate is; else ``pass``."""
    decisions = {s.decision for s in stats if s.gated}
    if "fail" in decisions:
        return "fail"
    if "errored" in decisions or not complete:
        return "error"
    if "inconclusive" in decisions:
        return "inconclusive"
    return "pass"


#: Exit code of each campaign verdict (README, ``run --help``).
EXIT_CODES = {"pass": 0, "fail": 1, "inconclusive": 3, "error": 4}
