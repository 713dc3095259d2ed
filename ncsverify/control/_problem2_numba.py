"""Compiled fast path of the exact Problem 2 solver (numba), one run at a time.

The same algorithm as the numpy reference in :mod:`ncsverify.control.problem2`
(:func:`~ncsverify.control.problem2.pwl_terms`, the interval of ``_intervals``,
:func:`~ncsverify.control.problem2.minimize_pwl_sum`, the fallbacks and λ), written as scalar
loops over one run so nothing is allocated per run and no numpy call is paid per step: at R = 1
the numpy path costs ~40 numpy calls per multi-section round, this one a few microseconds in all.

Bit-identical to the reference: both form ``P z``, ``P B``, ``Px z``, ``Px B`` as dot products
summed in index order (:func:`ncsverify._linalg.rows_dot_in_order`; no BLAS, whose blocking and
fused multiply-adds no scalar loop reproduces), and everything else follows the reference
operation by operation, so a campaign's table does not depend on the kernel switch
(:mod:`ncsverify._kernels`).
Tests (``tests/property/test_control_problem2_numba.py``) compare the two on thousands of random
instances. Each run is computed alone, so a run's result is the same bits whatever batch it is in
(the property the runner's chunking relies on).

Compiled with ``cache=True``: the first import in a fresh environment compiles (a few seconds,
measured by ``python -m benchmarks``), later processes load the cached machine code.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_EPS = float(np.finfo(float).eps)
_INF = np.inf

# Status / Fallback codes (must match problem2.Status and problem2.Fallback).
_OPTIMAL, _INACCURATE, _INFEASIBLE = 0, 1, 2
_NONE, _NO_RAMP, _HOLD_SS = 0, 1, 2


@njit(cache=True, nogil=True, error_model="numpy")
def _sum4(a0, a1, a2, a3):
    """``((a0 + a1) + a2) + a3``: the reference's ``_sum_terms`` over the four terms."""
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
def _update_active(s, c, smax, smin, cmax, cmin):
    """One active line ``(s, c)`` into the support state: the largest / smallest slope, ties
    to the largest intercept (the reference's order of comparisons)."""
    if s > smax:
        smax = s
        cmax = c
    elif s == smax and c > cmax:
        cmax = c
    if s < smin:
        smin = s
        cmin = c
    elif s == smin and c > cmin:
        cmin = c
    return smax, smin, cmax, cmin


@njit(cache=True, nogil=True, error_model="numpy")
def _evaluate_at(S, C, cnt, x, abc):
    """``(f, f'(x+), f'(x−), c+, c−)`` at ``x``: the four terms' maxima summed, and the slopes
    and intercepts of their supporting lines (per term over the lines attaining the maximum).

    One pass per term: the state restarts (as from no line) whenever a line exceeds the
    maximum so far, and takes every line equal to it, in index order; that is the reference's
    second pass over the lines equal to the final maximum, without recomputing them. A NaN
    first line is a NaN maximum that no line equals (no active line), as in the reference."""
    a4, b4, c4, d4, e4 = abc[:4], abc[4:8], abc[8:12], abc[12:16], abc[16:20]
    for t in range(4):
        m = S[t, 0] * x + C[t, 0]
        smax = -_INF
        smin = _INF
        cmax = -_INF
        cmin = -_INF
        if m == m:
            smax, smin, cmax, cmin = _update_active(S[t, 0], C[t, 0], smax, smin, cmax, cmin)
        for j in range(1, cnt[t]):
            v = S[t, j] * x + C[t, j]
            if v > m:
                m = v
                smax, smin, cmax, cmin = _update_active(S[t, j], C[t, j], -_INF, _INF, -_INF,
                                                        -_INF)  # fmt: skip
            elif v == m:
                smax, smin, cmax, cmin = _update_active(S[t, j], C[t, j], smax, smin, cmax,
                                                        cmin)  # fmt: skip
        a4[t] = m
        b4[t] = smax
        c4[t] = smin
        d4[t] = cmax
        e4[t] = cmin
    return (_sum4(a4[0], a4[1], a4[2], a4[3]), _sum4(b4[0], b4[1], b4[2], b4[3]),
            _sum4(c4[0], c4[1], c4[2], c4[3]), _sum4(d4[0], d4[1], d4[2], d4[3]),
            _sum4(e4[0], e4[1], e4[2], e4[3]))  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def _same_bits(x, y):
    """``x`` and ``y`` are the same float, signed zeros told apart (NaN never)."""
    return x == y and math.copysign(1.0, x) == math.copysign(1.0, y)


