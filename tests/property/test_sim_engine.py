"""The closed-loop engine against independent references on linear plants (docs/method.md §3–§5).

* ``sampled`` actuator: the simulated states follow the paper's discrete model
  ``x_{k+1} = A_d x_k + B_d u_{k−a_k}`` (A_d, B_d from scipy.signal.cont2discrete of the transfer
  function's state space, written out here) to 1e-12, and every recorded index and realised
  disturbance (m_k, j_k, m_{j_k}, x̂_k, u^d (2), x^d (7)) equals a recomputation from the delays
  alone (message j received at t_k iff j Ts + τ_j ≤ k Ts, newest wins, docs/method.md §4).
* The baseline controller's decisions equal ``clip(u_ss + K (x̂_k − x_ss))`` with the rate bound,
  so the engine hands the controller the right measurement.
* ``on-arrival`` actuator: the states equal a scipy.integrate.solve_ivp integration of the plant
  under the input signal rebuilt event by event from the recorded controls and the delays, and
  u^d's recorded range is that of every value applied in each interval.
* Zero delays: both fidelities give the same trajectory (also on the drivetrain).

Whatever the controller does (the DC servo under delays may oscillate), the properties are about
the loop's bookkeeping and the plant's propagation.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete

from ncsverify.plant import Propagator, dc_servo, double_integrator, drivetrain
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.engine import LoopSettings, simulate
from ncsverify.sim.references import named_profile
from ncsverify.testing import loop_delays

TS = 0.005
TAU_MAX = 0.017  # 3.4 Ts: a = b = 4
TOL = 1e-9 * TS  # "exactly at a sampling instant" (docs/method.md §4, ncsverify.sim.timing)


@dataclass(frozen=True)
class Case:
    name: str
    A: np.ndarray  # continuous-time, written from the transfer function
    B: np.ndarray
    plant: object
    u_max: float
    du: float  # rate bound per sample (inf: none)


def _case(name: str) -> Case:
    if name == "dc-servo":  # 1000 / (s (s + 1))
        A, B = np.array([[0.0, 1.0], [0.0, -1.0]]), np.array([[0.0], [1000.0]])
        return Case(name, A, B, dc_servo(), 1.0, np.inf)
    # 1 / s², with a rate bound of 0.2 per sample so (5) is exercised
    A, B = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]])
    return Case(name, A, B, double_integrator(du_max_per_s=0.2 / TS), 1.0, 0.2)


CASES = {name: _case(name) for name in ("dc-servo", "double-integrator")}


def _linear_design(case: Case, kind: str, **settings):
    return design_controller(
        case.plant, Ts_s=TS, design_reference=0.0, tau_max_sc_s=TAU_MAX, tau_max_ca_s=TAU_MAX,
        kind=kind, settings=settings or None,
    )  # fmt: skip


DESIGNS = {
    (name, kind): _linear_design(case, kind)
    for name, case in CASES.items()
    for kind in ("baseline", "mpc")
}


def _discrete(case: Case) -> tuple[np.ndarray, np.ndarray]:
    Ad, Bd, *_ = cont2discrete((case.A, case.B, np.eye(2), np.zeros((2, 1))), TS, method="zoh")
    return Ad, Bd[:, 0]


def _newest(tau_row: np.ndarray) -> np.ndarray:
    """Per instant k the newest message j with j Ts + τ_j ≤ k Ts (−1: pre-start), brute force."""
    K = len(tau_row)
    out = np.full(K, -1)
    for k in range(K):
        for j in range(k + 1):
            if np.isfinite(tau_row[j]) and j * TS + tau_row[j] <= k * TS + TOL:
                out[k] = max(out[k], j)
    return out


@st.composite
def loops(draw, *, max_runs: int = 3, max_steps: int = 20):
    """Initial states and inputs, a per-run reference step and both channels' delays."""
    R = draw(st.integers(1, max_runs))
    K = draw(st.integers(1, max_steps))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    x0 = rng.uniform(-0.2, 0.2, (R, 2)) * draw(st.sampled_from([0.0, 1.0]))
    u0 = rng.uniform(-1.0, 1.0, R) * draw(st.sampled_from([0.0, 1.0]))
    step_at = rng.integers(0, K + 1, R)
    levels = rng.uniform(-0.3, 0.3, (R, 2))
    ref = np.where(np.arange(K)[None, :] < step_at[:, None], levels[:, :1], levels[:, 1:])
    a = draw(st.integers(0, 5))  # up to one sample beyond the design bound a = 4
    tau_sc = draw(loop_delays(n_runs=R, n_steps=K, Ts_s=TS, max_samples=a))
    tau_ca = draw(loop_delays(n_runs=R, n_steps=K, Ts_s=TS, max_samples=a))
    return x0, u0, ref, tau_sc, tau_ca


