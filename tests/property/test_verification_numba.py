"""The verifier's pass (``add_verification``) compiled against its numpy reference.

The compiled path (``ncsverify.sim._loop_numba.verify``) forms the true-history box (11) and the
one-step prediction error (12) of every run and step in one kernel with the loop kernel's box;
the reference loops over the steps with ``feedback_box``. Both must give the same values (zeros'
and NaNs' signs aside) for any pieces, open-mode readings, delay bounds (b = 0 included) and
missing history (NaN, ±inf: such pairs are skipped). The box's values are checked against a
brute-force enumeration of (11) in tests/integration/test_sim_verification.py (default path).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify._kernels import kernels
from ncsverify.plant import drivetrain
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.verification import _reference, add_verification

pytest.importorskip("numba")

TS = 0.005
_PLANT = drivetrain(gear=1)
# Delay bounds of 0 (b = 0: the box is {0}), 1 and 4 samples on the two channels.
_DESIGNS = {
    (sc, ca): design_controller(
        _PLANT, Ts_s=TS, design_reference=30.0, tau_max_sc_s=sc, tau_max_ca_s=ca, kind="mpc"
    )
    for sc, ca in ((0.0, 0.0), (0.004, 0.017), (0.017, 0.004))
}


@dataclass
class _Trace:
    """The fields ``add_verification`` reads and writes (a BatchTrace's names)."""

    X: np.ndarray
    u: np.ndarray
    u0: np.ndarray
    x_hat: np.ndarray
    piece_hat: np.ndarray
    frozen: np.ndarray
    wx_lo: np.ndarray | None = None
    wx_hi: np.ndarray | None = None
    pred_error: np.ndarray | None = None


def _bits(a):
    """The bits of ``a`` with every NaN as one NaN: a NaN's sign from ``inf − inf`` in missing
    history depends on numpy's inner loop (SIMD or not), and every NaN reads −inf as a margin."""
    return np.where(np.isnan(a), np.nan, a).tobytes()


@settings(max_examples=60, deadline=None)
@given(
    design=st.sampled_from(sorted(_DESIGNS)), R=st.integers(1, 4), K=st.integers(1, 40),
    switch_p=st.sampled_from([0.0, 0.1, 0.6]), frozen_p=st.sampled_from([0.0, 0.3]),
    missing_p=st.sampled_from([0.0, 0.0, 0.03]), seed=st.integers(0, 2**32 - 1),
)  # fmt: skip
def test_compiled_verification_pass_is_the_reference_bits(
    design, R, K, switch_p, frozen_p, missing_p, seed
):
    d = _DESIGNS[design]
    rng = np.random.default_rng(seed)
    P, n = len(d.Ad), d.Ad.shape[1]
    # Pieces that mostly stay and sometimes switch (the kernel reuses centres while they stay).
    piece = np.empty((R, K), dtype=np.int64)
    piece[:, 0] = rng.integers(0, P, R)
    for k in range(1, K):
        switch = rng.random(R) < switch_p
        piece[:, k] = np.where(switch, rng.integers(0, P, R), piece[:, k - 1])
    X = rng.normal(size=(R, K + 1, n)) * np.array([0.05, 300.0, 0.02, 0.01, 300.0])
    u = rng.uniform(0.0, 100.0, (R, K))
    for arr in (X, u):
        hit = rng.random(arr.shape) < missing_p
        arr[hit] = rng.choice(np.array([np.nan, np.inf, -np.inf]), size=int(hit.sum()))
    tr = _Trace(X=X, u=u, u0=u[:, 0], x_hat=X[:, :-1] + rng.normal(size=(R, K, n)) * 1e-3,
                piece_hat=piece, frozen=rng.random((R, K)) < frozen_p)  # fmt: skip
    with kernels("numba"), np.errstate(invalid="ignore"):  # inf·0 in missing data: NaN
        add_verification(tr, d)  # type: ignore[arg-type]
    fast = (tr.wx_lo, tr.wx_hi, tr.pred_error)
    # The numpy reference loop: equal values (the numpy box's hull may keep a −0 where the
    # compiled one keeps its +0 start, as in the loop itself).
    Xs = np.concatenate([X[:, :1], X], axis=1)
    Us = np.concatenate([u[:, :1], u], axis=1)
    with kernels("numpy"), np.errstate(invalid="ignore"):
        ref = _reference(tr, d, Xs, Us)  # type: ignore[arg-type]
    for name, a, b in zip(("wx_lo", "wx_hi", "pred_error"), ref, fast, strict=True):
        np.testing.assert_array_equal(b, a, err_msg=f"{name} vs the numpy reference")
        assert _bits(np.where(b == 0, 0.0, b)) == _bits(np.where(a == 0, 0.0, a)), name
