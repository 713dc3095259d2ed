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


@njit(cache=True, nogil=True, error_model="numpy")
def _piece(x, reg):
    """``piece_of_regions`` for one state (5,) and one region row (9,)."""
    x1 = x[0]
    pos = (1 if x1 > reg[_T1D] else 0) + (1 if x1 > reg[_T2D] else 0)
    neg = (1 if x1 < -reg[_T1C] else 0) + (1 if x1 < -reg[_T2C] else 0)
    clutch = _CODE[3 * pos + neg] if x[2] > reg[_CLOSE] else _OPEN
    if x[4] > 0.0:
        wheel = _MOVING
    elif reg[_KS] * x[1] + reg[_CS] * (x[3] / reg[_GF] - x[4]) > reg[_ROLL]:  # the shaft torque
        wheel = _BREAKAWAY
    else:
        wheel = _STUCK
    return clutch * _N_WHEEL + wheel


@njit(cache=True, nogil=True, error_model="numpy")
def _row(A, a, x0, x1, x2, x3, x4, b, f, u):
    """Row ``a`` of ``A x + b u + f``, the dot product summed left to right."""
    return ((((A[a, 0] * x0 + A[a, 1] * x1) + A[a, 2] * x2) + A[a, 3] * x3) + A[a, 4] * x4
            + b[a] * u + f[a])  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def substeps_run(x, u, p, n_sub, Ad, Bd, fd, reg):
    """Advance one run's state ``x`` (5,) in place by ``n_sub`` whole sub-steps from piece
    ``p``, with that run's maps ``Ad, Bd, fd`` (P, 5, 5), (P, 5), (P, 5) and region row
    ``reg`` (9,). Returns the piece at the end.

    The drivetrain's five states are held as scalars across a sub-step's product (written out
    for ``_piece`` and the resets), the rows written out: the same sums in the same order."""
    x0, x1, x2, x3, x4 = x[0], x[1], x[2], x[3], x[4]
    for _ in range(n_sub):
        A, b, f = Ad[p], Bd[p], fd[p]
        y0 = _row(A, 0, x0, x1, x2, x3, x4, b, f, u)
        y1 = _row(A, 1, x0, x1, x2, x3, x4, b, f, u)
        y2 = _row(A, 2, x0, x1, x2, x3, x4, b, f, u)
        y3 = _row(A, 3, x0, x1, x2, x3, x4, b, f, u)
        y4 = _row(A, 4, x0, x1, x2, x3, x4, b, f, u)
        x[0], x[1], x[2], x[3], x[4] = y0, y1, y2, y3, y4
        old = p
        new = _piece(x, reg)
        for _chain in range(_MAX_RESET_CHAIN):
            if new == old:
                break
            # Drivetrain.reset: engaging from open zeroes x1 (29); stopping zeroes ωw.
            c_from, c_to = old // _N_WHEEL, new // _N_WHEEL
            w_from, w_to = old % _N_WHEEL, new % _N_WHEEL
            if c_from == _OPEN and c_to != _OPEN:
                x[0] = 0.0
            if w_to != _MOVING and w_from != w_to:
                x[4] = 0.0
            old = new
            new = _piece(x, reg)
        p = new
        x0, x1, x2, x3, x4 = x[0], x[1], x[2], x[3], x[4]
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
