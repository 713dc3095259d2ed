"""Problem 2 (24)–(25): exact scalar solver vs cvxpy reference vs HiGHS on the written-out LP.

The HiGHS oracle below builds the *vertex* form of Problem 2 (variables u, λ, λ^1..λ^E, ε1..ε4)
row by row from the raw inputs, sharing no code with ncsverify.control.problem2, so agreement also
proves the support-function form (one λ_W) equivalent to the paper's λ^e form.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from ncsverify.control.problem2 import (
    Fallback,
    Status,
    evaluate,
    feasible_interval,
    get_solver,
    hold_input,
    minimize_pwl_sum,
    pwl_terms,
)
from ncsverify.testing import problem2_data, problem2_instances

EXACT = get_solver("exact")
CVX = get_solver("cvxpy")
CVX_VERT = get_solver("cvxpy", form="vertices")
_HC = [HealthCheck.too_slow, HealthCheck.data_too_large]


def linprog_problem2(kw, i, *, with_ramp=True):
    """Problem 2 in standard form ``min c·v, A_ub v ≤ b_ub`` for run ``i``, solved by HiGHS.

    Variables ``v = [u, λ, λ^1..λ^E, ε1, ε2, ε3, ε4]``.
    """
    x, ad, bd, fd = kw["x_hat"][i], kw["Ad"][i], kw["Bd"][i], kw["fd"][i]
    xss, P, px, qx = kw["x_ss"][i], kw["P"], kw["px"], kw["qx"]
    verts = kw["w_vertices"][i]
    n_e = verts.shape[0]
    z0 = ad @ x + fd - xss
    xp0 = ad @ x + fd
    v_now = np.max(np.abs(P @ (x - xss)))
    q_norm = np.max(np.abs(qx @ (x - xss)))
    a3 = kw["alpha3"][i]
    nv = 2 + n_e + 4
    iu, il, ie, iep = 0, 1, 2, 2 + n_e
    rows, rhs = [], []

    def row(coefs, b):
        rr = np.zeros(nv)
        for j, c in coefs:
            rr[j] += c
        rows.append(rr)
        rhs.append(b)

    for s in (1.0, -1.0):
        for j in range(px.shape[0]):  # (25a)
            row([(iu, s * (px[j] @ bd)), (iep, -1)], -s * (px[j] @ z0) - q_norm)
        row([(iu, s * kw["r_weight"]), (iep + 1, -1)], s * kw["r_weight"] * kw["u_ss"][i])  # (25b)
        for e in range(n_e):  # (25c)
            row([(ie + e, s * kw["lam_weight"]), (iep + 2, -1)], 0.0)
        for j in range(P.shape[0]):
            row([(iu, s * (P[j] @ bd)), (il, -1)], -s * (P[j] @ z0) + v_now - a3)  # (22)
            for e in range(n_e):  # (23)
                row(
                    [(iu, s * (P[j] @ bd)), (ie + e, -1)],
                    -s * (P[j] @ (z0 + verts[e])) + v_now - a3,
                )
    row([(il, kw["lam_bar_weight"]), (iep + 3, -1)], 0.0)  # (25d)
    row([(iu, 1.0)], kw["u_prev"][i] + kw["du_max"][i])  # (20) rate
    row([(iu, -1.0)], -kw["u_prev"][i] + kw["du_max"][i])
    for j in range(len(x)):  # (20) states
        if np.isfinite(kw["x_max"][i][j]):
            row([(iu, bd[j])], kw["x_max"][i][j] - xp0[j])
        if np.isfinite(kw["x_min"][i][j]):
            row([(iu, -bd[j])], -kw["x_min"][i][j] + xp0[j])
    ramp = kw["ramp"][i]
    lam_hi = ramp if (with_ramp and np.isfinite(ramp)) else None  # (18)
    bounds = [(kw["u_min"][i], kw["u_max"][i]), (0, lam_hi)] + [(0, None)] * n_e
    bounds += [(None, None)] * 4
    c = np.zeros(nv)
    c[iep:] = 1.0
    opts = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
    return linprog(
        c, A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds, method="highs", options=opts
    )


def _margin(data, with_ramp):
    lo, hi = feasible_interval(data, with_ramp=with_ramp)
    scale = 1.0 + np.abs(lo) + np.abs(hi)
    return np.where(
        np.isfinite(hi - lo), np.abs(hi - lo) / np.where(np.isfinite(scale), scale, 1), 1
    )


def _not_borderline(data):
    """Instances within 1e-7 of the feasibility boundary are skipped: the exact solver decides
    feasibility with zero tolerance, Clarabel and HiGHS with ~1e-9, so they may disagree there."""
    return bool(np.all(_margin(data, True) > 1e-7) and np.all(_margin(data, False) > 1e-7))


def _rounding_scale(data, u):
    """Σ_t max_l (|S u| + |C|): line values carry rounding errors of eps times this, so no
    floating-point method can be more exact than that (P scaled to 1e4 makes it ~1e4)."""
    S, C = pwl_terms(data)
    return np.maximum(1.0, (np.abs(S * u[:, None, None]) + np.abs(C)).max(axis=2).sum(axis=1))


def _rel(a, b):
    return np.abs(a - b) / np.maximum(1.0, np.abs(b))


@settings(max_examples=300, suppress_health_check=_HC)
@given(problem2_instances(n_runs=8))
def test_exact_matches_highs_on_written_out_lp(kw):
    """2,400 instances per default run (300 examples × 8 runs solved as one batch)."""
    data = problem2_data(**kw)
    assume(_not_borderline(data))
    sol = EXACT.solve(data)
    lo, hi = feasible_interval(data)
    scale = _rounding_scale(data, sol.u)
    for i in range(data.n_runs):
        res = linprog_problem2(kw, i)
        if res.status == 0:
            assert sol.status[i] == Status.OPTIMAL and sol.fallback[i] == Fallback.NONE
            assert _rel(sol.cost[i], res.fun) < 1e-7, (i, sol.cost[i], res.fun)
            # Minimality to rounding: HiGHS's u, projected onto the exactly feasible interval,
            # is never better (HiGHS's own cost may undercut by its feasibility tolerance).
            u_h = np.full(data.n_runs, np.clip(res.x[0], lo[i], hi[i]))
            f_h = evaluate(data, u_h)[0][i]
            assert sol.cost[i] <= f_h + 1e-12 * scale[i], (i, sol.cost[i], f_h, scale[i])
            # λ* within the ramp (I5) and ≥ 0.
            assert 0.0 <= sol.lam[i] <= kw["ramp"][i]
        else:
            assert res.status == 2, res.message  # infeasible, never unbounded
            assert sol.status[i] == Status.INFEASIBLE
            res2 = linprog_problem2(kw, i, with_ramp=False)
            if res2.status == 0:
                assert sol.fallback[i] == Fallback.NO_RAMP
                assert _rel(sol.cost[i], res2.fun) < 1e-7, (i, sol.cost[i], res2.fun)
            else:
                assert res2.status == 2
                assert sol.fallback[i] == Fallback.HOLD_SS
                assert sol.u[i] == hold_input(data)[i]
    # The reported cost is the cost of the reported u (no bracket, an exact point).
    cost_at_u, lam_at_u, _ = evaluate(data, sol.u)
    np.testing.assert_allclose(sol.cost, cost_at_u, rtol=1e-12, atol=1e-12)
    assert np.all(np.abs(sol.lam - lam_at_u) <= 1e-12 * scale)


def _check_pair(data, a, b):
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.fallback, b.fallback)
    assert np.all(_rel(a.cost, b.cost) < 1e-6), (a.cost, b.cost)
    # u agrees where the optimum is unique; everywhere, each u is optimal for the other.
    cost_b_in_a, _, _ = evaluate(data, b.u)
    solved = a.fallback != Fallback.HOLD_SS
    assert np.all(_rel(cost_b_in_a[solved], a.cost[solved]) < 1e-6)
    np.testing.assert_array_equal(a.u[~solved], b.u[~solved])


@settings(max_examples=150, suppress_health_check=_HC)
@given(problem2_instances(n_runs=2))
def test_exact_matches_cvxpy_reference_support_form(kw):
    data = problem2_data(**kw)
    assume(_not_borderline(data))
    ref = CVX.solve(data)
    # Clarabel rarely stops at its reduced tolerances ("inaccurate", never success): no reference
    # then. hypothesis' filter health check fails the test if that stops being rare.
    assume(np.all(np.isin(ref.status, [Status.OPTIMAL, Status.INFEASIBLE])))
    _check_pair(data, EXACT.solve(data), ref)


@settings(max_examples=60, suppress_health_check=_HC)
@given(problem2_instances(n_runs=1, max_n=3))
def test_support_form_equals_vertex_form_in_cvxpy(kw):
    data = problem2_data(**kw)
    assume(_not_borderline(data))
    vert = CVX_VERT.solve(data)
    assume(np.all(np.isin(vert.status, [Status.OPTIMAL, Status.INFEASIBLE])))
    _check_pair(data, EXACT.solve(data), vert)
    # max_e λ^e of the vertex form equals λ_W of the support form at the same u.
    _, _, lam_w = evaluate(data, vert.u)
    np.testing.assert_allclose(vert.lam_w, lam_w, rtol=1e-12)


@settings(max_examples=5)
@given(problem2_instances(n_runs=3))
def test_cvxpy_problem_is_dpp_and_built_once(kw):
    solver = get_solver("cvxpy")
    data = problem2_data(**kw)
    solver.solve(data)
    n_built = len(solver._cache)
    solver.solve(data)
    assert len(solver._cache) == n_built
    assert all(lp.problem.is_dpp() for lp in solver._cache.values())


def _brute_min(S, C, lo, hi):
    """All pairwise line intersections inside [lo, hi] plus the ends: O(L²) candidates."""
    cands = [lo, hi]
    for t in range(S.shape[0]):
        for i in range(S.shape[1]):
            for j in range(i + 1, S.shape[1]):
                ds = S[t, i] - S[t, j]
                if ds != 0:
                    u = (C[t, j] - C[t, i]) / ds
                    if lo < u < hi:
                        cands.append(u)
    cands = np.array(cands)
    f = (S[None] * cands[:, None, None] + C[None]).max(axis=2).sum(axis=1)
    return cands[np.argmin(f)], f.min()


@settings(max_examples=300)
@given(
    st.integers(1, 5),
    st.integers(1, 7),
    st.integers(0, 2**32 - 1),
    st.sampled_from([1, 2, 8]),
    st.booleans(),
)
def test_minimize_pwl_sum_equals_breakpoint_enumeration(n_terms, n_lines, seed, grid, integer):
    rng = np.random.default_rng(seed)
    r = 6
    if integer:  # many exact ties and coincident kinks
        S = rng.integers(-3, 4, size=(r, n_terms, n_lines)).astype(float)
        C = rng.integers(-3, 4, size=(r, n_terms, n_lines)).astype(float)
    else:
        S = rng.normal(size=(r, n_terms, n_lines)) * 10.0 ** rng.integers(-3, 4)
        C = rng.normal(size=(r, n_terms, n_lines))
    lo = rng.uniform(-5, 0, size=r)
    hi = lo + rng.uniform(0, 10, size=r) * (rng.random(r) > 0.1)
    u, f, conv, _ = minimize_pwl_sum(S, C, lo, hi, grid=grid)
    assert np.all(conv)
    assert np.all((u >= lo) & (u <= hi))
    f_at_u = (S * u[:, None, None] + C).max(axis=2).sum(axis=1)
    np.testing.assert_allclose(f, f_at_u, rtol=0, atol=1e-12 * (1 + np.abs(f).max()))
    for i in range(r):
        _, f_ref = _brute_min(S[i], C[i], lo[i], hi[i])
        assert abs(f[i] - f_ref) <= 1e-12 * max(1.0, abs(f_ref)), (i, f[i], f_ref)
