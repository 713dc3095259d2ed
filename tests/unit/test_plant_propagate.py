"""The exact sub-stepped propagator against scipy's solve_ivp on hybrid trajectories.

docs/method.md §3.

The oracle integrates docs/method.md §2's equations written out here from the parameters (κ by
linear interpolation of its breakpoints, the load by the moving/stuck rules), not the plant's
matrices, with terminal events for every region boundary (direction-filtered exits) and the resets
applied at the located event times.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ncsverify.plant import Propagator, dc_servo, discretize_zoh, drivetrain
from ncsverify.plant.params import DrivetrainParams

TS = 5e-3


class HybridOracle:
    """solve_ivp (DOP853, rtol = atol = 1e-11) of the drivetrain with located mode switches."""

    def __init__(self, p: DrivetrainParams) -> None:
        self.p = p
        t1d, t2d, t1c, t2c = (
            p.theta1_drive_rad,
            p.theta2_drive_rad,
            p.theta1_coast_rad,
            p.theta2_coast_rad,
        )
        k1 = p.k_c1
        at = {  # κ at its breakpoints (Fig. 5a), from the stiffnesses
            t1d: k1 * t1d,
            t2d: k1 * t1d + p.k_c2_drive * (t2d - t1d),
            -t1c: -k1 * t1c,
            -t2c: -k1 * t1c - p.k_c2_coast * (t2c - t1c),
        }
        far = 1e3
        xs = [-far, -t2c, -t1c, 0.0, t1d, t2d, far]
        ys = [
            at[-t2c] - p.stop_stiffness_ratio * p.k_c2_coast * (far - t2c),
            at[-t2c],
            at[-t1c],
            0.0,
            at[t1d],
            at[t2d],
            at[t2d] + p.stop_stiffness_ratio * p.k_c2_drive * (far - t2d),
        ]
        self.kappa = lambda x1: float(np.interp(x1, xs, ys))
        self.t_roll = p.roll_c0 * p.mass_kg * p.gravity_m_s2 * p.r_w_m
        v_a = p.aero_secant_speed_kmh / 3.6
        self.b_wheel = (
            p.b_w
            + 0.5 * p.air_density_kg_m3 * p.drag_cd * p.frontal_area_m2 * v_a * p.r_w_m**2
            + p.roll_c1_s_per_m * p.mass_kg * p.gravity_m_s2 * p.r_w_m**2
        )
        self.jw = p.j_wheel_kgm2 + p.mass_kg * p.r_w_m**2
        self.jt = p.jt_base_kgm2 + p.j_gear_kgm2
        self.w_cl = p.closing_speed_rpm * 2 * np.pi / 60

    def ts(self, x):
        p = self.p
        return p.k_s * x[1] + p.c_s * (x[3] / p.g_f - x[4])

    def rhs(self, x, u, clutch, wheel):
        p = self.p
        x1, _, we, wt, ww = x
        tc = 0.0 if clutch == "open" else self.kappa(x1) + p.c_c * (we - p.g_t * wt)
        ts = self.ts(x)
        dww = 0.0 if wheel == "stuck" else (ts - self.b_wheel * ww - self.t_roll) / self.jw
        return np.array(
            [
                we - p.g_t * wt,
                wt / p.g_f - ww,
                (u - tc - p.b_e * we) / p.je_kgm2,
                (p.g_t * tc - ts / p.g_f - p.b_t * wt) / self.jt,
                dww,
            ]
        )

    def exits(self, clutch, wheel):
        """[(g(x), direction, new clutch, new wheel)] for the current region."""
        p = self.p
        t1d, t2d, t1c, t2c = (
            p.theta1_drive_rad,
            p.theta2_drive_rad,
            p.theta1_coast_rad,
            p.theta2_coast_rad,
        )
        out = []
        if clutch == "open":
            out.append((lambda x: x[2] - self.w_cl, 1, "closing", None))
        else:
            out.append((lambda x: x[2] - self.w_cl, -1, "open", None))
        table = {
            "closing": [(t1d, 1, "closed+"), (-t1c, -1, "closed-")],
            "closed+": [(t2d, 1, "locked+"), (t1d, -1, "closing")],
            "closed-": [(-t2c, -1, "locked-"), (-t1c, 1, "closing")],
            "locked+": [(t2d, -1, "closed+")],
            "locked-": [(-t2c, 1, "closed-")],
            "open": [],
        }
        for level, direction, new in table[clutch]:
            out.append((lambda x, level=level: x[0] - level, direction, new, None))
        if wheel == "stuck":
            out.append((lambda x: self.ts(x) - self.t_roll, 1, None, "breakaway"))
        elif wheel == "breakaway":
            out.append((lambda x: x[4], 1, None, "moving"))
            out.append((lambda x: self.ts(x) - self.t_roll, -1, None, "stuck"))
        else:
            out.append((lambda x: x[4], -1, None, "stop"))
        return out

    def run(self, x0, clutch, wheel, schedule, *, sample_s=TS):
        """Integrate ``schedule`` [(duration, u)]: states every ``sample_s``, regions, events."""
        x = np.array(x0, dtype=float)
        samples, visited, n_events = [x.copy()], {(clutch, wheel)}, 0
        for duration, u in schedule:
            n = round(duration / sample_s)
            for _ in range(n):
                t, t_end = 0.0, sample_s
                while True:
                    ex = self.exits(clutch, wheel)
                    events = []
                    for g, direction, _, _ in ex:
                        ev = lambda t_, y, g=g: g(y)  # noqa: E731
                        ev.terminal, ev.direction = True, direction
                        events.append(ev)
                    sol = solve_ivp(
                        lambda t_, y, u=u, c=clutch, w=wheel: self.rhs(y, u, c, w),
                        (t, t_end),
                        x,
                        method="DOP853",
                        rtol=1e-11,
                        atol=1e-11,
                        events=events,
                    )
                    if sol.status != 1:
                        x = sol.y[:, -1]
                        break
                    k = int(np.argmin([te[0] if te.size else np.inf for te in sol.t_events]))
                    t = float(sol.t_events[k][0])
                    x = sol.y_events[k][0].copy()
                    n_events += 1
                    _, _, new_clutch, new_wheel = ex[k]
                    if new_clutch is not None:
                        if clutch == "open":
                            x[0] = 0.0  # reset (29)
                        clutch = new_clutch
                    if new_wheel is not None:
                        if new_wheel == "stop":
                            x[4] = 0.0
                            new_wheel = "breakaway" if self.ts(x) > self.t_roll else "stuck"
                        elif new_wheel == "stuck":
                            x[4] = 0.0
                        wheel = new_wheel
                    visited.add((clutch, wheel))
                samples.append(x.copy())
        return np.array(samples), visited, n_events


def _simulate(prop, x0, schedule):
    x = np.array([x0], dtype=float)
    piece = prop.plant.piece_of(x)
    out = [x[0].copy()]
    for duration, u in schedule:
        for _ in range(round(duration / TS)):
            x, piece = prop.advance(x, np.array([u]), TS, piece)
            out.append(x[0].copy())
    return np.array(out)


# Two trajectories that together cross every boundary of (28) and the wheel split, both resets:
# a launch from rest (open -> closing with reset (29), stuck -> breakaway -> moving, closing ->
# closed+ -> locked+ and back, engine below ωe_closing -> open, coast to a stop: the stop reset),
# and a torque reversal at 30 km/h (closed+ <-> closing <-> closed- <-> locked-, closed+ <->
# locked+). (A launch held longer slides on ωe = ωe_closing, a Zeno chatter no ODE oracle can
# follow; the launch segment ends before that.)
def _cases():
    plant = drivetrain(gear=1)
    p = plant.params
    rest = [0.0, 0.0, p.idle_speed_rad_s, 0.0, 0.0]
    return plant, {
        "launch": (rest, "open", "stuck", [(0.075, 187.0), (1.8, 0.0)]),
        "reversal": (
            list(plant.steady_state(30.0).x_ss),
            "closed+",
            "moving",
            [(0.2, 0.0), (0.3, 187.0), (0.3, 0.0)],
        ),
    }


@pytest.fixture(scope="module")
def oracle_runs():
    plant, cases = _cases()
    oracle = HybridOracle(plant.params)
    return (
        plant,
        cases,
        {name: oracle.run(x0, c, w, sch) for name, (x0, c, w, sch) in cases.items()},
    )


def _rel_err(got, ref):
    """Max over time of |got − ref|, per state, relative to the state's max |ref| on the run."""
    return np.max(np.abs(got - ref), axis=0) / np.max(np.abs(ref), axis=0)


