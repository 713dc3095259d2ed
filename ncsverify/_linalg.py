"""Batch-size-independent linear algebra for per-run rows.

``X @ M.T`` on a 2-D ``X`` of R rows goes to BLAS, whose blocking (and so the order of its
floating-point sums) depends on R: the same run could then give different last bits in a batch of
100 and alone, breaking bit-identical replay. ``einsum`` without ``optimize`` sums each output in
a fixed order, whatever R.
"""

import numpy as np


def rows_times(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``x @ m.T`` row by row: (R, n), (q, n) -> (R, q), identical bits for any R."""
    return np.einsum("rn,qn->rq", x, m)


def rows_dot_in_order(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``x @ m.T`` as ``Σ_j x[:, j] m[:, j]`` summed left to right, one multiply and one add per
    term: (R, n), (q, n) -> (R, q). Slower than :func:`rows_times` but with a summation order
    a compiled scalar loop reproduces bit for bit (the exact Problem 2 solver's numba path)."""
    out = x[:, :1] * m[:, 0]
    for j in range(1, x.shape[1]):
        out = out + x[:, j : j + 1] * m[:, j]
    return out


def matvec_in_order(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``a[k] @ x[k]`` for a stack, summed as ``Σ_j a[:, :, j] x[:, j]`` left to right:
    (K, m, n), (K, n) -> (K, m). The order a compiled per-run loop reproduces bit for bit (the
    drivetrain's sub-stepping), whatever K."""
    out = a[:, :, 0] * x[:, None, 0]
    for j in range(1, a.shape[2]):
        out = out + a[:, :, j] * x[:, None, j]
    return out
