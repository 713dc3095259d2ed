"""The assumption invariants: the age of what the loop uses (I9) and segment reachability (I10).

Oracles: ages are recomputed from the delay sequences alone by brute force (every instant of a
fine time grid inside each sample interval, the newest message delivered by then), never from the
engine's timing code; the time a segment needs is recomputed with scipy's ODE solver on the
drivetrain's piecewise-affine vector field, or in closed form on the double integrator.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _servo import servo_step_loop
from scipy.integrate import solve_ivp

from ncsverify.campaign import expand, parse_campaign
from ncsverify.invariants import DEPENDS_ON, ROLES
from ncsverify.network import delay_process_from_config
from ncsverify.network.can_config import load_message_set
from ncsverify.network.can_rta import response_time_analysis
from ncsverify.plant import drivetrain
from ncsverify.runner import check_group, simulate_group
from ncsverify.sim.reachability import segment_reach_times

TS = 0.005
BUS = Path(__file__).resolve().parents[2] / "ncsverify" / "network" / "data" / "drivetrain_bus.toml"


def _held_index(tau: np.ndarray, t: float) -> int:
    """Newest message delivered by time t (sent at j Ts, arriving j Ts + τ_j), −1 if none."""
    sent = np.arange(tau.size) * TS
    got = np.flatnonzero(sent + tau <= t + 1e-12)
    return int(got.max()) if got.size else -1


def _oldest_applied_age(tau: np.ndarray, fidelity: str, grid: int = 50) -> np.ndarray:
    """Per sample k, in samples: k − the oldest control index applied during [t_k, t_{k+1}).

    ``sampled``: the actuator holds what it had at t_k for the whole interval; ``on-arrival``:
    it switches the instant a newer control arrives, so every instant of the interval counts
    (a fine grid, plus t_k itself).
    """
    K = tau.size
    out = np.empty(K, dtype=int)
    for k in range(K):
        times = [k * TS] if fidelity == "sampled" else k * TS + np.arange(grid) * TS / grid
        out[k] = k - min(_held_index(tau, t) for t in times)
    return out


def _servo(tau_sc, tau_ca, *, fidelity="sampled", design_tau_s=0.009, K=120):
    """DC servo, reference step 0 -> 1 at sample 10, both channels given. Rate bound 20 /s:
    uΔ = 0.1 per sample, so Wu (6) = [−a uΔ, a uΔ] is narrower than the box (4)."""
    return servo_step_loop(tau_sc, tau_ca, du_max_per_s=20.0, design_tau_s=design_tau_s,
                           fidelity=fidelity, K=K)  # fmt: skip


def test_roles_declare_i9_and_i10_as_assumptions_of_the_guarantees():
    assert ROLES["I9"] == ROLES["I10"] == "assumption"
    assert ROLES["I6_tracking"] == "requirement"
    for name in ("I3", "I4", "I6"):
        assert ROLES[name] == "guarantee" and "I9" in DEPENDS_ON[name]
    assert DEPENDS_ON["I1"] == ()  # the box and rate hold by construction of Problem 2


@pytest.mark.parametrize("fidelity", ["sampled", "on-arrival"])
def test_age_against_a_brute_force_oracle_under_bursty_loss(fidelity):
    """Gilbert–Elliott losses on both channels: I9's step margins are min(a − age_ca,
    b − age_sc)·Ts with the ages from the delays alone (on-arrival: the oldest value applied)."""
    K = 120
    process = delay_process_from_config({
        "kind": "gilbert_elliott_loss", "p_gb": 0.1, "p_bg": 0.3,
        "inner": {"kind": "uniform", "tau_max_s": 0.009},
    })  # fmt: skip
    rng = np.random.default_rng(3)
    tau_sc, tau_ca = process.sample(rng, 3, K), process.sample(rng, 3, K)
    assert np.isinf(tau_ca).sum(axis=1).min() >= 3  # some losses in every run
    trace, design, res = _servo(tau_sc, tau_ca, fidelity=fidelity)
    assert design.a_max == design.b_max == 2
    for r in range(3):
        age_ca = _oldest_applied_age(tau_ca[r], fidelity)
        age_sc = _oldest_applied_age(tau_sc[r], "sampled")  # the controller samples at t_k
        np.testing.assert_allclose(trace.ctrl_age_s[r], age_ca * TS, atol=1e-15)
        np.testing.assert_allclose(trace.meas_age_s[r], age_sc * TS, atol=1e-15)
        want = np.minimum(2 - age_ca, 2 - age_sc) * TS
        np.testing.assert_allclose(res["I9"].step_margin[r], want, atol=1e-15)
        assert res["I9"].passed[r] == (want.min() >= 0)


@pytest.mark.parametrize("fidelity", ["sampled", "on-arrival"])
def test_a_loss_burst_on_the_actuator_channel_is_flagged_and_explains_i3(fidelity):
    """A recorded trace of delays within the bound but with 8 controls lost during the step:
    the actuator holds u_11 while the controller ramps at its full rate, u^d leaves Wu (I3) and
    the age check fails (I9), so the I3 failure lies outside its assumption. The same trace
    without the losses passes both."""
    K = 80
    delays = [0.004] * K
    lossy = [*delays[:12], *["inf"] * 8, *delays[20:]]
    cfg = {"kind": "trace", "random_start": False, "tau_max_s": 0.009}
    tau_lossy = delay_process_from_config({**cfg, "delays_s": lossy}).sample(None, 1, K)
    tau_clean = delay_process_from_config({**cfg, "delays_s": delays}).sample(None, 1, K)
    assert np.isfinite(tau_lossy).sum() == K - 8
    assert (tau_lossy[np.isfinite(tau_lossy)] <= 0.009).all()  # every delivered delay is fine
    tau_sc = np.full((2, K), 0.004)
    tau_ca = np.vstack([tau_lossy, tau_clean])
    trace, _, res = _servo(tau_sc, tau_ca, fidelity=fidelity, K=K)
    # Run 0: control 11 is the newest until control 20 arrives (0.004 s < Ts: at t_21), so at
    # t_20 the actuator's control is 9 samples old against a = 2.
    age = _oldest_applied_age(tau_lossy[0], fidelity)
    assert age.max() == 9
    np.testing.assert_allclose(trace.ctrl_age_s[0], age * TS, atol=1e-15)
    assert res["I9"].margin[0] == pytest.approx((2 - 9) * TS) and not res["I9"].passed[0]
    assert not res["I3"].passed[0]
    assert "I9" in DEPENDS_ON["I3"]
    # Run 1: no loss, delays within the bound: the assumption and the guarantee hold.
    assert res["I9"].passed[1] and res["I9"].margin[1] >= 0
    assert res["I3"].passed[1]


def _can_mapping(ca: dict, *, design_tau_s: float) -> dict:
    bus = {"kind": "can_bus", "bus": str(BUS)}
    return {
        "name": "can-age", "seed": 11, "runs": 2,
        "plant": {"kind": "drivetrain", "gear": 1},
        "network": {
            "design_tau_max_s": design_tau_s,
            "sensor_to_controller": {**bus, "message": "engine_speed"},
            "controller_to_actuator": ca,
        },
        "reference": {"kind": "step", "name": "step", "start": 10.0, "end": 15.0, "at_s": 0.1,
                      "duration_s": 0.4},
        "controller": {"kind": "mpc", "solver": "exact"},
        "simulation": {"fidelity": "on-arrival", "Ts_s": TS},
    }  # fmt: skip


def _simulate_campaign(mapping: dict):
    spec = parse_campaign(mapping)
    runs = expand(spec)
    trace, design, plants = simulate_group(runs)
    options = {inv.name: inv.to_config() for inv in spec.invariants}
    results, _ = check_group(trace, design, plants, runs, options)
    return trace, results


def test_can_bus_delays_and_losses_feed_the_age_check():
    """Bus response times enter the loop as per-message delays: within a design bound above
    the bus's worst-case response time the ages stay within it; wrapped in a Gilbert–Elliott
    loss process, the lost frames show as age and fail I9. Margins match the oracle."""
    messages = load_message_set(BUS)
    wcrt = response_time_analysis(messages, 500_000)
    bound = max(wcrt.wcrt_s("engine_speed"), wcrt.wcrt_s("torque_request"))
    assert bound < TS  # every frame arrives within one sample: a = b = 1
    bus = {"kind": "can_bus", "bus": str(BUS), "message": "torque_request"}
    lossy = {"kind": "gilbert_elliott_loss", "p_gb": 0.2, "p_bg": 0.2, "inner": bus}
    for ca, holds in ((bus, True), (lossy, False)):
        trace, results = _simulate_campaign(_can_mapping(ca, design_tau_s=bound))
        assert (trace.tau_ca_s[np.isfinite(trace.tau_ca_s)] <= bound + 1e-12).all()
        assert np.isinf(trace.tau_ca_s).any() == (not holds)
        for r in range(trace.n_runs):
            age_ca = _oldest_applied_age(trace.tau_ca_s[r], "on-arrival")
            age_sc = _oldest_applied_age(trace.tau_sc_s[r], "sampled")
            want = (np.minimum(1 - age_ca, 1 - age_sc) * TS).min()
            assert results["I9"].margin[r] == pytest.approx(want, abs=1e-15)
        assert results["I9"].passed.all() == holds and results["I9"].passed.any() == holds


# ---------------------------------------------------------------------------------- I10
def _coast_time_oracle(plant, x0, u_first: float, target: float, du: float) -> float:
    """First sampling instant at which the speed is ≤ target, driving u down at the rate bound
    to u_min = 0, integrated with scipy's RK45 on the PWA vector field sample by sample."""

    def field(_t, x, u):
        piece = plant.pieces[int(plant.piece_of(x[None])[0])]
        return piece.A @ x + piece.B[:, 0] * u + piece.f

    x, u = np.array(x0, dtype=float), u_first
    for j in range(1, 4000):
        u = max(u - du, 0.0)
        sol = solve_ivp(field, (0.0, TS), x, args=(u,), rtol=1e-10, atol=1e-10, max_step=TS / 4)
        x = sol.y[:, -1]
        if plant.output(x[None])[0] <= target:
            return j * TS
    return math.inf


