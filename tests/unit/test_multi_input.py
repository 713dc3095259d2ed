"""Problem 2 for several inputs (ncsverify.control.multi_input, docs/method.md §6.1.2), against
independent oracles: the support of W against its vertices by brute force, the least-norm
steady state in closed form and against cvxpy's QP, the CLF certificate on sampled states, the
LP answers against HiGHS on the literal vertex form of (23) written out here, and a closed loop
on a two-input plant whose constraints hold and whose λ* and tracking error go to zero."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import linprog

from ncsverify.control.clf import lqr_gain
from ncsverify.control.multi_input import (
    VectorMpcState,
    VectorOneStepMpc,
    build_vector_problem2,
    evaluate_vector,
    feedback_box_inputs,
    forward_box,
    hold_input_vector,
    lqr_gain_inputs,
    steady_state_inputs,
    support_w,
    synthesize_clf_inputs,
)
from ncsverify.control.problem2 import Fallback, Problem2Weights, Status
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import discretize_zoh

# A two-input plant: ẋ1 = −x1 + x2 + u1, ẋ2 = −2 x2 + u2, output x1. Its equilibria at
# x1 = r have u1 = r − x2, u2 = 2 x2; the least-norm input is at x2 = r/5 (d/dx2 of
# (r − x2)² + 4 x2² = 0), so x_ss = (r, r/5), u_ss = (4r/5, 2r/5).
A = np.array([[-1.0, 1.0], [0.0, -2.0]])
B = np.eye(2)
C = np.array([1.0, 0.0])
TS = 0.05


def _weights(P: np.ndarray) -> Problem2Weights:
    n = P.shape[1]
    return Problem2Weights(P=P, px=1e-4 * np.eye(n), qx=2e-3 * np.eye(n), r_weight=0.25,
                           lam_weight=0.01, lam_bar_weight=1.0)  # fmt: skip


def _vertices(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.array(list(itertools.product(*zip(lo, hi, strict=True))), dtype=float)


def test_the_box_wu_is_per_input():
    w = forward_box([-1.0, -5.0], [1.0, 5.0], [0.3, 20.0], 2)
    assert np.array_equal(w, [min(2.0, 0.6), min(10.0, 40.0)])
    assert np.array_equal(forward_box([-1.0, -5.0], [1.0, 5.0], [np.inf, 1.0], 0), [0.0, 0.0])


@pytest.mark.parametrize("seed", range(10))
def test_the_support_of_w_equals_the_max_over_its_vertices(seed):
    rng = np.random.default_rng(seed)
    n, m = rng.integers(1, 4), rng.integers(1, 4)
    Bd = rng.normal(size=(n, m))
    wu = rng.uniform(0, 2, size=m)
    lo = -rng.uniform(0, 1, size=n)
    hi = rng.uniform(0, 1, size=n)
    dirs = rng.normal(size=(6, n))
    # oracle: W's vertices are among B_d (vertex of Wu) + (vertex of Wx)
    verts = np.array([Bd @ a + b for a in _vertices(-wu, wu) for b in _vertices(lo, hi)])
    assert np.allclose(support_w(dirs, Bd, wu, lo, hi), (dirs @ verts.T).max(axis=1),
                       rtol=1e-12, atol=1e-12)  # fmt: skip


def test_the_least_norm_steady_state_in_closed_form_and_against_a_qp():
    import cvxpy as cp

    r = 3.0
    x_ss, u_ss = steady_state_inputs(A, B, np.zeros(2), C, r)
    assert np.allclose(x_ss, [r, r / 5]) and np.allclose(u_ss, [4 * r / 5, 2 * r / 5])
    # oracle 2: the equality-constrained least-norm problem solved by cvxpy
    x, u = cp.Variable(2), cp.Variable(2)
    cp.Problem(cp.Minimize(cp.sum_squares(u)), [A @ x + B @ u == 0, C @ x == r]).solve()
    assert np.allclose(u_ss, u.value, atol=1e-6) and np.allclose(x_ss, x.value, atol=1e-6)
    # one input: the unique equilibrium of the square system
    x1, u1 = steady_state_inputs(A, B[:, :1], np.zeros(2), C, r)
    assert np.allclose(A @ x1 + B[:, 0] * u1[0], 0) and x1[0] == pytest.approx(r)
    with pytest.raises(ConfigError, match="rank below 3"):
        steady_state_inputs(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2), C, r)


def test_the_clf_is_certified_for_two_inputs():
    d = discretize_zoh(A, B, np.zeros(2), TS)
    clf = synthesize_clf_inputs(d.Ad, d.Bd, max_entry=100.0)
    assert clf.K.shape == (2, 2) and clf.rho_v < 1 and np.abs(clf.P).max() == pytest.approx(100)
    # oracle: the contraction on sampled states, V(A_cl x) <= rho_V V(x)
    X = np.random.default_rng(0).normal(size=(2000, 2))
    V = np.abs(X @ clf.P.T).max(axis=1)
    V_next = np.abs(X @ (clf.P @ clf.a_cl).T).max(axis=1)
    assert np.all(V_next <= clf.rho_v * V * (1 + 1e-9))
    # one input column: the same gain as the scalar design
    assert np.allclose(lqr_gain_inputs(d.Ad, d.Bd[:, :1])[0], lqr_gain(d.Ad, d.Bd[:, 0]))


def test_an_unstable_mode_no_input_reaches_is_refused():
    Ad = np.diag([1.2, 0.5])
    with pytest.raises(ConfigError, match=r"λ = 1\.2.*not reachable from any input"):
        synthesize_clf_inputs(Ad, np.array([[0.0, 0.0], [1.0, 2.0]]))


def _random_problem(seed: int):
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(2, 4)), int(rng.integers(2, 4))
    Ad = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    Bd = rng.normal(size=(n, m))
    clf = synthesize_clf_inputs(Ad, Bd, max_entry=100.0)
    x_ss = rng.normal(size=n)
    x_hat = x_ss + rng.normal(scale=0.5, size=n)
    u_min, u_max = -rng.uniform(1, 3, size=m), rng.uniform(1, 3, size=m)
    box = rng.uniform(0, 0.05, size=n)
    kwargs = dict(
        x_hat=x_hat, Ad=Ad, Bd=Bd, fd=0.1 * rng.normal(size=n), x_ss=x_ss,
        u_ss=rng.uniform(-0.5, 0.5, size=m), u_min=u_min, u_max=u_max,
        du_max=rng.uniform(0.2, 2, size=m), x_min=np.where(rng.random(n) < 0.5, -np.inf, -20.0),
        x_max=np.where(rng.random(n) < 0.5, np.inf, 20.0), wu=rng.uniform(0, 0.3, size=m),
        wx_lo=-box, wx_hi=box, u_prev=rng.uniform(-0.5, 0.5, size=m), q=0.02,
        ramp=float(rng.choice([np.inf, rng.uniform(5, 50)])),
    )  # fmt: skip
    return build_vector_problem2(_weights(clf.P), **kwargs), kwargs, clf


def _highs_vertex_form(d, kw):
    """HiGHS on Problem 2 written out with λ^1..λ^E for the vertices of W (23), not the support
    function: variables (u (m), λ, λ^1..λ^E, ε1..ε4)."""
    n, m = d.Bd.shape
    wu, lo, hi = kw["wu"], kw["wx_lo"], kw["wx_hi"]
    verts = np.array([d.Bd @ a + b for a in _vertices(-wu, wu) for b in _vertices(lo, hi)])
    E = len(verts)
    nv = m + 1 + E + 4
    iu, il, ie, iq = slice(0, m), m, slice(m + 1, m + 1 + E), slice(m + 1 + E, nv)
    rows, rhs = [], []

    def add(coef_u, const, lam=0.0, lam_e=None, eps=None):
        row = np.zeros(nv)
        row[iu] = coef_u
        row[il] = lam
        if lam_e is not None:
            row[ie] = lam_e
        if eps is not None:
            row[iq] = eps
        rows.append(row)
        rhs.append(-const)

    e = np.eye(4)
    c0 = d.alpha3 - d.v_now
    for s in (1.0, -1.0):
        for j in range(d.px.shape[0]):  # (25a)
            add(s * (d.px @ d.Bd)[j], s * (d.px @ d.z0)[j] + d.qx_norm, eps=-e[0])
        for i in range(m):  # (25b)
            add(s * d.r_weight * np.eye(m)[i], -s * d.r_weight * d.u_ss[i], eps=-e[1])
        for j in range(d.P.shape[0]):  # (22)
            add(s * (d.P @ d.Bd)[j], s * (d.P @ d.z0)[j] + c0, lam=-1.0)
            for v in range(E):  # (23), one λ^e per vertex
                lam_e = np.zeros(E)
                lam_e[v] = -1.0
                add(s * (d.P @ d.Bd)[j], s * (d.P @ (d.z0 + verts[v]))[j] + c0, lam_e=lam_e)
    for v in range(E):  # (25c) Λ λ^e <= ε3
        lam_e = np.zeros(E)
        lam_e[v] = d.lam_weight
        add(np.zeros(m), 0.0, lam_e=lam_e, eps=-e[2])
    add(np.zeros(m), 0.0, lam=d.lam_bar_weight, eps=-e[3])  # (25d)
    for i in range(m):  # rate (20)
        add(np.eye(m)[i], -d.u_prev[i] - d.du_max[i])
        add(-np.eye(m)[i], d.u_prev[i] - d.du_max[i])
    for l_ in range(n):  # state bounds (20)
        if np.isfinite(d.x_max[l_]):
            add(d.Bd[l_], d.x_pred0[l_] - d.x_max[l_])
        if np.isfinite(d.x_min[l_]):
            add(-d.Bd[l_], d.x_min[l_] - d.x_pred0[l_])
    bounds = [*zip(d.u_min, d.u_max, strict=True), (0, d.ramp if np.isfinite(d.ramp) else None),
              *[(0, None)] * E, *[(None, None)] * 4]  # fmt: skip
    cost = np.zeros(nv)
    cost[iq] = 1.0
    return linprog(cost, A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds, method="highs")


@pytest.mark.parametrize("seed", range(12))
def test_the_lp_answer_agrees_with_highs_on_the_vertex_form(seed):
    d, kw, _ = _random_problem(seed)
    from ncsverify.control.multi_input import VectorCvxpySolver

    sol = VectorCvxpySolver().solve(d)
    res = _highs_vertex_form(d, kw)
    if res.status != 0:  # infeasible with the ramp: the fallback solves it without
        assert sol.status != Status.OPTIMAL and sol.fallback != Fallback.NONE
        return
    assert sol.status == Status.OPTIMAL and sol.fallback == Fallback.NONE
    assert sol.cost == pytest.approx(res.fun, rel=1e-6, abs=1e-9)
    # the answer is feasible for HiGHS's LP: u in the box and the rate bound, and with its
    # λ's minimised out (evaluate_vector) it attains HiGHS's optimum
    cost, lam, _ = evaluate_vector(d, sol.u)
    assert cost == pytest.approx(res.fun, rel=1e-6, abs=1e-9)
    assert np.all(sol.u >= d.u_min - 1e-9) and np.all(sol.u <= d.u_max + 1e-9)
    assert np.all(np.abs(sol.u - d.u_prev) <= d.du_max + 1e-9)
    assert lam <= d.ramp * (1 + 1e-9) + 1e-9
    x_next = d.x_pred0 + d.Bd @ sol.u
    assert np.all(x_next <= d.x_max + 1e-7) and np.all(x_next >= d.x_min - 1e-7)


def test_the_fallbacks_of_section_6_4():
    from ncsverify.control.multi_input import VectorCvxpySolver

    d, kw, _ = _random_problem(1)
    # Far from x_ss with almost no input authority V cannot fall by α3 in one step, so λ* > 0
    # and the ramp (18) cannot hold.
    m = len(kw["u_ss"])
    far = {**kw, "x_hat": kw["x_ss"] + 50.0, "ramp": 1e-9, "u_min": np.full(m, -1e-3),
           "u_max": np.full(m, 1e-3), "u_prev": np.zeros(m), "u_ss": np.zeros(m),
           "x_min": np.full(len(kw["x_ss"]), -np.inf), "x_max": np.full(len(kw["x_ss"]), np.inf)}
    sol = VectorCvxpySolver().solve(build_vector_problem2(_weights(d.P), **far))
    assert sol.status == Status.INFEASIBLE and sol.fallback == Fallback.NO_RAMP
    # no input keeps the next state inside a state bound: hold u_ss within rate and box
    stuck = {**kw, "x_min": np.full(len(kw["x_ss"]), 1e6), "x_max": np.full(len(kw["x_ss"]), 2e6)}
    problem = build_vector_problem2(_weights(d.P), **stuck)
    sol = VectorCvxpySolver().solve(problem)
    assert sol.fallback == Fallback.HOLD_SS and np.array_equal(sol.u, hold_input_vector(problem))
    expected = np.clip(np.clip(problem.u_ss, problem.u_prev - problem.du_max,
                               problem.u_prev + problem.du_max), problem.u_min, problem.u_max)
    assert np.array_equal(sol.u, expected)


def test_a_two_input_closed_loop_tracks_with_its_constraints_holding():
    """The plant above under the MPC with the actuator one sample late (a = 1: the input
    applied over [t_k, t_k+1) is u_{k−1}) and the measurement one sample old (b = 1: the
    controller predicts from x_{k−1}, with the box (11) from its history in W)."""
    from ncsverify.control.multi_input import design_inputs

    d = discretize_zoh(A, B, np.zeros(2), TS)
    u_min, u_max, du = np.array([-4.0, -4.0]), np.array([4.0, 4.0]), np.array([0.5, 0.5])
    x_end, u_end = steady_state_inputs(A, B, np.zeros(2), C, 2.0)
    design = design_inputs(d.Ad, d.Bd, Ts_s=TS, x_ss=x_end, u_ss=u_end, u_min=u_min,
                           u_max=u_max, du_max_per_s=du / TS, tau_max_sc_s=TS, tau_max_ca_s=TS,
                           max_entry=100.0)  # fmt: skip
    assert (design.a_max, design.b_max) == (1, 1)
    wu = design.wu
    assert np.allclose(wu, forward_box(u_min, u_max, du, 1))
    mpc = VectorOneStepMpc(weights=_weights(design.clf.P), delta=150.0)
    X, U = [np.zeros(2)], []
    applied = np.zeros(2)
    state = VectorMpcState(u_prev=np.zeros(2))
    refs = np.r_[np.zeros(5), np.full(195, 2.0)]
    lams = []
    for k, r in enumerate(refs):
        x_ss, u_ss = steady_state_inputs(A, B, np.zeros(2), C, r)
        x_hat = X[max(k - 1, 0)]
        lo, hi = feedback_box_inputs(d.Ad, d.Bd, d.fd, np.array(X[:k]).reshape(k, 2),
                                     np.array(U).reshape(k, 2), k, 1, 1, wu)  # fmt: skip
        state, sol, _ = mpc.step(
            state, reference_changed=k > 0 and r != refs[k - 1], x_hat=x_hat, Ad=d.Ad,
            Bd=d.Bd, fd=d.fd, x_ss=x_ss, u_ss=u_ss, u_min=u_min, u_max=u_max, du_max=du,
            x_min=np.full(2, -np.inf), x_max=np.full(2, np.inf), wu=wu, wx_lo=lo, wx_hi=hi,
        )  # fmt: skip
        assert sol.status == Status.OPTIMAL and sol.fallback == Fallback.NONE
        prev = U[-1] if U else np.zeros(2)
        lams.append(sol.lam)
        # the realised forward disturbance (2) lies in the box Wu (4)/(6), per input
        assert np.all(np.abs(applied - sol.u) <= wu + 1e-9)
        assert np.all(sol.u >= u_min - 1e-9) and np.all(sol.u <= u_max + 1e-9)
        assert np.all(np.abs(sol.u - prev) <= du + 1e-9)
        U.append(sol.u)
        X.append(d.Ad @ X[-1] + d.Bd @ applied + d.fd)
        applied = sol.u
        if k >= 1:  # the realised feedback disturbance (7) x_{k−1} − x_k lies in the box (11)
            xd = X[k - 1] - X[k]
            assert np.all(xd >= lo - 1e-9) and np.all(xd <= hi + 1e-9)
    assert abs(C @ X[-1] - 2.0) < 1e-2  # tracks the step
    assert lams[-1] < 1e-6  # λ* -> 0 (the relaxation vanishes at the end of the segment)
    assert np.allclose(U[-1], [1.6, 0.8], atol=1e-2)  # the least-norm steady input


def _pairs_brute_force(Ad, Bd, fd, X, U, k, a, b, wu):
    """The box (11) by enumerating, for every pair, every vertex of the u^d boxes of its b'
    steps (the hull of a zonotope is attained at its vertices)."""
    n = Bd.shape[0]
    lo, hi = np.zeros(n), np.zeros(n)
    for bp in range(1, b + 1):
        for ap in range(a + 1):
            j = k - ap - bp
            steps = [k - ap - i - 1 for i in range(bp)]
            if j < 0 or min(steps) < 0:
                continue
            for corner in itertools.product(*[_vertices(-wu, wu)] * bp):
                x = X[j]
                for i in reversed(range(bp)):  # propagate from x_j through b' steps
                    x = Ad @ x + Bd @ (U[steps[i]] + corner[i]) + fd
                xd = X[j] - x
                lo, hi = np.minimum(lo, xd), np.maximum(hi, xd)
    return lo, hi


@pytest.mark.parametrize("seed", range(6))
def test_the_box_11_equals_its_brute_force_and_the_scalar_box(seed):
    from ncsverify.disturbance import feedback_box

    rng = np.random.default_rng(seed)
    n, m, a, b, k = 3, 2, int(rng.integers(0, 3)), int(rng.integers(1, 3)), 6
    Ad = np.eye(n) + 0.2 * rng.normal(size=(n, n))
    Bd, fd = rng.normal(size=(n, m)), 0.1 * rng.normal(size=n)
    X, U = rng.normal(size=(k, n)), rng.normal(size=(k, m))
    wu = rng.uniform(0, 0.5, size=m)
    lo, hi = feedback_box_inputs(Ad, Bd, fd, X, U, k, a, b, wu)
    blo, bhi = _pairs_brute_force(Ad, Bd, fd, X, U, k, a, b, wu)
    assert np.allclose(lo, blo, atol=1e-12) and np.allclose(hi, bhi, atol=1e-12)
    # one input: the same box as the scalar (11) of ncsverify.disturbance
    slo, shi = feedback_box(Ad, Bd[:, 0], fd, X, U[:, 0], k, a, b, wu[0])
    one = feedback_box_inputs(Ad, Bd[:, :1], fd, X, U[:, :1], k, a, b, wu[:1])
    assert np.allclose(one[0], slo, atol=1e-12) and np.allclose(one[1], shi, atol=1e-12)
    # an unknown state drops the pairs that need it, as for one input
    X[k - 1 - a] = np.nan
    slo, shi = feedback_box(Ad, Bd[:, 0], fd, X, U[:, 0], k, a, b, wu[0])
    one = feedback_box_inputs(Ad, Bd[:, :1], fd, X, U[:, :1], k, a, b, wu[:1])
    assert np.allclose(one[0], slo, atol=1e-12) and np.allclose(one[1], shi, atol=1e-12)


def test_a_campaign_takes_a_two_input_plant_with_the_cvxpy_solver_only():
    from ncsverify.campaign import parse_campaign

    campaign = {
        "name": "two-inputs", "seed": 1, "runs": 1,
        "plant": {"kind": "lti", "model": {"A": A.tolist(), "B": B.tolist(), "C": C.tolist(),
                                           "u_min": -4.0, "u_max": 4.0}},
        "network": {"design_tau_max_s": 0.005,
                    "sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.005},
                    "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.005}},
        "reference": {"kind": "step", "start": 0.0, "end": 1.0, "at_s": 0.05, "duration_s": 0.3},
    }  # fmt: skip
    # the default solver is the exact one, whose interval is of one input (docs/method.md §6.2)
    with pytest.raises(ConfigError, match=r"^controller\.solver = 'exact': the plant has 2 "):
        parse_campaign(campaign)
    spec = parse_campaign({**campaign, "controller": {"kind": "mpc", "solver": "cvxpy"}})
    assert spec.controller.solver == "cvxpy"


def test_the_design_refuses_where_an_assumption_fails():
    from ncsverify.control.multi_input import design_inputs

    d = discretize_zoh(A, B, np.zeros(2), TS)
    x_ss, u_ss = steady_state_inputs(A, B, np.zeros(2), C, 2.0)  # u_ss = (1.6, 0.8)
    common = dict(Ts_s=TS, x_ss=x_ss, u_ss=u_ss, tau_max_sc_s=TS, tau_max_ca_s=2 * TS,
                  max_entry=100.0)  # fmt: skip
    design = design_inputs(d.Ad, d.Bd, u_min=-4.0, u_max=4.0, du_max_per_s=[10.0, 1.0],
                           **common)  # fmt: skip
    assert (design.a_max, design.b_max) == (2, 1) and design.clf.rho_v < 1
    assert np.allclose(design.wu, [min(8.0, 2 * 10.0 * TS), min(8.0, 2 * 1.0 * TS)])
    with pytest.raises(ConfigError, match=r"needs input 0 at u_ss = 1\.6, outside its box"):
        design_inputs(d.Ad, d.Bd, u_min=-1.0, u_max=1.0, **common)
    with pytest.raises(ConfigError, match=r"state 1 = 0\.4, outside the state bounds"):
        design_inputs(d.Ad, d.Bd, u_min=-4.0, u_max=4.0, x_max=[10.0, 0.3], **common)
    with pytest.raises(ConfigError, match="below u_max per input"):
        design_inputs(d.Ad, d.Bd, u_min=[-4.0, 5.0], u_max=4.0, **common)
    with pytest.raises(ConfigError, match="not reachable from any input"):
        design_inputs(np.diag([1.2, 0.5]), np.array([[0.0, 0.0], [1.0, 2.0]]), u_min=-4.0,
                      u_max=4.0, **common)  # fmt: skip
