"""Statistics over runs: Clopper–Pearson bounds on each invariant's violation probability.

Each checked run is a Bernoulli trial (violated or not) of the invariant under the campaign's
sampling distribution, so k violations in n checked runs bound the violation probability p with
the exact (Clopper–Pearson) interval (METHOD.md §8):

* one-sided (the default, the claim "p < target" is one-sided): upper bound
  ``beta.ppf(conf, k + 1, n − k)`` (1 when k = n), lower bound 0;
* two-sided: ``[beta.ppf(α/2, k, n − k + 1), beta.ppf(1 − α/2, k + 1, n − k)]`` with α = 1 − conf
  (equal to ``scipy.stats.binomtest(k, n).proportion_ci(conf, method="exact")``).

The number of runs needed to claim p < target is the smallest n whose upper bound, with the
observed k violations, is strictly below the target; for k = 0 one-sided it is the smallest
integer n > ln(1 − conf)/ln(1 − target) (the "rule of three" for conf = 0.95 is n ≈ 3/target).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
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


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantStats:
    """Evidence about one invariant over a campaign's runs.

    Attributes
    ----------
    checked : int
        Runs where the invariant was evaluated (pass flag not null; errored runs are excluded).
    violations : int
        Checked runs where it failed.
    p_hat : float
        violations / checked (NaN if nothing was checked).
    lower, upper : float
        Clopper–Pearson bounds at ``confidence`` (``sided``).
    runs_needed : int
        Smallest total number of checked runs with the observed violations (the rest clean)
        whose upper bound is below ``target_p``.
    more_runs_needed : int
        ``max(0, runs_needed − checked)``: clean runs still to add.
    gate_pass : bool or None
        None if the invariant does not gate (disabled or ``gate = false``); else True when no
        checked run violated it or ``upper < target_p``, and False otherwise — including when no
        run was checked (no evidence is not a pass).
    """

    name: str
    enabled: bool
    gate: bool
    target_p: float
    checked: int
    violations: int
    p_hat: float
    lower: float
    upper: float
    confidence: float
    sided: str
    runs_needed: int
    more_runs_needed: int
    gate_pass: bool | None

    def to_dict(self) -> dict[str, Any]:
        out = {f: getattr(self, f) for f in self.__slots__}  # type: ignore[attr-defined]
        out["p_hat"] = None if math.isnan(self.p_hat) else self.p_hat
        return out


def gate_passes(*, checked: int, violations: int, upper: float, target_p: float) -> bool:
    """The gate rule: evidence exists and (no violation, or the upper bound is below target)."""
    if checked == 0:
        return False
    return violations == 0 or upper < target_p


def invariant_stats(
    name: str,
    passed: Any,
    *,
    enabled: bool = True,
    gate: bool = True,
    target_p: float = 0.01,
    confidence: float = 0.95,
    sided: str = "one-sided",
) -> InvariantStats:
    """Statistics of one invariant from its per-run pass flags (True/False, NA = not checked)."""
    flags = pd.array(passed, dtype="boolean")
    checked_mask = ~flags.isna()
    checked = int(np.sum(checked_mask))
    violations = int(np.sum(~flags[checked_mask].to_numpy(dtype=bool)))
    low, high = clopper_pearson(violations, checked, confidence=confidence, sided=sided)
    needed = runs_needed(target_p, confidence=confidence, failures=violations, sided=sided)
    gated = enabled and gate
    return InvariantStats(
        name=name,
        enabled=enabled,
        gate=gate,
        target_p=target_p,
        checked=checked,
        violations=violations,
        p_hat=violations / checked if checked else math.nan,
        lower=low,
        upper=high,
        confidence=confidence,
        sided=sided,
        runs_needed=needed,
        more_runs_needed=max(0, needed - checked),
        gate_pass=gate_passes(checked=checked, violations=violations, upper=high, target_p=target_p)
        if gated
        else None,
    )


def campaign_stats(
    df: pd.DataFrame, invariants: Any, *, confidence: float = 0.95, sided: str = "one-sided"
) -> tuple[InvariantStats, ...]:
    """Per-invariant statistics from a results table (column ``<name>_pass`` per invariant).

    Parameters
    ----------
    df : DataFrame
        One row per run (``ncsverify.results``); a missing ``<name>_pass`` column counts as
        "never checked".
    invariants : iterable of InvariantSpec-like objects or mapping name -> options
        Each with ``name``, ``enabled``, ``gate``, ``target_p``.
    """
    items = invariants.values() if isinstance(invariants, Mapping) else invariants
    out = []
    for inv in items:
        column = f"{inv.name}_pass"
        flags = df[column] if column in df.columns else pd.Series([pd.NA] * len(df))
        if not inv.enabled:
            flags = pd.Series([pd.NA] * len(df))
        out.append(
            invariant_stats(
                inv.name,
                flags,
                enabled=inv.enabled,
                gate=inv.gate,
                target_p=inv.target_p,
                confidence=confidence,
                sided=sided,
            )
        )
    return tuple(out)
