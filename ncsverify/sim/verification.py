"""What only the verifier needs, derived from a recorded loop (docs/develop.md rule 12).

The loop (:func:`ncsverify.sim.engine.simulate_loop`) records what the controller used: the
measurement ``x̂_k``, the piece of the prediction model and its open-mode reading, the controls
and the states. From that record this pass computes, per sample ``k``,

* ``wx_lo``/``wx_hi``: the box ``Wx_k`` (11), as the controller's ``feedback_set`` defines it
  (docs/method.md §5.1), from the *true* history ``x_{k−a−b} .. x_{k−1}``,
  ``u_{k−a−b−1} .. u_{k−1}`` with the controller's prediction model of step ``k`` (I4 checks the
  realised ``x^d_k`` (7) against it; docs/method.md §5);
* ``pred_error``: the realised error of the one-step prediction (12),
  ``x_{k+1} − (A_d x̂_k + B_d u_k + f_d)`` with the model and reading the controller used (I8).

The numpy pass (``_reference``) calls the same functions on the same arrays as a computation
inside the loop would; with the compiled kernels (:mod:`ncsverify._kernels`) one compiled pass
over every run and step (:func:`ncsverify.sim._loop_numba.verify`, the loop kernel's own box)
performs the same operations; both give the same values (tested).
"""

from __future__ import annotations

import numpy as np

from ncsverify import _kernels
from ncsverify.sim.controller_node import ControllerDesign
from ncsverify.sim.trace import BatchTrace
from ncsverify.sim.vector_node import VectorControllerDesign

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
    n = trace.X.shape[2]
    if isinstance(design, VectorControllerDesign):
        trace.wx_lo, trace.wx_hi, trace.pred_error = _reference_inputs(
            trace, design, *_histories(trace)
        )
        return trace
    pieces = trace.piece_hat
    # The kernel reads its tables unchecked: a piece outside the design takes the reference
    # loop, which raises.
    known = pieces.size == 0 or 0 <= pieces.min() <= pieces.max() < len(design.Ad)
    # The compiled pass computes (11)'s box; a set that widens it takes the reference pass.
    if _kernels.use_numba() and known and design.switching is None:
        loop = _kernels.load("ncsverify.sim._loop_numba")
        if loop.einsum_order_holds(n):
            # The reference's operations per run and sample, compiled with the loop's own box
            # (ncsverify.sim._loop_numba.verify, which shifts each run's history itself).
            trace.wx_lo, trace.wx_hi, trace.pred_error = _compiled(loop, trace, design)
            return trace
    trace.wx_lo, trace.wx_hi, trace.pred_error = _reference(trace, design, *_histories(trace))
    return trace


def _histories(trace: BatchTrace) -> tuple[np.ndarray, np.ndarray]:
    """The loop's histories, shifted by one: ``X`` (R, K+2, n), ``U`` (R, K+1, ...), slot 0
    index −1 (x0 and u0, which the controller knows), so the window of (11) may reach before
    the first sample as it does in the loop."""
    R, K = trace.u.shape[:2]
    X = np.empty((R, K + 2, trace.X.shape[2]))
    X[:, 0] = trace.X[:, 0]
    X[:, 1:] = trace.X
    U = np.empty((R, K + 1, *trace.u.shape[2:]))
    U[:, 0] = trace.u0
    U[:, 1:] = trace.u
    return X, U


def _compiled(
    loop, trace: BatchTrace, design: ControllerDesign
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``add_verification``'s three arrays in one compiled pass over every run and step."""
    R, K = trace.u.shape
    n = trace.X.shape[2]
    wx_lo, wx_hi, pred_error = (np.empty((R, K, n)) for _ in range(3))
    A, B, f, gains = design.prediction_tables()
    c = np.ascontiguousarray
    loop.verify(
        np.asarray(trace.X, dtype=float), c(trace.u, dtype=float), c(trace.u0, dtype=float),
        c(trace.x_hat, dtype=float), c(trace.piece_hat, dtype=np.int64),
        c(trace.frozen, dtype=bool), len(design.Ad), c(A), c(B), c(f),
        c(gains.i_minus_power), c(gains.g), c(gains.f_cum), c(gains.rad_cum),
        design.a_max, design.b_max, float(design.wu), wx_lo, wx_hi, pred_error,
    )  # fmt: skip
    return wx_lo, wx_hi, pred_error


def _reference(
    trace: BatchTrace, design: ControllerDesign, X: np.ndarray, U: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``add_verification``'s three arrays, step by step with the loop's own calls."""
    R, K = trace.u.shape
    n = X.shape[2]
    reach = design.a_max + design.b_max
    wx_lo, wx_hi, pred_error = (np.empty((R, K, n)) for _ in range(3))
    for k in range(K):
        frozen = trace.frozen[:, k]
        Ad, Bd, fd, gains = design.prediction_model(trace.piece_hat[:, k], frozen)
        lo = max(0, k - reach)  # history slots lo..k hold indices lo−1..k−1
        wx_lo[:, k], wx_hi[:, k] = design.feedback_box(
            trace.piece_hat[:, k], frozen, Ad, Bd, fd, gains, X[:, lo : k + 1],
            U[:, lo : k + 1], k - lo + 1,
        )  # fmt: skip
        x_hat = design.prediction_state(trace.x_hat[:, k], frozen)
        prediction = np.einsum("rij,rj->ri", Ad, x_hat) + Bd * U[:, k + 1, None] + fd
        pred_error[:, k] = X[:, k + 2] - prediction
    return wx_lo, wx_hi, pred_error


def _reference_inputs(
    trace: BatchTrace, design: VectorControllerDesign, X: np.ndarray, U: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``add_verification``'s three arrays for m > 1 inputs (docs/method.md §6.1.2): the box
    (11) by :meth:`~ncsverify.sim.vector_node.VectorControllerDesign.feedback_box_runs` from
    the true history, the prediction with ``B_d u_k`` (R, n, m) @ (R, m)."""
    R, K = trace.u.shape[:2]
    n = X.shape[2]
    reach = design.a_max + design.b_max
    wx_lo, wx_hi, pred_error = (np.empty((R, K, n)) for _ in range(3))
    for k in range(K):
        piece = trace.piece_hat[:, k]
        Ad, Bd, fd = design.Ad[piece], design.Bd[piece], design.fd[piece]
        lo = max(0, k - reach)  # history slots lo..k hold indices lo−1..k−1
        wx_lo[:, k], wx_hi[:, k] = design.feedback_box_runs(
            Ad, Bd, fd, X[:, lo : k + 1], U[:, lo : k + 1], k - lo + 1
        )
        prediction = (np.einsum("rij,rj->ri", Ad, trace.x_hat[:, k])
                      + np.einsum("rij,rj->ri", Bd, U[:, k + 1]) + fd)  # fmt: skip
        pred_error[:, k] = X[:, k + 2] - prediction
    return wx_lo, wx_hi, pred_error