def test_reach_time_of_the_tip_out_segment_against_an_ode_solver():
    """Paper tip-in-out: from 30 km/h in steady state, with 0 ≤ u (30) the car coasts to only
    about 15 km/h in 5 s, and 10 km/h takes longer than the 5 s segment."""
    plant = drivetrain(gear=1)
    ss = plant.steady_state(30.0)
    K = 1200
    ref = np.full((1, K), 10.0)
    ref[:, :200] = 30.0
    X = np.repeat(ss.x_ss[None, None], K + 1, axis=1)
    c = plant.constraints
    need = segment_reach_times(
        [plant], X, ref, np.full((1, K), ss.u_ss), Ts_s=TS, u_min=c.u_min, u_max=c.u_max,
        du_max=c.du_max(TS), substep_s=5e-4, min_segment_steps=200, horizon_s=30.0,
    )  # fmt: skip
    assert need[0, 0] == 0.0  # the first segment starts at its reference
    assert np.isnan(need[0, 1:200]).all() and np.isnan(need[0, 201:]).all()
    want = _coast_time_oracle(plant, ss.x_ss, ss.u_ss, 10.0, c.du_max(TS))
    assert 5.0 < want < 30.0
    assert need[0, 200] == pytest.approx(want, abs=TS + 1e-12)


