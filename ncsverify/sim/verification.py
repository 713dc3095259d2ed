"""What only the verifier needs, derived from a recorded loop (docs/develop.md rule 12).

The loop (:func:`ncsverify.sim.engine.simulate_loop`) records what the controller used: the
measurement ``x̂_k``, the piece of the prediction model and its open-mode reading, the controls
and the states. From that record this pass computes, per sample ``k``,

* ``wx_lo``/``wx_hi``: the box ``Wx_k`` (11) from the *true* history ``x_{k−a−b} .. x_{k−1}``,
  ``u_{k−a−b−1} .. u_{k−1}`` with the controller's prediction model of step ``k`` (I4 checks the
  realised ``x^d_k`` (7) against it; docs/method.md §5);
* ``pred_error``: the realised error of the one-step prediction (12),
  ``x_{k+1} − (A_d x̂_k + B_d u_k + f_d)`` with the model and reading the controller used (I8).

It calls the same kernels on the same arrays (layout included) as a computation inside the loop
would, so the results are the same bits (docs/develop.md "Bit identity"). With the compiled
kernels (:mod:`ncsverify._kernels`) the boxes are formed in one compiled pass over every run and
step (:func:`ncsverify._invariants_numba.verification_boxes`: the operations of the loop's box
kernel, each delay pair's centre formed once per model) and the prediction error in blocks of
steps (one ``einsum`` per block, whose per-element sums are those of the per-step ``einsum``),
the same bits (tested).
"""

from __future__ import annotations

import numpy as np

from ncsverify import _kernels
from ncsverify.disturbance import feedback_box
from ncsverify.sim.controller_node import ControllerDesign
from ncsverify.sim.trace import BatchTrace

__all__ = ["add_verification"]


def add_verification(trace: BatchTrace, design: ControllerDesign) -> BatchTrace:
    """Fill ``trace``'s ``wx_lo``, ``wx_hi``, ``pred_error`` (R, K, n) in place; returns it.

    Parameters
    ----------
    trace : BatchTrace
        A loop recorded with ``design`` (its ``X``, ``u``, ``u0``, ``x_hat``, ``piece_hat``,
        ``frozen``).
    design : ControllerDesign
        The controller node the loop ran with (prediction models, ``a``, ``b``, ``Wu``).
    """
    R, K = trace.u.shape
    n = trace.X.shape[2]
    # The loop's histories, shifted by one: slot 0 is index −1 (x0 and u0, which the controller
    # knows), so the window of (11) may reach before the first sample as it does in the loop.
    X = np.empty((R, K + 2, n))
    X[:, 0] = trace.X[:, 0]
    X[:, 1:] = trace.X
    U = np.empty((R, K + 1))
    U[:, 0] = trace.u0
    U[:, 1:] = trace.u
    pieces = trace.piece_hat
    # The kernel reads its tables unchecked: a piece outside the design takes the reference
    # loop, which raises.
    known = pieces.size == 0 or 0 <= pieces.min() <= pieces.max() < len(design.Ad)
    derive = _compiled if _kernels.use_numba() and known else _reference
    trace.wx_lo, trace.wx_hi, trace.pred_error = derive(trace, design, X, U)
    return trace


def _reference(
    trace: BatchTrace, design: ControllerDesign, X: np.ndarray, U: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``add_verification``'s three arrays, step by step with the loop's own calls."""
    R, K = trace.u.shape
    n = X.shape[2]
    reach = design.a_max + design.b_max
    wx_lo, wx_hi, pred_error = (np.empty((R, K, n)) for _ in range(3))
    if _kernels.use_numba():
        loop = _kernels.load("ncsverify.sim._loop_numba")
        if loop.einsum_order_holds(n):
            # The same operations per run and sample, compiled (ncsverify.sim._loop_numba).
            A, B, f, gains = design.prediction_tables()
            c = np.ascontiguousarray
            loop.verify(
                X, U, c(trace.x_hat, dtype=float), c(trace.piece_hat, dtype=np.int64),
                c(trace.frozen, dtype=bool), len(design.Ad), c(A), c(B), c(f),
                c(gains.i_minus_power), c(gains.g), c(gains.f_cum), c(gains.rad_cum),
                design.a_max, design.b_max, float(design.wu), wx_lo, wx_hi, pred_error,
            )  # fmt: skip
            trace.wx_lo, trace.wx_hi, trace.pred_error = wx_lo, wx_hi, pred_error
            return trace
    for k in range(K):
        frozen = trace.frozen[:, k]
        Ad, Bd, fd, gains = design.prediction_model(trace.piece_hat[:, k], frozen)
        lo = max(0, k - reach)  # history slots lo..k hold indices lo−1..k−1
        wx_lo[:, k], wx_hi[:, k] = feedback_box(
            Ad, Bd, fd, X[:, lo : k + 1], U[:, lo : k + 1], k - lo + 1,
            design.a_max, design.b_max, design.wu, gains=gains,
        )  # fmt: skip
        x_hat = design.prediction_state(trace.x_hat[:, k], frozen)
        prediction = np.einsum("rij,rj->ri", Ad, x_hat) + Bd * U[:, k + 1, None] + fd
        pred_error[:, k] = X[:, k + 2] - prediction
    return wx_lo, wx_hi, pred_error


# Elements of the gathered (R, steps, n, n) models per einsum of the compiled path (~16 MB).
_BLOCK_ELEMENTS = 2_000_000


def _compiled(
    trace: BatchTrace, design: ControllerDesign, X: np.ndarray, U: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``add_verification``'s three arrays with the compiled box kernel: the bits of
    :func:`_reference` with the compiled box of the loop (``feedback_box``'s kernel)."""
    R, K = trace.u.shape
    n = X.shape[2]
    # Every prediction model, in the order prediction_model indexes them: the pieces, then the
    # same pieces with the open-mode reading.
    P = len(design.Ad)
    Ad, Bd, fd, gains = design.prediction_model(
        np.concatenate([np.arange(P), np.arange(P)]), np.repeat([False, True], P)
    )
    models = np.ascontiguousarray(trace.piece_hat + P * trace.frozen, dtype=np.int64)
    if design.b_max == 0:  # every delay pair has b' = 0: x^d = 0 (feedback_box)
        wx_lo, wx_hi = np.zeros((R, K, n)), np.zeros((R, K, n))
    else:
        wx_lo, wx_hi = _kernels.load("ncsverify._invariants_numba").verification_boxes(
            X, U, models, design.a_max, design.b_max, float(design.wu),
            gains.i_minus_power, gains.g, gains.f_cum, gains.rad_cum,
        )  # fmt: skip
    x_hat = np.where(trace.frozen[..., None] & (np.arange(n) == 0), 0.0, trace.x_hat)
    pred_error = np.empty((R, K, n))
    block = max(1, _BLOCK_ELEMENTS // max(1, R * n * n))
    for k0 in range(0, K, block):
        ks = slice(k0, k0 + block)
        m = models[:, ks]
        # The per-step reference's operations: A_d x̂ (einsum), + B_d u_k, + f_d, x_{k+1} − that.
        prediction = np.einsum("rkij,rkj->rki", Ad[m], x_hat[:, ks]) + Bd[m] * U[:, 1:][:, ks, None]
        prediction = prediction + fd[m]
        pred_error[:, ks] = X[:, 2:][:, ks] - prediction
    return wx_lo, wx_hi, pred_error