@njit(cache=True, nogil=True, error_model="numpy")
def _minimize(S, C, cnt, lo, hi, frac, max_rounds, f, dp, dm, cp, cm, pts, abc):
    """Scalar version of minimize_pwl_sum for one run: (u, f, converged, rounds). ``f, dp, dm,
    cp, cm, pts`` (grid + 1) and ``abc`` (20) are scratch. ``cp``, ``cm``: intercept sums of the
    supporting lines (per term the active line of largest / smallest slope, ties to the largest
    intercept), gathered in the same pass as the slopes.

    A round uses the points up to the first with ``f'(+) ≥ 0`` and that point's predecessor
    only, so the points after it are not evaluated; the next round's bracket ends are this
    round's two points, so their values are carried over (when the new end is the same float:
    the values are a function of the point). Same answers as evaluating every point."""
    grid = frac.shape[0] - 1
    a4, b4 = abc[:4], abc[4:8]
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
    c_mag = c_mag + _EPS * (s_mag * max(abs(lo), abs(hi)))
    a = lo
    b = hi
    u_best = a
    f_best = 0.0
    # The previous round's evaluations at the new bracket's ends (x, f, f'+, f'−, c+, c−).
    lo_x = hi_x = np.nan
    lo_v = hi_v = (0.0, 0.0, 0.0, 0.0, 0.0)
    for rnd in range(max_rounds):
        for g in range(grid + 1):
            pts[g] = a + (b - a) * frac[g]
        pts[grid] = b
        ir = grid
        found = False
        for g in range(grid + 1):
            x = pts[g]
            if g == 0 and _same_bits(x, lo_x):
                v = lo_v
            elif g == grid and _same_bits(x, hi_x):
                v = hi_v
            else:
                v = _evaluate_at(S, C, cnt, x, abc)
            f[g], dp[g], dm[g], cp[g], cm[g] = v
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
            lower = 0.0  # not used: a kink is a minimiser
        else:
            ca = cp[il]
            cb = cm[ir]
            den = sa - sb
            uc = (cb - ca) / den if den != 0.0 else np.nan
            if not np.isfinite(uc):
                uc = ua
            uc = min(max(uc, ua), ub)
            lower = min(sa * uc + ca, sb * uc + cb)
        f_c = fb  # a kink needs no f(u_c) (it is f(u_b)): done, and f_best = f_b
        if not kink:
            _terms_at(S, C, cnt, uc, a4)
            f_c = _sum4(a4[0], a4[1], a4[2], a4[3])
        tol = 16.0 * _EPS * (s_mag * abs(uc) + c_mag)
        done = (
            kink
            or (f_c - lower <= tol)
            or (s_mag * (ub - ua) <= tol)
            or (ub - ua <= 4.0 * _EPS * (abs(ua) + abs(ub)))
        )
        fmin = min(fa, fb)
        f_best = fb if kink else min(f_c, fmin)
        if kink or f_c <= fmin:
            u_best = uc
        else:
            u_best = ua if fa <= fb else ub
        if done:
            return u_best, f_best, True, rnd + 1
        lo_x, hi_x = ua, ub
        lo_v = (f[il], dp[il], dm[il], cp[il], cm[il])
        hi_v = (f[ir], dp[ir], dm[ir], cp[ir], cm[ir])
        a = ua
        b = ub
    return u_best, f_best, False, max_rounds


@njit(cache=True, nogil=True, error_model="numpy")
def _touching(lo, hi, lo_br, hi_br):
    """Reference ``problem2._touching`` for one run: ends crossing by at most their rounding
    (``2 eps (|lo| + |hi|)``) become one point inside box ∩ rate."""
    gap = lo - hi
    if gap > 0 and gap <= 2.0 * _EPS * (abs(lo) + abs(hi)):
        point = min(max(lo, lo_br), hi_br)
        return point, point
    return lo, hi


@njit(cache=True, nogil=True, error_model="numpy")
def _tighten(c, d, s, lo, hi):
    """``[lo, hi]`` intersected with ``{u : c + d u ≤ s}`` (one row of ``_intervals``), and
    whether the row admits no ``u`` at all (``d = 0`` and ``c > s``). A NaN bound (``±inf``
    on both sides) constrains nothing."""
    if d > 0:
        t = (s - c) / d
        if not np.isnan(t) and t < hi:
            hi = t
    elif d < 0:
        t = (s - c) / d
        if not np.isnan(t) and t > lo:
            lo = t
    elif d == 0 and c > s:
        return lo, hi, True
    return lo, hi, False


