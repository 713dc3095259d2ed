"""The switching CLF (docs/method.md §6.1.3): one P certified on several pieces, checked against
independent oracles (vertex enumeration with qhull, sampled ratios, a HiGHS LP written out)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

from ncsverify.control.clf import (
    certify_pieces,
    common_quadratic_gains,
    contraction_factor,
    polyhedral_common_lyapunov,
    synthesize_switching_clf,
)
from ncsverify.errors import ConfigError


def _vertices(P):
    n = P.shape[1]
    halfspaces = np.vstack(
        [np.hstack([P, -np.ones((len(P), 1))]), np.hstack([-P, -np.ones((len(P), 1))])]
    )
    return HalfspaceIntersection(halfspaces, np.zeros(n)).intersections


def _brute_force_rho(P, A):
    """max ||P A v||_∞ over the vertices of {x : ||P x||_∞ ≤ 1}: the exact contraction factor
    (a convex function's maximum over a polytope is at a vertex)."""
    return np.abs(_vertices(P) @ (P @ A).T).max()


def _controlled_rho(P, A, B):
    """max over the vertices v of min_u ||P (A v + B u)||_∞, each an LP in (u, t) (HiGHS): the
    exact one-step contraction with the best input, whatever the feedback."""
    pb = P @ B
    worst = 0.0
    for a in _vertices(P) @ (P @ A).T:
        a_ub = np.vstack([np.column_stack([pb, -np.ones(len(pb))]),
                          np.column_stack([-pb, -np.ones(len(pb))])])  # fmt: skip
        res = linprog([0.0, 1.0], A_ub=a_ub, b_ub=np.concatenate([-a, a]),
                      bounds=[(None, None), (0, None)], method="highs")  # fmt: skip
        worst = max(worst, res.fun)
    return worst


def _oscillators(stiffness, Ts=0.05):
    """Damped oscillators x = (position, speed), force input, one per stiffness: the same
    coordinates with a different spring, like the clutch's stages."""
    models = []
    for k in stiffness:
        m = np.zeros((3, 3))
        m[:2, :2] = [[0.0, 1.0], [-k, -0.05]]
        m[1, 2] = 1.0
        e = expm(m * Ts)
        models.append((e[:2, :2], e[:2, 2]))
    return models


def test_one_p_certifies_both_springs():
    models = _oscillators([4.0, 0.2])
    Ad = np.stack([a for a, _ in models])
    Bd = np.stack([b for _, b in models])
    design = synthesize_switching_clf(Ad, Bd, design_piece=0, pieces=[1], rate=0.95,
                                      rho_target=0.98, max_entry=1.0)  # fmt: skip
    assert set(design.piece_gains) == {0, 1}
    rhos = certify_pieces(design.P, design.K, list(models), design.piece_gains)
    assert np.all(rhos <= 0.98 + 1e-9)
    assert design.rho_v == pytest.approx(rhos.max(), rel=1e-12)
    for i, (a, b) in enumerate(models):
        a_cl = a + np.outer(b, design.piece_gains[i])
        # Independent oracle: the vertices of the unit ball (qhull), not the LP.
        assert _brute_force_rho(design.P, a_cl) == pytest.approx(rhos[i], rel=1e-6)
        # Sampled ratios never exceed the certificate.
        x = np.random.default_rng(i).normal(size=(5000, 2))
        v = np.abs(x @ design.P.T).max(axis=1)
        assert np.all(np.abs(x @ a_cl.T @ design.P.T).max(axis=1) <= rhos[i] * v * (1 + 1e-9))
        # A CLF whatever the feedback: the best input at every vertex also contracts.
        assert _controlled_rho(design.P, a, b) <= rhos[i] + 1e-7


def test_common_quadratic_gains_contract_every_piece():
    models = _oscillators([4.0, 0.2, 1.0])
    gains = common_quadratic_gains(models, rate=0.95)
    for (a, b), k in zip(models, gains, strict=True):
        assert np.abs(np.linalg.eigvals(a + np.outer(b, k))).max() <= 0.95 + 1e-6


def test_contractive_set_iteration_output_is_contractive_and_irredundant():
    models = _oscillators([4.0, 0.2])
    gains = common_quadratic_gains(models, rate=0.9)
    loops = [a + np.outer(b, k) for (a, b), k in zip(models, gains, strict=True)]
    P = polyhedral_common_lyapunov(np.eye(2), loops, rho=0.95)
    for a in loops:
        assert contraction_factor(P, a)[0] <= 0.95 + 1e-9
    # Every row is a facet: dropping it enlarges the set (its maximum over the rest > 1).
    for j in range(len(P)):
        rest = np.delete(P, j, axis=0)
        res = linprog(-P[j], A_ub=np.vstack([rest, -rest]), b_ub=np.ones(2 * len(rest)),
                      bounds=(None, None), method="highs")  # fmt: skip
        assert res.status != 0 or -res.fun > 1 + 1e-9


def test_refuses_what_it_cannot_certify():
    models = _oscillators([4.0, 0.2])
    # An uncontrollable integrator cannot contract at any rate below 1.
    stuck = (np.array([[1.0, 0.0], [0.0, 0.5]]), np.array([0.0, 1.0]))
    with pytest.raises(ConfigError, match="common quadratic"):
        common_quadratic_gains([models[0], stuck], rate=0.95)
    loops = [a + np.outer(b, k) for (a, b), k in
             zip(models, common_quadratic_gains(models, rate=0.95), strict=True)]  # fmt: skip
    with pytest.raises(ConfigError, match="did not end"):
        polyhedral_common_lyapunov(np.eye(2), loops, rho=0.9501, max_rows=5)


@pytest.mark.slow
def test_drivetrain_switching_p_certifies_closing_and_closed():
    """The drivetrain's switching design (docs/method.md §6.1.3): closing and closed+ (moving
    and breakaway: the same linear part) certified, checked by vertex enumeration; the paper's
    P certifies closed+ only."""
    from ncsverify.plant import drivetrain
    from ncsverify.sim.controller_node import design_controller

    plant = drivetrain(gear=1)
    kw = dict(Ts_s=0.005, design_reference=30.0, tau_max_sc_s=0.017, tau_max_ca_s=0.017)
    switching = design_controller(plant, settings={"clf": "switching"}, **kw)
    paper = design_controller(plant, **kw)
    certified = {plant.piece_index(c, w) for c in ("closing", "closed+")
                 for w in ("moving", "breakaway")}  # fmt: skip
    assert set(switching.clf.piece_gains) == certified
    rho = switching.rho_v_pieces
    rho_paper = paper.rho_v_pieces
    for p in certified:
        assert rho[p] < 1.0
        a_cl = switching.Ad[p] + np.outer(switching.Bd[p], switching.clf.piece_gains[p])
        assert _brute_force_rho(switching.clf.P, a_cl) == pytest.approx(rho[p], rel=1e-6)
    assert rho_paper[plant.piece_index("closing")] > 1.0
    assert rho_paper[plant.piece_index("closed+")] < 1.0
    # The paper's design is untouched by the option.
    np.testing.assert_array_equal(paper.clf.P, design_controller(plant, **kw).clf.P)
    np.testing.assert_array_equal(switching.clf.K, paper.clf.K)
