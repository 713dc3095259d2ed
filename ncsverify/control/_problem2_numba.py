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
instances, ``tests/property/test_control_problem2_pruning.py`` the minimiser's bits and rounds
on line sets made to defeat its pruning (:func:`_minimize`). Each run is computed alone, so a
run's result is the same bits whatever batch it is in (the property the runner's chunking
relies on).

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
def _term_max(S, C, n_t, t, u):
    """max_l S[t, l] u + C[t, l] over the ``n_t`` lines of term ``t`` (its ε at u)."""
    m = S[t, 0] * u + C[t, 0]
    for j in range(1, n_t):
        v = S[t, j] * u + C[t, j]
        if v > m:
            m = v
    return m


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
def _same_bits(x, y):
    """``x`` and ``y`` are the same float, signed zeros told apart (NaN never)."""
    return x == y and math.copysign(1.0, x) == math.copysign(1.0, y)


@njit(cache=True, nogil=True, error_model="numpy")
def _minimize(L, nl, lo, hi, frac, max_rounds, pv):
    """Scalar version of minimize_pwl_sum for one run: (u, f, converged, rounds)
    (docs/method.md §6.2).

    ``L`` (2, 2, 4, width): ``L[0, 0]``, ``L[0, 1]`` the slopes and intercepts of the four
    terms' lines, ``nl[0]`` their counts (the problem); ``L[1]``, ``nl[1]`` and ``pv``
    (3, width) are scratch for the kept lines (below). Per point ``x`` the values are
    ``(f, f'(x+), f'(x−), c+, c−)``: the four terms' maxima summed, and the slopes and
    intercepts of their supporting lines (per term the active line of largest / smallest
    slope, ties to the largest intercept), all in one pass over the lines.

    A round uses the points up to the first with ``f'(+) ≥ 0`` and that point's predecessor
    only, so the points after it are not evaluated; the next round's bracket ends are this
    round's two points, so their values are carried over (when the new end is the same float:
    the values are a function of the point). Same answers as evaluating every point.

    From the second round on, some rounds' bracket ``[a, b]`` first drops into ``L[1]`` the
    lines no value in it needs. A line ``l`` is left out when another line ``k`` (a maximiser
    of its term at ``a`` or at ``b``) lies above it at both ends by more than
    ``4 (err_k + err_l)``, so its *computed* value ``fl(fl(s u) + c)`` is strictly below line
    ``k``'s at every ``u`` in ``[a, b]``: a computed value is within ``E = eps (|s| U + |c|)``
    (``U = max(|a|, |b|)``, 1e-300 added for underflow) of the exact line, ``err = 2 E``; the
    exact difference of two lines is linear in ``u``, so on ``[a, b]`` it is at least its
    smaller end value, which exceeds the computed difference's less ``E_k + E_l`` (and its
    rounding): more than ``E_k + E_l``. So each term's maximum is the same float, attained by
    the same lines in the same order, with the kept lines as with all of them, and every value
    formed is the same. A bracket inside the last pruned one prunes the kept lines further;
    points outside the last pruned bracket, a bracket with a non-finite end and lines of
    non-finite or huge (> 1e300, overflow) magnitude use all the lines.

    Everything is evaluated inline, with no call taking arrays in the round loop: numba counts
    the references of every array passed to a call, an atomic operation each."""
    grid = frac.shape[0] - 1
    s_mag = c_mag = 0.0
    for t in range(4):
        ms = abs(L[0, 0, t, 0])
        mc = abs(L[0, 1, t, 0])
        for j in range(1, nl[0, t]):
            if abs(L[0, 0, t, j]) > ms:
                ms = abs(L[0, 0, t, j])
            if abs(L[0, 1, t, j]) > mc:
                mc = abs(L[0, 1, t, j])
        # Summed over the terms as _sum4 sums them: ((t0 + t1) + t2) + t3.
        s_mag = ms if t == 0 else s_mag + ms
        c_mag = mc if t == 0 else c_mag + mc
    c_mag = c_mag + _EPS * (s_mag * max(abs(lo), abs(hi)))
    a = lo
    b = hi
    u_best = a
    f_best = 0.0
    # The previous round's evaluations at the new bracket's ends (x, f, f'+, f'−, c+, c−).
    lo_x = hi_x = np.nan
    lo_v = hi_v = (0.0, 0.0, 0.0, 0.0, 0.0)
    # The bracket [pa, pb] the kept lines L[1] are valid on (none before the first pruning).
    pruned = False
    pa = pb = np.nan
    for rnd in range(max_rounds):
        # Pruned at rounds 1, 4, 16, 64: the kept set hardly shrinks after its first pruning
        # (each pass over the kept lines costs about a point's evaluation).
        if rnd > 0 and (rnd & (rnd - 1)) == 0 and (rnd & 0x55555555) != 0:
            # --- prune: L[src] -> L[1] on [a, b] (in place when src = 1: entry m <= j) -----
            src = 1 if (pruned and pa <= a and b <= pb) else 0
            pruned = np.isfinite(a) and np.isfinite(b)
            um = max(abs(a), abs(b))
            for t in range(4):
                if not pruned:
                    break
                n_t = nl[src, t]
                ka = 0
                kb = 0
                va_max = -_INF
                vb_max = -_INF
                for j in range(n_t):
                    sl = L[src, 0, t, j]
                    ic = L[src, 1, t, j]
                    mag = abs(sl) * um + abs(ic)
                    if not mag <= 1e300:  # no overflow in [a, b]; also a NaN or inf line
                        pruned = False
                        break
                    va = sl * a + ic
                    vb = sl * b + ic
                    pv[0, j] = va
                    pv[1, j] = vb
                    pv[2, j] = 2.0 * _EPS * mag + 1e-300
                    if va > va_max:
                        ka = j
                        va_max = va
                    if vb > vb_max:
                        kb = j
                        vb_max = vb
                if not pruned:
                    break
                m = 0
                for j in range(n_t):
                    gap = 4.0 * (pv[2, ka] + pv[2, j])
                    out = ka != j and pv[0, ka] - pv[0, j] > gap and pv[1, ka] - pv[1, j] > gap
                    if not out and kb != j:
                        gap = 4.0 * (pv[2, kb] + pv[2, j])
                        out = pv[0, kb] - pv[0, j] > gap and pv[1, kb] - pv[1, j] > gap
                    if not out:
                        L[1, 0, t, m] = L[src, 0, t, j]
                        L[1, 1, t, m] = L[src, 1, t, j]
                        m += 1
                nl[1, t] = m
            pa = a
            pb = b
        ir = grid
        found = False
        # The point before the current one (il's values when the current is ir).
        x_l = f_l = dp_l = dm_l = cp_l = cm_l = 0.0
        x = fx = dpx = dmx = cpx = cmx = 0.0
        for g in range(grid + 1):
            # The grid point, the last one the bracket's end exactly.
            x = a + (b - a) * frac[g] if g < grid else b
            if g == 0 and _same_bits(x, lo_x):
                fx, dpx, dmx, cpx, cmx = lo_v
            elif g == grid and _same_bits(x, hi_x):
                fx, dpx, dmx, cpx, cmx = hi_v
            else:
                # --- f and its one-sided slopes at x (see the docstring) ---------------------
                src = 1 if (pruned and pa <= x and x <= pb) else 0
                for t in range(4):
                    m = L[src, 0, t, 0] * x + L[src, 1, t, 0]
                    smax = -_INF
                    smin = _INF
                    cmax = -_INF
                    cmin = -_INF
                    if m == m:
                        smax, smin, cmax, cmin = _update_active(
                            L[src, 0, t, 0], L[src, 1, t, 0], smax, smin, cmax, cmin
                        )
                    for j in range(1, nl[src, t]):
                        v = L[src, 0, t, j] * x + L[src, 1, t, j]
                        if v > m:
                            # A new maximum: the state restarts (as from no line).
                            m = v
                            smax, smin, cmax, cmin = _update_active(
                                L[src, 0, t, j], L[src, 1, t, j], -_INF, _INF, -_INF, -_INF
                            )
                        elif v == m:
                            smax, smin, cmax, cmin = _update_active(
                                L[src, 0, t, j], L[src, 1, t, j], smax, smin, cmax, cmin
                            )
                    # The terms summed as _sum4 sums them: ((t0 + t1) + t2) + t3.
                    if t == 0:
                        fx, dpx, dmx, cpx, cmx = m, smax, smin, cmax, cmin
                    else:
                        fx, dpx, dmx, cpx, cmx = fx + m, dpx + smax, dmx + smin, cpx + cmax, \
                            cmx + cmin  # fmt: skip
            if dpx >= 0:
                ir = g
                found = True
                break
            if g < grid:
                x_l, f_l, dp_l, dm_l, cp_l, cm_l = x, fx, dpx, dmx, cpx, cmx
        if ir == 0:
            x_l, f_l, dp_l, dm_l, cp_l, cm_l = x, fx, dpx, dmx, cpx, cmx
        kink = (dmx <= 0) or (ir == 0) or (not found)
        ua = x_l
        ub = x
        fa = f_l
        fb = fx
        sa = dp_l
        sb = dmx
        if kink:
            uc = ub
            lower = 0.0  # not used: a kink is a minimiser
        else:
            ca = cp_l
            cb = cmx
            den = sa - sb
            uc = (cb - ca) / den if den != 0.0 else np.nan
            if not np.isfinite(uc):
                uc = ua
            uc = min(max(uc, ua), ub)
            lower = min(sa * uc + ca, sb * uc + cb)
        f_c = fb  # a kink needs no f(u_c) (it is f(u_b)): done, and f_best = f_b
        if not kink:
            src = 1 if (pruned and pa <= uc and uc <= pb) else 0
            for t in range(4):
                m = L[src, 0, t, 0] * uc + L[src, 1, t, 0]
                for j in range(1, nl[src, t]):
                    v = L[src, 0, t, j] * uc + L[src, 1, t, j]
                    if v > m:
                        m = v
                f_c = m if t == 0 else f_c + m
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
        lo_v = (f_l, dp_l, dm_l, cp_l, cm_l)
        hi_v = (fx, dpx, dmx, cpx, cmx)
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
def scratch(p, nx):
    """The work arrays of :func:`solve_run` for ``p`` CLF rows and ``nx`` rows of ``Px``,
    allocated once per call and reused for every run and step: ``L`` (2, 2, 4, width) and
    ``nl`` (2, 4) the lines of the four terms and their counts (:func:`_minimize`), ``tmp``
    (7, width) the products ``P z, P B, Px z, Px B`` (rows 3–6) and the minimiser's scratch
    (rows 0–2). Three arrays, not one per use: numba counts the references of every array
    passed to a call, at an atomic operation each."""
    width = max(2 * nx, 2 * p + 1, 2)
    nl = np.empty((2, 4), dtype=np.int64)
    nl[0, 0] = 2 * nx
    nl[0, 1] = 2
    nl[0, 2] = 2 * p + 1
    nl[0, 3] = 2 * p + 1
    return np.empty((2, 2, 4, width)), nl, np.empty((7, width))


