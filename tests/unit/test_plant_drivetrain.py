"""The PWA drivetrain (docs/method.md §2): pieces vs the written-out equations, shuffle mode, steady
states, resets, parameter validation and the defaults file."""

from __future__ import annotations

import re
import tomllib
from importlib import resources

import numpy as np
import pytest

from ncsverify.errors import ConfigError
from ncsverify.plant import (
    CLUTCH_PIECES,
    WHEEL_PIECES,
    Drivetrain,
    Plant,
    drivetrain,
    load_drivetrain_params,
)
from ncsverify.plant.summary import modal_frequencies, shuffle_mode


def physics_rhs(p, x, u):
    """docs/method.md §2 written out for one state (independent of the piece matrices)."""
    x1, x2, we, wt, ww = x
    t1d, t2d, t1c, t2c = (
        p.theta1_drive_rad,
        p.theta2_drive_rad,
        p.theta1_coast_rad,
        p.theta2_coast_rad,
    )
    pts = [-t2c, -t1c, 0.0, t1d, t2d]
    vals = [-p.k_c1 * t1c - p.k_c2_coast * (t2c - t1c), -p.k_c1 * t1c, 0.0, p.k_c1 * t1d,
            p.k_c1 * t1d + p.k_c2_drive * (t2d - t1d)]  # fmt: skip
    if x1 > t2d:
        kappa = vals[-1] + p.stop_stiffness_ratio * p.k_c2_drive * (x1 - t2d)
    elif x1 < -t2c:
        kappa = vals[0] + p.stop_stiffness_ratio * p.k_c2_coast * (x1 + t2c)
    else:
        kappa = float(np.interp(x1, pts, vals))
    engaged = we > p.closing_speed_rpm * np.pi / 30
    tc = kappa + p.c_c * (we - p.g_t * wt) if engaged else 0.0
    ts = p.k_s * x2 + p.c_s * (wt / p.g_f - ww)
    jw = p.j_wheel_kgm2 + p.mass_kg * p.r_w_m**2
    t_roll = p.roll_c0 * p.mass_kg * p.gravity_m_s2 * p.r_w_m
    drag = (
        0.5 * p.air_density_kg_m3 * p.drag_cd * p.frontal_area_m2 * (p.aero_secant_speed_kmh / 3.6)
    )
    load = t_roll + p.roll_c1_s_per_m * p.mass_kg * p.gravity_m_s2 * p.r_w_m**2 * ww
    load += drag * p.r_w_m**2 * ww + p.b_w * ww
    stuck = ww <= 0 and ts <= t_roll
    dww = 0.0 if stuck else (ts - load) / jw
    return np.array([
        we - p.g_t * wt,
        wt / p.g_f - ww,
        (u - tc - p.b_e * we) / p.je_kgm2,
        (p.g_t * tc - ts / p.g_f - p.b_t * wt) / (p.jt_base_kgm2 + p.j_gear_kgm2),
        dww,
    ])  # fmt: skip


@pytest.mark.parametrize("gear", [1, 2])
def test_every_piece_matches_the_written_out_equations(gear):
    plant = drivetrain(gear=gear)
    p = plant.params
    rng = np.random.default_rng(gear)
    seen = set()
    x = np.column_stack([
        rng.uniform(-0.8, 0.8, 4000), rng.uniform(-0.03, 0.05, 4000),
        rng.uniform(0.0, 400.0, 4000), rng.uniform(-5.0, 120.0, 4000),
        np.where(rng.random(4000) < 0.3, rng.uniform(-1, 0, 4000), rng.uniform(0, 30, 4000)),
    ])  # fmt: skip
    u = rng.uniform(0, p.te_max_nm, 4000)
    pieces = plant.piece_of(x)
    for k in range(x.shape[0]):
        piece = plant.pieces[pieces[k]]
        got = piece.A @ x[k] + piece.B[:, 0] * u[k] + piece.f
        want = physics_rhs(p, x[k], u[k])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9 * np.abs(want).max())
        seen.add(int(pieces[k]))
    assert seen == set(range(len(plant.pieces)))  # the sample reached every piece


def test_piece_bookkeeping():
    plant = drivetrain()
    assert isinstance(plant, Plant)
    assert plant.n_x == 5 and plant.n_u == 1 and len(plant.pieces) == 18
    assert [plant.mode_of_piece[plant.piece_index(c)] for c in CLUTCH_PIECES] == [1, 2, 3, 3, 4, 4]
    for c in CLUTCH_PIECES:
        for w in WHEEL_PIECES:
            assert plant.pieces[plant.piece_index(c, w)].name == f"{c} / {w}"
    with pytest.raises(ConfigError, match="clutch"):
        plant.piece_index("slipping")


