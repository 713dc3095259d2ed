"""Every invariant made to hold and made to fail on purpose (docs/method.md §8).

Two kinds of cases:

* campaign level: a campaign mapping (``parse_campaign``) expanded and simulated by the runner,
  the drivetrain in the sampled fidelity, short runs (≤ 0.6 s);
* loop level: the linear DC servo (with a finite rate bound, which the campaign schema's linear
  plants lack) simulated by the engine with hand-made delay sequences, where (11) is exact.

Expected signs and values come from the definitions (each test says how), and where a value is
asserted it is recomputed from the trace independently of ncsverify.invariants.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from _servo import servo_step_loop

from ncsverify.campaign import expand, parse_campaign
from ncsverify.control.problem2 import Fallback, Status
from ncsverify.disturbance import delay_steps
from ncsverify.plant import dc_servo, load_drivetrain_params
from ncsverify.runner import check_group, simulate_group, simulate_runs
from ncsverify.sim.controller_node import design_controller

TS = 0.005
STEP = {"kind": "step", "name": "step", "start": 10.0, "end": 15.0, "at_s": 0.1, "duration_s": 0.6}


def _uniform(tau_max_s: float) -> dict:
    return {"kind": "uniform", "tau_max_s": tau_max_s}


def _mapping(*, network=None, reference=None, controller=None, invariants=None, runs=2) -> dict:
    return {
        "name": "invariants-test",
        "seed": 7,
        "runs": runs,
        "plant": {"kind": "drivetrain", "gear": 1},
        "network": network
        or {
            "design_tau_max_s": 0.017,
            "sensor_to_controller": _uniform(0.017),
            "controller_to_actuator": _uniform(0.017),
        },
        "reference": reference or STEP,
        "controller": controller or {"kind": "mpc", "solver": "exact"},
        "simulation": {"fidelity": "sampled", "Ts_s": TS},
        "invariants": invariants or {},
    }


_CACHE: dict[str, tuple] = {}


def _campaign(key: str, mapping: dict):
    """Simulate a campaign once (cached per test module): trace, design, results."""
    if key not in _CACHE:
        spec = parse_campaign(mapping)
        runs = expand(spec)
        options = {inv.name: inv.to_config() for inv in spec.invariants}
        trace, design, plants = simulate_group(runs)
        results, _ = check_group(trace, design, plants, runs, options)
        _CACHE[key] = (trace, design, results, runs, options)
    return _CACHE[key]


def _in_bound():
    return _campaign("in-bound", _mapping())


def _beyond_design():
    # Design for τmax = Ts (a = b = 1), while every control message takes 3.4 Ts.
    network = {
        "design_tau_max_s": 0.005,
        "sensor_to_controller": _uniform(0.017),
        "controller_to_actuator": {"kind": "constant", "delay_s": 0.017},
    }
    return _campaign("beyond", _mapping(network=network))


# ---------------------------------------------------------------------------------- I9 and I3
def _age_samples(tau: np.ndarray) -> np.ndarray:
    """k − (newest message j with j Ts + τ_j ≤ t_k, −1 if none), per run and sample, by loops."""
    R, K = tau.shape
    out = np.empty((R, K), dtype=int)
    for r in range(R):
        for k in range(K):
            got = [j for j in range(k + 1) if j * TS + tau[r, j] <= k * TS + 1e-12]
            out[r, k] = k - max(got, default=-1)
    return out


def _i9_want(trace, a: int, b: int) -> np.ndarray:
    """Worst over the run of min(a − age_ca, b − age_sc)·Ts, from the delays alone."""
    sc, ca = _age_samples(trace.tau_sc_s), _age_samples(trace.tau_ca_s)
    return (np.minimum(a - ca, b - sc) * TS).min(axis=1)


def test_i9_holds_when_every_delay_is_within_the_design_bound():
    trace, _, results, _, _ = _in_bound()
    np.testing.assert_array_less(trace.tau_sc_s, 0.017 + 1e-15)
    assert results["I9"].passed.all()
    np.testing.assert_allclose(results["I9"].margin, _i9_want(trace, 4, 4), atol=1e-15)


def test_i9_fails_when_delays_exceed_the_design_bound():
    trace, _, results, _, _ = _beyond_design()
    # Every control takes 0.017 s = 3.4 Ts: the actuator holds one 4 samples old, design a = 1.
    np.testing.assert_allclose(results["I9"].margin, (1 - 4) * TS, atol=1e-15)
    np.testing.assert_allclose(results["I9"].margin, _i9_want(trace, 1, 1), atol=1e-15)
    assert not results["I9"].passed.any()


def _forward_margin(trace, a_steps: int, w: float) -> np.ndarray:
    """w − max_k |u_{k−a} − u_k| for a constant forward delay of a samples (u_{<0} = u0)."""
    u = trace.u
    padded = np.concatenate([np.repeat(trace.u0[:, None], a_steps, axis=1), u], axis=1)
    return w - np.abs(padded[:, : u.shape[1]] - u).max(axis=1)


def test_i3_holds_within_the_design_bound():
    _trace, design, results, _, _ = _in_bound()
    # (6): with a_k ≤ a and the rate bound (5), |u^d_k| ≤ a_k uΔ ≤ a uΔ = w.
    assert design.a_max == 4 and design.wu == pytest.approx(min(4 * design.du_max, 187.0))
    assert results["I1"].passed.all()  # the rate bound the argument needs
    assert results["I3"].passed.all()


def test_i3_fails_when_the_forward_delay_exceeds_the_design():
    trace, design, results, _, _ = _beyond_design()
    a_real = math.ceil(0.017 / TS)  # 4 samples late, every message
    np.testing.assert_array_equal(trace.a[:, a_real:], a_real)
    c = design.model.constraints
    w = min(c.u_max - c.u_min, delay_steps(0.005, TS) * c.du_max(TS))
    assert design.wu == pytest.approx(w)
    want = _forward_margin(trace, a_real, w)
    np.testing.assert_allclose(results["I3"].margin, want, atol=1e-9)
    # The step makes the controller move at its full rate for more than one sample, so some
    # |u_{k−4} − u_k| exceeds the design's w = 1·uΔ.
    assert not results["I3"].passed.any()


# ---------------------------------------------------------------------------------- I4
def _servo_loop(tau_sc, tau_ca, *, design_tau_s, u0=None, K=160):
    """DC servo (rate bound 200 /s) in the sampled loop; reference step 0 -> 1 at sample 10."""
    return servo_step_loop(tau_sc, tau_ca, du_max_per_s=200.0, design_tau_s=design_tau_s, u0=u0,
                           K=K)  # fmt: skip


def test_i4_holds_exactly_on_a_linear_plant_in_the_sampled_loop():
    """docs/method.md §5: for a linear plant and the sampled actuator, (11) bounds x^d exactly."""
    rng = np.random.default_rng(1)
    tau = rng.uniform(0.0, 0.009, (2, 2, 160))
    trace, design, results = _servo_loop(tau[0], tau[1], design_tau_s=0.009)
    assert design.a_max == design.b_max == 2
    assert results["I3"].passed.all() and results["I9"].passed.all()
    assert results["I4"].passed.all()
    assert (np.abs(trace.xd) > 1e-6).any()  # ... and not trivially: x^d is not always 0


def test_i4_fails_when_sensor_messages_are_lost_beyond_the_design():
    """A burst of lost measurements during the step: b_k far above b, x^d leaves Wx_k."""
    K = 160
    tau_sc = np.full((1, K), 0.004)
    tau_sc[:, 12:40] = np.inf  # 28 measurements lost while the servo moves
    tau_ca = np.full((1, K), 0.004)
    trace, design, results = _servo_loop(tau_sc, tau_ca, design_tau_s=0.009)
    assert trace.b.max() > design.b_max  # the realised feedback delay leaves the design
    # ... which the age check sees although every delivered delay is within the bound: I4's
    # failure lies outside its assumption.
    assert not results["I9"].passed.any()
    np.testing.assert_allclose(results["I9"].margin, _i9_want(trace, 2, 2), atol=1e-15)
    assert not results["I4"].passed.any()
    k = round(results["I4"].t_worst_s[0] / TS)
    assert trace.b[0, k] > design.b_max  # the worst step is one beyond the design


def test_i4_and_i3_fail_with_heavy_packet_loss_in_a_campaign():
    network = {
        "design_tau_max_s": 0.017,
        "sensor_to_controller": {"kind": "bernoulli_loss", "p_loss": 0.7, "inner": _uniform(0.017)},
        "controller_to_actuator": {
            "kind": "bernoulli_loss", "p_loss": 0.7, "inner": _uniform(0.017),
        },
    }  # fmt: skip
    trace, design, results, _, _ = _campaign("loss", _mapping(network=network))
    assert (trace.a.max(axis=1) > design.a_max).all()
    # Every delivered delay is within 0.017 s, but the losses make what the loop uses too old.
    assert not results["I9"].passed.any()
    np.testing.assert_allclose(results["I9"].margin, _i9_want(trace, 4, 4), atol=1e-15)
    assert not results["I4"].passed.any()
    assert not results["I3"].passed.all()


# ---------------------------------------------------------------------------------- I1, I7
def test_i1_and_i7_fail_when_the_pre_start_input_is_outside_the_box():
    """u0 = u_max + 5 uΔ: box ∩ rate is empty at k = 0, Problem 2 is infeasible, the fallback
    (box wins) applies u_max, so the rate margin is uΔ − 5 uΔ = −4 uΔ and I7 reads −1."""
    du = 200.0 * TS
    tau = np.zeros((1, 60))
    trace, _design, results = _servo_loop(
        tau, tau, design_tau_s=0.0, u0=np.array([1.0 + 5 * du]), K=60
    )
    assert trace.status[0, 0] == Status.INFEASIBLE and trace.fallback[0, 0] == Fallback.HOLD_SS
    assert trace.u[0, 0] == 1.0
    assert results["I1"].margin[0] == pytest.approx(-4 * du) and results["I1"].t_worst_s[0] == 0
    assert results["I7"].margin[0] == -1.0 and not results["I7"].passed[0]


def test_i1_and_i7_hold_when_every_step_is_solved_to_optimality():
    trace, _design, results, runs, options = _in_bound()
    assert results["I1"].passed.all()
    assert (trace.status == Status.OPTIMAL).all()
    assert results["I7"].passed.all()
    np.testing.assert_array_equal(results["I7"].margin, 1.0)
    # I7 is a status: the same runs give the same rows, whatever the machine's load.
    assert simulate_runs(runs, options) == simulate_runs(runs, options)


# ---------------------------------------------------------------------------------- I2
def test_i2_holds_in_the_nominal_campaign():
    trace, design, results, _, _ = _in_bound()
    c = design.model.constraints
    X = trace.X[:, 1:]
    lo = np.where(np.isfinite(c.x_min), X - c.x_min, np.inf).min(axis=(1, 2))
    hi = np.where(np.isfinite(c.x_max), c.x_max - X, np.inf).min(axis=(1, 2))
    np.testing.assert_allclose(results["I2"].margin, np.minimum(lo, hi))
    assert results["I2"].passed.all()


def test_i2_fails_when_the_run_starts_above_the_engine_speed_limit():
    """70 km/h in 1st gear needs ωe ≈ 810 rad/s > ωe_max = 6900 rpm: the state starts outside
    (31) and one sample cannot bring it back."""
    ref = {"kind": "step", "name": "fast", "start": 70.0, "end": 70.0, "at_s": 0.1,
           "duration_s": 0.3}  # fmt: skip
    trace, design, results, _, _ = _campaign("i2", _mapping(reference=ref))
    p = load_drivetrain_params(gear=1)
    we_ss = 70.0 / 3.6 / p.r_w_m * p.g_t * p.g_f
    we_max = design.model.constraints.x_max[2]
    assert we_ss > we_max
    assert (trace.X[:, 1, 2] > we_max).all()  # ωe at t_1 is still above its bound
    assert (results["I2"].margin <= we_max - trace.X[:, 1, 2]).all()
    assert not results["I2"].passed.any()


# ---------------------------------------------------------------------------------- I5
def test_i5_holds_under_the_ramp():
    trace, _, results, _, _ = _in_bound()
    assert (trace.fallback == Fallback.NONE).all()
    assert results["I5"].passed.all()


def test_i5_fails_without_the_ramp_allowance():
    """Δ = 0 leaves (18) as ramp_k = ρ^{1/M} λ*_{k−1}, 0 at every (re-)initialisation: a step that
    needs λ* > ramp is infeasible, the no-ramp fallback applies and λ* exceeds the ramp."""
    ctrl = {"kind": "mpc", "solver": "exact", "settings": {"Delta": 0.0}}
    trace, _, results, _, _ = _campaign("delta0", _mapping(controller=ctrl))
    lam_prev = np.concatenate([np.zeros((trace.n_runs, 1)), trace.lam[:, :-1]], axis=1)
    lam_prev[:, 1:][trace.reference[:, 1:] != trace.reference[:, :-1]] = 0.0
    np.testing.assert_allclose(trace.ramp, 0.99 ** (1 / 5) * lam_prev, rtol=1e-12, atol=0)
    bad = trace.fallback == Fallback.NO_RAMP
    assert bad.any(axis=1).all()
    np.testing.assert_allclose(
        results["I5"].margin, np.minimum(trace.lam, trace.ramp - trace.lam).min(axis=1)
    )
    assert not results["I5"].passed.any()
    # ... and the non-optimal steps fail I7 (a status, not a time).
    assert (trace.status[bad] == Status.INFEASIBLE).all()
    np.testing.assert_array_equal(results["I7"].margin, -1.0)


# ---------------------------------------------------------------------------------- I6
def test_i6_holds_when_the_reference_is_held():
    ref = {"kind": "step", "name": "hold", "start": 10.0, "end": 10.0, "at_s": 0.1,
           "duration_s": 0.6}  # fmt: skip
    _trace, _, results, _, _ = _campaign("i6-hold", _mapping(reference=ref,
                                        invariants={"I6": {"window_s": 0.1}}))  # fmt: skip
    assert results["I6"].passed.all()


def _double_integrator_step(end: float) -> list[dict]:
    mapping = _mapping(
        reference={"kind": "step", "name": "far", "start": 0.0, "end": end, "at_s": 0.0,
                   "duration_s": 0.6},
        invariants={"I6": {"window_s": 0.1}, "I6_tracking": {"window_s": 0.1,
                                                            "tracking_tolerance": 0.01}},
    )  # fmt: skip
    mapping["plant"] = {"kind": "double-integrator"}
    spec = parse_campaign(mapping)
    rows = simulate_runs(expand(spec), {inv.name: inv.to_config() for inv in spec.invariants})
    for row in rows:
        assert row["outcome"] != "error", row["error"]
    return rows


def test_i10_flags_a_step_out_of_reach_with_the_time_it_needs():
    """Double integrator |u| ≤ 1 (no rate bound) from rest: x(t) = t²/2 at u = 1 reaches 1 at
    √2 s, the first sample at or after it is ⌈√2/Ts⌉ Ts, so the 0.6 s segment is short by that
    minus 0.6 s. Unreachable, it is not judged by I6 or I6_tracking (not checked)."""
    need = math.ceil(math.sqrt(2.0) / TS - 1e-9) * TS
    for row in _double_integrator_step(1.0):
        assert row["I10_margin"] == pytest.approx(0.6 - need, abs=1e-12)
        assert row["I10_pass"] is False and row["I10_t_worst_s"] == 0.0
        for name in ("I6", "I6_tracking"):
            assert row[f"{name}_pass"] is pd.NA and math.isnan(row[f"{name}_margin"])


def test_i10_holds_for_a_reachable_step_and_tracking_is_judged():
    """The same plant to 0.1: reached at ⌈√0.2/Ts⌉ Ts ≈ 0.45 s < 0.6 s; tracking to 0.01 within
    the last 0.1 s is then the controller's requirement, and this one misses it."""
    need = math.ceil(math.sqrt(0.2) / TS - 1e-9) * TS
    for row in _double_integrator_step(0.1):
        assert row["I10_margin"] == pytest.approx(0.6 - need, abs=1e-12) and row["I10_pass"]
        assert row["I6_tracking_pass"] is False


