"""Hypothesis properties of the PWA drivetrain for random parameters (docs/method.md §2)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from ncsverify.plant import WHEEL_PIECES, Drivetrain, Propagator, load_drivetrain_params
from ncsverify.testing import drivetrain_params, drivetrain_states, finite_states


def _plant(overrides, gear=1):
    return Drivetrain(params=load_drivetrain_params(gear=gear, overrides=overrides))


@given(drivetrain_params(), st.sampled_from([1, 2]))
def test_spring_and_vector_field_are_continuous_at_the_breakpoints(overrides, gear):
    """κ is continuous at ±θ1, ±θ2, and so is the vector field across each clutch boundary:
    on the boundary state both adjacent pieces give the same ẋ."""
    plant = _plant(overrides, gear)
    p = plant.params
    k_max = max(p.k_c1, p.k_c3_drive, p.k_c3_coast)
    names = {
        p.theta1_drive_rad: ("closing", "closed+"),
        p.theta2_drive_rad: ("closed+", "locked+"),
        -p.theta1_coast_rad: ("closing", "closed-"),
        -p.theta2_coast_rad: ("closed-", "locked-"),
    }
    for theta, (inner, outer) in names.items():
        eps = 1e-9 * max(1.0, abs(theta))
        left, mid, right = plant.spring_torque(np.array([theta - eps, theta, theta + eps]))
        assert abs(right - left) <= 2.5 * k_max * eps + 1e-9 * abs(mid)
        x = np.array([theta, 0.01, p.closing_speed_rad_s + 50.0, 20.0, 5.0])
        rhs = [
            plant.pieces[plant.piece_index(name, "moving")].rhs(x[None, :], np.array([50.0]))[0]
            for name in (inner, outer)
        ]
        np.testing.assert_allclose(rhs[0], rhs[1], rtol=1e-9, atol=1e-9 * np.abs(rhs[0]).max())


def _regions(plant, x):
    """Every piece's region as an independent boolean test, (P, R)."""
    p = plant.params
    x1, ww = x[:, 0], x[:, 4]
    engaged = x[:, 2] > p.closing_speed_rad_s
    clutch = {
        "open": ~engaged,
        "closing": engaged & (x1 >= -p.theta1_coast_rad) & (x1 <= p.theta1_drive_rad),
        "closed+": engaged & (x1 > p.theta1_drive_rad) & (x1 <= p.theta2_drive_rad),
        "closed-": engaged & (x1 < -p.theta1_coast_rad) & (x1 >= -p.theta2_coast_rad),
        "locked+": engaged & (x1 > p.theta2_drive_rad),
        "locked-": engaged & (x1 < -p.theta2_coast_rad),
    }
    ts = p.k_s * x[:, 1] + p.c_s * (x[:, 3] / p.g_f - ww)
    t_roll = p.roll_c0 * p.mass_kg * p.gravity_m_s2 * p.r_w_m
    wheel = {"stuck": (ww <= 0) & (ts <= t_roll), "breakaway": (ww <= 0) & (ts > t_roll),
             "moving": ww > 0}  # fmt: skip
    out = np.zeros((len(plant.pieces), x.shape[0]), dtype=bool)
    for cname, cmask in clutch.items():
        for wname, wmask in wheel.items():
            out[plant.piece_index(cname, wname)] = cmask & wmask
    return out


@given(drivetrain_params(), st.data())
def test_piece_assignment_is_total_and_unique(overrides, data):
    plant = _plant(overrides)
    for x in (data.draw(finite_states(5)), data.draw(drivetrain_states(plant.params))):
        with np.errstate(over="ignore", invalid="ignore"):  # huge finite states overflow Ts
            pieces = plant.piece_of(x)
            regions = _regions(plant, x)
        assert pieces.shape == (x.shape[0],)
        assert np.all((pieces >= 0) & (pieces < len(plant.pieces)))
        finite_ts = np.all(np.abs(x) < 1e150, axis=1)
        # Exactly one region holds (where Ts is computable), and it is the one returned.
        assert np.all(regions[:, finite_ts].sum(axis=0) == 1)
        np.testing.assert_array_equal(regions[pieces[finite_ts], np.flatnonzero(finite_ts)], True)
        np.testing.assert_array_equal(plant.mode_of(x), plant.mode_of_piece[pieces])


@given(
    drivetrain_params(),
    st.floats(min_value=-3.0, max_value=3.0),
    st.floats(min_value=0.0, max_value=1.0),
    st.integers(min_value=1, max_value=20),
)
def test_vehicle_at_rest_with_zero_torque_does_not_roll(overrides, x1, we_fraction, n_steps):
    """Open clutch, untwisted shaft, wheel and gearbox at rest, u = 0: nothing moves."""
    plant = _plant(overrides)
    p = plant.params
    x = np.array([[x1, 0.0, we_fraction * p.closing_speed_rad_s, 0.0, 0.0]])
    prop = Propagator(plant, substep_s=1e-3)
    piece = plant.piece_of(x)
    assert plant.wheel_of_piece(piece[0]) == WHEEL_PIECES.index("stuck")
    for _ in range(n_steps):
        x, piece = prop.advance(x, np.zeros(1), 5e-3, piece)
        assert x[0, 4] == 0.0 and x[0, 3] == 0.0 and x[0, 1] == 0.0
        assert plant.mode_of(x)[0] == 1


@given(drivetrain_params(), st.data())
def test_wheel_speed_never_goes_negative(overrides, data):
    """From any state with ωw >= 0 and any admissible torque, ωw stays >= 0 (stop reset)."""
    plant = _plant(overrides)
    p = plant.params
    x = data.draw(drivetrain_states(plant.params, max_runs=4))
    x[:, 4] = np.abs(x[:, 4]) * data.draw(st.sampled_from([0.0, 0.01, 1.0]))
    u = np.array(data.draw(st.lists(st.floats(0.0, p.te_max_nm), min_size=len(x), max_size=len(x))))
    prop = Propagator(plant, substep_s=5e-4)
    piece = plant.piece_of(x)
    for _ in range(12):
        x, piece = prop.advance(x, u, 5e-3, piece)
        assert np.all(x[:, 4] >= 0.0), x[:, 4]
        np.testing.assert_array_equal(piece, plant.piece_of(x))
