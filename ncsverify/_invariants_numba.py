"""Compiled verifier (numba): I4 and I8, one pass per run.

The numpy reference (``invariants._box_margin``, ``_coordinate_scale``, ``_i8``) builds
(R, K, n) and, for I8's exact maximin, (R, steps, candidates, lines) arrays. These kernels loop
over one run's steps with the lines in a scratch vector and perform the reference's
floating-point operations on the same operands: every value is a single subtraction, division,
multiplication or addition of the same inputs (no reassociation, no fused multiply-add), the
NaN decisions are the same (``np.max``/``np.min`` propagate a NaN; a NaN line offset is
``−inf``; a non-finite crossing is 0), and maxima and minima are exact. Only the order of a
reduction may differ, which can change nothing but the sign of a zero; both paths return +0
for a zero margin. So the two paths give the same bits (tested with hypothesis), whatever the
batch, since each run is computed alone.

Only coordinate 0 of a step whose open-mode prediction was used is skipped
(``invariants._frozen_coordinates``, docs/method.md §6.5).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def _max_propagating(m, v):
    """``np.maximum`` for a running maximum: NaN if either is NaN."""
    if m != m or v != v:
        return np.nan
    return v if v > m else m


@njit(cache=True, nogil=True, error_model="numpy")
def state_magnitude(X):
    """(R, n): each coordinate's largest finite magnitude over the run (``_state_magnitude``)."""
    R, N, n = X.shape
    out = np.zeros((R, n))
    for r in range(R):
        for k in range(N):
            for q in range(n):
                v = X[r, k, q]
                a = abs(v) if np.isfinite(v) else 0.0
                if a > out[r, q]:
                    out[r, q] = a
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def coordinate_scale(value, lo, hi, Bd, w, with_input, frozen, state, width_floor, state_floor):
    """(R, n) divisor of the box margins (``_coordinate_scale``).

    The width is ``hi − lo`` (I4), plus ``2 w |Bd|`` when ``with_input`` (I8's set W (12));
    ``state`` is :func:`state_magnitude`'s."""
    R, K, n = value.shape
    out = np.empty((R, n))
    two_w = 2.0 * w
    for r in range(R):
        for q in range(n):
            scale = -np.inf
            magnitude = -np.inf
            for k in range(K):
                skip = q == 0 and frozen[r, k]
                if skip:
                    width = 0.0
                    mag = 0.0
                else:
                    width = hi[r, k, q] - lo[r, k, q]
                    if with_input:
                        width = width + two_w * abs(Bd[r, k, q])
                    mag = abs(value[r, k, q])
                scale = _max_propagating(scale, width)
                magnitude = _max_propagating(magnitude, mag)
            floor = width_floor * (1.0 + magnitude)
            floor = _max_propagating(floor, state_floor * state[r, q])
            out[r, q] = _max_propagating(scale, floor)
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def box_margin(value, lo, hi, frozen, scale):
    """(R, K) signed distance to the nearest face, per coordinate over ``scale`` (I4's
    ``_box_margin``, before the NaN decision); a zero margin is +0."""
    R, K, n = value.shape
    out = np.empty((R, K))
    for r in range(R):
        for k in range(K):
            m = np.inf
            nan = False
            for q in range(n):
                if q == 0 and frozen[r, k]:
                    continue  # np.inf in the reference: never the minimum
                d_lo = value[r, k, q] - lo[r, k, q]
                d_hi = hi[r, k, q] - value[r, k, q]
                if d_lo != d_lo or d_hi != d_hi:
                    nan = True
                    continue
                per = (d_lo if d_lo < d_hi else d_hi) / scale[r, q]
                if per != per:
                    nan = True
                elif per < m:
                    m = per
            out[r, k] = np.nan if nan else m + 0.0
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def i8_maximin(e, lo, hi, Bd, w, frozen, scale):
    """(R, K) max over s ∈ [−w, w] of the lower envelope of the 2n lines of ``_i8`` (before the
    NaN decision), at the candidates ``−w``, ``w`` and every pairwise crossing clipped to the
    interval, in ``_i8``'s order (lower faces, then upper faces; pairs i < j row by row); a zero
    maximum is +0."""
    R, K, n = e.shape
    L = 2 * n
    out = np.empty((R, K))
    ak = np.empty(L)
    bk = np.empty(L)
    cand = np.empty(2 + L * (L - 1) // 2)
    for r in range(R):
        for k in range(K):
            for q in range(n):
                c = scale[r, q]
                if q == 0 and frozen[r, k]:
                    ak[q] = np.inf
                    ak[n + q] = np.inf
                    bk[q] = 0.0
                    bk[n + q] = 0.0
                    continue
                a_lo = (e[r, k, q] - lo[r, k, q]) / c
                a_hi = (hi[r, k, q] - e[r, k, q]) / c
                ak[q] = -np.inf if a_lo != a_lo else a_lo  # NaN data: a violation
                ak[n + q] = -np.inf if a_hi != a_hi else a_hi
                bk[q] = -Bd[r, k, q] / c
                bk[n + q] = Bd[r, k, q] / c
            cand[0] = -w
            cand[1] = w
            p = 2
            for i in range(L):
                for j in range(i + 1, L):
                    x = (ak[j] - ak[i]) / (bk[i] - bk[j])
                    if not np.isfinite(x):
                        x = 0.0
                    # np.clip(x, -w, w): max with the lower bound, then min with the upper.
                    x = x if x > -w else -w
                    cand[p] = x if x < w else w
                    p += 1
            # With finite slopes and w no line value can be NaN (the offsets are finite or
            # ±inf), so a candidate whose envelope reaches the best so far is left early: it
            # cannot raise the maximum. Otherwise every value is formed, to find a NaN.
            can_nan = not np.isfinite(w)
            for line in range(L):
                if not np.isfinite(bk[line]):
                    can_nan = True
            best = -np.inf
            nan = False
            for t in range(p):
                s = cand[t]
                env = np.inf
                for line in range(L):
                    v = ak[line] + bk[line] * s
                    if v != v:
                        nan = True
                        break
                    if v < env:
                        env = v
                        if not can_nan and env <= best:
                            break
                if nan:
                    break
                if env > best:
                    best = env
            out[r, k] = np.nan if nan else best + 0.0
    return out
