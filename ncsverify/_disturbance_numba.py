"""Compiled fast paths of :func:`ncsverify.disturbance.feedback_box` and ``w_support_pm`` (numba).

Same formulas as the numpy reference (the box (11) as the hull over delay pairs, the exact support
of ``W`` (12)), one run at a time in scalar loops, so the per-step cost is a few microseconds per
run with no temporary (R, pairs, n, n) arrays. Every dot product and sum is formed as the
reference forms it (first term, then the others added left to right; the input sum of (11) over
all ``b`` lags with zero controls beyond ``b'``), so the results are the reference's bits
(tested with ``assert_array_equal``); each run is computed alone, so its bits do not depend on
the batch.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def pair_valid(x, r, u, last, bp):
    """Whether the pair with ``b' = bp`` whose state is ``x[r]`` and whose newest control is
    ``u[last]`` has a finite state and finite controls ``u[last − bp + 1 .. last]``."""
    for q in range(x.shape[1]):
        if not np.isfinite(x[r, q]):
            return False
    for lag in range(bp):
        if not np.isfinite(u[last - lag]):
            return False
    return True


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def pair_center(x, r, u, last, bp, b, imp, g, f_cum, q):
    """Coordinate ``q`` of the centre of the box (11) of the pair with ``b' = bp``: state
    ``x[r]``, controls ``u[last − lag]`` for ``lag < b'`` and zero for ``b' ≤ lag < b``:
    ``(I − A_d^b') x − Σ_lag g_lag u_lag − f_cum``, each sum from its first term, left to right
    (the reference's order). Inlined where it is called (numba counts the references of the
    arrays passed to a call)."""
    n = x.shape[1]
    s = imp[bp - 1, q, 0] * x[r, 0]
    for j in range(1, n):
        s = s + imp[bp - 1, q, j] * x[r, j]
    t = g[0, q] * u[last]
    for lag in range(1, b):
        uu = u[last - lag] if lag < bp else 0.0
        t = t + g[lag, q] * uu
    return s - t - f_cum[bp - 1, q]


@njit(cache=True, nogil=True, error_model="numpy")
def feedback_box_run(x, u, k, a, b, w, imp, g, f_cum, rad_cum, lo, hi, center):
    """:func:`feedback_box_batch` for one run: ``x`` (N, n), ``u`` (N,), ``w`` a float, the
    gains of its model (b, n, n), (b, n), (b, n), (b, n); fills ``lo``, ``hi`` (n,) (zeroed
    here); ``center`` (n,) is scratch."""
    n = x.shape[1]
    for q in range(n):
        lo[q] = 0.0
        hi[q] = 0.0
    for bp in range(1, b + 1):
        for ap in range(a + 1):
            m = k - ap - bp
            if m < 0:
                continue  # an index before 0 (its controls are then before 0 too)
            last = k - ap - 1  # u_{k−a'−1}, the pair's newest control
            if not pair_valid(x, m, u, last, bp):
                continue
            for q in range(n):
                center[q] = pair_center(x, m, u, last, bp, b, imp, g, f_cum, q)
            for q in range(n):
                rad = rad_cum[bp - 1, q] * w
                v = center[q] - rad
                if v < lo[q]:
                    lo[q] = v
                v = center[q] + rad
                if v > hi[q]:
                    hi[q] = v


@njit(cache=True, nogil=True, error_model="numpy")
def feedback_box_batch(x, u, k, a, b, w, imp, g, f_cum, rad_cum):
    """Hull of the feedback disturbance boxes over all delay pairs, per run.

    Parameters
    ----------
    x : (R, N, n); u : (R, N)
        History windows (NaN where unknown), entries up to ``k − 1`` used.
    k, a, b : int
        Current step in the window, delay bounds in samples.
    w : (R,)
        Half-width of ``Wu``.
    imp, g, f_cum, rad_cum : (R, b, n, n), (R, b, n), (R, b, n), (R, b, n)
        :class:`~ncsverify.disturbance.FeedbackGains` of each run's model.

    Returns
    -------
    lo, hi : (R, n)
    """
    r = x.shape[0]
    n = x.shape[2]
    lo = np.zeros((r, n))
    hi = np.zeros((r, n))
    center = np.empty(n)
    for i in range(r):
        feedback_box_run(x[i], u[i], k, a, b, w[i], imp[i], g[i], f_cum[i], rad_cum[i], lo[i],
                         hi[i], center)  # fmt: skip
    return lo, hi


@njit(cache=True, nogil=True, error_model="numpy")
def support_pm_run(P, bd, w, lo, hi, out):
    """:func:`support_pm_batch` for one run: ``bd``, ``lo``, ``hi`` (n,), ``w`` a float;
    fills ``out`` (2p,).

    Both directions in one pass: with ``c = −P_j`` every product is the negated product of
    ``+P_j`` (negation is exact), so ``max(c lo, c hi) = −min(P_j lo, P_j hi)`` (``min``
    keeping the first on a tie, as ``max`` does) and the segment's dot product is the negated
    one: the same values as computing ``−P_j`` on its own."""
    n = lo.shape[0]
    p = P.shape[0]
    for j in range(p):
        c = P[j, 0]
        a = c * lo[0]
        b = c * hi[0]
        seg = c * bd[0]
        box = max(a, b)
        box_neg = -min(a, b)
        for q in range(1, n):
            c = P[j, q]
            a = c * lo[q]
            b = c * hi[q]
            seg = seg + c * bd[q]
            box = box + max(a, b)
            box_neg = box_neg + -min(a, b)
        out[j] = abs(seg) * w + box
        out[p + j] = abs(seg) * w + box_neg


@njit(cache=True, nogil=True, error_model="numpy")
def support_pm_batch(P, bd, w, lo, hi):
    """``[h_W(P_j)]_j`` then ``[h_W(−P_j)]_j`` for ``W = Bd·[−w, w] ⊕ [lo, hi]``, per run.

    Shapes: P (p, n); bd, lo, hi (R, n); w (R,) -> (R, 2p).
    """
    r = lo.shape[0]
    out = np.empty((r, 2 * P.shape[0]))
    for i in range(r):
        support_pm_run(P, bd[i], w[i], lo[i], hi[i], out[i])
    return out
