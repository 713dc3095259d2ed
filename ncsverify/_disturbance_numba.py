"""Compiled fast paths of :func:`ncsverify.disturbance.feedback_box` and ``w_support_pm`` (numba).

Same formulas as the numpy reference (the box (11) as the hull over delay pairs, the exact support
of ``W`` (12)), one run at a time in scalar loops, so the per-step cost is a few microseconds per
run with no temporary (R, pairs, n, n) arrays. Dot products are summed sequentially, so results
differ from the reference's ``einsum`` by rounding only (tests compare to 1e-12); each run is
computed alone, so its bits do not depend on the batch.
"""

from __future__ import annotations

import numpy as np
from numba import njit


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
        for bp in range(1, b + 1):
            for ap in range(a + 1):
                m = k - ap - bp
                if m < 0:
                    continue  # an index before 0 (its controls are then before 0 too)
                valid = True
                for q in range(n):
                    if not np.isfinite(x[i, m, q]):
                        valid = False
                for lag in range(bp):
                    if not np.isfinite(u[i, k - ap - lag - 1]):
                        valid = False
                if not valid:
                    continue
                for q in range(n):
                    s = 0.0
                    for j in range(n):
                        s += imp[i, bp - 1, q, j] * x[i, m, j]
                    t = 0.0
                    for lag in range(bp):
                        t += g[i, lag, q] * u[i, k - ap - lag - 1]
                    center[q] = s - t - f_cum[i, bp - 1, q]
                for q in range(n):
                    rad = rad_cum[i, bp - 1, q] * w[i]
                    v = center[q] - rad
                    if v < lo[i, q]:
                        lo[i, q] = v
                    v = center[q] + rad
                    if v > hi[i, q]:
                        hi[i, q] = v
    return lo, hi


@njit(cache=True, nogil=True, error_model="numpy")
def support_pm_batch(P, bd, w, lo, hi):
    """``[h_W(P_j)]_j`` then ``[h_W(−P_j)]_j`` for ``W = Bd·[−w, w] ⊕ [lo, hi]``, per run.

    Shapes: P (p, n); bd, lo, hi (R, n); w (R,) -> (R, 2p).
    """
    r, n = lo.shape
    p = P.shape[0]
    out = np.empty((r, 2 * p))
    for i in range(r):
        for sgn in range(2):
            for j in range(p):
                seg = 0.0
                box = 0.0
                for q in range(n):
                    c = P[j, q] if sgn == 0 else -P[j, q]
                    seg += c * bd[i, q]
                    box += max(c * lo[i, q], c * hi[i, q])
                out[i, sgn * p + j] = abs(seg) * w[i] + box
    return out
