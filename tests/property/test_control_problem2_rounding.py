"""Problem 2 at the edge of floating point: a single feasible point, wide intervals, and the cvxpy
reference's independence from the solves before it (docs/method.md §6.2).

Oracles: exact rational arithmetic (``fractions.Fraction`` on the floats given), HiGHS on the
written-out LP (``test_control_problem2.linprog_problem2``, no shared code) and fresh solver
objects.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_control_problem2 import linprog_problem2

from ncsverify._kernels import kernels
from ncsverify.control.problem2 import (
    CvxpySolver,
    ExactSolver,
    Fallback,
    Status,
    feasible_interval,
    minimize_pwl_sum,
)
from ncsverify.testing import problem2_data

EPS = np.finfo(float).eps


def _next_up(x: Fraction) -> float:
    """The smallest float ≥ the rational ``x``."""
    f = float(x)
    return f if Fraction(f) >= x else float(np.nextafter(f, np.inf))


def _single_point_instance(seed: int):
    """Raw inputs whose ramp row ``pz + pb·u ≤ ramp`` holds at ``u*`` exactly (checked in
    rationals) while the rate bound uΔ = 0 pins ``u = u_prev = u*``: the exact feasible set is
    the single point ``u*``, yet the rounded bound ``(ramp − pz)/pb`` lies below ``u*``.

    With n = p = 1, ``P = 1``, ``x̂ = x_ss = 0``, ``A_d = 0`` and ``f_d = pz``, the solver sees
    ``P z0 = pz`` and ``P B = pb`` exactly and ``V_now = α3 = 0``, so its slack is the ramp.
    """
    rng = np.random.default_rng(seed)
    for _ in range(10_000):
        u_star = float(rng.uniform(0.1, 1.0))
        pb = float(rng.uniform(1.0, 10.0))
        pz = float(rng.uniform(-1.0, 1.0))
        exact = Fraction(pz) + Fraction(pb) * Fraction(u_star)
        ramp = _next_up(exact)  # u* feasible in exact arithmetic, by the least margin
        if exact > 0 and (ramp - pz) / pb < u_star:
            break
    else:  # pragma: no cover - the search succeeds within a few tries
        raise AssertionError("no rounding-crossed instance found")
    assert Fraction(pz) + Fraction(pb) * Fraction(u_star) <= Fraction(ramp)  # feasible at u*
    assert -(Fraction(pz) + Fraction(pb) * Fraction(u_star)) <= Fraction(ramp)
    one = np.ones((1, 1))
    return dict(
        x_hat=np.zeros((1, 1)), Ad=np.zeros((1, 1, 1)), Bd=np.array([[pb]]),
        fd=np.array([[pz]]), x_ss=np.zeros((1, 1)), u_ss=np.array([0.0]), P=one,
        px=one * 1e-4, qx=one * 2e-3, r_weight=0.25, lam_weight=0.01, lam_bar_weight=1.0,
        alpha3=np.array([0.0]), u_min=np.array([-2.0]), u_max=np.array([2.0]),
        du_max=np.array([0.0]), u_prev=np.array([u_star]), x_min=np.full((1, 1), -np.inf),
        x_max=np.full((1, 1), np.inf), ramp=np.array([ramp]),
        w_vertices=np.zeros((1, 1, 1)),
    ), u_star  # fmt: skip


@pytest.mark.parametrize("choice", ["numpy", "numba"])
@pytest.mark.parametrize("seed", range(5))
def test_a_single_feasible_point_is_solved_not_infeasible(seed, choice):
    kw, u_star = _single_point_instance(seed)
    data = problem2_data(**kw)
    # The rows' rounded bounds cross by about an ulp ...
    (pz,), (pb,), ramp = kw["fd"][0], kw["Bd"][0], kw["ramp"][0]
    assert 0 < u_star - (ramp - pz) / pb <= 2 * EPS * u_star
    # ... and the interval is still the point u*, feasible, with the ramp.
    lo, hi = feasible_interval(data)
    assert lo[0] == hi[0] == u_star
    with kernels(choice):
        sol = ExactSolver().solve(data)
    assert sol.status[0] == Status.OPTIMAL and sol.fallback[0] == Fallback.NONE
    assert sol.u[0] == u_star
    assert 0.0 <= sol.lam[0] <= ramp  # I5 at the point (λ snapped to the ramp)
    # HiGHS on the written-out LP: feasible, the same point and cost.
    res = linprog_problem2(kw, 0)
    assert res.status == 0, res.message
    assert abs(res.x[0] - u_star) <= 1e-9
    assert abs(sol.cost[0] - res.fun) <= 1e-9 * max(1.0, abs(res.fun))


def _exact_min(S, C, lo, hi):
    """min over [lo, hi] of Σ_t max_l (S u + C) in rational arithmetic: at an end or at an
    intersection of two lines of one term (the only kinks)."""
    Sq = [[Fraction(v) for v in row] for row in S]
    Cq = [[Fraction(v) for v in row] for row in C]
    lo_q, hi_q = Fraction(lo), Fraction(hi)
    cands = {lo_q, hi_q}
    for st_, ct in zip(Sq, Cq, strict=True):
        for i in range(len(st_)):
            for j in range(i + 1, len(st_)):
                if st_[i] != st_[j]:
                    u = (ct[j] - ct[i]) / (st_[i] - st_[j])
                    if lo_q <= u <= hi_q:
                        cands.add(u)

    def f(u):
        return sum(max(s * u + c for s, c in zip(st_, ct, strict=True))
                   for st_, ct in zip(Sq, Cq, strict=True))  # fmt: skip

    best = min(cands, key=f)
    return best, f(best), f


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), width=st.sampled_from([1e2, 1e3, 1e4]))
def test_cost_error_on_wide_intervals_scales_with_the_solution(seed, width):
    """Four terms with kinks ~1e-12 apart near u* ~ 1 on [−width, width]: the error of the
    reported minimum against the exact rational minimum is a few ulps of the solution's scale
    ``Σ_t max_l (|S| |u*| + |C|)``, not of the interval's (width× larger)."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(0.5, 2.0)
    kinks = centre + rng.uniform(-1, 1, 4) * 1e-12 * rng.choice([1.0, 10.0, 100.0])
    S = np.empty((1, 4, 2))
    C = np.empty((1, 4, 2))
    for t, k in enumerate(kinks):
        left, right = -rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0)
        S[0, t] = left, right
        C[0, t] = -left * k, -right * k  # max(left (u − k), right (u − k)), rounded
    lo, hi = np.array([-width]), np.array([width])
    u_best, f_star, f = _exact_min(S[0], C[0], -width, width)
    scale = float(sum(np.abs(S[0, t]).max() * abs(float(u_best)) + np.abs(C[0, t]).max()
                      for t in range(4)))  # fmt: skip
    u, cost, conv, rounds = minimize_pwl_sum(S, C, lo, hi)
    assert conv[0]
    # The cost of the returned u, exactly, and the reported cost: both within 16 ulps.
    assert float(f(Fraction(u[0])) - f_star) <= 16 * EPS * scale, (u[0], float(u_best))
    assert abs(cost[0] - float(f_star)) <= 16 * EPS * scale
    # The compiled scalar version: the same bits and rounds.
    kernel = pytest.importorskip("ncsverify.control._problem2_numba")
    L, nl, tmp = kernel.scratch(1, 1)  # width 3: room for the two lines of each term
    L[0, 0, :, :2] = S[0]
    L[0, 1, :, :2] = C[0]
    nl[0] = 2
    got = kernel._minimize(L, nl, -width, width, np.linspace(0.0, 1.0, 5), 200, tmp)
    assert got == (u[0], cost[0], True, rounds[0])
    # The same through the solver on a Problem 2 of one term-set: HiGHS agrees on the optimum.
    res = _linprog_terms(S[0], C[0], -width, width)
    assert res.status == 0
    assert abs(res.fun - float(f_star)) <= 1e-9 * scale


