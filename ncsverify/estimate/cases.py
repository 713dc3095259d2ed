"""Limit states with closed-form failure probabilities, for validating the estimators.

* :class:`DelaySum` — "the sum of k consecutive delays, i.i.d. uniform on [0, τmax], exceeds
  ``threshold``": with ``u = delay/τmax`` the margin is ``t − Σ_{j<k} u_j`` (``t`` the threshold
  in units of τmax), and ``P(Σ u_j > t)`` is the Irwin–Hall tail, computed exactly in rational
  arithmetic by :func:`irwin_hall_tail`. Coordinates beyond the first k are inputs the margin
  ignores (the other delays of a run), which is what makes high-dimensional tilting hard.
* :class:`HalfSpace` — ``β − a·z/|a|`` in the standard-normal image ``z = Φ⁻¹(u)``:
  ``p = Φ(−β)``, the linear case of structural reliability (a first-order loop whose failure
  region is a half-space in its delay sequence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from scipy.special import ndtr, ndtri

from ncsverify._validation import check_in_range, check_int, check_positive
from ncsverify.errors import ConfigError


def irwin_hall_tail(k: int, t: Fraction | float) -> float:
    """``P(U_1 + … + U_k > t)`` for i.i.d. uniform [0, 1], exactly (rational arithmetic).

    ``1 − (1/k!) Σ_{j=0}^{⌊t⌋} (−1)^j C(k, j) (t − j)^k``, evaluated as the complementary sum
    from the upper end by symmetry (``Σ U > t`` iff ``Σ (1 − U) < k − t``), so that a tail near
    1e-7 is not the difference of two numbers near 1.
    """
    k = check_int("k", k, minimum=1)
    s = Fraction(k) - Fraction(t)
    if s <= 0:
        return 0.0
    if s >= k:
        return 1.0
    total = sum((-1) ** j * math.comb(k, j) * (s - j) ** k for j in range(math.floor(s) + 1))
    return float(Fraction(total) / math.factorial(k))


@dataclass(frozen=True, slots=True, kw_only=True)
class DelaySum:
    """Margin ``threshold − Σ_{j<k} u_j`` on a cube of ``dim ≥ k`` coordinates."""

    k: int
    threshold: float
    dim: int

    def __post_init__(self) -> None:
        check_int("k", self.k, minimum=1)
        check_positive("threshold", self.threshold)
        if check_int("dim", self.dim, minimum=1) < self.k:
            raise ConfigError(f"dim must be >= k={self.k}, got {self.dim}")

    @classmethod
    def with_probability(cls, p: float, *, k: int, dim: int) -> DelaySum:
        """The threshold whose exceedance probability is ``p`` (bisection on the exact tail)."""
        check_in_range("p", p, 0.0, 0.5, closed=False)
        lo, hi = k / 2.0, float(k)
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if irwin_hall_tail(k, Fraction(mid)) > p else (lo, mid)
        return cls(k=k, threshold=hi, dim=dim)

    @property
    def probability(self) -> float:
        return irwin_hall_tail(self.k, Fraction(self.threshold))

    def __call__(self, u: np.ndarray) -> np.ndarray:
        # Summed left to right, one column at a time: the same bits for any batch size.
        total = np.zeros(u.shape[0])
        for j in range(self.k):
            total = total + u[:, j]
        return self.threshold - total


@dataclass(frozen=True, slots=True, kw_only=True)
class HalfSpace:
    """Margin ``β − Σ_j z_j/√d`` with ``z = Φ⁻¹(u)``: ``P(margin < 0) = Φ(−β)``."""

    beta: float
    dim: int

    def __post_init__(self) -> None:
        check_positive("beta", self.beta)
        check_int("dim", self.dim, minimum=1)

    @classmethod
    def with_probability(cls, p: float, *, dim: int) -> HalfSpace:
        check_in_range("p", p, 0.0, 0.5, closed=False)
        return cls(beta=float(-ndtri(p)), dim=dim)

    @property
    def probability(self) -> float:
        return float(ndtr(-self.beta))

    def __call__(self, u: np.ndarray) -> np.ndarray:
        z = ndtri(np.clip(u, 1e-300, 1.0 - 2**-53))
        return self.beta - z.sum(axis=1) / math.sqrt(self.dim)