def _simulate(case: Case, kind: str, loop, fidelity: str):
    x0, u0, ref, tau_sc, tau_ca = loop
    return simulate(
        DESIGNS[(case.name, kind)], Propagator(case.plant, substep_s=5e-4), x0=x0, u0=u0,
        reference=ref, tau_sc_s=tau_sc, tau_ca_s=tau_ca, settings=LoopSettings(fidelity=fidelity),
    )  # fmt: skip


def _check_bookkeeping(trace, loop) -> tuple[np.ndarray, np.ndarray]:
    """Recorded indices, x̂, u_applied and x^d against the delays; returns (meas, ctrl)."""
    x0, u0, _, tau_sc, tau_ca = loop
    R, K = tau_sc.shape
    meas = np.stack([_newest(tau_sc[r]) for r in range(R)])
    ctrl = np.stack([_newest(tau_ca[r]) for r in range(R)])
    np.testing.assert_array_equal(trace.meas_index, meas)
    np.testing.assert_array_equal(trace.ctrl_index, ctrl)
    X = trace.X  # (R, K+1, n): x(t_0) .. x(t_K)

    def x_at(r, j):  # x_j; index −1 is the pre-start state (the loop at rest at x0)
        return x0[r] if j < 0 else X[r, j]

    def u_at(r, j):  # u_j; index −1 is the pre-start input u0
        return u0[r] if j < 0 else trace.u[r, j]

    for r in range(R):
        for k in range(K):
            j = ctrl[r, k]
            m_of_j = meas[r, j] if j >= 0 else -1
            assert trace.meas_of_ctrl[r, k] == m_of_j
            assert np.array_equal(trace.x_hat[r, k], x_at(r, meas[r, k]))
            assert trace.u_applied[r, k] == u_at(r, j)
            # (7): state the applied control was computed from minus the true state then
            np.testing.assert_array_equal(trace.xd[r, k], x_at(r, m_of_j) - x_at(r, j))
    np.testing.assert_array_equal(trace.a, np.arange(K) - ctrl)
    return meas, ctrl


@pytest.mark.parametrize("plant", list(CASES))
@settings(max_examples=50)
@given(loop=loops())
def test_sampled_loop_is_the_discrete_model_and_bookkeeping_matches(plant, loop):
    case = CASES[plant]
    trace = _simulate(case, "baseline", loop, "sampled")
    x0, u0, ref, _, _ = loop
    R, K = ref.shape
    meas, ctrl = _check_bookkeeping(trace, loop)
    applied = np.where(ctrl >= 0, np.take_along_axis(trace.u, np.maximum(ctrl, 0), 1), u0[:, None])
    # (2) in sampled mode: one value per interval, u^d = u_{k−a_k} − u_k
    np.testing.assert_array_equal(trace.ud_lo, applied - trace.u)
    np.testing.assert_array_equal(trace.ud_hi, applied - trace.u)
    # The discrete model, one step from each simulated state, 1e-12 relative.
    Ad, Bd = _discrete(case)
    X = trace.X
    pred = np.einsum("ij,rkj->rki", Ad, X[:, :-1]) + Bd[None, None, :] * applied[:, :, None]
    scale = np.abs(X[:, :-1]) @ np.abs(Ad).T + np.abs(applied)[:, :, None] * np.abs(Bd)
    assert np.all(np.abs(X[:, 1:] - pred) <= 1e-12 * scale + 1e-300)
    # Rolled out from x0 with the applied inputs only (errors accumulate over K steps).
    x = x0.copy()
    for k in range(K):
        x = x @ Ad.T + applied[:, k, None] * Bd
        assert np.all(np.abs(X[:, k + 1] - x) <= 1e-11 * (np.abs(x) + np.abs(X[:, : k + 2]).max()))
    # The one-step prediction error (I8) of the linear model from x̂_k with u_k.
    x_hat = np.where(
        meas[:, :, None] >= 0, X[np.arange(R)[:, None], np.maximum(meas, 0)], x0[:, None]
    )
    pred_hat = np.einsum("ij,rkj->rki", Ad, x_hat) + Bd * trace.u[:, :, None]
    np.testing.assert_allclose(trace.pred_error, X[:, 1:] - pred_hat, rtol=0, atol=1e-9)
    # The baseline controller saw x̂_k = x_{m_k}: u_k = clip(u_ss + K (x̂_k − x_ss)), rate (5).
    gain = DESIGNS[(plant, "baseline")].clf.K
    u_prev = u0.copy()
    for k in range(K):
        x_ss = np.stack([ref[:, k], np.zeros(R)], axis=1)  # C x = r, u_ss = 0 (pole at 0)
        raw = (x_hat[:, k] - x_ss) @ gain
        u = np.clip(np.clip(raw, u_prev - case.du, u_prev + case.du), -case.u_max, case.u_max)
        np.testing.assert_allclose(trace.u[:, k], u, rtol=1e-12, atol=1e-15)
        u_prev = trace.u[:, k]


