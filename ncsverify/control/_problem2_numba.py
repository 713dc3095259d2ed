"""Compiled fast path of the exact Problem 2 solver (numba), one run at a time.

The same algorithm as the numpy reference in :mod:`ncsverify.control.problem2`
(:func:`~ncsverify.control.problem2.pwl_terms`, the interval of ``_intervals``,
:func:`~ncsverify.control.problem2.minimize_pwl_sum`, the fallbacks and λ), written as scalar
loops over one run so nothing is allocated per run and no numpy call is paid per step: at R = 1
the numpy path costs ~40 numpy calls per multi-section round, this one a few microseconds in all.

Why it is not bit-identical to the reference: the reference forms ``P z``, ``P B`` with a stacked
``matmul`` (BLAS, fused multiply-adds in its kernels), here they are plain sequential dot
products. Everything else follows the reference operation by operation. Tests
(``tests/property/test_control_problem2_numba.py``) compare the two on thousands of random
instances to 1e-12 and against HiGHS. Each run is computed alone, so a run's result is the same
bits whatever batch it is in (the property the runner's chunking relies on).

Compiled with ``cache=True``: the first import in a fresh environment compiles (a few seconds,
measured by ``python -m benchmarks``), later processes load the cached machine code.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_EPS = float(np.finfo(float).eps)
_INF = np.inf

# Status / Fallback codes (must match problem2.Status and problem2.Fallback).
_OPTIMAL, _INACCURATE, _INFEASIBLE = 0, 1, 2
_NONE, _NO_RAMP, _HOLD_SS = 0, 1, 2


@njit(cache=True, nogil=True, error_model="numpy")
def _sum4(a0, a1, a2, a3):
    """``a0 + a1 + a2 + a3`` in the order numpy's add.reduce sums a row of four (left to right,
    checked empirically against numpy 2.4; the tests compare the two solvers)."""
    return ((a0 + a1) + a2) + a3


@njit(cache=True, nogil=True, error_model="numpy")
def _terms_at(S, C, cnt, u, out):
    """out[t] = max_l S[t, l] u + C[t, l] (the four ε's at u)."""
    for t in range(4):
        m = S[t, 0] * u + C[t, 0]
        for j in range(1, cnt[t]):
            v = S[t, j] * u + C[t, j]
            if v > m:
                m = v
        out[t] = m


@njit(cache=True, nogil=True, error_model="numpy")
def _minimize(S, C, cnt, lo, hi, frac, max_rounds, f, dp, dm, pts):
    """Scalar version of minimize_pwl_sum for one run: (u, f, converged)."""
    grid = frac.shape[0] - 1
    a4 = np.empty(4)
    b4 = np.empty(4)
    c4 = np.empty(4)
    for t in range(4):
        ms = abs(S[t, 0])
        mc = abs(C[t, 0])
        for j in range(1, cnt[t]):
            if abs(S[t, j]) > ms:
                ms = abs(S[t, j])
            if abs(C[t, j]) > mc:
                mc = abs(C[t, j])
        a4[t] = ms
        b4[t] = mc
    s_mag = _sum4(a4[0], a4[1], a4[2], a4[3])
    c_mag = _sum4(b4[0], b4[1], b4[2], b4[3])
    tol = 16.0 * _EPS * (s_mag * max(abs(lo), abs(hi)) + c_mag)
    a = lo
    b = hi
    u_best = a
    f_best = 0.0
    for _ in range(max_rounds):
        for g in range(grid + 1):
            pts[g] = a + (b - a) * frac[g]
        pts[grid] = b
        for g in range(grid + 1):
            x = pts[g]
            for t in range(4):
                m = S[t, 0] * x + C[t, 0]
                for j in range(1, cnt[t]):
                    v = S[t, j] * x + C[t, j]
                    if v > m:
                        m = v
                smax = -_INF
                smin = _INF
                for j in range(cnt[t]):
                    if S[t, j] * x + C[t, j] == m:
                        if S[t, j] > smax:
                            smax = S[t, j]
                        if S[t, j] < smin:
                            smin = S[t, j]
                a4[t] = m
                b4[t] = smax
                c4[t] = smin
            f[g] = _sum4(a4[0], a4[1], a4[2], a4[3])
            dp[g] = _sum4(b4[0], b4[1], b4[2], b4[3])
            dm[g] = _sum4(c4[0], c4[1], c4[2], c4[3])
        ir = grid
        found = False
        for g in range(grid + 1):
            if dp[g] >= 0:
                ir = g
                found = True
                break
        il = max(ir - 1, 0)
        kink = (dm[ir] <= 0) or (ir == 0) or (not found)
        ua = pts[il]
        ub = pts[ir]
        fa = f[il]
        fb = f[ir]
        sa = dp[il]
        sb = dm[ir]
        if kink:
            uc = ub
        else:
            den = sa - sb
            uc = (fb - fa + sa * ua - sb * ub) / den if den != 0.0 else np.nan
            if not np.isfinite(uc):
                uc = ua
            uc = min(max(uc, ua), ub)
        _terms_at(S, C, cnt, uc, a4)
        f_c = _sum4(a4[0], a4[1], a4[2], a4[3])
        lower = max(fa + sa * (uc - ua), fb + sb * (uc - ub))
        done = (
            kink
            or (f_c - lower <= tol + 16.0 * _EPS * abs(lower))
            or (ub - ua <= 4.0 * _EPS * (abs(ua) + abs(ub)))
        )
        fmin = min(fa, fb)
        f_best = fb if kink else min(f_c, fmin)
        if kink or f_c <= fmin:
            u_best = uc
        else:
            u_best = ua if fa <= fb else ub
        if done:
            return u_best, f_best, True
        a = ua
        b = ub
    return u_best, f_best, False


@njit(cache=True, nogil=True, error_model="numpy")
def solve_batch(
    zb, zp, bd, x_pred0, qx_norm, v_now, alpha3, h_plus, h_minus, u_ss,
    rw, lw, lb, u_min, u_max, du_max, u_prev, x_min, x_max, ramp, frac, max_rounds,
):  # fmt: skip
    """Exact Problem 2 for every run; arrays as in ``Problem2Data`` (see the module docstring).

    ``zb`` (R, 2, p + nx) is ``[z0; B_d]`` times ``[P; Px]ᵀ`` and ``zp`` (R, 2, p) the same with
    ``Pᵀ``, formed by the caller exactly as the numpy reference forms them, so the lines and
    the interval here are the reference's bits.

    Returns
    -------
    u, cost, lam, lam_w : (R,) float
    status, fallback : (R,) int8
    """
    r, n = x_pred0.shape
    p = zp.shape[2]
    nx = zb.shape[2] - p
    width = max(2 * nx, 2 * p + 1, 2)
    S = np.empty((4, width))
    C = np.empty((4, width))
    cnt = np.empty(4, dtype=np.int64)
    cnt[0] = 2 * nx
    cnt[1] = 2
    cnt[2] = 2 * p + 1
    cnt[3] = 2 * p + 1
    g1 = frac.shape[0]
    f = np.empty(g1)
    dp = np.empty(g1)
    dm = np.empty(g1)
    pts = np.empty(g1)
    pz = np.empty(p)
    pb = np.empty(p)
    terms = np.empty(4)
    u_out = np.empty(r)
    cost_out = np.empty(r)
    lam_out = np.empty(r)
    lamw_out = np.empty(r)
    status = np.empty(r, dtype=np.int8)
    fallback = np.empty(r, dtype=np.int8)
    for i in range(r):
        # --- pwl_terms: the four ε's as maxima of lines in u -------------------------------
        for j in range(p):
            pz[j] = zb[i, 0, j]
            pb[j] = zb[i, 1, j]
        q = qx_norm[i]
        for j in range(nx):
            sz = zb[i, 0, p + j]
            sb = zb[i, 1, p + j]
            S[0, j] = sb  # (25a)
            C[0, j] = sz + q
            S[0, nx + j] = -sb
            C[0, nx + j] = q - sz
        S[1, 0] = rw  # (25b)
        C[1, 0] = -rw * u_ss[i]
        S[1, 1] = -rw
        C[1, 1] = rw * u_ss[i]
        c0 = alpha3[i] - v_now[i]
        S[3, 0] = 0.0  # (22) + (25d), and (23) + (25c) in the support form
        C[3, 0] = 0.0
        S[2, 0] = 0.0
        C[2, 0] = 0.0
        for j in range(p):
            S[3, 1 + j] = pb[j] * lb
            S[3, 1 + p + j] = -pb[j] * lb
            C[3, 1 + j] = (pz[j] + c0) * lb
            C[3, 1 + p + j] = (c0 - pz[j]) * lb
            S[2, 1 + j] = pb[j] * lw
            S[2, 1 + p + j] = -pb[j] * lw
            C[2, 1 + j] = ((pz[j] + c0) + h_plus[i, j]) * lw
            C[2, 1 + p + j] = ((c0 - pz[j]) + h_minus[i, j]) * lw
        # --- the feasible interval: box, rate, states (20); with the ramp rows (22)+(18) ---
        lo = max(u_min[i], u_prev[i] - du_max[i])
        hi = min(u_max[i], u_prev[i] + du_max[i])
        bad = False
        for pass_ in range(2):
            for m in range(n):
                if pass_ == 0:
                    c = x_pred0[i, m]
                    d = bd[i, m]
                    s = x_max[i, m]
                else:
                    c = -x_pred0[i, m]
                    d = -bd[i, m]
                    s = -x_min[i, m]
                if d > 0:
                    t = (s - c) / d
                    if not np.isnan(t) and t < hi:
                        hi = t
                elif d < 0:
                    t = (s - c) / d
                    if not np.isnan(t) and t > lo:
                        lo = t
                elif d == 0 and c > s:
                    bad = True
        if bad:
            hi = -_INF
        slack = ramp[i] + v_now[i] - alpha3[i]
        lo_r = lo
        hi_r = hi
        bad_r = ramp[i] < 0
        for sgn in range(2):
            for j in range(p):
                c = zp[i, 0, j] if sgn == 0 else -zp[i, 0, j]
                d = zp[i, 1, j] if sgn == 0 else -zp[i, 1, j]
                if d > 0:
                    t = (slack - c) / d
                    if not np.isnan(t) and t < hi_r:
                        hi_r = t
                elif d < 0:
                    t = (slack - c) / d
                    if not np.isnan(t) and t > lo_r:
                        lo_r = t
                elif d == 0 and c > slack:
                    bad_r = True
        if bad_r:
            hi_r = -_INF
        ok_ramp = lo_r <= hi_r
        ok_n = lo <= hi
        # --- solve, or fall back (METHOD.md §6.4) -------------------------------------------
        conv = True
        if ok_ramp:
            fb = _NONE
            u, cost, conv = _minimize(S, C, cnt, lo_r, hi_r, frac, max_rounds, f, dp, dm, pts)
        elif ok_n:
            fb = _NO_RAMP
            u, cost, conv = _minimize(S, C, cnt, lo, hi, frac, max_rounds, f, dp, dm, pts)
        else:
            fb = _HOLD_SS
            u = min(max(u_ss[i], u_prev[i] - du_max[i]), u_prev[i] + du_max[i])
            u = min(max(u, u_min[i]), u_max[i])
            cost = 0.0
        _terms_at(S, C, cnt, u, terms)
        if fb == _HOLD_SS:
            cost = _sum4(terms[0], terms[1], terms[2], terms[3])
        # With a zero weight λ is not a term of the cost: the caller computes it (reference).
        lam = terms[3] / lb if lb > 0 else np.nan
        lam_w = terms[2] / lw if lw > 0 else np.nan
        # λ where (18) binds: report the ramp, not ramp + a few ulp (as the reference does).
        over = lam - ramp[i]
        if fb == _NONE and over > 0:
            mz = abs(zp[i, 0, 0])
            mb = abs(zp[i, 1, 0])
            for j in range(1, p):
                mz = max(mz, abs(zp[i, 0, j]))
                mb = max(mb, abs(zp[i, 1, j]))
            if over <= 16.0 * _EPS * (mz + mb * abs(u) + v_now[i]):
                lam = ramp[i]
        u_out[i] = u
        cost_out[i] = cost
        lam_out[i] = lam
        lamw_out[i] = lam_w
        fallback[i] = fb
        if ok_ramp:
            status[i] = _OPTIMAL if conv else _INACCURATE
        else:
            status[i] = _INFEASIBLE
    return u_out, cost_out, lam_out, lamw_out, status, fallback