def _linprog_terms(S, C, lo, hi):
    """min Σ ε_t s.t. S_tl u + C_tl ≤ ε_t, lo ≤ u ≤ hi, by HiGHS."""
    from scipy.optimize import linprog

    t_count, n_lines = S.shape
    rows, rhs = [], []
    for t in range(t_count):
        for j in range(n_lines):
            row = np.zeros(1 + t_count)
            row[0], row[1 + t] = S[t, j], -1.0
            rows.append(row)
            rhs.append(-C[t, j])
    c = np.r_[0.0, np.ones(t_count)]
    return linprog(c, A_ub=np.array(rows), b_ub=np.array(rhs),
                   bounds=[(lo, hi)] + [(None, None)] * t_count, method="highs")  # fmt: skip


def _scaled_instances(count: int, seed: int = 1):
    """Problem 2 steps at max|P| = 2e6 with states, steady states and ``W`` spread over many
    orders of magnitude, as a long campaign feeds one solver object."""
    rng = np.random.default_rng(seed)
    n, p, nx = 3, 6, 2
    P = np.vstack([np.eye(n), rng.normal(size=(p - n, n))]) * 2e6
    px, qx = rng.normal(size=(nx, n)) * 1e-4, rng.normal(size=(nx, n)) * 0.1
    ad, bd = rng.normal(size=(n, n)) / np.sqrt(n), rng.normal(size=n)
    out = []
    for _ in range(count):
        x_hat = rng.normal(size=(1, n)) * 10 ** rng.uniform(-6, 2)
        x_ss = rng.normal(size=(1, n)) * 10 ** rng.uniform(-6, 1)
        v = np.abs((x_hat - x_ss) @ P.T).max()
        out.append(problem2_data(
            x_hat=x_hat, Ad=ad, Bd=bd, fd=np.zeros(n), x_ss=x_ss,
            u_ss=rng.uniform(-1, 1, 1) * 10 ** rng.uniform(-3, 3), P=P, px=px, qx=qx,
            r_weight=0.25, lam_weight=0.01, lam_bar_weight=1.0, alpha3=np.array([0.02 * v]),
            u_min=-300.0, u_max=300.0, du_max=100.0, u_prev=rng.uniform(-200, 200, 1),
            ramp=np.array([v * rng.uniform(0.5, 3)]),
            w_support=np.abs(rng.normal(size=(1, 2 * p))) * 2e6 * 10 ** rng.uniform(-6, 0),
        ))  # fmt: skip
    return out


def test_cvxpy_reference_does_not_depend_on_the_solves_before_it():
    """One reused solver object against a fresh one per step, over a sequence of steps: the same
    bits (with cvxpy's default warm start, Clarabel's object was updated in place and its
    answers drifted with the history: ~1e-14 here, a 1.2 % cost error in a long campaign), and
    both agree with the exact solver."""
    reused = CvxpySolver()
    exact = ExactSolver()
    for data in _scaled_instances(60):
        a = reused.solve(data)
        b = CvxpySolver().solve(data)
        for name in ("u", "cost", "lam", "lam_w", "status", "fallback", "work"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert a.work[0] > 0 or a.status[0] == Status.SOLVER_ERROR  # Clarabel's iterations
        ref = exact.solve(data)
        if a.status[0] == Status.OPTIMAL and ref.status[0] == Status.OPTIMAL:
            assert abs(a.cost[0] - ref.cost[0]) <= 1e-7 * max(1.0, abs(ref.cost[0]))
