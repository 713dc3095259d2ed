"""Soundness of the feedback box across mode switches, ``feedback_set = "pwa"`` (docs/method.md
§5.1), by brute force on a small switching plant.

A reference loop written here, independent of ncsverify: a two-state PWA plant with three
pieces split by x1 and a reset (entering the middle piece from the right sets x2 := 0), the
piece of the state at a sample giving that sample's map and the reset applied at the sample's
end (the discrete PWA model the set is derived in); sensor message ``i`` arrives after
``d^sc_i ≤ b`` samples, control ``i`` after ``d^ca_i ≤ a``; both sides use the newest message
received. Every delay pattern on a
7-sample horizon is enumerated: the realised ``x^d`` (7) lies in the "pwa" box at every step of
every pattern (the simulator's view, the true history), and the paper's box (11) is violated on
this plant. Also: "pwa" is (11) to the bit where no switch can occur, and the drivetrain's region
test and reset masks.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ncsverify.disturbance import feedback_box, forward_set
from ncsverify.disturbance_pwa import FEEDBACK_SETS, SwitchingModels, reset_masks
from ncsverify.plant.affine import discretize_zoh
from ncsverify.plant.drivetrain import drivetrain
from ncsverify.testing import dc_servo_discrete

U_MIN, U_MAX, DU = -1.0, 2.0, 0.3
THRESHOLDS = (0.0, 0.3)  # piece 0: x1 <= 0, piece 1: 0 < x1 <= 0.3, piece 2: x1 > 0.3
TS = 0.1  # s


def _piece(x):
    x = np.atleast_2d(x)
    return (x[:, 0] > THRESHOLDS[0]).astype(int) + (x[:, 0] > THRESHOLDS[1])


def _meets(lo, hi):
    return np.stack([lo[:, 0] <= THRESHOLDS[0],
                     (hi[:, 0] > THRESHOLDS[0]) & (lo[:, 0] <= THRESHOLDS[1]),
                     hi[:, 0] > THRESHOLDS[1]], axis=1)  # fmt: skip


def _reset(x, p_from, p_to):
    x = np.array(x, dtype=float, copy=True)
    x[(p_from == 2) & (p_to == 1), 1] = 0.0
    return x


def _pieces():
    """Sample maps of three mass-spring-damper pieces with different springs and offsets."""
    out = []
    for k_s, c_d, g in ((0.5, 0.2, 0.1), (0.5, 0.1, 0.5), (3.0, 0.3, -12.0)):
        A = np.array([[0.0, 1.0], [-k_s, -c_d]])
        d = discretize_zoh(A, np.array([[0.0], [1.0]]), np.array([0.0, g]), TS)
        out.append((d.Ad, d.Bd[:, 0], d.fd))
    return [np.stack(v) for v in zip(*out, strict=True)]


AD, BD, FD = _pieces()


SWITCHING = SwitchingModels(
    Ad=AD, Bd=BD, fd=FD, zeroed=reset_masks(_reset, 3, 2), meets=_meets,
    model_piece=np.arange(3), model_exact=np.ones(3, dtype=bool),
)  # fmt: skip


def _truth(x0, applied):
    """Sample states x_0..x_K of the PWA truth under the applied inputs (one per sample)."""
    x = np.asarray(x0, dtype=float)
    out = [x]
    for ua in applied:
        p = int(_piece(x)[0])
        y = AD[p] @ x + BD[p] * ua + FD[p]
        x = _reset(y[None], np.array([p]), _piece(y))[0]
        out.append(x)
    return np.array(out)


def _newest(delays, k):
    got = [i for i in range(k + 1) if i + delays[i] <= k]
    return max(got) if got else None


def _boxes(x_hist, u, k, a, b, w, lag, which):
    """Wx_k for R histories (R, K+1, n), the model of each run's measurement at k − lag."""
    R = x_hist.shape[0]
    model = _piece(x_hist[:, k - lag]) if k - lag >= 0 else np.zeros(R, dtype=int)
    uu = np.broadcast_to(u, (R, len(u)))
    lo, hi = feedback_box(AD[model], BD[model], FD[model], x_hist[:, : k + 1], uu[:, : k + 1],
                          k, a, b, w)  # fmt: skip
    return FEEDBACK_SETS[which].factory(SWITCHING, model, lo, hi, x_hist[:, : k + 1],
                                        uu[:, : k + 1], k, a, b, np.full(R, w),
                                        np.zeros_like(lo, dtype=bool))  # fmt: skip


