"""OneStepMpc in a closed loop on the DC servo (sampled timing): ramp (18), re-initialisation,
constraints, and exact vs cvxpy decisions; plus the baseline and the open-mode helper."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify.control.base import StepInput
from ncsverify.control.baseline import SaturatedLqr
from ncsverify.control.clf import synthesize_clf
from ncsverify.control.mpc import OneStepMpc, freeze_state_in_prediction
from ncsverify.control.problem2 import Fallback, Status
from ncsverify.disturbance import feedback_box, forward_set, w_support_pm
from ncsverify.errors import ConfigError
from ncsverify.testing import dc_servo_discrete, message_delays

AD, BD = dc_servo_discrete(0.005)
DESIGN = synthesize_clf(AD, BD, Q=np.diag([1.0, 1e-4]), R=1e-3)
U_MIN, U_MAX, DU = -1.0, 1.0, 0.5
RHO, M, DELTA = 0.99, 5, 15000.0


def _closed_loop(mpc, refs, changes, a, b, d_ca, d_sc, *, other=None):
    """Sampled-timing loop, W from ncsverify.disturbance; returns the records (and the other
    solver's records on the same data when ``other`` is given)."""
    n_steps = len(refs)
    xs = [np.zeros(2)]
    us = []
    w = forward_set(U_MIN, U_MAX, DU, a)
    state = mpc.initial_state(1, 0.0)
    state_o = None if other is None else other.initial_state(1, 0.0)
    recs, recs_o = [], []
    for k in range(n_steps):
        got = [i for i in range(k + 1) if i + d_sc[i] <= k]
        m = max(got) if got else 0
        x_hat = xs[m]
        x_known = np.array([xs[i] if i + d_sc[i] <= k else [np.nan] * 2 for i in range(k + 1)])
        u_known = np.array([*us, 0.0])
        lo, hi = feedback_box(AD, BD, None, x_known, u_known, k, a, b, w)
        inputs = StepInput(
            k=k,
            x_hat=x_hat[None],
            meas_index=np.array([m]),
            reference=np.array([refs[k]]),
            reference_changed=np.array([changes[k]]),
            x_ss=np.array([[refs[k], 0.0]]),
            u_ss=np.zeros(1),
            Ad=AD,
            Bd=BD,
            fd=np.zeros(2),
            u_min=U_MIN,
            u_max=U_MAX,
            du_max=DU,
            x_min=np.array([-np.inf, -50.0]),
            x_max=np.array([np.inf, 50.0]),
            w_support=w_support_pm(DESIGN.P, BD, w, lo, hi)[None],
        )
        if other is not None:
            _, rec_o = other.step(state, inputs)  # same state: same data for both solvers
            recs_o.append(rec_o)
        state, rec = mpc.step(state, inputs)
        recs.append(rec)
        us.append(rec.u[0])
        got = [i for i in range(k + 1) if i + d_ca[i] <= k]
        u_applied = us[max(got)] if got else us[0]
        xs.append(AD @ xs[-1] + BD * u_applied)
    del state_o
    return recs, recs_o, np.array(xs)


@st.composite
def scenarios(draw, n_steps=60):
    a = draw(st.integers(0, 2))
    b = draw(st.integers(0, 2))
    n_seg = draw(st.integers(1, 4))
    starts = sorted(
        draw(st.sets(st.integers(1, n_steps - 1), min_size=n_seg - 1, max_size=n_seg - 1))
    )
    levels = draw(st.lists(st.floats(-0.05, 0.05), min_size=n_seg, max_size=n_seg))
    refs, changes, seg = [], [], 0
    for k in range(n_steps):
        if seg < len(starts) and k == starts[seg]:
            seg += 1
        refs.append(levels[seg])
        changes.append(k in starts)
    return a, b, refs, changes, draw(message_delays(n_steps, a)), draw(message_delays(n_steps, b))


MPC = OneStepMpc(P=DESIGN.P, rho=RHO, m_horizon=M, delta=DELTA)


@settings(max_examples=40)
@given(scenarios())
def test_ramp_bound_and_reinitialisation_in_closed_loop(sc):
    a, b, refs, changes, d_ca, d_sc = sc
    recs, _, _ = _closed_loop(MPC, refs, changes, a, b, d_ca, d_sc)
    lam_prev, k_exp, u_prev = 0.0, 1, 0.0
    root = RHO ** (1 / M)
    for k, rec in enumerate(recs):
        if changes[k]:
            k_exp, lam_prev = 1, 0.0
        assert rec.k[0] == k_exp  # re-initialised exactly at reference changes (and at start)
        ramp = root * (lam_prev + root ** (k_exp - 1) * DELTA)  # (18), written out here
        assert rec.ramp[0] == pytest.approx(ramp, rel=1e-14)
        assert rec.lam[0] >= 0.0
        if rec.fallback[0] == Fallback.NONE:
            assert rec.status[0] == Status.OPTIMAL
            assert rec.lam[0] <= rec.ramp[0]  # I5
        # Box (3) and rate (5) hold for every decision, fallback or not.
        assert U_MIN <= rec.u[0] <= U_MAX
        assert abs(rec.u[0] - u_prev) <= DU * (1 + 1e-12)
        lam_prev, k_exp, u_prev = rec.lam[0], k_exp + 1, rec.u[0]


def test_exact_and_cvxpy_take_the_same_decisions_in_closed_loop():
    cvx = OneStepMpc(P=DESIGN.P, rho=RHO, m_horizon=M, delta=DELTA, solver="cvxpy")
    n = 40
    refs = [0.03] * 20 + [-0.02] * 20
    changes = [k == 20 for k in range(n)]
    rng = np.random.default_rng(5)
    d_ca, d_sc = list(rng.integers(0, 2, n)), list(rng.integers(0, 3, n))
    recs, recs_o, _ = _closed_loop(MPC, refs, changes, 1, 2, d_ca, d_sc, other=cvx)
    for rec, ref in zip(recs, recs_o, strict=True):
        assert ref.status[0] == rec.status[0] and ref.fallback[0] == rec.fallback[0]
        assert rec.cost[0] == pytest.approx(ref.cost[0], rel=1e-6, abs=1e-9)


def test_mpc_tracks_small_steps_and_lambda_vanishes():
    n = 200
    refs = [0.04] * 100 + [-0.02] * 100
    changes = [k == 100 for k in range(n)]
    recs, _, xs = _closed_loop(MPC, refs, changes, 0, 0, [0] * n, [0] * n)
    assert abs(xs[100, 0] - 0.04) < 1e-3 and abs(xs[-1, 0] + 0.02) < 1e-3
    assert max(r.lam[0] for r in recs[80:100]) < 1e-6
    assert all(r.fallback[0] == Fallback.NONE for r in recs)


def test_baseline_respects_box_and_rate_and_is_lqr_inside():
    base = SaturatedLqr(K=DESIGN.K)
    st0 = base.initial_state(3, 0.0)
    x_hat = np.array([[0.0, 0.0], [1e-4, 0.0], [-1.0, 0.0]])
    x_ss = np.zeros((3, 2))
    inputs = StepInput(
        k=0, x_hat=x_hat, meas_index=np.zeros(3, dtype=int), reference=np.zeros(3),
        reference_changed=np.zeros(3, dtype=bool), x_ss=x_ss, u_ss=np.zeros(3),
        Ad=np.full((3, 2, 2), np.nan), Bd=np.full((3, 2), np.nan), fd=np.full((3, 2), np.nan),
        u_min=-1.0, u_max=1.0, du_max=0.5, x_min=np.full(2, -np.inf), x_max=np.full(2, np.inf),
    )  # fmt: skip
    _, rec = base.step(st0, inputs)  # the baseline reads no prediction model (NaN here)
    np.testing.assert_allclose(rec.u, [0.0, DESIGN.K @ x_hat[1], 0.5])
    assert np.all(np.isnan(rec.lam))


def test_freeze_state_in_prediction():
    x, A, B, f = freeze_state_in_prediction(
        np.array([[1.0, 2.0], [3.0, 4.0]]), AD, BD, np.ones(2), index=0, mask=[True, False]
    )
    nxt = np.einsum("rij,rj->ri", A, x) + B * 7.0 + f
    assert nxt[0, 0] == 0.0 and x[0, 0] == 0.0
    np.testing.assert_allclose(nxt[1], AD @ [3.0, 4.0] + BD * 7.0 + 1.0)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="rho"):
        OneStepMpc(P=DESIGN.P, rho=1.0)
    with pytest.raises(ConfigError, match="full column rank"):
        OneStepMpc(P=np.ones((3, 2)))
    with pytest.raises(ConfigError, match="solver"):
        OneStepMpc(P=DESIGN.P, solver="exactt")