def _shuffle_two_inertia_hz(p):
    """Independent estimate: engine vs vehicle through the series of clutch stage 2 and shaft.

    Everything referred to the wheels: J1 = Je (g_t g_f)², J2 = Jw; springs k_c2 (g_t g_f)² and
    k_s in series; Jt is neglected (it is 0.2 % of the vehicle inertia at the wheels).
    """
    n2 = (p.g_t * p.g_f) ** 2
    j1, j2 = p.je_kgm2 * n2, p.jw_kgm2
    k = 1.0 / (1.0 / (p.k_c2_drive * n2) + 1.0 / p.k_s)
    return np.sqrt(k * (j1 + j2) / (j1 * j2)) / (2 * np.pi)


@pytest.mark.parametrize("gear, published_hz", [(1, 2.6), (2, 3.5)])
def test_shuffle_frequency_from_eigenvalues(gear, published_hz):
    """docs/method.md §2 validation figures (≈ 2.6 Hz 1st, ≈ 3.5 Hz 2nd; 2nd-gear eigenvalue −2.40 ±
    22.26i ↔ 3.54 Hz) within ±15 %; measured 2.61 and 3.58 Hz. The two-inertia estimate agrees
    within 3 %."""
    plant = drivetrain(gear=gear)
    A = plant.pieces[plant.piece_index("closed+", "moving")].A
    modes = modal_frequencies(A)
    assert len(modes) == 2  # shuffle and the transmission mode
    f_hz = min(np.abs(np.linalg.eigvals(A).imag)[np.abs(np.linalg.eigvals(A).imag) > 0]) / (
        2 * np.pi
    )
    assert f_hz == pytest.approx(published_hz, rel=0.15)
    assert f_hz == pytest.approx(_shuffle_two_inertia_hz(plant.params), rel=0.03)
    assert shuffle_mode(plant)[0] == pytest.approx(f_hz, rel=1e-12)


STEADY_CASES = [(1, 10.0), (1, 20.0), (1, 30.0), (1, 50.0), (2, 15.0), (2, 30.0), (3, 40.0)]


@pytest.mark.parametrize("gear, speed_kmh", STEADY_CASES)
def test_steady_state_is_an_equilibrium_of_its_piece(gear, speed_kmh):
    plant = drivetrain(gear=gear)
    ss = plant.steady_state(speed_kmh)
    piece = plant.pieces[ss.piece]
    residual = piece.A @ ss.x_ss + piece.B[:, 0] * ss.u_ss + piece.f
    assert np.max(np.abs(residual)) <= 1e-9
    assert np.max(np.abs(physics_rhs(plant.params, ss.x_ss, ss.u_ss))) <= 1e-9
    x = ss.x_ss[None, :]
    assert plant.piece_of(x)[0] == ss.piece
    assert plant.mode_of(x)[0] == ss.mode == plant.mode_of_piece[ss.piece]
    assert plant.wheel_of_piece(ss.piece) == WHEEL_PIECES.index("moving")
    assert ss.mode in (2, 3, 4)
    assert plant.vehicle_speed_kmh(x)[0] == pytest.approx(speed_kmh, rel=1e-12)
    assert plant.output(x)[0] == pytest.approx(speed_kmh, rel=1e-12)
    assert plant.axle_wrap(x)[0] == pytest.approx(0.0, abs=1e-12)
    assert ss.drifting_states == ()


def test_steady_state_at_rest_and_unreachable_speeds():
    plant = drivetrain(gear=1)
    ss = plant.steady_state(0.0)
    assert ss.mode == 1 and ss.piece == plant.piece_index("open", "stuck")
    piece = plant.pieces[ss.piece]
    residual = piece.A @ ss.x_ss + piece.B[:, 0] * ss.u_ss + piece.f
    assert ss.drifting_states == (0,)
    # x1 drifts at the idle speed (docs/method.md §6.5)
    assert np.max(np.abs(residual[1:])) <= 1e-12
    assert residual[0] == pytest.approx(plant.params.idle_speed_rad_s)
    with pytest.raises(ConfigError, match="reference"):
        drivetrain(gear=2).steady_state(10.0)  # 729 rpm < closing speed
    with pytest.raises(ConfigError, match="reference"):
        plant.steady_state(-1.0)