def _excess(xd, lo, hi):
    """How far x^d is outside the box (0 inside), relative to the magnitudes involved."""
    scale = 1.0 + np.abs(xd) + np.abs(lo) + np.abs(hi)
    return (np.maximum(lo - xd, 0.0) + np.maximum(xd - hi, 0.0)) / scale


@pytest.mark.parametrize("a, b", [(1, 2), (0, 3)])
def test_every_delay_pattern_lies_in_the_pwa_box_and_the_paper_box_fails(a, b):
    n_steps = 7
    u = np.array([0.0, 0.3, 0.6, 0.9, 0.6, 0.3, 0.6])
    x0 = np.array([-0.15, 1.5])
    w = forward_set(U_MIN, U_MAX, DU, a)
    ca_patterns = list(itertools.product(range(a + 1), repeat=n_steps))
    sc_patterns = np.array(list(itertools.product(range(b + 1), repeat=n_steps)))
    # The truth depends on the forward delays only (the controls are a fixed sequence).
    j_of = np.array([[-1 if (j := _newest(d, k)) is None else j for k in range(n_steps)]
                     for d in ca_patterns])  # fmt: skip
    applied = np.where(j_of >= 0, u[np.maximum(j_of, 0)], u[0])
    X = np.stack([_truth(x0, applied[i]) for i in range(len(ca_patterns))])  # (C, K+1, n)
    # Newest measurement at each step for every sensor pattern: m_k = max{i : i + d_i <= k}.
    arrive = np.arange(n_steps)[None, :] + sc_patterns  # (S, K)
    newest = np.full((len(sc_patterns), n_steps), -1)
    for k in range(n_steps):
        got = np.where(arrive <= k, np.arange(n_steps)[None, :], -1)
        newest[:, k] = got[:, : k + 1].max(axis=1)
    pieces_seen = set()
    trajectories = _piece(X.reshape(-1, 2)).reshape(X.shape[:2])
    # Some pattern's window holds the reset (2 -> 1) and every window-long run of pieces occurs.
    assert np.any((trajectories[:, :-1] == 2) & (trajectories[:, 1:] == 1))
    worst = {"pwa": 0.0, "paper": 0.0}
    width = {"pwa": [], "paper": []}
    for k in range(1, n_steps):
        j = j_of[:, k]  # (C,)
        boxes = {s: [_boxes(X, u, k, a, b, w, lag, s) for lag in range(b + 1)]
                 for s in worst}  # fmt: skip
        for s in worst:
            width[s].append(np.stack([h - lo for lo, h in boxes[s]]))
        for c in range(len(ca_patterns)):
            if j[c] < 0:
                continue
            m_of_j = newest[:, j[c]]  # (S,)
            ok = m_of_j >= 0
            xd = X[c, m_of_j[ok]] - X[c, j[c]]  # (7), every sensor pattern
            lag = k - newest[ok, k]
            assert np.all((lag >= 0) & (lag <= b)) and np.all(j[c] - m_of_j[ok] <= b)
            pieces_seen.update(_piece(X[c, max(0, k - a - b) : k + 1]).tolist())
            for s in worst:
                lo = np.stack([boxes[s][lg][0][c] for lg in range(b + 1)])[lag]
                hi = np.stack([boxes[s][lg][1][c] for lg in range(b + 1)])[lag]
                worst[s] = max(worst[s], float(_excess(xd, lo, hi).max()))
    assert pieces_seen == {0, 1, 2}  # the windows do hold switches (and the reset)
    assert worst["pwa"] <= 1e-12, worst
    assert worst["paper"] > 1e-3, worst  # (11) with one model is not sound here
    ratio = np.concatenate(width["pwa"]).sum() / np.concatenate(width["paper"]).sum()
    assert ratio > 1.0


