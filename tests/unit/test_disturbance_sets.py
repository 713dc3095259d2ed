"""Unit checks of ncsverify.disturbance: bounds (4)/(6), W (12) vertices vs support function."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from ncsverify.disturbance import (
    delay_steps,
    feedback_box,
    feedback_disturbance,
    forward_disturbance,
    forward_set,
    support_W,
    w_support_pm,
    w_vertices,
)
from ncsverify.errors import ConfigError
from ncsverify.testing import dc_servo_discrete


def test_delay_steps_is_the_ceiling():
    assert delay_steps(3.4 * 0.005, 0.005) == 4  # the paper's τmax = 3.4 Ts
    assert delay_steps(0.015, 0.005) == 3  # exact multiple despite float rounding
    assert delay_steps(0.0, 0.005) == 0
    assert delay_steps(0.0051, 0.005) == 2


def test_forward_set_is_min_of_range_and_rate():
    assert forward_set(0.0, 187.0, 10.0, 4) == 40.0  # (6) binds
    assert forward_set(0.0, 187.0, 100.0, 4) == 187.0  # (4) binds
    assert forward_set(0.0, 187.0, 10.0, 0) == 0.0
    np.testing.assert_array_equal(forward_set(0.0, np.array([5.0, 50.0]), 2.0, 3), [5.0, 6.0])
    with pytest.raises(ConfigError, match="u_max"):
        forward_set(1.0, 0.0, 1.0, 1)


def test_realised_disturbance_helpers():
    u = np.array([[0.0, 1.0, 2.0, 3.0], [5.0, 4.0, 3.0, 2.0]])
    np.testing.assert_array_equal(forward_disturbance(u, 3, np.array([1, 3])), [-2.0, 0.0])
    x = np.arange(24.0).reshape(2, 4, 3)
    np.testing.assert_array_equal(
        feedback_disturbance(x, np.array([3, 2]), np.array([1, 2])), [[-6.0] * 3, [0.0] * 3]
    )


def test_feedback_box_batched_matches_unbatched_and_skips_missing():
    ad, bd = dc_servo_discrete(0.005)
    fd = np.array([0.02, -0.1])
    rng = np.random.default_rng(3)
    xs = rng.normal(size=(4, 12, 2))
    us = rng.normal(size=(4, 12))
    xs[2, 5:9] = np.nan  # run 2 has not received these measurements
    lo, hi = feedback_box(ad, bd, fd, xs, us, 11, 2, 3, np.array([0.1, 0.2, 0.3, 0.0]))
    for r in range(4):
        lo1, hi1 = feedback_box(ad, bd, fd, xs[r], us[r], 11, 2, 3, [0.1, 0.2, 0.3, 0.0][r])
        np.testing.assert_array_equal(lo[r], lo1)
        np.testing.assert_array_equal(hi[r], hi1)
    assert np.all(np.isfinite(lo)) and np.all(lo <= 0) and np.all(hi >= 0)
    # All needed states unknown -> only the b' = 0 pairs remain -> the box is {0}.
    xs_none = np.full((12, 2), np.nan)
    lo0, hi0 = feedback_box(ad, bd, fd, xs_none, us[0], 11, 2, 3, 0.1)
    np.testing.assert_array_equal(lo0, 0.0)
    np.testing.assert_array_equal(hi0, 0.0)


def test_feedback_box_rejects_short_history():
    ad, bd = dc_servo_discrete(0.005)
    with pytest.raises(ConfigError, match="k=5"):
        feedback_box(ad, bd, None, np.zeros((3, 2)), np.zeros(3), 5, 1, 1, 0.1)


@settings(max_examples=200)
@given(
    st.integers(1, 4),
    st.integers(1, 6),
    st.integers(0, 2**32 - 1),
)
def test_support_function_equals_max_over_vertices_and_lp(n, q, seed):
    rng = np.random.default_rng(seed)
    bd = rng.normal(size=n)
    w = rng.uniform(0, 2)
    lo = -rng.uniform(0, 1, size=n)
    hi = rng.uniform(0, 1, size=n)
    c = rng.normal(size=(q, n))
    h = support_W(c, bd, w, lo, hi)
    verts = w_vertices(bd, w, lo, hi)
    np.testing.assert_allclose(h, (verts @ c.T).max(axis=0), rtol=1e-12, atol=1e-12)
    # Independent: LP over (box point y, segment parameter s): max c·(y + s Bd).
    for i in range(q):
        res = linprog(
            -np.concatenate([c[i], [c[i] @ bd]]),
            bounds=[*zip(lo, hi, strict=True), (-w, w)],
            method="highs",
        )
        assert res.status == 0
        np.testing.assert_allclose(h[i], -res.fun, rtol=1e-9, atol=1e-9)


def test_support_batched_and_pm_layout():
    rng = np.random.default_rng(0)
    p_mat = rng.normal(size=(3, 2))
    bd = rng.normal(size=(5, 2))
    lo, hi = -rng.uniform(size=(5, 2)), rng.uniform(size=(5, 2))
    w = rng.uniform(size=5)
    h = w_support_pm(p_mat, bd, w, lo, hi)
    assert h.shape == (5, 6)
    for r in range(5):
        np.testing.assert_allclose(h[r, :3], support_W(p_mat, bd[r], w[r], lo[r], hi[r]))
        np.testing.assert_allclose(h[r, 3:], support_W(-p_mat, bd[r], w[r], lo[r], hi[r]))


def test_forward_set_without_forward_delay_is_zero_even_without_a_rate_bound():
    # (6) with a = 0: no control is ever stale, so Wu = {0}; 0 * inf must not make it NaN.
    from ncsverify.disturbance import forward_set

    assert forward_set(-1.0, 1.0, np.inf, 0) == 0.0
    assert forward_set(-1.0, 1.0, np.inf, 3) == 2.0  # (4): the box span bounds it
    np.testing.assert_array_equal(forward_set(np.zeros(2), np.ones(2), np.inf, 0), [0.0, 0.0])