def test_lambda_to_zero_holds_where_tracking_fails_on_the_drivetrain():
    """10 → 15 km/h in 0.5 s: λ* is 0 in the last 0.1 s (I6 holds) while the speed is still
    about 2 km/h short, far outside a 0.01 km/h tracking tolerance: the two are separate."""
    invariants = {"I6": {"window_s": 0.1},
                  "I6_tracking": {"window_s": 0.1, "tracking_tolerance": 0.01}}  # fmt: skip
    trace, design, results, _, _ = _campaign("i6-split", _mapping(invariants=invariants))
    assert results["I10"].passed.all()  # 5 km/h up is within reach in 0.5 s
    assert results["I6"].passed.all()
    np.testing.assert_array_less(trace.lam[:, -20:], 1.0)
    assert not results["I6_tracking"].passed.any()
    speed = design.model.output(trace.X[:, -1])  # the nominal plant is the simulated one here
    np.testing.assert_array_less(0.01, np.abs(speed - 15.0))


# ---------------------------------------------------------------------------------- I8
def test_i8_holds_with_zero_delays_on_a_linear_plant():
    """a = b = 0 and no delay: x̂_k = x_k, u^d = 0, the prediction is exact up to rounding."""
    tau = np.zeros((1, 160))
    trace, design, results = _servo_loop(tau, tau, design_tau_s=0.0)
    assert design.wu == 0.0
    assert np.abs(trace.pred_error).max() < 1e-9 * np.abs(trace.X).max()
    assert results["I8"].passed.all() and results["I4"].passed.all()


