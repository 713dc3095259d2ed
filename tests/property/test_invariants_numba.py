"""The compiled I4 and I8 (numba) against the numpy reference: the same bits.

Both perform the same floating-point operations on the same operands (the docstring of
ncsverify/_invariants_numba.py), so every step margin, worst margin and time must be
bit-identical, including the NaN decisions (NaN data is −inf, a skipped coordinate never counts,
a box that never opens is scaled by the state), degenerate boxes, points exactly on a face,
signed zeros and infinite values. The reference itself is tested against HiGHS in
tests/unit/test_invariants_margins.py, whose default path is the compiled one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify._kernels import kernels
from ncsverify.invariants import check_invariants

pytest.importorskip("numba")


@dataclass
class _Trace:
    """The fields I4 and I8 read (a BatchTrace's names)."""

    Ts_s: float
    wu: float
    X: np.ndarray
    xd: np.ndarray
    frozen: np.ndarray
    wx_lo: np.ndarray
    wx_hi: np.ndarray
    pred_error: np.ndarray
    wxc_lo: np.ndarray
    wxc_hi: np.ndarray
    Bd_hat: np.ndarray

    def verification_vectors(self):
        return self.wx_lo, self.wx_hi, self.pred_error


_SPECIAL = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0])


def _spoil(rng, a, fraction):
    """Replace a fraction of ``a``'s entries by NaN, ±inf or a signed zero (in place)."""
    hit = rng.random(a.shape) < fraction
    a[hit] = rng.choice(_SPECIAL, size=int(hit.sum()))


def _trace(rng, R, K, n, wu, frozen_p, special_p, degenerate_p, on_face_p):
    lo = -rng.uniform(0.0, 2.0, (R, K, n)) * 10.0 ** rng.integers(-3, 3, n)
    hi = rng.uniform(0.0, 2.0, (R, K, n)) * 10.0 ** rng.integers(-3, 3, n)
    shut = rng.random((R, K, n)) < degenerate_p  # a box that is a point (W = {0} when a = b = 0)
    lo[shut] = hi[shut] = 0.0
    e = rng.uniform(-3.0, 3.0, (R, K, n)) * np.maximum(hi - lo, 1e-12)
    face = rng.random((R, K, n)) < on_face_p
    e[face] = np.where(rng.random(int(face.sum())) < 0.5, lo[face], hi[face])
    xd = rng.uniform(-3.0, 3.0, (R, K, n)) * np.maximum(hi - lo, 1e-12)
    xd[face] = lo[face]
    Bd = rng.normal(size=(R, K, n)) * (rng.random((R, K, n)) > 0.2)
    X = rng.normal(size=(R, K + 1, n)) * 100.0
    for arr in (e, xd, lo, hi, Bd, X):
        _spoil(rng, arr, special_p)
    return _Trace(
        Ts_s=0.005, wu=wu, X=X, xd=xd, frozen=rng.random((R, K)) < frozen_p,
        wx_lo=lo, wx_hi=hi, pred_error=e, wxc_lo=lo * rng.uniform(0.5, 1.5, lo.shape),
        wxc_hi=hi * rng.uniform(0.5, 1.5, hi.shape), Bd_hat=Bd,
    )  # fmt: skip


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


@settings(max_examples=200, deadline=None)
@given(
    R=st.integers(1, 4), K=st.integers(1, 9), n=st.integers(1, 5),
    wu=st.sampled_from([0.0, 0.3, 2.0, 1e3]), frozen_p=st.sampled_from([0.0, 0.3, 1.0]),
    special_p=st.sampled_from([0.0, 0.0, 0.05, 0.3]), degenerate_p=st.sampled_from([0.0, 0.3]),
    on_face_p=st.sampled_from([0.0, 0.3]), seed=st.integers(0, 2**32 - 1),
)  # fmt: skip
def test_compiled_i4_i8_are_the_reference_bits(
    R, K, n, wu, frozen_p, special_p, degenerate_p, on_face_p, seed
):
    tr = _trace(np.random.default_rng(seed), R, K, n, wu, frozen_p, special_p, degenerate_p,
                on_face_p)  # fmt: skip
    out = {}
    for choice in ("numpy", "numba"):
        # inf/inf and inf − inf in the reference's arrays (infinite data) warn; they are NaN.
        with kernels(choice), np.errstate(invalid="ignore"):
            out[choice] = check_invariants(tr, None, enabled=("I4", "I8"))  # type: ignore[arg-type]
    for name in ("I4", "I8"):
        ref, fast = out["numpy"][name], out["numba"][name]
        # The looser check first, so that a failure shows its size.
        np.testing.assert_array_equal(fast.step_margin, ref.step_margin)
        for field in ("step_margin", "margin", "t_worst_s", "passed", "applies"):
            assert _bits(getattr(fast, field)) == _bits(getattr(ref, field)), (name, field)


def test_i8_blocks_and_batches_do_not_change_the_compiled_bits(monkeypatch):
    """Each run is computed alone: a run's margins are the same in any batch, and the numpy
    reference's blocks of steps (memory) do not change its bits either."""
    tr = _trace(np.random.default_rng(7), 5, 40, 5, 2.0, 0.3, 0.02, 0.1, 0.1)
    one = _trace(np.random.default_rng(7), 5, 40, 5, 2.0, 0.3, 0.02, 0.1, 0.1)
    for name in ("X", "xd", "frozen", "wx_lo", "wx_hi", "pred_error", "wxc_lo", "wxc_hi",
                 "Bd_hat"):  # fmt: skip
        setattr(one, name, np.ascontiguousarray(getattr(tr, name)[2:3]))
    with kernels("numba"):
        batch = check_invariants(tr, None, enabled=("I4", "I8"))  # type: ignore[arg-type]
        alone = check_invariants(one, None, enabled=("I4", "I8"))  # type: ignore[arg-type]
    monkeypatch.setattr("ncsverify.invariants._I8_BLOCK_ELEMENTS", 1)
    with kernels("numpy"):
        blocked = check_invariants(tr, None, enabled=("I8",))  # type: ignore[arg-type]
    for name in ("I4", "I8"):
        assert _bits(batch[name].step_margin[2:3]) == _bits(alone[name].step_margin)
    assert _bits(blocked["I8"].step_margin) == _bits(batch["I8"].step_margin)