@settings(max_examples=25)
@given(loop=loops(max_steps=12))
def test_sampled_mpc_loop_is_the_discrete_model(loop):
    """Same discrete-model and bookkeeping property with the MPC in the loop."""
    case = CASES["double-integrator"]
    trace = _simulate(case, "mpc", loop, "sampled")
    _, ctrl = _check_bookkeeping(trace, loop)
    u0 = loop[1]
    applied = np.where(ctrl >= 0, np.take_along_axis(trace.u, np.maximum(ctrl, 0), 1), u0[:, None])
    Ad, Bd = _discrete(case)
    X = trace.X
    pred = np.einsum("ij,rkj->rki", Ad, X[:, :-1]) + Bd[None, None, :] * applied[:, :, None]
    scale = np.abs(X[:, :-1]) @ np.abs(Ad).T + np.abs(applied)[:, :, None] * np.abs(Bd)
    assert np.all(np.abs(X[:, 1:] - pred) <= 1e-12 * scale + 1e-300)


# --- on-arrival --------------------------------------------------------------------------------


def _input_signal(tau_row: np.ndarray, u: np.ndarray, u0: float) -> list[tuple[float, float]]:
    """The actuator's input as (switch time s, value), event by event: arrivals in time order,
    each applied the instant it arrives if it is newer than the one held (docs/method.md §4)."""
    events = sorted(
        (j * TS + tau_row[j], j) for j in range(len(tau_row)) if np.isfinite(tau_row[j])
    )
    held, signal = -1, [(-np.inf, u0)]
    for t, j in events:
        if j > held:
            held = j
            signal.append((t, u[j]))
    return signal


def _interval_values(signal, k: int) -> list[float]:
    """Values applied for a positive time inside [t_k, t_{k+1}) (switches within TOL of an
    instant count at that instant; simultaneous switches: only the last)."""
    t0, t1 = k * TS, (k + 1) * TS
    start = [v for t, v in signal if t <= t0 + TOL][-1]
    inside = [(t, v) for t, v in signal if t0 + TOL < t < t1 - TOL]
    values = [start]
    for i, (t, v) in enumerate(inside):
        if i + 1 < len(inside) and inside[i + 1][0] - t <= TOL:
            continue
        values.append(v)
    return values


def _solve_ivp_states(case: Case, x0: np.ndarray, signal, K: int) -> np.ndarray:
    """x(t_0..t_K) of ẋ = A x + B u with breakpoints at every switch and sampling instant."""
    breaks = sorted({k * TS for k in range(K + 1)} | {t for t, _ in signal if 0 < t < K * TS})
    out = [x0]
    x = x0.copy()
    for a, b in itertools.pairwise(breaks):
        if b - a <= 1e-15:
            continue
        u = [v for t, v in signal if t <= a + 1e-15][-1]
        sol = solve_ivp(
            lambda t, y, u=u: case.A @ y + case.B[:, 0] * u, (a, b), x, method="DOP853",
            rtol=1e-12, atol=1e-14,
        )  # fmt: skip
        x = sol.y[:, -1]
        if any(abs(b - k * TS) < 1e-15 for k in range(1, K + 1)):
            out.append(x.copy())
    return np.array(out)