def test_controller_view_with_unreceived_measurements_is_sound():
    """The controller's history has NaN where a measurement has not arrived; pairs needing it
    are skipped, and the realised pair is never among them (docs/method.md §5)."""
    a, b, n_steps = 1, 2, 7
    u = np.array([0.0, 0.3, 0.6, 0.9, 0.6, 0.3, 0.6])
    x0 = np.array([-0.15, 1.5])
    w = forward_set(U_MIN, U_MAX, DU, a)
    rng = np.random.default_rng(3)
    for _ in range(150):
        d_ca = rng.integers(0, a + 1, n_steps)
        d_sc = rng.integers(0, b + 1, n_steps)
        j_of = [_newest(d_ca, k) for k in range(n_steps)]
        applied = [u[j] if j is not None else u[0] for j in j_of]
        X = _truth(x0, applied)
        for k in range(1, n_steps):
            j = j_of[k]
            m = _newest(d_sc, j) if j is not None else None
            if m is None:
                continue
            known = X[: k + 1].copy()
            for i in range(k + 1):
                if i + d_sc[i] > k:
                    known[i] = np.nan
            lag = k - _newest(d_sc, k)
            lo, hi = _boxes(known[None], u, k, a, b, w, lag, "pwa")
            assert _excess(X[m] - X[j], lo[0], hi[0]).max() <= 1e-12


def test_pwa_is_the_paper_box_to_the_bit_without_switches():
    """One piece and no reset: the switching term is 0 and the box is (11)'s, bits included."""
    ad, bd = dc_servo_discrete(0.005)
    n = 2
    sw = SwitchingModels(
        Ad=ad[None], Bd=bd[None], fd=np.zeros((1, n)), zeroed=np.zeros((1, 1, n), dtype=bool),
        meets=lambda lo, hi: np.ones((len(lo), 1), dtype=bool), model_piece=np.zeros(1, int),
        model_exact=np.ones(1, bool),
    )  # fmt: skip
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 9, n))
    u = rng.uniform(U_MIN, U_MAX, size=(4, 9))
    w = forward_set(U_MIN, U_MAX, DU, 2)
    lo, hi = feedback_box(ad, bd, None, x, u, 8, 2, 3, w)
    lo2, hi2 = FEEDBACK_SETS["pwa"].factory(sw, np.zeros(4, dtype=int), lo, hi, x, u, 8, 2, 3,
                                            np.full(4, w), np.zeros((4, n), dtype=bool))
    np.testing.assert_array_equal(lo2, lo)
    np.testing.assert_array_equal(hi2, hi)


def test_drivetrain_region_test_names_the_piece_of_every_state_in_the_box():
    plant = drivetrain(gear=1)
    rng = np.random.default_rng(5)
    centre = np.array([0.1, 0.01, 90.0, 25.0, 0.5])
    half = np.array([0.3, 0.01, 10.0, 8.0, 2.0])
    lo = centre + half * rng.uniform(-1.5, 1.0, size=(400, 5))
    hi = lo + half * rng.uniform(0.0, 1.0, size=(400, 5))
    met = plant.pieces_meeting(lo, hi)
    for _ in range(20):
        pts = lo + (hi - lo) * rng.uniform(size=lo.shape)
        assert np.all(met[np.arange(400), plant.piece_of(pts)])
    # A point box meets exactly its own piece.
    pts = lo
    assert np.array_equal(plant.pieces_meeting(pts, pts).sum(axis=1), np.ones(400))


def test_drivetrain_reset_masks_are_the_engagement_and_the_wheel_stop():
    plant = drivetrain(gear=1)
    masks = reset_masks(plant.reset, len(plant.pieces), 5)
    open_ = plant.mode_of_piece == 1
    x1 = masks[:, :, 0]
    assert np.array_equal(x1, open_[:, None] & ~open_[None, :])
    assert not masks[:, :, 1:4].any()