def test_resets():
    plant = drivetrain()
    p = plant.params
    x = np.array([[5.0, 0.01, p.closing_speed_rad_s + 1, 10.0, 0.2],
                  [5.0, 0.01, p.closing_speed_rad_s + 1, 10.0, -0.1]])  # fmt: skip
    open_mov = plant.piece_index("open", "moving")
    lock_mov = plant.piece_index("locked+", "moving")
    out = plant.reset(x, np.array([open_mov] * 2), np.array([lock_mov, lock_mov]))
    assert out[0, 0] == 0.0 and out[1, 0] == 0.0  # (29): x1 := 0 on leaving open
    assert plant.piece_of(out[:1])[0] == plant.piece_index("closing", "moving")
    np.testing.assert_array_equal(out[:, 1:], x[:, 1:])
    # Stop: moving -> stuck sets ωw := 0; closed -> locked is no reset.
    stuck = plant.piece_index("locked+", "stuck")
    out = plant.reset(x, np.array([lock_mov] * 2), np.array([stuck, lock_mov]))
    assert out[0, 4] == 0.0 and out[1, 4] == -0.1
    np.testing.assert_array_equal(out[:, :4], x[:, :4])


def test_constraints_follow_the_parameters():
    plant = drivetrain(gear=1)
    c = plant.constraints
    assert (c.u_min, c.u_max) == (0.0, 187.0)
    assert c.du_max(5e-3) == pytest.approx(5.0)
    assert c.x_max[2] == pytest.approx(6900 * np.pi / 30)
    assert c.x_min[2] == pytest.approx(800 * np.pi / 30)
    assert c.x_min[4] == 0.0 and np.isinf(c.x_min[0]) and np.isinf(c.x_max[1])


def test_closing_speed_between_idle_and_10_kmh_in_first():
    p = load_drivetrain_params(gear=1)
    assert p.idle_speed_rpm < p.closing_speed_rpm
    assert p.closing_speed_rad_s < p.engine_speed_at_kmh(10.0)
    assert p.engine_speed_at_kmh(10.0) * 30 / np.pi == pytest.approx(1106, abs=1)


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"je_kgm2": -0.2}, "je_kgm2"),
        ({"mass_kg": 0.0}, "mass_kg"),
        ({"theta2_drive_rad": 0.1}, "theta2_drive_rad"),
        ({"theta2_coast_rad": 0.035}, "theta2_coast_rad"),
        ({"k_s": float("nan")}, "k_s"),
        ({"b_e": float("inf")}, "b_e"),
        ({"closing_speed_rpm": 700.0}, "closing_speed_rpm"),
        ({"stop_stiffness_ratio": 0.5}, "stop_stiffness_ratio"),
        ({"c_s": "5"}, "c_s"),
    ],
)
def test_bad_parameters_name_the_field(overrides, field):
    with pytest.raises(ConfigError, match=re.escape(field)):
        load_drivetrain_params(overrides=overrides)


def test_unknown_key_and_gear():
    with pytest.raises(ConfigError, match=r"je_kgm\b.*did you mean 'je_kgm2'"):
        load_drivetrain_params(overrides={"je_kgm": 0.2})
    for gear in (0, 6, 1.0, True):
        with pytest.raises(ConfigError, match="gear"):
            load_drivetrain_params(gear=gear)


def test_overrides_change_the_model():
    base = drivetrain(gear=1)
    stiff = drivetrain(gear=1, overrides={"k_s": 14400.0})
    assert stiff.params.k_s == 14400.0 and stiff.params.je_kgm2 == base.params.je_kgm2
    assert shuffle_mode(stiff)[0] > shuffle_mode(base)[0]
    assert Drivetrain(params=load_drivetrain_params(gear=2)).params.g_t == 2.13


def test_every_default_has_a_source():
    """Every key of drivetrain.toml carries a source tag on its line.

    The tags: [M], [F], [E] or a docs/method.md section."""
    text = resources.files("ncsverify.plant").joinpath("drivetrain.toml").read_text("utf-8")
    data = tomllib.loads(text)
    lines = {line.split("=")[0].strip(): line for line in text.splitlines() if "=" in line
             and not line.lstrip().startswith("#")}  # fmt: skip
    for key in data["drivetrain"]:
        assert re.search(r"#.*(\[M\]|\[F\]|\[E\]|docs/method\.md)", lines[key]), key
    assert "[M]" in text.split("[gears]")[1]