def test_oracle_trajectories_cross_every_region(oracle_runs):
    _, _, runs = oracle_runs
    visited = set().union(*(v for _, v, _ in runs.values()))
    assert {c for c, _ in visited} == {
        "open",
        "closing",
        "closed+",
        "closed-",
        "locked+",
        "locked-",
    }
    assert {w for _, w in visited} == {"stuck", "breakaway", "moving"}
    assert ("open", "stuck") in runs["launch"][1] and ("closing", "stuck") in runs["launch"][1]


@pytest.mark.parametrize("name", ["launch", "reversal"])
def test_event_locating_propagator_matches_solve_ivp(oracle_runs, name):
    """Tolerance 1e-7 relative: the oracle runs at rtol = atol = 1e-11 and both locate switches
    to ~1e-11 s; 9–14 switches on a lightly damped (ζ ≈ 0.02) oscillator amplify that, measured
    ≈ 1.4e-9. Two decades of margin, still 4 decades below the plain mode's error."""
    plant, cases, runs = oracle_runs
    x0, _, _, schedule = cases[name]
    got = _simulate(Propagator(plant, substep_s=1e-4, locate_events=True), x0, schedule)
    err = _rel_err(got, runs[name][0])
    assert np.all(err < 1e-7), err


def test_substep_propagator_converges_first_order_to_solve_ivp(oracle_runs):
    """Plain sub-steps detect a switch up to one sub-step late; at a jump of the vector field
    (engagement: Tc jumps by c_c × slip ≈ 94 Nm; the wheel stopping) that is an O(h) error.
    Measured on the launch: 2.7e-2 (h = 1e-4 s) -> 9.3e-3 (5e-5 s) relative (x2, ωt worst)."""
    plant, cases, runs = oracle_runs
    x0, _, _, schedule = cases["launch"]
    ref = runs["launch"][0]
    errs = [
        _rel_err(_simulate(Propagator(plant, substep_s=h), x0, schedule), ref).max()
        for h in (1e-4, 5e-5)
    ]
    assert errs[0] < 5e-2
    assert errs[1] < 0.6 * errs[0]
    # Without discontinuous switches (the reversal) the same sub-step is far more accurate.
    x0, _, _, schedule = cases["reversal"]
    err = _rel_err(_simulate(Propagator(plant, substep_s=1e-4), x0, schedule), runs["reversal"][0])
    assert err.max() < 2e-4