@njit(cache=True, nogil=True, error_model="numpy")
def _row_products(vec, k, m, out):
    """out[q] = Σ_j vec[k, j] m[q, j], summed in index order with separate multiply and add:
    the bits of :func:`ncsverify._linalg.rows_dot_in_order`, which the reference uses."""
    for q in range(m.shape[0]):
        acc = vec[k, 0] * m[q, 0]
        for j in range(1, m.shape[1]):
            acc = acc + vec[k, j] * m[q, j]
        out[q] = acc


@njit(cache=True, nogil=True, error_model="numpy")
def scratch(p, nx, g1):
    """The work arrays of :func:`solve_run` for ``p`` CLF rows, ``nx`` rows of ``Px`` and
    ``g1`` grid points: one allocation cut into views (at R = 1 each allocation is a visible
    cost), reused for every run and step."""
    width = max(2 * nx, 2 * p + 1, 2)
    cnt = np.empty(4, dtype=np.int64)
    cnt[0] = 2 * nx
    cnt[1] = 2
    cnt[2] = 2 * p + 1
    cnt[3] = 2 * p + 1
    work = np.empty(8 * width + 6 * g1 + 2 * p + 2 * nx + 24)
    S = work[: 4 * width].reshape((4, width))
    C = work[4 * width : 8 * width].reshape((4, width))
    at = 8 * width
    f, dp, dm = work[at : at + g1], work[at + g1 : at + 2 * g1], work[at + 2 * g1 : at + 3 * g1]
    cp, cm = work[at + 3 * g1 : at + 4 * g1], work[at + 4 * g1 : at + 5 * g1]
    pts = work[at + 5 * g1 : at + 6 * g1]
    at += 6 * g1
    pz, pb, pxz, pxb = work[at : at + p], work[at + p : at + 2 * p], \
        work[at + 2 * p : at + 2 * p + nx], work[at + 2 * p + nx : at + 2 * p + 2 * nx]  # fmt: skip
    at += 2 * p + 2 * nx
    terms, abc = work[at : at + 4], work[at + 4 :]
    return cnt, S, C, f, dp, dm, cp, cm, pts, pz, pb, pxz, pxb, terms, abc


