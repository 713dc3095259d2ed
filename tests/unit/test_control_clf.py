"""CLF synthesis (docs/method.md §6.1): LQR, the ∞-norm Lyapunov certificate, the bounds (14)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import HalfspaceIntersection

from ncsverify.control.clf import (
    ClfDesign,
    certify_pieces,
    contraction_factor,
    lqr_gain,
    polygonal_lyapunov,
    synthesize_clf,
)
from ncsverify.errors import ConfigError
from ncsverify.testing import dc_servo_discrete


def _brute_force_rho(P, A):
    """max ||P A v||_∞ over the vertices of {x : ||P x||_∞ ≤ 1} (qhull vertex enumeration)."""
    n = P.shape[1]
    halfspaces = np.vstack(
        [np.hstack([P, -np.ones((len(P), 1))]), np.hstack([-P, -np.ones((len(P), 1))])]
    )
    verts = HalfspaceIntersection(halfspaces, np.zeros(n)).intersections
    return np.abs(verts @ (P @ A).T).max()


def _riccati_iteration_gain(A, b, Q, r, n_iter=20000):
    X = Q.copy()
    for _ in range(n_iter):
        g = np.linalg.solve(r + b.T @ X @ b, b.T @ X @ A)
        X_new = Q + A.T @ X @ A - A.T @ X @ b @ g
        if np.allclose(X_new, X, rtol=1e-14, atol=0):
            break
        X = X_new
    return -np.linalg.solve(r + b.T @ X @ b, b.T @ X @ A)[0]


def test_lqr_gain_matches_riccati_iteration():
    ad, bd = dc_servo_discrete(0.005)
    K = lqr_gain(ad, bd, np.diag([1.0, 0.01]), 0.1)
    K_ref = _riccati_iteration_gain(ad, bd[:, None], np.diag([1.0, 0.01]), np.array([[0.1]]))
    np.testing.assert_allclose(K, K_ref, rtol=1e-6)
    assert np.abs(np.linalg.eigvals(ad + np.outer(bd, K))).max() < 1


def _random_stable(n, seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    return a / (np.abs(np.linalg.eigvals(a)).max() * rng.uniform(1.05, 2.0)), rng.normal(size=n)


@settings(max_examples=40)
@given(st.integers(2, 4), st.integers(0, 2**32 - 1))
def test_lp_certificate_equals_vertex_enumeration(n, seed):
    A, b = _random_stable(n, seed)
    design = synthesize_clf(A, b, R=1.0)
    rho_lp, _ = contraction_factor(design.P, design.a_cl)
    assert rho_lp == pytest.approx(design.rho_v, rel=1e-12)
    assert design.spectral_radius <= design.rho_v + 1e-12 < 1.0
    assert rho_lp == pytest.approx(_brute_force_rho(design.P, design.a_cl), rel=1e-7)
    # A deliberately bad P (identity) is certified exactly as well, contraction or not.
    rho_i, _ = contraction_factor(np.eye(n), A)
    assert rho_i == pytest.approx(np.abs(A).sum(axis=1).max(), rel=1e-9)


def test_dc_servo_design_certified_and_scaled():
    ad, bd = dc_servo_discrete(0.005)
    design = synthesize_clf(ad, bd, Q=np.diag([1.0, 1e-4]), R=1e-3)
    assert np.abs(design.P).max() == pytest.approx(1e4)
    assert design.rho_v < 1
    assert design.rho_v == pytest.approx(_brute_force_rho(design.P, design.a_cl), rel=1e-7)
    small = synthesize_clf(ad, bd, Q=np.diag([1.0, 1e-4]), R=1e-3, max_entry=1.0)
    assert small.rho_v == pytest.approx(design.rho_v, rel=1e-9)  # scale-free


def test_polygon_refinement_reaches_target_for_lightly_damped_pair():
    th = 0.05
    A = 0.999 * np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
    for sides in (4, 16, 64):
        rho, _ = contraction_factor(polygonal_lyapunov(A, sides), A)
        assert 0.999 - 1e-12 <= rho <= 0.999 / np.cos(np.pi / (2 * sides)) + 1e-12


def test_drivetrain_pieces_certified_by_the_same_p():
    plant = pytest.importorskip("ncsverify.plant")
    dt = plant.drivetrain(gear=1)
    ss = dt.steady_state(30.0)
    models = [plant.discretize_zoh(p.A, p.B, p.f, 0.005) for p in dt.pieces]
    op = models[ss.piece]
    design = synthesize_clf(op.Ad, np.ravel(op.Bd))
    assert design.rho_v < 1
    assert design.rho_v == pytest.approx(_brute_force_rho(design.P, design.a_cl), rel=1e-6)
    rhos = certify_pieces(design.P, design.K, [(m.Ad, np.ravel(m.Bd)) for m in models])
    assert rhos[ss.piece] == pytest.approx(design.rho_v, rel=1e-12)


@settings(max_examples=50)
@given(st.integers(2, 5), st.integers(0, 2**32 - 1))
def test_bounds_14_hold_on_random_states(n, seed):
    A, b = _random_stable(n, seed)
    design = synthesize_clf(A, b)
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(500, n)) * 10.0 ** rng.integers(-3, 4, size=(500, 1))
    v = np.abs(x @ design.P.T).max(axis=1)
    n2 = np.linalg.norm(x, axis=1)
    ninf = np.abs(x).max(axis=1)
    assert np.all(design.alpha1(n2) <= v * (1 + 1e-12))
    assert np.all(v <= design.alpha2(ninf) * (1 + 1e-12))
    assert np.all(v <= design.alpha2(n2) * (1 + 1e-12))
    # Contraction on samples, consistent with the certificate.
    vn = np.abs(x @ (design.P @ design.a_cl).T).max(axis=1)
    assert np.all(vn <= design.rho_v * v * (1 + 1e-9))


def test_rejects_rank_deficient_p_and_bad_target():
    with pytest.raises(ConfigError, match="full column rank"):
        ClfDesign(
            K=np.zeros(2),
            P=np.ones((3, 2)),
            rho_v=0.5,
            a_cl=np.eye(2),
            sides=(),
            spectral_radius=0.5,
        )
    ad, bd = dc_servo_discrete(0.005)
    with pytest.raises(ConfigError, match="spectral radius"):
        synthesize_clf(ad, bd, rho_target=0.1)
