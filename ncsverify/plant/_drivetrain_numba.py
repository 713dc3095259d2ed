"""Compiled sub-stepping of the drivetrain (numba): the plain mode of :class:`Propagator`.

Per run, for its own number of whole sub-steps: the exact ZOH map of its current piece (one
5x5 matrix-vector product), the piece of the new state from the region boundaries (28) and the
wheel split, and the reset maps (29) until the piece is stable: the same operations as
``Propagator._substep`` (``locate_events=False``) with ``Drivetrain.piece_of`` / ``reset``, in
the same order, including the dot product summed left to right as
:func:`ncsverify._linalg.matvec_in_order` sums it, so the states are the reference's bits
(tested). Each run is computed alone: bits independent of the batch.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ncsverify.plant.drivetrain import (
    _BREAKAWAY,
    _CLUTCH_OF_CODE,
    _MOVING,
    _N_WHEEL,
    _OPEN,
    _STUCK,
    REGION_PARAMETERS,
)

# Column of each region parameter in the (·, 9) region table.
_T1D, _T2D, _T1C, _T2C, _CLOSE, _ROLL, _KS, _CS, _GF = (
    REGION_PARAMETERS.index(name)
    for name in (
        "theta1_drive_rad", "theta2_drive_rad", "theta1_coast_rad", "theta2_coast_rad",
        "closing_speed_rad_s", "rolling_torque_nm", "k_s", "c_s", "g_f",
    )
)  # fmt: skip
_MAX_RESET_CHAIN = 4  # as Propagator
_CODE = _CLUTCH_OF_CODE.astype(np.int64)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _piece_of_state(x1, x2, x3, x4, x5, reg):
    """``piece_of_regions`` for one state ``(x1, .., x5)`` and one region row (9,)."""
    pos = (1 if x1 > reg[_T1D] else 0) + (1 if x1 > reg[_T2D] else 0)
    neg = (1 if x1 < -reg[_T1C] else 0) + (1 if x1 < -reg[_T2C] else 0)
    clutch = _CODE[3 * pos + neg] if x3 > reg[_CLOSE] else _OPEN
    torque = reg[_KS] * x2 + reg[_CS] * (x4 / reg[_GF] - x5)
    if x5 > 0.0:
        wheel = _MOVING
    elif torque > reg[_ROLL]:
        wheel = _BREAKAWAY
    else:
        wheel = _STUCK
    return clutch * _N_WHEEL + wheel


@njit(cache=True, nogil=True, error_model="numpy")
def _piece(x, reg):
    """``piece_of_regions`` for one state (5,) and one region row (9,)."""
    return _piece_of_state(x[0], x[1], x[2], x[3], x[4], reg)


@njit(cache=True, nogil=True, error_model="numpy")
def substeps_run(x, u, p, n_sub, Ad, Bd, fd, reg):
    """Advance one run's state ``x`` (5,) in place by ``n_sub`` whole sub-steps from piece
    ``p``, with that run's maps ``Ad, Bd, fd`` (P, 5, 5), (P, 5), (P, 5) and region row
    ``reg`` (9,). Returns the piece at the end.

    The five states are scalars rather than an array, so they stay in registers from one
    sub-step to the next (each sub-step depends on the last); each row's product is the same
    left-to-right sum, ``((A_a0 x1 + A_a1 x2) + ..) + A_a4 x5``, then ``+ B_a u``, then
    ``+ f_a``."""
    x1, x2, x3, x4, x5 = x[0], x[1], x[2], x[3], x[4]
    for _ in range(n_sub):
        A, B, f = Ad[p], Bd[p], fd[p]
        y1 = ((((A[0, 0] * x1 + A[0, 1] * x2) + A[0, 2] * x3) + A[0, 3] * x4) + A[0, 4] * x5
              + B[0] * u) + f[0]
        y2 = ((((A[1, 0] * x1 + A[1, 1] * x2) + A[1, 2] * x3) + A[1, 3] * x4) + A[1, 4] * x5
              + B[1] * u) + f[1]
        y3 = ((((A[2, 0] * x1 + A[2, 1] * x2) + A[2, 2] * x3) + A[2, 3] * x4) + A[2, 4] * x5
              + B[2] * u) + f[2]
        y4 = ((((A[3, 0] * x1 + A[3, 1] * x2) + A[3, 2] * x3) + A[3, 3] * x4) + A[3, 4] * x5
              + B[3] * u) + f[3]
        y5 = ((((A[4, 0] * x1 + A[4, 1] * x2) + A[4, 2] * x3) + A[4, 3] * x4) + A[4, 4] * x5
              + B[4] * u) + f[4]
        x1, x2, x3, x4, x5 = y1, y2, y3, y4, y5
        old = p
        new = _piece_of_state(x1, x2, x3, x4, x5, reg)
        for _chain in range(_MAX_RESET_CHAIN):
            if new == old:
                break
            # Drivetrain.reset: engaging from open zeroes x1 (29); stopping zeroes ωw.
            c_from, c_to = old // _N_WHEEL, new // _N_WHEEL
            w_from, w_to = old % _N_WHEEL, new % _N_WHEEL
            if c_from == _OPEN and c_to != _OPEN:
                x1 = 0.0
            if w_to != _MOVING and w_from != w_to:
                x5 = 0.0
            old = new
            new = _piece_of_state(x1, x2, x3, x4, x5, reg)
        p = new
    x[0], x[1], x[2], x[3], x[4] = x1, x2, x3, x4, x5
    return p


@njit(cache=True, nogil=True, error_model="numpy")
def substeps(x, u, piece, n_sub, Ad, Bd, fd, table_row, regions, region_row):
    """Advance every run ``n_sub[i]`` whole sub-steps in place.

    Parameters
    ----------
    x : (R, 5) float, updated in place; u : (R,); piece : (R,) int64, updated in place
    n_sub : (R,) int
    Ad, Bd, fd : (T, P, 5, 5), (T, P, 5), (T, P, 5)
        Sub-step maps of every piece; run ``i`` uses table ``table_row[i]``.
    regions : (T2, 9)
        Region parameters; run ``i`` uses row ``region_row[i]``.
    """
    for i in range(x.shape[0]):
        t = table_row[i]
        piece[i] = substeps_run(
            x[i], u[i], piece[i], n_sub[i], Ad[t], Bd[t], fd[t], regions[region_row[i]]
        )