@njit(cache=True, nogil=True, error_model="numpy")
def solve_run(vec, pr, ws, P, px, rw, lw, lb, frac, max_rounds, L, nl, tmp):
    """Exact Problem 2 for one run: ``vec`` (5, n), ``pr`` (9,) and ``ws`` (2p,) are that
    run's rows of the packed tables (see :func:`solve_batch`), ``L, nl, tmp`` are
    :func:`scratch`.

    Returns ``(u, cost, lam, lam_w, status, fallback, work)``.
    """
    S = L[0, 0]
    C = L[0, 1]
    cnt = nl[0]
    pz = tmp[3]
    pb = tmp[4]
    pxz = tmp[5]
    pxb = tmp[6]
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
        u, cost, conv, rounds = _minimize(L, nl, lo_r, hi_r, frac, max_rounds, tmp)
    elif ok_n:
        fb = _NO_RAMP
        u, cost, conv, rounds = _minimize(L, nl, lo, hi, frac, max_rounds, tmp)
    else:
        fb = _HOLD_SS
        u = min(max(u_ss, u_prev - du_max), u_prev + du_max)
        u = min(max(u, u_min), u_max)
        cost = 0.0
    e0 = _term_max(S, C, cnt[0], 0, u)
    e1 = _term_max(S, C, cnt[1], 1, u)
    e2 = _term_max(S, C, cnt[2], 2, u)
    e3 = _term_max(S, C, cnt[3], 3, u)
    if fb == _HOLD_SS:
        cost = _sum4(e0, e1, e2, e3)
    # With a zero weight λ is not a term of the cost: the caller computes it (reference).
    lam = e3 / lb if lb > 0 else np.nan
    lam_w = e2 / lw if lw > 0 else np.nan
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
    L, nl, tmp = scratch(P.shape[0], px.shape[0])
    out = np.empty((5, r))
    codes = np.empty((2, r), dtype=np.int8)
    work = np.empty(r, dtype=np.int64)
    for i in range(r):
        u, cost, lam, lam_w, status, fb, wk = solve_run(
            vectors[i], per_run[i], w_support[i], P, px, rw, lw, lb, frac, max_rounds, L, nl, tmp
        )
        out[0, i] = u
        out[1, i] = cost
        out[2, i] = lam
        out[3, i] = lam_w
        codes[0, i] = status
        codes[1, i] = fb
        work[i] = wk
    return out, codes, work
