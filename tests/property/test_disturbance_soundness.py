"""Soundness of Wu (4)/(6) and Wx_k (11) in the paper's own discrete model (docs/method.md §4–§5).

A tiny discrete-time reference loop, written here and independent of ncsverify.disturbance:
sensor message ``i`` arrives after ``d^sc_i ≤ b`` samples, control message ``i`` after
``d^ca_i ≤ a`` samples, both sides use the newest message received (``sampled`` actuator), the plant
is ``x_{k+1} = Ad x_k + Bd u_applied,k + fd``.
"""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify.disturbance import feedback_box, forward_set
from ncsverify.testing import dc_servo_discrete, message_delays, rate_bounded_inputs

U_MIN, U_MAX, DU = -1.0, 2.0, 0.3


def _newest(delays, k):
    """Index of the newest message received by step k (None if none yet)."""
    got = [i for i in range(k + 1) if i + delays[i] <= k]
    return max(got) if got else None


def _reference_loop(ad, bd, fd, x0, u, d_ca, d_sc):
    n_steps = len(u)
    x = [np.asarray(x0, dtype=float)]
    j_of, applied = [], []
    for k in range(n_steps):
        j = _newest(d_ca, k)
        j_of.append(j)
        # Before any control arrived the actuator holds the predetermined u_0.
        ua = u[j] if j is not None else u[0]
        applied.append(ua)
        x.append(ad @ x[-1] + bd * ua + fd)
    m_of = [_newest(d_sc, j) for j in range(n_steps)]
    return np.array(x), j_of, m_of, np.array(applied)


def _models():
    ad, bd = dc_servo_discrete(0.005)
    rng = np.random.default_rng(7)
    a3 = np.array([[0.95, 0.1, 0.0], [-0.2, 0.9, 0.05], [0.0, 0.3, 0.7]])
    return [
        (ad, bd, np.zeros(2)),
        (ad, bd, np.array([0.01, -0.4])),
        (a3, rng.normal(size=3), rng.normal(size=3)),
    ]


MODELS = _models()


@st.composite
def loops(draw):
    ad, bd, fd = draw(st.sampled_from(MODELS))
    n = ad.shape[0]
    a = draw(st.integers(0, 3))
    b = draw(st.integers(0, 3))
    n_steps = draw(st.integers(4, 18))
    u = draw(rate_bounded_inputs(n_steps, U_MIN, U_MAX, DU))
    d_ca = draw(message_delays(n_steps, a))
    d_sc = draw(message_delays(n_steps, b))
    x0 = np.array(draw(st.lists(st.floats(-5, 5), min_size=n, max_size=n)))
    return ad, bd, fd, a, b, u, d_ca, d_sc, x0


def _inside(v, lo, hi):
    tol = 1e-9 * (1.0 + np.abs(v) + np.abs(lo) + np.abs(hi))
    return bool(np.all(v >= lo - tol) and np.all(v <= hi + tol))


@settings(max_examples=300)
@given(loops())
def test_realised_disturbances_lie_in_wu_and_wx(case):
    ad, bd, fd, a, b, u, d_ca, d_sc, x0 = case
    x, j_of, m_of, applied = _reference_loop(ad, bd, fd, x0, u, d_ca, d_sc)
    w = forward_set(U_MIN, U_MAX, DU, a)
    n_steps = len(u)
    for k in range(n_steps):
        # (2): input applied during step k minus u_k.
        ud = applied[k] - u[k]
        assert abs(ud) <= w + 1e-12, (k, ud, w)
        j = j_of[k]
        if j is None or m_of[j] is None:
            continue  # no control or no measurement behind it yet: x^d undefined
        assert k - j <= a and j - m_of[j] <= b
        xd = x[m_of[j]] - x[j]  # (7) as docs/method.md §5 reads it
        # Simulator's view: the true history.
        lo, hi = feedback_box(ad, bd, fd, x[: k + 1], u[: k + 1], k, a, b, w)
        assert _inside(xd, lo, hi), (k, xd, lo, hi)
        # Controller's view at t_k: only measurements received by then, the rest NaN.
        x_known = x[: k + 1].copy()
        for i in range(k + 1):
            if i + d_sc[i] > k:
                x_known[i] = np.nan
        lo_c, hi_c = feedback_box(ad, bd, fd, x_known, u[: k + 1], k, a, b, w)
        assert _inside(xd, lo_c, hi_c), (k, xd, lo_c, hi_c)
        # Less information never gives a larger box (skipped pairs only shrink the hull).
        assert np.all(lo_c >= lo - 1e-12) and np.all(hi_c <= hi + 1e-12)


