"""Compiled feedback box (11) and support of W (12) (numba) against the numpy reference.

Same formulas in the same order of operations, so the results must be the same bits; missing
history (NaN) and indices before 0 must be skipped alike. The brute-force soundness tests in
test_disturbance_soundness.py run the default (compiled) path too.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify._kernels import kernels
from ncsverify.disturbance import feedback_box, feedback_gains, w_support_pm

pytest.importorskip("numba")


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 5), a=st.integers(0, 4), b=st.integers(0, 4), k=st.integers(0, 12),
    r=st.integers(1, 6), missing=st.sampled_from([0.0, 0.2, 0.6]), seed=st.integers(0, 2**32 - 1),
)  # fmt: skip
def test_numba_feedback_box_and_support_match_numpy(n, a, b, k, r, missing, seed):
    rng = np.random.default_rng(seed)
    ad = np.eye(n) + 0.3 * rng.normal(size=(r, n, n))
    bd = rng.normal(size=(r, n))
    fd = 0.1 * rng.normal(size=(r, n))
    x = 10 * rng.normal(size=(r, k + 1, n))
    u = 100 * rng.normal(size=(r, k + 1))
    mag = 1 + np.abs(x).max() + np.abs(u).max()
    x[rng.random((r, k + 1)) < missing] = np.nan
    u[rng.random((r, k + 1)) < missing / 2] = np.nan
    w = rng.uniform(0, 5, size=r)
    gains = feedback_gains(ad, bd, fd, b)
    out = {}
    for choice in ("numpy", "numba"):
        with kernels(choice):
            out[choice] = feedback_box(ad, bd, fd, x, u, k, a, b, w, gains=gains)
            # Without precomputed gains, too (they are then formed inside).
            again = feedback_box(ad, bd, fd, x, u, k, a, b, w)
        np.testing.assert_array_equal(again[0], out[choice][0])
        np.testing.assert_array_equal(again[1], out[choice][1])
    # The looser check first, so that a failure shows its size.
    scale = 1e-12 * mag * (1 + np.abs(ad).max()) ** b
    for ref, fast in zip(out["numpy"], out["numba"], strict=True):
        assert np.all(np.abs(ref - fast) <= scale * 10 * (b + 1) * n)
        np.testing.assert_array_equal(fast, ref)
    lo, hi = out["numpy"]
    P = rng.normal(size=(n + 2, n)) * 1e4
    with kernels("numpy"):
        s_ref = w_support_pm(P, bd, w, lo, hi)
    with kernels("numba"):
        s_fast = w_support_pm(P, bd, w, lo, hi)
    np.testing.assert_array_equal(s_fast, s_ref)


def test_numba_feedback_box_unbatched():
    rng = np.random.default_rng(3)
    ad, bd, fd = np.eye(2) * 0.9, np.array([0.1, 1.0]), np.zeros(2)
    x, u = rng.normal(size=(6, 2)), rng.normal(size=6)
    with kernels("numpy"):
        ref = feedback_box(ad, bd, fd, x, u, 5, 2, 3, 0.5)
    with kernels("numba"):
        fast = feedback_box(ad, bd, fd, x, u, 5, 2, 3, 0.5)
    assert ref[0].shape == fast[0].shape == (2,)
    np.testing.assert_array_equal(fast, ref)
