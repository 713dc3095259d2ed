"""The paper's two drivetrain scenarios end to end: design, closed loop, and what they must show.

Scenario 1: acceleration from rest to 30 km/h (clutch open at idle, docs/method.md §6.5); scenario
2: tip-out 30 → 10 km/h and tip-in back to 30 km/h. Both in 1st gear with i.i.d. uniform delays up
to τmax = 17 ms on both channels (the design bound). The asserted properties come from the
requirements, not from recorded outputs:

* the launch reaches 29 km/h within 3 s (and not sooner than full torque through a lossless
  rigid driveline allows, derived below), and the speed is within 1 km/h of the reference
  over the last second of every segment the actuator can reach;
* the tip-out target (10 km/h) is not reachable in 5 s with u ≥ 0 and no brakes, so there the
  requirement is "within the actuator authority": once the torque had time to ramp down, the
  controller commands the lower bound for as long as the car is more than 1 km/h too fast;
* λ*_k respects the ramp (18) at every optimal step, λ* at the end is ~0 (≤ 1e-3 of V at the
  start of the segment), fallbacks are rare, the input honours (3) and (5), and the axle wrap
  oscillation after the launch has died out in the last second.

Durations are shortened where the property does not need the full profile (runtime budget).
"""

from __future__ import annotations

import numpy as np
import pytest

from ncsverify.control.problem2 import Status
from ncsverify.plant import Propagator, drivetrain
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.engine import LoopSettings, simulate
from ncsverify.sim.references import named_profile, piecewise_constant

TS = 0.005
TAU_MAX = 0.017
PLANT = drivetrain(gear=1)


def _design(kind: str = "mpc"):
    return design_controller(
        PLANT, Ts_s=TS, design_reference=30.0, tau_max_sc_s=TAU_MAX, tau_max_ca_s=TAU_MAX,
        kind=kind,
    )  # fmt: skip


def _run(design, profile, *, runs: int, fidelity: str = "sampled", duration_s=None, seed=11):
    k_steps = round((duration_s or profile.duration_s) / TS)
    ref = np.tile(profile.sample(TS, k_steps), (runs, 1))
    start = PLANT.steady_state(profile.start_value)
    rng = np.random.default_rng(seed)
    trace = simulate(
        design,
        Propagator(PLANT, substep_s=5e-4),
        x0=np.tile(start.x_ss, (runs, 1)),
        u0=np.full(runs, start.u_ss),
        reference=ref,
        tau_sc_s=rng.uniform(0.0, TAU_MAX, (runs, k_steps)),
        tau_ca_s=rng.uniform(0.0, TAU_MAX, (runs, k_steps)),
        settings=LoopSettings(fidelity=fidelity),
    )
    speed = np.stack([PLANT.vehicle_speed_kmh(trace.X[r]) for r in range(runs)])
    wrap = np.stack([PLANT.axle_wrap(trace.X[r]) for r in range(runs)])
    return trace, ref, speed, wrap


def _launch_time_lower_bound_s() -> float:
    """No car can reach 29 km/h sooner than Te_max through the rigid driveline without losses.

    Rigid driveline at the wheel: inertia J = Jw + Jt g_f² + Je (g_t g_f)², drive torque at most
    Te_max g_t g_f, no road load, no engine drag, no torque ramp: t ≥ ωw(29 km/h) J / (Te_max g).
    A launch faster than this would mean the simulation creates energy.
    """
    p = PLANT.params
    g = p.g_t * p.g_f
    j = p.jw_kgm2 + p.jt_kgm2 * p.g_f**2 + p.je_kgm2 * g**2
    return 29.0 / 3.6 / p.r_w_m * j / (p.te_max_nm * g)


def _check_ramp_and_input(trace, design):
    ok = trace.status == Status.OPTIMAL
    assert np.all(trace.lam[ok] <= trace.ramp[ok] * (1 + 1e-9) + 1e-9), "λ* above the ramp (18)"
    c = design.model.constraints
    assert np.all((trace.u >= c.u_min - 1e-9) & (trace.u <= c.u_max + 1e-9))
    du = np.diff(np.concatenate([trace.u0[:, None], trace.u], axis=1), axis=1)
    assert np.all(np.abs(du) <= design.du_max * (1 + 1e-9))
    assert (trace.fallback != 0).mean() <= 0.01