@settings(max_examples=60)
@given(
    st.sampled_from(MODELS),
    st.integers(0, 3),
    st.integers(1, 3),
    st.integers(0, 2**32 - 1),
)
def test_box_equals_brute_force_hull_of_all_patterns(model, a, b, seed):
    """Enumerate every pair (a', b') and every u^d sequence at the vertices of Wu.

    x^d is computed by *simulating* the b' steps from x_{k−a'−b'} (not by the closed form (11)).
    Checked: every pattern lies in the box, and each face of the box equals the extreme value over
    the patterns (the hull is tight when u^d ranges freely over Wu, as (11) assumes: a linear
    function of independent interval variables attains its extremes at vertices).
    """
    ad, bd, fd = model
    n = ad.shape[0]
    rng = np.random.default_rng(seed)
    k = a + b + 2
    x_hist = rng.normal(size=(k + 1, n))
    u_hist = rng.uniform(U_MIN, U_MAX, size=k + 1)
    w = forward_set(U_MIN, U_MAX, DU, a)
    lo, hi = feedback_box(ad, bd, fd, x_hist, u_hist, k, a, b, w)
    pats = []
    for ap in range(a + 1):
        for bp in range(b + 1):
            m = k - ap - bp
            for uds in itertools.product((-w, w), repeat=bp):
                xs = x_hist[m].copy()
                for i in range(bp):  # steps m .. k−a'−1
                    s = m + i
                    xs = ad @ xs + bd * (u_hist[s] + uds[i]) + fd
                pats.append(x_hist[m] - xs)
    pats = np.array(pats)
    assert np.all(pats >= lo - 1e-10) and np.all(pats <= hi + 1e-10)
    np.testing.assert_allclose(pats.min(axis=0), lo, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pats.max(axis=0), hi, rtol=1e-12, atol=1e-12)


def test_faces_attained_by_realised_delay_patterns_when_forward_delay_is_zero():
    """With a = 0 (so Wu = {0}) every face of Wx_k is attained by some realised sensor-delay
    pattern: enumerate all 3^7 patterns with b = 2 on a 7-step horizon in the reference loop."""
    ad, bd, fd = MODELS[1]
    a, b, n_steps = 0, 2, 7
    u = np.array([0.0, 0.3, 0.6, 0.3, 0.0, -0.3, -0.6])
    w = forward_set(U_MIN, U_MAX, DU, a)
    assert w == 0.0
    k = n_steps - 1
    seen = []
    for d_sc in itertools.product(range(b + 1), repeat=n_steps):
        x0 = np.array([0.1, -2.0])
        x, j_of, m_of, _ = _reference_loop(ad, bd, fd, x0, u, [0] * n_steps, d_sc)
        j = j_of[k]
        if m_of[j] is not None:
            seen.append(x[m_of[j]] - x[j])
    lo, hi = feedback_box(ad, bd, fd, x[: k + 1], u[: k + 1], k, a, b, w)
    seen = np.array(seen)
    assert _inside(seen, lo, hi)
    np.testing.assert_allclose(seen.min(axis=0), lo, atol=1e-12)
    np.testing.assert_allclose(seen.max(axis=0), hi, atol=1e-12)
