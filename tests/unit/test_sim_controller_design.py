"""Controller design: Bryson's-rule LQR weights, drivetrain scales, settings, certificate."""

from __future__ import annotations

import numpy as np
import pytest

from ncsverify.control.clf import bryson_weights, contraction_factor, lqr_gain
from ncsverify.errors import ConfigError
from ncsverify.plant import drivetrain
from ncsverify.sim.controller_node import bryson_scales, design_controller

PLANT = drivetrain(gear=1)


def test_bryson_weights_equal_identity_weights_on_the_scaled_system():
    # Oracle: LQR with Q = diag(1/s²), R = 1/r² on x equals LQR with Q = I, R = 1 on
    # z = x/s, v = u/r; so K_x = r · K_z · diag(1/s).
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 4)) * 0.5
    B = rng.normal(size=4)
    s = np.array([0.1, 2.0, 30.0, 0.5])
    r = 7.0
    Q, R = bryson_weights(s, r)
    np.testing.assert_allclose(np.diag(Q), 1 / s**2)
    assert R == pytest.approx(1 / r**2)
    k_x = lqr_gain(A, B, Q, R)
    k_z = lqr_gain(np.diag(1 / s) @ A @ np.diag(s), B / s * r, np.eye(4), 1.0)
    np.testing.assert_allclose(k_x, r * k_z / s, rtol=1e-8)


@pytest.mark.parametrize("bad", [[1.0, 0.0], [1.0, -2.0], [np.nan, 1.0], []])
def test_bryson_weights_reject_bad_scales(bad):
    with pytest.raises(ConfigError, match="x_scale"):
        bryson_weights(bad, 1.0)
    with pytest.raises(ConfigError, match="u_scale"):
        bryson_weights([1.0], 0.0)


def test_drivetrain_scales_are_the_physical_ones():
    p = PLANT.params
    x_scale, u_scale = bryson_scales(PLANT, output_tolerance=2.0)
    x = np.zeros((1, 5))
    x[0, 4] = x_scale[4]
    assert PLANT.vehicle_speed_kmh(x)[0] == pytest.approx(2.0)  # ωw scale is the tolerance
    assert x_scale[2] == pytest.approx(x_scale[4] * p.g_t * p.g_f)  # rigid driveline
    assert x_scale[3] == pytest.approx(x_scale[4] * p.g_f)
    assert p.k_s * x_scale[1] == pytest.approx(p.te_max_nm * p.g_t * p.g_f)  # shaft at Te_max
    assert x_scale[0] == pytest.approx(p.theta2_drive_rad - p.theta1_drive_rad)
    assert u_scale == pytest.approx(p.te_max_nm - p.te_min_nm)
    with pytest.raises(ConfigError, match="lqr_output_tolerance"):
        bryson_scales(PLANT, output_tolerance=0.0)


def _design(**settings):
    return design_controller(
        PLANT, Ts_s=0.005, design_reference=30.0, tau_max_sc_s=0.017, tau_max_ca_s=0.017,
        settings=settings,
    )  # fmt: skip


def test_design_uses_bryson_lqr_and_keeps_the_certificate():
    d = _design()
    piece = PLANT.steady_state(30.0).piece
    Ad, Bd = d.Ad[piece], d.Bd[piece]
    Q, R = bryson_weights(*bryson_scales(PLANT, output_tolerance=1.0))
    np.testing.assert_allclose(d.clf.K, lqr_gain(Ad, Bd, Q, R), rtol=1e-10)
    assert np.abs(d.clf.P).max() == pytest.approx(1e4)
    # Certificate on the design piece, recomputed independently of the design's own number.
    rho, _ = contraction_factor(d.clf.P, Ad + np.outer(Bd, d.clf.K))
    assert rho < 1.0
    assert rho == pytest.approx(d.rho_v_pieces[piece], rel=1e-9)
    # The certified V really contracts under A_cl on random states (sampled cross-check).
    x = (
        np.random.default_rng(0).normal(size=(2000, 5))
        * bryson_scales(PLANT, output_tolerance=1.0)[0]
    )
    v = np.abs(x @ d.clf.P.T).max(axis=1)
    v_next = np.abs(x @ d.clf.a_cl.T @ d.clf.P.T).max(axis=1)
    assert np.all(v_next <= rho * v * (1 + 1e-9))


def test_explicit_scales_override_and_are_validated():
    d = _design(lqr_x_scale=[1.0] * 5, lqr_u_scale=1.0)  # the old Q = I, R = 1 design
    piece = PLANT.steady_state(30.0).piece
    np.testing.assert_allclose(d.clf.K, lqr_gain(d.Ad[piece], d.Bd[piece]), rtol=1e-10)
    with pytest.raises(ConfigError, match="lqr_x_scale"):
        _design(lqr_x_scale=[1.0, 2.0])
    with pytest.raises(ConfigError, match="lqr_u_scale"):
        _design(lqr_u_scale=-1.0)
    with pytest.raises(ConfigError, match="lqr_x_scal"):
        _design(lqr_x_scales=[1.0] * 5)