@pytest.mark.parametrize("plant", list(CASES))
@settings(max_examples=30)
@given(loop=loops(max_runs=2, max_steps=12))
def test_on_arrival_matches_solve_ivp_of_the_same_input_switching(plant, loop):
    case = CASES[plant]
    trace = _simulate(case, "baseline", loop, "on-arrival")
    x0, u0, _, tau_sc, tau_ca = loop
    R, K = tau_sc.shape
    _check_bookkeeping(trace, loop)  # indices at the sampling instants as in sampled mode
    for r in range(R):
        signal = _input_signal(tau_ca[r], trace.u[r], u0[r])
        ref = _solve_ivp_states(case, x0[r], signal, K)
        assert ref.shape == trace.X[r].shape
        scale = np.abs(ref).max(axis=0) + 1e-3
        assert np.all(np.abs(trace.X[r] - ref) <= 1e-9 * scale), np.abs(trace.X[r] - ref).max()
        for k in range(K):
            ud = np.array(_interval_values(signal, k)) - trace.u[r, k]
            assert trace.ud_lo[r, k] == ud.min() and trace.ud_hi[r, k] == ud.max(), (r, k)


@pytest.mark.parametrize("plant", list(CASES))
@settings(max_examples=20)
@given(loop=loops(max_steps=15))
def test_zero_delays_both_fidelities_agree_on_linear_plants(plant, loop):
    x0, u0, ref, tau_sc, _ = loop
    zero = np.zeros_like(tau_sc)
    loop = (x0, u0, ref, zero, zero)
    sampled = _simulate(CASES[plant], "mpc", loop, "sampled")
    arrival = _simulate(CASES[plant], "mpc", loop, "on-arrival")
    np.testing.assert_allclose(arrival.X, sampled.X, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(
        arrival.ctrl_index, np.arange(ref.shape[1])[None].repeat(len(x0), 0)
    )


def test_zero_delays_both_fidelities_agree_on_the_drivetrain():
    """Launch from rest (clutch open at idle: piece switches and resets) for 0.4 s."""
    plant = drivetrain(gear=1)
    design = design_controller(
        plant, Ts_s=TS, design_reference=30.0, tau_max_sc_s=TAU_MAX, tau_max_ca_s=TAU_MAX
    )
    profile = named_profile("acceleration")
    K = 80
    start = plant.steady_state(profile.start_value)
    traces = {}
    for fidelity in ("sampled", "on-arrival"):
        traces[fidelity] = simulate(
            design,
            Propagator(plant, substep_s=5e-4),
            x0=start.x_ss[None],
            u0=np.array([start.u_ss]),
            reference=profile.sample(TS, K)[None],
            tau_sc_s=np.zeros((1, K)),
            tau_ca_s=np.zeros((1, K)),
            settings=LoopSettings(fidelity=fidelity),
        )
    s, a = traces["sampled"], traces["on-arrival"]
    assert np.ptp(s.X[0, :, 4]) > 0, "the launch must move the wheel"
    scale = np.abs(s.X).max(axis=1, keepdims=True)
    assert np.all(np.abs(a.X - s.X) <= 1e-9 * scale)
    np.testing.assert_array_equal(a.piece, s.piece)
    np.testing.assert_allclose(a.u, s.u, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(a.ud_lo, np.zeros((1, K)))


# docs/method.md §6.5 freezes the clutch torsion x1 in the prediction while the drivetrain's clutch
# is open (its mode 1). LinearPlant.mode_of_piece is [1] too: the reading must not freeze the
# position of the DC servo or the double integrator (it once did; the controller node now applies
# it to the drivetrain only).
@pytest.mark.parametrize("plant", list(CASES))
def test_linear_plants_are_not_frozen_by_default(plant):
    case = CASES[plant]
    design = _linear_design(case, "baseline")
    K = 5
    trace = simulate(
        design, Propagator(case.plant, substep_s=5e-4), x0=np.array([[0.1, 0.0]]),
        u0=np.zeros(1), reference=np.zeros((1, K)), tau_sc_s=np.zeros((1, K)),
        tau_ca_s=np.zeros((1, K)), settings=LoopSettings(),
    )  # fmt: skip
    assert not trace.frozen.any()
    # The baseline decision uses the measured position: u_0 = K (x0 − x_ss) with x_ss = 0.
    np.testing.assert_allclose(trace.u[0, 0], np.clip(np.array([0.1, 0.0]) @ design.clf.K, -1, 1))
