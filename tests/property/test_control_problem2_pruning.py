"""The compiled minimiser's line pruning (``_problem2_numba._minimize``) against the numpy
reference ``minimize_pwl_sum``, which evaluates every line at every point: the same bits of the
minimiser and the minimum, the same convergence flag and the same round count (a column of the
golden tables), on line sets built to defeat the pruning's margin: near-ties a few ulps apart,
duplicated lines, lines crossing inside the bracket, magnitudes from 1e-300 to beyond 1e300
(overflow), signed zeros and infinite lines (docs/method.md §6.2).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ncsverify.control.problem2 import minimize_pwl_sum

kernel = pytest.importorskip("ncsverify.control._problem2_numba")

KINDS = ("plain", "near_ties", "duplicates", "huge", "tiny", "non_finite", "zeros")


def _lines(rng: np.random.Generator, kind: str, n_lines: int, centre: float):
    """Four terms of ``n_lines`` lines each, convex pieces with kinks near ``centre``."""
    S = rng.standard_normal((4, n_lines)) * 10.0 ** rng.integers(-3, 4, (4, 1))
    kinks = centre + rng.standard_normal((4, n_lines)) * 10.0 ** rng.integers(-12, 1, (4, 1))
    C = -S * kinks + rng.standard_normal((4, n_lines)) * 10.0 ** rng.integers(-14, 0, (4, 1))
    if kind == "near_ties":
        # Copies of one line moved by a few ulps, in slope, intercept or both.
        src = rng.integers(0, n_lines, (4, n_lines))
        steps = rng.integers(-4, 5, (2, 4, n_lines))
        rows = np.arange(4)[:, None]
        S = S[rows, src]
        C = C[rows, src]
        for _ in range(4):
            S = np.where(steps[0] > 0, np.nextafter(S, np.inf), S)
            S = np.where(steps[0] < 0, np.nextafter(S, -np.inf), S)
            C = np.where(steps[1] > 0, np.nextafter(C, np.inf), C)
            C = np.where(steps[1] < 0, np.nextafter(C, -np.inf), C)
            steps = steps - np.sign(steps)
    elif kind == "duplicates":
        src = rng.integers(0, max(1, n_lines // 2), (4, n_lines))
        rows = np.arange(4)[:, None]
        S, C = S[rows, src], C[rows, src]
    elif kind == "huge":
        scale = 10.0 ** rng.uniform(290, 308)
        S, C = S * scale, C * scale
    elif kind == "tiny":
        scale = 10.0 ** rng.uniform(-320, -290)
        S, C = S * scale, C * scale
    elif kind == "non_finite":
        bad = rng.random((4, n_lines)) < 0.15
        C = np.where(bad, rng.choice([np.inf, -np.inf], (4, n_lines)), C)
    elif kind == "zeros":
        S = np.where(rng.random(S.shape) < 0.4, rng.choice([0.0, -0.0], S.shape), S)
        C = np.where(rng.random(C.shape) < 0.4, rng.choice([0.0, -0.0], C.shape), C)
    return S, C


def _same(x: float, y: float) -> bool:
    """Bit equality of two floats, any NaN equal to any NaN."""
    if np.isnan(x) or np.isnan(y):
        return bool(np.isnan(x) and np.isnan(y))
    return bool(x == y and np.signbit(x) == np.signbit(y))


@settings(max_examples=600, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(KINDS), st.integers(1, 12))
def test_pruned_minimiser_gives_the_reference_bits_and_rounds(seed, kind, n_lines):
    rng = np.random.default_rng(seed)
    centre = float(rng.standard_normal() * 10.0 ** rng.integers(-2, 3))
    with np.errstate(all="ignore"):
        S, C = _lines(rng, kind, n_lines, centre)
    half = float(10.0 ** rng.uniform(-10, 3))
    lo, hi = centre - half * rng.uniform(0.1, 2.0), centre + half * rng.uniform(0.1, 2.0)
    with np.errstate(all="ignore"):
        u, f, conv, rounds = minimize_pwl_sum(S[None], C[None], [lo], [hi])
    # Where a NaN arises (inf − inf, 0 · inf) the reference's reductions and the kernel's scalar
    # maxima part (the kernel ignores a NaN after a term's first line), pruning or not: the
    # pruning itself keeps every line of a term with a non-finite or overflowing line.
    assume(not np.isnan(f[0]))
    width = max(n_lines, 3)
    L, nl, tmp = kernel.scratch(1, (width + 1) // 2)
    assert L.shape[-1] >= n_lines
    L[0, 0, :, :n_lines] = S
    L[0, 1, :, :n_lines] = C
    nl[0] = n_lines
    got = kernel._minimize(L, nl, lo, hi, np.linspace(0.0, 1.0, 5), 200, tmp)
    assert _same(got[0], u[0]) and _same(got[1], f[0]), (got, u[0], f[0])
    assert (got[2], got[3]) == (bool(conv[0]), int(rounds[0]))