def _v_at_start(trace, design, k: int) -> np.ndarray:
    return np.abs((trace.x_hat[:, k] - trace.x_ss[:, k]) @ design.clf.P.T).max(axis=1)


@pytest.fixture(scope="module")
def mpc():
    return _design("mpc")


@pytest.fixture(scope="module")
def launch(mpc):
    return _run(mpc, named_profile("acceleration"), runs=2, duration_s=4.0)


def test_launch_reaches_29_kmh_in_time_and_settles(launch):
    _, _, speed, _ = launch
    t = np.arange(speed.shape[1]) * TS
    assert np.all((speed >= 29.0).any(axis=1)), "a run never reached 29 km/h"
    reached = t[np.argmax(speed >= 29.0, axis=1)]
    assert np.all(reached <= 3.0)  # the requirement ("within ~3 s")
    assert np.all(reached >= _launch_time_lower_bound_s())
    assert np.all(np.abs(speed[:, -200:] - 30.0) <= 1.0)


def test_launch_lambda_ramp_and_limits(launch, mpc):
    trace, *_ = launch
    _check_ramp_and_input(trace, mpc)
    assert np.all(trace.lam[:, -1] <= 1e-3 * _v_at_start(trace, mpc, 0))


def test_launch_axle_wrap_oscillation_dies_out(launch):
    _, _, speed, wrap = launch
    for r in range(speed.shape[0]):
        after = np.argmax(speed[r] >= 29.0)  # engaged and near the target from here on
        peak = np.abs(wrap[r, after:]).max()
        assert np.abs(wrap[r, -200:]).max() <= 0.1 * peak + 1e-3


def test_launch_on_arrival_actuator(mpc):
    # One run: the on-arrival plant integrates every intra-sample segment (costly).
    trace, _, speed, _ = _run(
        mpc, named_profile("acceleration"), runs=1, fidelity="on-arrival", duration_s=3.0
    )
    t = np.arange(speed.shape[1]) * TS
    assert np.all((speed >= 29.0).any(axis=1))
    assert np.all(t[np.argmax(speed >= 29.0, axis=1)] <= 3.0)
    _check_ramp_and_input(trace, mpc)


def test_baseline_launch_runs_within_limits():
    design = _design("baseline")
    trace, _, speed, _ = _run(design, named_profile("acceleration"), runs=2, duration_s=3.0)
    assert np.all(np.isnan(trace.lam))
    assert np.all((speed >= 29.0).any(axis=1))  # same K, same torque authority
    c = design.model.constraints
    assert np.all((trace.u >= c.u_min) & (trace.u <= c.u_max))


def test_tip_out_tip_in(mpc):
    # The paper's 30 -> 10 -> 30 km/h with shorter segments (the tip-out cannot reach 10 km/h
    # within either length; the tip-in settles in well under 4 s).
    t_out, t_in, end = 0.5, 3.0, 7.0
    profile = piecewise_constant(
        "tip-in-out-short", values=[30.0, 10.0, 30.0], switch_times_s=[t_out, t_in], duration_s=end
    )
    trace, ref, speed, _ = _run(mpc, profile, runs=2)
    k_out, k_in, k_end = (round(t / TS) for t in (t_out, t_in, end))
    # Segment 1 (at the steady state) and 3: within 1 km/h over their last second.
    for lo, hi in ((0, k_out), (k_end - 200, k_end)):
        assert np.all(np.abs(speed[:, lo + 1 : hi + 1] - ref[:, lo:hi]) <= 1.0)
    # Segment 2: once the torque had time to ramp from u_ss to u_min (rate bound) and the
    # newest command to reach the actuator (a + b samples), full authority while too fast.
    settle = int(np.ceil(trace.u_ss[0, k_out] / mpc.du_max)) + mpc.a_max + mpc.b_max
    seg = slice(k_out + settle, k_in)
    too_fast = speed[:, seg] > ref[:, seg] + 1.0
    assert too_fast.any()
    assert np.all(trace.u[:, seg][too_fast] <= mpc.model.constraints.u_min + 1e-6)
    assert np.all(speed[:, k_in] < speed[:, k_out] - 5.0)  # it did decelerate
    _check_ramp_and_input(trace, mpc)
    assert np.all(trace.lam[:, -1] <= 1e-3 * _v_at_start(trace, mpc, k_in))
