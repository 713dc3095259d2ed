"""Compiled feedback box (11) and support of W (12) (numba) against the numpy reference.

Same formulas, summed in another order, so the results agree to 1e-12 of the magnitudes
involved; missing history (NaN) and indices before 0 must be skipped alike. The brute-force
soundness tests in test_disturbance_soundness.py run the default (compiled) path too.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
    for backend in ("numpy", "numba"):
        out[backend] = feedback_box(ad, bd, fd, x, u, k, a, b, w, gains=gains, backend=backend)
        # Without precomputed gains, too (they are then formed inside).
        again = feedback_box(ad, bd, fd, x, u, k, a, b, w, backend=backend)
        np.testing.assert_allclose(again[0], out[backend][0], rtol=1e-12, atol=1e-9)
    scale = 1e-12 * mag * (1 + np.abs(ad).max()) ** b
    for ref, fast in zip(out["numpy"], out["numba"], strict=True):
        assert np.all(np.abs(ref - fast) <= scale * 10 * (b + 1) * n)
    lo, hi = out["numpy"]
    P = rng.normal(size=(n + 2, n)) * 1e4
    s_ref = w_support_pm(P, bd, w, lo, hi, backend="numpy")
    s_fast = w_support_pm(P, bd, w, lo, hi, backend="numba")
    mag = np.abs(P).sum(axis=1).max() * (1 + np.abs(lo).max() + np.abs(hi).max() + w.max())
    np.testing.assert_allclose(s_fast, s_ref, rtol=0, atol=1e-12 * mag)


def test_numba_feedback_box_unbatched_and_backend_check():
    from ncsverify.errors import ConfigError

    rng = np.random.default_rng(3)
    ad, bd, fd = np.eye(2) * 0.9, np.array([0.1, 1.0]), np.zeros(2)
    x, u = rng.normal(size=(6, 2)), rng.normal(size=6)
    ref = feedback_box(ad, bd, fd, x, u, 5, 2, 3, 0.5, backend="numpy")
    fast = feedback_box(ad, bd, fd, x, u, 5, 2, 3, 0.5, backend="numba")
    assert ref[0].shape == fast[0].shape == (2,)
    np.testing.assert_allclose(fast, ref, rtol=1e-13, atol=1e-15)
    with pytest.raises(ConfigError, match="backend"):
        feedback_box(ad, bd, fd, x, u, 5, 2, 3, 0.5, backend="gpu")
