"""Exact ZOH of affine pieces (docs/method.md §3) against scipy.signal.cont2discrete."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import cont2discrete

from ncsverify.errors import ConfigError
from ncsverify.plant import (
    AffinePiece,
    Constraints,
    LinearPlant,
    Plant,
    dc_servo,
    discretize_zoh,
    double_integrator,
    drivetrain,
)


def _all_pieces():
    out = []
    for gear in (1, 2):
        plant = drivetrain(gear=gear)
        out += [(f"gear{gear}:{p.name}", p) for p in plant.pieces]
    out += [("dc_servo", dc_servo().piece), ("double_integrator", double_integrator().piece)]
    return out


def _rel(a, b):
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300)


@pytest.mark.parametrize("dt_s", [1e-4, 5e-3, 0.05])
def test_zoh_matches_cont2discrete_on_every_piece(dt_s):
    """The affine term enters cont2discrete as a second input held at 1 (B_aug = [B f])."""
    for name, piece in _all_pieces():
        n = piece.n_x
        B_aug = np.column_stack([piece.B, piece.f])
        Ad, Bd_aug, *_ = cont2discrete(
            (piece.A, B_aug, np.eye(n), np.zeros((n, 2))), dt_s, method="zoh"
        )
        d = discretize_zoh(piece.A, piece.B, piece.f, dt_s)
        assert _rel(d.Ad, Ad) < 1e-10, name
        assert _rel(d.Bd, Bd_aug[:, :1]) < 1e-10, name
        if np.any(piece.f):
            assert _rel(d.fd, Bd_aug[:, 1]) < 1e-10, name
        else:
            assert np.all(d.fd == 0), name
        assert d.dt_s == dt_s


def test_discrete_step_matches_continuous_semigroup():
    """Two half steps equal one full step (the flow property of an exact discretization)."""
    plant = drivetrain(gear=1)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 5))
    u = rng.uniform(0, 100, size=3)
    for piece in plant.pieces:
        full = discretize_zoh(piece.A, piece.B, piece.f, 5e-3)
        half = discretize_zoh(piece.A, piece.B, piece.f, 2.5e-3)
        np.testing.assert_allclose(
            half.step(half.step(x, u), u), full.step(x, u), rtol=1e-9, atol=1e-9
        )


def test_affine_piece_validates_shapes():
    with pytest.raises(ConfigError, match="square"):
        AffinePiece(A=np.zeros((2, 3)), B=np.zeros((2, 1)), f=np.zeros(2))
    with pytest.raises(ConfigError, match=r"AffinePiece\.f"):
        AffinePiece(A=np.zeros((2, 2)), B=np.zeros((2, 1)), f=np.zeros(3))
    with pytest.raises(ConfigError, match=r"AffinePiece\.A"):
        AffinePiece(A=np.full((2, 2), np.nan), B=np.zeros((2, 1)), f=np.zeros(2))
    with pytest.raises(ConfigError, match="dt_s"):
        discretize_zoh(np.zeros((2, 2)), np.zeros((2, 1)), np.zeros(2), 0.0)
    piece = AffinePiece(A=np.eye(2), B=np.ones((2, 1)), f=np.zeros(2))
    with pytest.raises(ValueError, match="read-only"):
        piece.A[0, 0] = 3.0


@pytest.mark.parametrize("factory", [dc_servo, double_integrator])
def test_linear_plant_protocol_and_steady_state(factory):
    plant = factory()
    assert isinstance(plant, Plant)
    assert plant.n_x == 2 and plant.n_u == 1 and len(plant.pieces) == 1
    x = np.array([[1.0, 2.0], [-3.0, 0.5]])
    np.testing.assert_array_equal(plant.piece_of(x), [0, 0])
    np.testing.assert_array_equal(plant.mode_of(x), [1, 1])
    np.testing.assert_array_equal(plant.reset(x, np.zeros(2, int), np.zeros(2, int)), x)
    np.testing.assert_array_equal(plant.output(x), x[:, 0])
    for r in (-2.0, 0.0, 0.7):
        ss = plant.steady_state(r)
        piece = plant.pieces[ss.piece]
        residual = piece.A @ ss.x_ss + piece.B[:, 0] * ss.u_ss + piece.f
        assert np.max(np.abs(residual)) <= 1e-12
        assert plant.output(ss.x_ss[None, :])[0] == pytest.approx(r)
        assert plant.piece_of(ss.x_ss[None, :])[0] == ss.piece


def test_dc_servo_transfer_function():
    """States (position, velocity) realise 1000/(s(s+1)): C (sI − A)^{-1} B at s = 2j."""
    plant = dc_servo()
    A, B = plant.piece.A, plant.piece.B
    s = 2j
    g = plant.C @ np.linalg.solve(s * np.eye(2) - A, B[:, 0])
    assert g == pytest.approx(1000 / (s * (s + 1)), rel=1e-12)


def test_constraints_validate_and_give_discrete_rate():
    c = Constraints(u_min=0, u_max=1, du_max_per_s=1000.0, x_min=[-np.inf], x_max=[np.inf])
    assert c.du_max(5e-3) == pytest.approx(5.0)
    with pytest.raises(ConfigError, match="u_max"):
        Constraints(u_min=1, u_max=1, du_max_per_s=1.0, x_min=[0.0], x_max=[1.0])
    with pytest.raises(ConfigError, match="du_max_per_s"):
        Constraints(u_min=0, u_max=1, du_max_per_s=np.nan, x_min=[0.0], x_max=[1.0])
    with pytest.raises(ConfigError, match="x_min < x_max"):
        Constraints(u_min=0, u_max=1, du_max_per_s=1.0, x_min=[2.0], x_max=[1.0])
    with pytest.raises(ConfigError, match=r"LinearPlant\.C"):
        LinearPlant(
            piece=dc_servo().piece,
            C=np.ones(3),
            state_names=("a", "b"),
            input_name="u",
            constraints=dc_servo().constraints,
        )