def test_i8_error_is_the_model_gap_on_a_linear_plant():
    """The true one-step error is A_d (x_k − x̂_k) + B_d u^d_k (sampled, linear).

    docs/method.md §8."""
    rng = np.random.default_rng(2)
    tau = rng.uniform(0.0, 0.009, (2, 1, 160))
    trace, design, _ = _servo_loop(tau[0], tau[1], design_tau_s=0.009)
    Ad, Bd = design.Ad[0], design.Bd[0]
    x = trace.X[0, :-1]
    ud = trace.u_applied[0] - trace.u[0]
    want = (x - trace.x_hat[0]) @ Ad.T + ud[:, None] * Bd
    np.testing.assert_allclose(trace.pred_error[0], want, atol=1e-9 * np.abs(trace.X).max())


def test_i8_fails_on_the_drivetrain_where_i3_and_i4_hold():
    """The gap docs/method.md §8 reports: with delays inside the design, u^d ∈ Wu and x^d ∈ Wx, yet
    the error of the prediction from the stale x̂_k leaves W = B_d Wu ⊕ Wx_k."""
    _, _, results, _, _ = _in_bound()
    assert results["I3"].passed.all() and results["I4"].passed.all()
    assert not results["I8"].passed.any()


def test_open_mode_reset_never_freezes_a_linear_plant():
    plant = dc_servo(du_max_per_s=200.0)
    design = design_controller(plant, Ts_s=TS, design_reference=1.0, tau_max_sc_s=0.0,
                               tau_max_ca_s=0.0)  # fmt: skip
    inputs = design.prediction_inputs(
        x_hat=np.array([[0.3, 0.0]]), x_known=np.zeros((1, 0, 2)), u_known=np.zeros((1, 0)),
        k_local=0, x_ss=np.array([[1.0, 0.0]]),
    )  # fmt: skip
    assert not inputs.frozen.any()