def test_closed_loop_tip_out_segment_is_an_assumption_violation_not_judged_by_i6():
    """30 → 10 → 30 km/h with a 5 s segment at 10 km/h: I10 fails at the segment's start with
    the time needed; I6 and I6_tracking judge only the last (reachable) segment."""
    mapping = _can_mapping({"kind": "uniform", "tau_max_s": 0.017}, design_tau_s=0.017)
    mapping["network"]["sensor_to_controller"] = {"kind": "uniform", "tau_max_s": 0.017}
    mapping["simulation"]["fidelity"] = "sampled"
    mapping["runs"] = 1
    mapping["reference"] = {"kind": "piecewise", "name": "tip", "values": [30.0, 10.0, 30.0],
                            "switch_times_s": [0.2, 5.2], "duration_s": 6.6}  # fmt: skip
    _, results = _simulate_campaign(mapping)
    i10 = results["I10"]
    assert not i10.passed[0] and i10.t_worst_s[0] == pytest.approx(0.2)
    needed = 5.0 - i10.margin[0]
    assert 6.5 < needed < 10.0  # ≈ 7.8 s from the steady state (the ODE oracle above)
    # The 10 km/h segment (samples 40..1039) is not judged; the last one (1040..) is.
    for name in ("I6", "I6_tracking"):
        step = results[name].step_margin[0]
        assert np.isnan(step[40:1040]).all() and not np.isnan(step[-200:]).any()
        assert results[name].applies[0]