@njit(cache=True, nogil=True, error_model="numpy")
def solve_run(vec, pr, ws, P, px, rw, lw, lb, frac, max_rounds, buf):
    """Exact Problem 2 for one run: ``vec`` (5, n), ``pr`` (9,) and ``ws`` (2p,) are that
    run's rows of the packed tables (see :func:`solve_batch`), ``buf`` is :func:`scratch`.

    Returns ``(u, cost, lam, lam_w, status, fallback, work)``.
    """
    cnt, S, C, f, dp, dm, cp, cm, pts, pz, pb, pxz, pxb, terms, abc = buf
    n = vec.shape[1]
    p = P.shape[0]
    nx = px.shape[0]
    g1 = frac.shape[0]
    n_rows = 2 * n + 2 * p
    n_lines = cnt[0] + cnt[1] + cnt[2] + cnt[3]
    # --- pwl_terms: the four ε's as maxima of lines in u -----------------------------------
    _row_products(vec, 0, P, pz)
    _row_products(vec, 1, P, pb)
    _row_products(vec, 0, px, pxz)
    _row_products(vec, 1, px, pxb)
    qx_norm, v_now, alpha3 = pr[0], pr[1], pr[2]
    u_ss, u_min, u_max = pr[3], pr[4], pr[5]
    du_max, u_prev, ramp = pr[6], pr[7], pr[8]
    q = qx_norm
    for j in range(nx):
        sz = pxz[j]
        sb = pxb[j]
        S[0, j] = sb  # (25a)
        C[0, j] = sz + q
        S[0, nx + j] = -sb
        C[0, nx + j] = q - sz
    S[1, 0] = rw  # (25b)
    C[1, 0] = -rw * u_ss
    S[1, 1] = -rw
    C[1, 1] = rw * u_ss
    c0 = alpha3 - v_now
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
        C[2, 1 + j] = ((pz[j] + c0) + ws[j]) * lw
        C[2, 1 + p + j] = ((c0 - pz[j]) + ws[p + j]) * lw
    # --- the feasible interval: box, rate, states (20); with the ramp rows (22)+(18) -------
    lo_br = max(u_min, u_prev - du_max)
    hi_br = min(u_max, u_prev + du_max)
    lo = lo_br
    hi = hi_br
    bad = False
    for pass_ in range(2):
        for m in range(n):
            if pass_ == 0:
                c = vec[2, m]
                d = vec[1, m]
                s = vec[4, m]
            else:
                c = -vec[2, m]
                d = -vec[1, m]
                s = -vec[3, m]
            lo, hi, empty = _tighten(c, d, s, lo, hi)
            bad = bad or empty
    if bad:
        hi = -_INF
    slack = ramp + v_now - alpha3
    lo_r = lo
    hi_r = hi
    bad_r = ramp < 0
    for sgn in range(2):
        for j in range(p):
            c = pz[j] if sgn == 0 else -pz[j]
            d = pb[j] if sgn == 0 else -pb[j]
            lo_r, hi_r, empty = _tighten(c, d, slack, lo_r, hi_r)
            bad_r = bad_r or empty
    if bad_r:
        hi_r = -_INF
    lo, hi = _touching(lo, hi, lo_br, hi_br)
    lo_r, hi_r = _touching(lo_r, hi_r, lo_br, hi_br)
    ok_ramp = lo_r <= hi_r
    ok_n = lo <= hi
    # --- solve, or fall back (docs/method.md §6.4) ---------------------------------------------
    conv = True
    rounds = 0
    if ok_ramp:
        fb = _NONE
        u, cost, conv, rounds = _minimize(
            S, C, cnt, lo_r, hi_r, frac, max_rounds, f, dp, dm, cp, cm, pts, abc
        )
    elif ok_n:
        fb = _NO_RAMP
        u, cost, conv, rounds = _minimize(
            S, C, cnt, lo, hi, frac, max_rounds, f, dp, dm, cp, cm, pts, abc
        )
    else:
        fb = _HOLD_SS
        u = min(max(u_ss, u_prev - du_max), u_prev + du_max)
        u = min(max(u, u_min), u_max)
        cost = 0.0
    _terms_at(S, C, cnt, u, terms)
    if fb == _HOLD_SS:
        cost = _sum4(terms[0], terms[1], terms[2], terms[3])
    # With a zero weight λ is not a term of the cost: the caller computes it (reference).
    lam = terms[3] / lb if lb > 0 else np.nan
    lam_w = terms[2] / lw if lw > 0 else np.nan
    # λ where (18) binds: report the ramp, not ramp + a few ulp (as the reference does).
    over = lam - ramp
    if fb == _NONE and over > 0:
        mz = abs(pz[0])
        mb = abs(pb[0])
        for j in range(1, p):
            mz = max(mz, abs(pz[j]))
            mb = max(mb, abs(pb[j]))
        if over <= 16.0 * _EPS * (mz + mb * abs(u) + v_now):
            lam = ramp
    if ok_ramp:
        status = _OPTIMAL if conv else _INACCURATE
    else:
        status = _INFEASIBLE
    return u, cost, lam, lam_w, status, fb, n_rows + rounds * (g1 + 1) * n_lines


@njit(cache=True, nogil=True, error_model="numpy")
def solve_batch(vectors, per_run, w_support, P, px, rw, lw, lb, frac, max_rounds):
    """Exact Problem 2 for every run, on the packed tables of ``Problem2Data``.

    ``vectors`` (R, 5, n) has the rows ``z0, b, x_pred0, x_min, x_max``, ``per_run`` (R, 9) the
    columns ``qx_norm, v_now, alpha3, u_ss, u_min, u_max, du_max, u_prev, ramp`` and
    ``w_support`` (R, 2p) ``h_plus`` then ``h_minus`` (problem2.VECTORS, problem2.PER_RUN).

    Returns
    -------
    out : (5, R) float
        Rows ``u, cost, lam, lam_w`` and a spare row the caller fills (the solve time): one
        array to box instead of five, which at R = 1 is a sizeable part of the call.
    codes : (2, R) int8
        Rows ``status, fallback``.
    work : (R,) int64
        The work measure of ``Problem2Solution.work``.
    """
    r = vectors.shape[0]
    buf = scratch(P.shape[0], px.shape[0], frac.shape[0])
    out = np.empty((5, r))
    codes = np.empty((2, r), dtype=np.int8)
    work = np.empty(r, dtype=np.int64)
    for i in range(r):
        u, cost, lam, lam_w, status, fb, wk = solve_run(
            vectors[i], per_run[i], w_support[i], P, px, rw, lw, lb, frac, max_rounds, buf
        )
        out[0, i] = u
        out[1, i] = cost
        out[2, i] = lam
        out[3, i] = lam_w
        codes[0, i] = status
        codes[1, i] = fb
        work[i] = wk
    return out, codes, work