def test_per_run_durations_are_exact_and_batched():
    """Arbitrary per-run dt (not multiples of the sub-step) equal one exact ZOH of that dt."""
    plant = dc_servo()
    rng = np.random.default_rng(5)
    R = 64
    x = rng.normal(size=(R, 2))
    u = rng.uniform(-1, 1, size=R)
    dt = rng.uniform(0.0, 0.02, size=R)
    dt[:4] = [0.0, 1e-4, 5e-3, 0.0123456789]
    prop = Propagator(plant, substep_s=1e-3)
    x_new, piece = prop.advance(x, u, dt, np.zeros(R, dtype=int))
    piece0 = plant.pieces[0]
    for r in range(R):
        if dt[r] == 0:
            np.testing.assert_array_equal(x_new[r], x[r])
            continue
        d = discretize_zoh(piece0.A, piece0.B, piece0.f, dt[r])
        want = d.Ad @ x[r] + d.Bd[:, 0] * u[r] + d.fd
        np.testing.assert_allclose(x_new[r], want, rtol=1e-11, atol=1e-11)
    assert np.all(piece == 0)


def test_batch_equals_single_runs_on_the_drivetrain():
    """Running R runs together gives the same states as running each alone (no cross-talk)."""
    plant = drivetrain(gear=1)
    p = plant.params
    ss = plant.steady_state(30.0).x_ss
    x = np.array([[0.0, 0.0, p.idle_speed_rad_s, 0.0, 0.0], ss, ss * 0.5, ss])
    u = np.array([187.0, 0.0, 120.0, 187.0])
    dt = np.array([5e-3, 5e-3, 3.3e-3, 1.7e-3])
    for locate in (False, True):
        prop = Propagator(plant, substep_s=1e-4, locate_events=locate)
        xb, pb = x, plant.piece_of(x)
        for _ in range(4):
            xb, pb = prop.advance(xb, u, dt, pb)
        for r in range(4):
            xs, ps = x[r : r + 1], plant.piece_of(x[r : r + 1])
            for _ in range(4):
                xs, ps = prop.advance(xs, u[r : r + 1], dt[r], ps)
            np.testing.assert_allclose(xb[r], xs[0], rtol=1e-12, atol=1e-12)
            assert pb[r] == ps[0]


def test_advance_rejects_bad_arguments():
    from ncsverify.errors import ConfigError

    prop = Propagator(dc_servo())
    with pytest.raises(ConfigError, match="dt_s"):
        prop.advance(np.zeros((2, 2)), np.zeros(2), -1.0)
    with pytest.raises(ConfigError, match="x must have shape"):
        prop.advance(np.zeros((2, 3)), np.zeros(2), 1e-3)
    with pytest.raises(ConfigError, match="substep_s"):
        Propagator(dc_servo(), substep_s=0.0)
