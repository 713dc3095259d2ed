"""Affine pieces ``ẋ = A x + B u + f`` and their exact zero-order hold (docs/method.md §3).

Every plant in :mod:`ncsverify.plant` is a collection of affine pieces in continuous time; the
controller predicts with their ZOH discretizations and the simulator propagates the continuous
truth with them (sub-steps, :mod:`ncsverify.plant.propagate`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ncsverify._validation import check_array, check_positive
from ncsverify.errors import ConfigError

__all__ = ["AffinePiece", "DiscreteAffine", "augmented_matrix", "discretize_zoh"]


@dataclass(frozen=True, slots=True, kw_only=True)
class AffinePiece:
    """One affine piece of a PWA plant in continuous time, ``ẋ = A x + B u + f``.

    Parameters
    ----------
    A : (n, n) array
        State matrix (1/s).
    B : (n, m) array
        Input matrix.
    f : (n,) array
        Constant (affine) term, in state units per second.
    name : str
        Human-readable label, e.g. ``"closed+ / moving"``.
    """

    A: np.ndarray
    B: np.ndarray
    f: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        A = check_array("AffinePiece.A", self.A, shape=(None, None))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ConfigError(f"AffinePiece.A must be square, got shape {A.shape}")
        B = check_array("AffinePiece.B", self.B, shape=(n, None))
        f = check_array("AffinePiece.f", self.f, shape=(n,))
        for name, value in (("A", A), ("B", B), ("f", f)):
            value = value.copy()
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_x(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_u(self) -> int:
        return int(self.B.shape[1])

    def rhs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Batched vector field: ``x`` (R, n), ``u`` (R,) or (R, m) -> ``ẋ`` (R, n)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float).reshape(x.shape[0], -1)
        return x @ self.A.T + u @ self.B.T + self.f


@dataclass(frozen=True, slots=True, kw_only=True)
class DiscreteAffine:
    """ZOH discretization ``x⁺ = Ad x + Bd u + fd`` of an :class:`AffinePiece` over ``dt_s``.

    Shapes: ``Ad`` (n, n), ``Bd`` (n, m), ``fd`` (n,); ``dt_s`` in seconds.
    """

    Ad: np.ndarray
    Bd: np.ndarray
    fd: np.ndarray
    dt_s: float

    def __post_init__(self) -> None:
        check_positive("DiscreteAffine.dt_s", self.dt_s)
        Ad = check_array("DiscreteAffine.Ad", self.Ad, shape=(None, None))
        n = Ad.shape[0]
        Bd = check_array("DiscreteAffine.Bd", self.Bd, shape=(n, None))
        fd = check_array("DiscreteAffine.fd", self.fd, shape=(n,))
        for name, value in (("Ad", Ad), ("Bd", Bd), ("fd", fd)):
            value = value.copy()
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Batched one-step map: ``x`` (R, n), ``u`` (R,) or (R, m) -> (R, n)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float).reshape(x.shape[0], -1)
        return x @ self.Ad.T + u @ self.Bd.T + self.fd


def augmented_matrix(A: np.ndarray, B: np.ndarray, f: np.ndarray) -> np.ndarray:
    """The (n+m+1)-square matrix ``[[A, B, f], [0, 0, 0], [0, 0, 0]]`` of docs/method.md §3.

    Its exponential times ``dt`` holds ``[Ad, Bd, fd]`` in the first ``n`` rows, because the
    input and the constant 1 are states with zero derivative over the hold interval.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    f = np.asarray(f, dtype=float).reshape(A.shape[0])
    n, m = B.shape
    M = np.zeros((n + m + 1, n + m + 1))
    M[:n, :n] = A
    M[:n, n : n + m] = B
    M[:n, n + m] = f
    return M


def discretize_zoh(A: np.ndarray, B: np.ndarray, f: np.ndarray, dt_s: float) -> DiscreteAffine:
    """Exact zero-order hold of ``ẋ = A x + B u + f`` over ``dt_s`` seconds (docs/method.md §3).

    Parameters
    ----------
    A : (n, n) array
    B : (n, m) array (a 1-D array of length n is read as m = 1)
    f : (n,) array
    dt_s : float
        Hold interval in seconds, > 0.

    Returns
    -------
    DiscreteAffine
        ``Ad = e^{A dt}``, ``Bd = ∫₀^dt e^{A s} ds B``, ``fd = ∫₀^dt e^{A s} ds f``.
    """
    dt = check_positive("dt_s", dt_s)
    A = check_array("A", A, shape=(None, None))
    n = A.shape[0]
    B = check_array("B", np.asarray(B, dtype=float).reshape(n, -1), shape=(n, None))
    f = check_array("f", f, shape=(n,))
    m = B.shape[1]
    E = scipy.linalg.expm(augmented_matrix(A, B, f) * dt)
    return DiscreteAffine(Ad=E[:n, :n], Bd=E[:n, n : n + m], fd=E[:n, n + m], dt_s=dt)
