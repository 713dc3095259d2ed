"""Problem 2 of the paper (24)–(25), one sampling instant, batched over runs (docs/method.md §6).

With ``z(u) = A_d x + B_d u + f_d − x_ss`` and ``V_now = ||P (x − x_ss)||_∞``::

    min ε1 + ε2 + ε3 + ε4   over u, λ^1..λ^E ≥ 0, λ ≥ 0
    (25a) ±[Px z(u)]_j + ||Qx (x − x_ss)||_∞ ≤ ε1
    (25b) ±R (u − u_ss) ≤ ε2
    (25c) ±Λ λ^e ≤ ε3            (Λ = c·I, a positive scalar times identity)
    (25d) Λ̄ λ ≤ ε4
    (22)  ±[P z(u)]_j − V_now + α3 ≤ λ
    (23)  ±[P (z(u) + w_e)]_j − V_now + α3 ≤ λ^e,  e = 1..E
    (20)  u_min ≤ u ≤ u_max, |u − u_{k−1}| ≤ uΔ, x_min ≤ A_d x + B_d u + f_d ≤ x_max
    (18)  λ ≤ ramp_k = ρ^{1/M} (λ*_{k−1} + ρ^{(k−1)/M} Δ)

**One λ_W instead of λ^1..λ^E (decision).** With ``Λ = c·I`` the cost (25c) is ``c·max_e λ^e``,
and ``max_e λ^e`` at the optimum equals
``λ_W = max(0, max_j max(±[P z(u)]_j + h_W(±P_j)) − V_now + α3)`` where ``h_W`` is the support
function of ``W``, because ``max_e ±[P w_e]_j = h_W(±P_j)`` for ``W = conv{w_e}``. So the problem
with one variable λ_W and the support function has the same optimal ``u`` and cost. The solvers here
use the support form; the cvxpy reference can also build the literal vertex form, and the tests
prove the two agree (and agree with HiGHS on the vertex form written out by hand).

With scalar ``u`` every term is a convex piecewise-linear function of ``u`` once the λ's are
minimised out (λ = max(0, ·)), and the constraints (20), (22)+(18) carve an interval of ``u``:
the ``"exact"`` solver minimises that sum over that interval; ``"cvxpy"`` solves the LP.

**Fallback (decision, docs/method.md §6.4).** Infeasible or non-optimal steps never raise. In order:
(1) the same problem without the ramp (18) (``Fallback.NO_RAMP``); (2) if that fails too, the
input closest to ``u_ss`` within the box (3) and the rate bound (5), the box winning when the two
conflict (``Fallback.HOLD_SS``). The record keeps the status of the original problem.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from ncsverify import _kernels
from ncsverify._linalg import rows_dot_in_order, rows_times
from ncsverify._validation import check_choice, check_int, check_nonnegative
from ncsverify.control.base import StepInput
from ncsverify.errors import ConfigError
from ncsverify.registry import Entry, Registry

__all__ = [
    "SOLVERS",
    "CvxpySolver",
    "ExactSolver",
    "Fallback",
    "Problem2Data",
    "Problem2Solution",
    "Problem2Solver",
    "Problem2Weights",
    "Status",
    "build_problem2",
    "evaluate",
    "feasible_interval",
    "get_solver",
    "hold_input",
    "minimize_pwl_sum",
    "pwl_terms",
    "ramp_bound",
]

_EPS = np.finfo(float).eps


class Status(IntEnum):
    """Solver status of Problem 2 (docs/develop.md rule 4: "inaccurate" is never success)."""

    OPTIMAL = 0
    INACCURATE = 1
    INFEASIBLE = 2
    UNBOUNDED = 3
    SOLVER_ERROR = 4


class Fallback(IntEnum):
    """What was applied when Problem 2 was not solved to optimality (docs/method.md §6.4)."""

    NONE = 0
    NO_RAMP = 1
    HOLD_SS = 2


def ramp_bound(
    lam_prev: npt.ArrayLike, k: npt.ArrayLike, *, rho: float, m: int, delta: float
) -> np.ndarray:
    """Upper bound of (18) on λ_k: ``ρ^{1/M} (λ*_{k−1} + ρ^{(k−1)/M} Δ)``.

    Parameters
    ----------
    lam_prev : float or array (R,)
        ``λ*_{k−1}``, the previous optimal relaxation (0 right after a re-initialisation).
    k : int or int array (R,)
        Steps since the last re-initialisation, ``k ≥ 1``.
    rho, m, delta
        ``ρ ∈ [0, 1)``, ``M ≥ 1``, ``Δ ≥ 0`` of Lemma 1.
    """
    k = np.asarray(k)
    if np.any(k < 1):
        raise ConfigError(f"k must be >= 1 (steps since re-initialisation), got {k!r}")
    root = rho ** (1.0 / m)
    return root * (np.asarray(lam_prev, dtype=float) + root ** (k - 1.0) * delta)


# Column order of Problem2Data.per_run and Problem2Data.vectors (the compiled solver's too).
PER_RUN = ("qx_norm", "v_now", "alpha3", "u_ss", "u_min", "u_max", "du_max", "u_prev", "ramp")
VECTORS = ("z0", "b", "x_pred0", "x_min", "x_max")


def _column(table: str, index: int, doc: str) -> property:
    return property(lambda self: getattr(self, table)[:, index], doc=doc)


@dataclass(frozen=True, slots=True, kw_only=True)
class Problem2Data:
    """One step's Problem 2 for ``R`` runs, frozen. Build it with :func:`build_problem2`.

    The per-run numbers are stored packed, two tables and the support of ``W``, so the compiled
    solver takes a handful of arrays (at R = 1 each argument costs about as much as the
    arithmetic); the named views below are how everything else reads them.

    Attributes
    ----------
    P : ndarray (p, n)
        CLF matrix of ``V(x) = ||P x||_∞`` (21).
    px : ndarray (nx, n)
        Cost weight ``Px`` of (25a).
    vectors : ndarray (R, 5, n)
        Rows :data:`VECTORS`, read as the views ``z0`` (``A_d x̂ + f_d − x_ss``, the predicted
        deviation at ``u = 0``), ``b`` (``B_d``), ``x_pred0`` (``A_d x̂ + f_d``, for the state
        constraints (20)), ``x_min``, ``x_max`` (state bounds of (20), ``±inf`` where unbounded).
    per_run : ndarray (R, 9)
        Columns :data:`PER_RUN`, read as the views ``qx_norm`` (``||Qx (x̂ − x_ss)||_∞``),
        ``v_now`` (``||P (x̂ − x_ss)||_∞``), ``alpha3``, ``u_ss``, ``u_min``, ``u_max``
        (box (3)), ``du_max`` (rate bound per sample (5)), ``u_prev`` (previous computed control
        ``u_{k−1}``) and ``ramp`` (bound (18) on λ; ``+inf`` disables it).
    w_support : ndarray (R, 2p)
        Support of ``W`` in ``+P_j`` then ``−P_j`` (23), read as ``h_plus`` and ``h_minus``.
    w_vertices : ndarray (R, E, n) or None
        Vertices of ``W`` when known (only the cvxpy vertex form and tests use them).
    r_weight, lam_weight, lam_bar_weight : float
        ``R``, ``Λ`` (scalar of ``Λ = c·I``) and ``Λ̄``.
    """

    P: np.ndarray
    px: np.ndarray
    vectors: np.ndarray
    per_run: np.ndarray
    w_support: np.ndarray
    w_vertices: np.ndarray | None = None
    r_weight: float
    lam_weight: float
    lam_bar_weight: float

    z0 = _column("vectors", 0, "(R, n) ``A_d x̂ + f_d − x_ss``")
    b = _column("vectors", 1, "(R, n) ``B_d``")
    x_pred0 = _column("vectors", 2, "(R, n) ``A_d x̂ + f_d``")
    x_min = _column("vectors", 3, "(R, n) lower state bounds of (20)")
    x_max = _column("vectors", 4, "(R, n) upper state bounds of (20)")
    qx_norm = _column("per_run", 0, "(R,) ``||Qx (x̂ − x_ss)||_∞``")
    v_now = _column("per_run", 1, "(R,) ``||P (x̂ − x_ss)||_∞``")
    alpha3 = _column("per_run", 2, "(R,) ``α3``")
    u_ss = _column("per_run", 3, "(R,) steady-state input")
    u_min = _column("per_run", 4, "(R,) lower input bound (3)")
    u_max = _column("per_run", 5, "(R,) upper input bound (3)")
    du_max = _column("per_run", 6, "(R,) rate bound per sample (5)")
    u_prev = _column("per_run", 7, "(R,) previous computed control")
    ramp = _column("per_run", 8, "(R,) bound (18) on λ")

    @property
    def h_plus(self) -> np.ndarray:
        """(R, p) ``h_W(P_j)``."""
        return self.w_support[:, : self.P.shape[0]]

    @property
    def h_minus(self) -> np.ndarray:
        """(R, p) ``h_W(−P_j)``."""
        return self.w_support[:, self.P.shape[0] :]

    def __post_init__(self) -> None:
        r = self.per_run.shape[0] if self.per_run.ndim == 2 else -1
        p, n = self.P.shape if self.P.ndim == 2 else (-1, -1)
        shapes = {
            "vectors": (r, len(VECTORS), n),
            "per_run": (r, len(PER_RUN)),
            "w_support": (r, 2 * p),
        }
        for name, want in shapes.items():
            arr = getattr(self, name)
            if arr.shape != want or arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise ConfigError(
                    f"Problem2Data.{name} must be a C-contiguous float64 array of shape {want}, "
                    f"got {arr.dtype} {arr.shape}"
                )
        if self.px.ndim != 2 or self.px.shape[1] != n:
            raise ConfigError(f"Problem2Data.px must have shape (nx, {n}), got {self.px.shape}")
        if self.w_vertices is not None and (
            self.w_vertices.ndim != 3 or self.w_vertices.shape[::2] != (r, n)
        ):
            raise ConfigError(
                f"Problem2Data.w_vertices must have shape ({r}, E, {n}), "
                f"got {self.w_vertices.shape}"
            )
        for name in ("r_weight", "lam_weight", "lam_bar_weight"):
            check_nonnegative(f"Problem2Data.{name}", getattr(self, name))
        if not (np.all(np.isfinite(self.u_min)) and np.all(np.isfinite(self.u_max))):
            raise ConfigError("Problem2Data.u_min and u_max must be finite (the box (3) bounds u)")
        if np.any(self.du_max < 0):
            raise ConfigError(f"Problem2Data.du_max must be >= 0, got {self.du_max!r}")

    @property
    def n_runs(self) -> int:
        return self.per_run.shape[0]


def _fill(dst: np.ndarray, name: str, value) -> None:
    """``dst[...] = value`` broadcast, with the field named when it does not fit."""
    try:
        dst[...] = value
    except (ValueError, TypeError) as exc:
        raise ConfigError(
            f"{name} must be numbers broadcasting to {dst.shape}, got shape {np.shape(value)}"
        ) from exc


def _runs(name: str, value: npt.ArrayLike, r: int, shape: tuple[int, ...] = ()) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape == (r, *shape):
        return arr
    try:
        return np.broadcast_to(arr, (r, *shape)).copy()
    except ValueError as exc:
        raise ConfigError(f"{name} must broadcast to {(r, *shape)}, got {arr.shape}") from exc


@dataclass(frozen=True, slots=True, kw_only=True)
class Problem2Weights:
    """The design-time data of Problem 2: the CLF matrix and the cost weights of (24)–(25).

    Attributes
    ----------
    P : (p, n)
        CLF matrix of ``V(x) = ||P x||_∞`` (21).
    px, qx : (nx, n), (nq, n)
        Cost weights ``Px``, ``Qx`` of (25a).
    r_weight, lam_weight, lam_bar_weight : float
        ``R`` of (25b), ``Λ`` (the scalar of ``Λ = c·I``) of (25c), ``Λ̄`` of (25d).
    """

    P: np.ndarray
    px: np.ndarray
    qx: np.ndarray
    r_weight: float
    lam_weight: float
    lam_bar_weight: float

    def __post_init__(self) -> None:
        P = np.asarray(self.P, dtype=float)
        if P.ndim != 2:
            raise ConfigError(f"Problem2Weights.P must be a (p, n) matrix, got shape {P.shape}")
        for name in ("px", "qx"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.ndim != 2 or value.shape[1] != P.shape[1]:
                raise ConfigError(
                    f"Problem2Weights.{name} must have shape (·, {P.shape[1]}), got {value.shape}"
                )
            object.__setattr__(self, name, value)
        object.__setattr__(self, "P", P)
        for name in ("r_weight", "lam_weight", "lam_bar_weight"):
            object.__setattr__(
                self, name, check_nonnegative(f"Problem2Weights.{name}", getattr(self, name))
            )


def build_problem2(
    weights: Problem2Weights,
    inputs: StepInput,
    *,
    u_prev: np.ndarray | float,
    alpha3: np.ndarray | float,
    ramp: np.ndarray | float = np.inf,
    v_now: np.ndarray | None = None,
) -> Problem2Data:
    """Freeze one step's Problem 2 for ``R`` runs.

    Parameters
    ----------
    weights : Problem2Weights
        The design-time data: ``P`` and the cost weights.
    inputs : StepInput
        What the controller knows at this step; read: ``x_hat`` (R, n) (the caller applies the
        open-mode reset of docs/method.md §6.5), the prediction model ``Ad`` (R, n, n) or
        (n, n), ``Bd``, ``fd`` (R, n) or (n,), the steady state ``x_ss`` (R, n), ``u_ss`` (R,)
        (docs/method.md §6.3), the box (3) ``u_min``, ``u_max`` and the rate per sample (5)
        ``du_max`` (floats or (R,)), the state bounds (20) ``x_min``, ``x_max`` ((n,) or
        (R, n), ``±inf`` allowed) and ``W``: ``w_support`` (R, 2p), ``[h_W(P_j)]_j`` then
        ``[h_W(−P_j)]_j`` (:func:`ncsverify.disturbance.w_support_pm`), or ``w_vertices``
        (R, E, n), used for the support when it is not given; neither: ``W = {0}``.
    u_prev : float or array (R,)
        Previous computed control ``u_{k−1}``.
    alpha3 : float or array (R,)
        ``α3`` of (22)–(23), e.g. ``q·||P (x̂ − x_ss)||_∞``.
    ramp : float or array (R,)
        Bound (18) on λ (``inf``: none).
    v_now : array (R,) or None
        ``||P (x̂ − x_ss)||_∞`` when the caller has it already (α3 is usually made of it);
        computed here otherwise.
    """
    x_hat = np.atleast_2d(np.asarray(inputs.x_hat, dtype=float))
    r, n = x_hat.shape
    P = weights.P
    p = P.shape[0]
    vectors = np.empty((r, len(VECTORS), n))
    z0, bd, x_pred0 = vectors[:, 0], vectors[:, 1], vectors[:, 2]
    _fill(bd, "Bd", inputs.Bd)
    _fill(x_pred0, "fd", inputs.fd)
    x_pred0 += np.einsum("rij,rj->ri", _runs("Ad", inputs.Ad, r, (n, n)), x_hat)
    x_ss = _runs("x_ss", inputs.x_ss, r, (n,))
    np.subtract(x_pred0, x_ss, out=z0)
    _fill(vectors[:, 3], "x_min", inputs.x_min)
    _fill(vectors[:, 4], "x_max", inputs.x_max)
    dev = x_hat - x_ss
    per_run = np.empty((r, len(PER_RUN)))
    per_run[:, 0] = np.abs(rows_times(dev, weights.qx)).max(axis=1)
    if v_now is None:
        v_now = np.abs(rows_times(dev, P)).max(axis=1)
    _fill(per_run[:, 1], "v_now", v_now)
    given = dict(alpha3=alpha3, u_ss=inputs.u_ss, u_min=inputs.u_min, u_max=inputs.u_max,
                 du_max=inputs.du_max, u_prev=u_prev, ramp=ramp)  # fmt: skip
    for i, name in enumerate(PER_RUN[2:], start=2):
        _fill(per_run[:, i], name, given[name])
    w_support, w_vertices = inputs.w_support, inputs.w_vertices
    if w_support is None and w_vertices is not None:
        w_vertices = _runs("w_vertices", w_vertices, r, np.shape(w_vertices)[-2:])
        proj = np.einsum("pn,ren->rpe", P, w_vertices)
        w_support = np.concatenate([proj.max(axis=2), (-proj).max(axis=2)], axis=1)
    support = np.zeros((r, 2 * p))
    if w_support is not None:
        _fill(support, "w_support", w_support)
    return Problem2Data(
        P=P,
        px=weights.px,
        vectors=vectors,
        per_run=per_run,
        w_support=support,
        w_vertices=None if w_vertices is None else np.array(w_vertices, dtype=float),
        r_weight=weights.r_weight,
        lam_weight=weights.lam_weight,
        lam_bar_weight=weights.lam_bar_weight,
    )


# --- the piecewise-linear view ------------------------------------------------------------------


def pwl_terms(data: Problem2Data) -> tuple[np.ndarray, np.ndarray]:
    """The four cost terms as maxima of lines in ``u``: ``ε_t(u) = max_l (S[t,l] u + C[t,l])``.

    ε1 from (25a), ε2 from (25b), ε3 = Λ·λ_W(u) from (23)+(25c), ε4 = Λ̄·λ(u) from (22)+(25d),
    with λ_W(u) = max(0, …) and λ(u) = max(0, …) the smallest feasible relaxations. Shorter terms
    are padded by repeating their first line (a duplicate changes neither max nor slope). Written
    with few numpy calls because it runs every step (per-call overhead dominates at R = 1).

    Returns
    -------
    S, C : ndarray (R, 4, L)
        Slopes (cost units per input unit) and intercepts (cost units).
    """
    p, nx = data.P.shape[0], data.px.shape[0]
    pz, pb, pxz, pxb = _lines(data)
    r = pz.shape[0]
    w = max(2 * nx, 2 * p + 1)
    S = np.empty((r, 4, w))
    C = np.empty((r, 4, w))
    q = data.qx_norm[:, None]
    S[:, 0, :nx], S[:, 0, nx : 2 * nx] = pxb, -pxb  # (25a)
    C[:, 0, :nx], C[:, 0, nx : 2 * nx] = pxz + q, q - pxz
    S[:, 0, 2 * nx :], C[:, 0, 2 * nx :] = S[:, 0, :1], C[:, 0, :1]
    rw = data.r_weight  # (25b)
    S[:, 1, 0], S[:, 1, 1:] = rw, -rw
    C[:, 1, 0], C[:, 1, 1:] = -rw * data.u_ss, rw * data.u_ss[:, None]
    c0 = (data.alpha3 - data.v_now)[:, None]  # (22): 0 line, ±P z(u) − V + α3
    S[:, 3, 0], C[:, 3, 0] = 0.0, 0.0
    S[:, 3, 1 : p + 1], S[:, 3, p + 1 : 2 * p + 1] = pb, -pb
    C[:, 3, 1 : p + 1], C[:, 3, p + 1 : 2 * p + 1] = pz + c0, c0 - pz
    S[:, 3, 2 * p + 1 :], C[:, 3, 2 * p + 1 :] = 0.0, 0.0
    S[:, 2] = S[:, 3]  # (23), support form: same slopes, intercepts + h_W(±P_j)
    C[:, 2, 0] = 0.0
    C[:, 2, 1 : p + 1] = C[:, 3, 1 : p + 1] + data.h_plus
    C[:, 2, p + 1 : 2 * p + 1] = C[:, 3, p + 1 : 2 * p + 1] + data.h_minus
    C[:, 2, 2 * p + 1 :] = 0.0
    S[:, 2:] *= np.array([data.lam_weight, data.lam_bar_weight])[:, None]
    C[:, 2:] *= np.array([data.lam_weight, data.lam_bar_weight])[:, None]
    return S, C


def _intervals(data: Problem2Data) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Box ∩ rate ∩ state interval, and its intersection with the ramp rows, in one pass.

    The ramp rows are term 4 of :func:`pwl_terms` before its weight ``Λ̄`` scales them, so they
    are formed from ``P z``, ``P B`` here. Each bound ``(s − c)/d`` carries two roundings, so
    ends that cross by no more than that (:func:`_touching`) are one feasible point."""
    p = data.P.shape[0]
    n = data.z0.shape[1]
    pz, pb, _, _ = _lines(data)
    slack = (data.ramp + data.v_now - data.alpha3)[:, None]
    c = np.concatenate((data.x_pred0, -data.x_pred0, pz, -pz), axis=1)
    d = np.concatenate((data.b, -data.b, pb, -pb), axis=1)
    s = np.concatenate((data.x_max, -data.x_min, np.broadcast_to(slack, (len(slack), 2 * p))), 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (s - c) / d
    upper = np.where(d > 0, t, np.inf)
    lower = np.where(d < 0, t, -np.inf)
    bad = (d == 0) & (c > s)
    # NaN only from ±inf bounds (inf − inf): no constraint.
    upper[np.isnan(upper)] = np.inf
    lower[np.isnan(lower)] = -np.inf
    lo_br = np.maximum(data.u_min, data.u_prev - data.du_max)
    hi_br = np.minimum(data.u_max, data.u_prev + data.du_max)
    lo = np.maximum(lo_br, lower[:, : 2 * n].max(1))
    hi = np.minimum(hi_br, upper[:, : 2 * n].min(1))
    hi = np.where(bad[:, : 2 * n].any(axis=1), -np.inf, hi)
    lo_r = np.maximum(lo, lower[:, 2 * n :].max(1))
    hi_r = np.minimum(hi, upper[:, 2 * n :].min(1))
    hi_r = np.where(bad[:, 2 * n :].any(axis=1) | (data.ramp < 0), -np.inf, hi_r)
    lo, hi = _touching(lo, hi, lo_br, hi_br)
    lo_r, hi_r = _touching(lo_r, hi_r, lo_br, hi_br)
    return lo, hi, lo_r, hi_r


def _touching(
    lo: np.ndarray, hi: np.ndarray, lo_br: np.ndarray, hi_br: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``[lo, hi]`` with ends that cross by at most their rounding made one point.

    A bound ``(s − c)/d`` of exact data is rounded twice (the subtraction, the division), so it
    is within ``eps·|t|`` of the exact bound; two bounds that meet in exact arithmetic (a single
    feasible ``u``) can thus come out up to ``eps·(|lo| + |hi|)`` apart in the wrong order. Gaps
    up to twice that are one point, taken inside box ∩ rate (``lo_br``, ``hi_br``: exact up to
    one rounding of ``u_prev ± uΔ``, and the box (3) must hold exactly), so the step is solved
    instead of reported infeasible."""
    gap = lo - hi
    touch = (gap > 0) & (gap <= 2.0 * _EPS * (np.abs(lo) + np.abs(hi)))
    if not touch.any():
        return lo, hi
    point = np.minimum(np.maximum(lo, lo_br), hi_br)
    return np.where(touch, point, lo), np.where(touch, point, hi)


def feasible_interval(
    data: Problem2Data, *, with_ramp: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Feasible ``u`` of (20), and of (22)+(18) when ``with_ramp``: an interval ``[lo, hi]``.

    (22)+(18) with the minimal ``λ = max(0, g(u))``: feasible iff ``ramp ≥ 0`` and
    ``|[P z(u)]_j| ≤ ramp + V_now − α3`` for every ``j``.

    Returns
    -------
    lo, hi : ndarray (R,)
        Empty (infeasible) where ``lo > hi``.
    """
    lo, hi, lo_r, hi_r = _intervals(data)
    return (lo_r, hi_r) if with_ramp else (lo, hi)


def evaluate(data: Problem2Data, u: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cost (24) and minimal relaxations at given inputs, ignoring the ramp (18).

    Returns
    -------
    cost, lam, lam_w : ndarray (R,)
        ``Σ ε``, ``λ(u) = max(0, max_j |[P z(u)]_j| − V_now + α3)`` and the support-form λ_W(u).
    """
    u = np.asarray(u, dtype=float)
    S, C = pwl_terms(data)
    terms = (S * u[:, None, None] + C).max(axis=2)
    lam = terms[:, 3] / data.lam_bar_weight if data.lam_bar_weight > 0 else _lam(data, u)
    lam_w = terms[:, 2] / data.lam_weight if data.lam_weight > 0 else _lam_w(data, u)
    return _sum_terms(terms), lam, lam_w


def _lines(data: Problem2Data) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``P z0``, ``P B_d``, ``Px z0``, ``Px B_d``, each (R, ·), summed in the order the compiled
    path reproduces (:func:`~ncsverify._linalg.rows_dot_in_order`)."""
    r, p = data.n_runs, data.P.shape[0]
    prod = rows_dot_in_order(np.concatenate((data.z0, data.b)), np.concatenate((data.P, data.px)))
    return prod[:r, :p], prod[r:, :p], prod[:r, p:], prod[r:, p:]


def _pz(data: Problem2Data, u: np.ndarray) -> np.ndarray:
    """``P z(u) = P (z0 + B_d u)`` as the lines of :func:`pwl_terms` evaluate it."""
    pz, pb, _, _ = _lines(data)
    return pz + pb * u[:, None]


def _lam(data: Problem2Data, u: np.ndarray) -> np.ndarray:
    pz = _pz(data, u)
    return np.maximum(0.0, np.abs(pz).max(axis=1) - data.v_now + data.alpha3)


def _lam_w(data: Problem2Data, u: np.ndarray) -> np.ndarray:
    pz = _pz(data, u)
    g = np.maximum((pz + data.h_plus).max(axis=1), (-pz + data.h_minus).max(axis=1))
    return np.maximum(0.0, g - data.v_now + data.alpha3)


def hold_input(data: Problem2Data) -> np.ndarray:
    """Fallback input (2): closest to ``u_ss`` in box ∩ rate; the box wins if they conflict."""
    return np.clip(
        np.clip(data.u_ss, data.u_prev - data.du_max, data.u_prev + data.du_max),
        data.u_min,
        data.u_max,
    )


# --- exact minimisation of a sum of convex PWL functions of a scalar ------------------------------


def _flat(
    S: np.ndarray, C: np.ndarray, starts: npt.ArrayLike | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    S = np.asarray(S, dtype=float)
    C = np.asarray(C, dtype=float)
    if S.ndim == 3:
        r, t, ln = S.shape
        return S.reshape(r, t * ln), C.reshape(r, t * ln), np.arange(t) * ln
    if starts is None:
        raise ConfigError("minimize_pwl_sum: flat (R, L) lines need the term offsets 'starts'")
    return S, C, np.asarray(starts)


def _sum_terms(x: np.ndarray) -> np.ndarray:
    """Sum over the last axis, left to right (``((x0 + x1) + x2) + …``): the order the compiled
    solver's scalar loop uses, fixed here instead of left to numpy's reduction internals."""
    out = x[..., 0]
    for t in range(1, x.shape[-1]):
        out = out + x[..., t]
    return out


def minimize_pwl_sum(
    S: np.ndarray,
    C: np.ndarray,
    lo: npt.ArrayLike,
    hi: npt.ArrayLike,
    *,
    starts: npt.ArrayLike | None = None,
    grid: int = 4,
    max_rounds: int = 200,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact minimiser of ``f(u) = Σ_t max_{l ∈ term t} (S[:, l] u + C[:, l])`` on ``[lo, hi]``.

    Vectorised over the run axis; all runs share the same few numpy calls per round (no per-run
    Python loop). Each round evaluates, on ``grid + 1`` equally spaced points of the bracket, ``f``
    and its one-sided derivatives ``f'(u±)`` (sums over terms of the largest / smallest slope
    among each term's active lines). Then:

    * a point with ``f'(u−) ≤ 0 ≤ f'(u+)`` is a minimiser (subgradient condition);
    * otherwise the minimiser lies between the last point with ``f'(u+) < 0`` (``a``) and the
      first with ``f'(u+) ≥ 0`` (``b``). Taking in every term the line active at ``a`` with the
      largest slope gives ``m_a(u) = s_a u + c_a`` (a sum of one line per term, so a global lower
      bound of ``f``), likewise ``m_b`` at ``b`` with the smallest slopes; at their intersection
      ``u_c``, ``min(m_a(u_c), m_b(u_c)) ≤ min f``, so ``f(u_c) − min(m_a(u_c), m_b(u_c)) ≤ tol``
      certifies ``u_c``; failing that, the bracket holds two or more kinks and the next round
      multi-sections it.

    The lower bound is evaluated at ``u_c`` from the lines themselves, so its rounding, like that
    of ``f(u_c)``, is about ``eps·(s_mag |u_c| + c_mag)`` (``s_mag``, ``c_mag``: ``Σ_t max_l
    |S|``, ``Σ_t max_l |C|``), the scale of the solution, not of the interval's ends (which
    enter only at ``eps²``, so that a minimiser at 0 with zero intercepts still stops); the
    tolerance is 16 times that. A bracket over which ``f`` varies by less (``s_mag·width ≤
    tol``) also ends the search. Because ``f`` is piecewise linear, the certificate fires as soon
    as the bracket holds at most one kink, so the answer is a breakpoint or an end of the
    interval exact to rounding, not a bisection bracket.

    Parameters
    ----------
    S, C : array (R, T, L), or (R, L_total) with ``starts``
        Slopes and intercepts of the lines of each term.
    lo, hi : array (R,)
        Interval, ``lo ≤ hi`` (finite).
    starts : int array (T,), optional
        Offsets of the terms' lines in a flat layout (increasing, first 0).
    grid : int
        Cells per round (≥ 2).

    Returns
    -------
    u, f : ndarray (R,)
        Minimiser and minimum.
    converged : ndarray (R,) bool
        False only if ``max_rounds`` ran out (reported as inaccurate by the solver).
    rounds : ndarray (R,) int64
        Multi-section rounds used (each evaluates every line at ``grid + 2`` points).
    """
    S, C, starts = _flat(S, C, starts)
    r = S.shape[0]
    grid = max(2, int(grid))
    seg = np.diff(np.append(starts, S.shape[1]))
    s_mag = _sum_terms(np.maximum.reduceat(np.abs(S), starts, axis=1))
    c_mag = _sum_terms(np.maximum.reduceat(np.abs(C), starts, axis=1))
    # Floor of the scale: eps times the interval's, so a minimiser below eps of the interval
    # (e.g. ~1e-226 with intercepts ~1e-226) still ends the search in ~50 rounds.
    c_mag = c_mag + _EPS * (s_mag * np.maximum(np.abs(lo), np.abs(hi)))
    frac = np.linspace(0.0, 1.0, grid + 1)
    u_out = np.empty(r)
    f_out = np.empty(r)
    conv = np.zeros(r, dtype=bool)
    rounds = np.zeros(r, dtype=np.int64)
    idx = np.arange(r)
    a, b = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    for _ in range(max_rounds):
        m = idx.size
        rows = np.arange(m)
        rounds[idx] += 1
        pts = a[:, None] + (b - a)[:, None] * frac
        pts[:, -1] = b
        vals = S[:, None, :] * pts[:, :, None] + C[:, None, :]  # (m, G+1, L)
        mx = np.maximum.reduceat(vals, starts, axis=2)  # (m, G+1, T)
        f = _sum_terms(mx)
        act = vals == np.repeat(mx, seg, axis=2)
        s_b = np.broadcast_to(S[:, None, :], vals.shape)
        dpt = np.maximum.reduceat(np.where(act, s_b, -np.inf), starts, axis=2)  # (m, G+1, T)
        dmt = -np.maximum.reduceat(np.where(act, -s_b, -np.inf), starts, axis=2)
        dp, dm = _sum_terms(dpt), _sum_terms(dmt)
        nonneg = dp >= 0
        # First point with f'(+) ≥ 0 (the last point if none: f decreasing up to b).
        ir = np.where(nonneg.any(axis=1), nonneg.argmax(axis=1), grid)
        il = np.maximum(ir - 1, 0)
        kink = (dm[rows, ir] <= 0) | (ir == 0) | ~nonneg[rows, ir]
        ua, ub = pts[rows, il], pts[rows, ir]
        fa, fb = f[rows, il], f[rows, ir]
        sa, sb = dp[rows, il], dm[rows, ir]
        # Intercepts of the supporting lines: per term, the largest among the active lines
        # with the chosen slope (any one line per term is a lower bound; this fixes which).
        sel_a = act[rows, il] & (S == np.repeat(dpt[rows, il], seg, axis=1))
        sel_b = act[rows, ir] & (S == np.repeat(dmt[rows, ir], seg, axis=1))
        ca = _sum_terms(np.maximum.reduceat(np.where(sel_a, C, -np.inf), starts, axis=1))
        cb = _sum_terms(np.maximum.reduceat(np.where(sel_b, C, -np.inf), starts, axis=1))
        with np.errstate(divide="ignore", invalid="ignore"):
            uc = (cb - ca) / (sa - sb)
        uc = np.where(kink, ub, np.clip(np.where(np.isfinite(uc), uc, ua), ua, ub))
        f_c = _sum_terms(np.maximum.reduceat(S * uc[:, None] + C, starts, axis=1))
        with np.errstate(invalid="ignore"):  # kink rows: inf − inf, not used
            lower = np.minimum(sa * uc + ca, sb * uc + cb)
        tol = 16.0 * _EPS * (s_mag * np.abs(uc) + c_mag)
        done = (
            kink
            | (f_c - lower <= tol)
            | (s_mag * (ub - ua) <= tol)
            | (ub - ua <= 4.0 * _EPS * (np.abs(ua) + np.abs(ub)))
        )
        f_best = np.where(kink, fb, np.minimum(f_c, np.minimum(fa, fb)))
        u_best = np.where(kink | (f_c <= np.minimum(fa, fb)), uc, np.where(fa <= fb, ua, ub))
        u_out[idx], f_out[idx] = u_best, f_best
        if done.all():
            conv[idx] = True
            break
        conv[idx[done]] = True
        keep = ~done
        idx, S, C, a, b = idx[keep], S[keep], C[keep], ua[keep], ub[keep]
        s_mag, c_mag = s_mag[keep], c_mag[keep]
    return u_out, f_out, conv, rounds


# --- solvers --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Problem2Solution:
    """Result of one Problem 2 step for ``R`` runs (arrays over runs).

    Attributes
    ----------
    u : ndarray (R,)
        Control to apply (after any fallback), input units.
    lam, lam_w : ndarray (R,)
        λ* of (22) and λ_W = max_e λ^e of (23) at ``u``.
    cost : ndarray (R,)
        Objective (24): the solver's optimum, or the cost at the fallback input without (18).
    status : ndarray (R,) int8
        :class:`Status` of the original problem (with the ramp).
    fallback : ndarray (R,) int8
        :class:`Fallback` applied.
    solve_time_s : ndarray (R,)
        Wall time per run: own time for per-run solvers, the batched call's time / R otherwise.
    work : ndarray (R,) int64
        Deterministic work of the step, a function of the data only (the same for any batch,
        process or kernel), for picking the steps whose latency to measure. Exact solver: rows
        of the interval examined plus line evaluations of the minimisation (``2n + 2p +
        rounds·(grid + 2)·L``, ``L = 2 nx + 2 + 2 (2p + 1)`` lines); cvxpy: the interior-point
        iterations, summed over the original solve and its fallback.
    """

    u: np.ndarray
    lam: np.ndarray
    lam_w: np.ndarray
    cost: np.ndarray
    status: np.ndarray
    fallback: np.ndarray
    solve_time_s: np.ndarray
    work: np.ndarray


def _solution_from_kernel(out, codes, work):
    """``Problem2Solution`` of the compiled solver's rows, without the frozen ``__init__``'s
    per-field ``object.__setattr__`` (about 1 µs, a fifth of an R = 1 step): the slots are set
    through their descriptors. ``out`` rows: u, cost, lam, lam_w, solve time; ``codes`` rows:
    status, fallback; ``work`` the work measure."""
    sol = _new(Problem2Solution)
    _SET_U(sol, out[0])
    _SET_COST(sol, out[1])
    _SET_LAM(sol, out[2])
    _SET_LAM_W(sol, out[3])
    _SET_TIME(sol, out[4])
    _SET_STATUS(sol, codes[0])
    _SET_FALLBACK(sol, codes[1])
    _SET_WORK(sol, work)
    return sol


_new = object.__new__
_SET_U, _SET_COST, _SET_LAM, _SET_LAM_W, _SET_TIME, _SET_STATUS, _SET_FALLBACK, _SET_WORK = (
    getattr(Problem2Solution, name).__set__
    for name in ("u", "cost", "lam", "lam_w", "solve_time_s", "status", "fallback", "work")
)


class Problem2Solver(Protocol):
    """Anything that solves a batch of Problem 2 instances."""

    @property
    def name(self) -> str:
        """The solver's name (:data:`SOLVERS`)."""
        ...

    def solve(self, data: Problem2Data) -> Problem2Solution: ...


@dataclass(frozen=True, slots=True, kw_only=True)
class ExactSolver:
    """Exact scalar solver: minimise the sum of the four PWL terms over the feasible interval.

    Two implementations of one algorithm, chosen by :mod:`ncsverify._kernels` (the
    ``NCSVERIFY_KERNELS`` switch): the vectorised numpy reference below, and the same operations
    compiled, one run at a time (:mod:`ncsverify.control._problem2_numba`); they return the same
    bits (tested), and so the same work measure.

    Attributes
    ----------
    grid : int
        Cells per multi-section round of :func:`minimize_pwl_sum`. Default 4: on the drivetrain
        one round settles every step, and small grids keep the batched arrays small (faster per
        run-step than larger grids: ``python -m benchmarks --only control``).
    """

    name: str = "exact"
    grid: int = 4

    def __post_init__(self) -> None:
        check_int("ExactSolver.grid", self.grid, minimum=1)

    def solve(self, data: Problem2Data) -> Problem2Solution:
        if _kernels.use_numba():
            return self._solve_numba(data)
        return self._solve_numpy(data)

    def kernel_settings(self) -> tuple[np.ndarray, int]:
        """The compiled solve's grid fractions and round limit (what :meth:`solve` passes
        to :func:`ncsverify.control._problem2_numba.solve_batch`), for a caller that runs the
        per-run kernel itself (the compiled closed loop, ``ncsverify.sim._loop_numba``)."""
        return _grid_fractions(max(2, self.grid)), _MAX_ROUNDS

    def _solve_numba(self, data: Problem2Data) -> Problem2Solution:
        # Lean on purpose: at R = 1 each numpy call here costs as much as the compiled solve.
        t0 = time.perf_counter()
        out, codes, work = (_SOLVE_BATCH or _solve_batch())(
            data.vectors, data.per_run, data.w_support, data.P, data.px,
            data.r_weight, data.lam_weight, data.lam_bar_weight,
            _grid_fractions(max(2, self.grid)), _MAX_ROUNDS,
        )  # fmt: skip
        # With a zero weight λ is not a term of the cost: the kernel leaves NaN, the reference
        # functions fill it in (same bits as the numpy path).
        if not data.lam_bar_weight > 0:
            out[2] = _snap_to_ramp(data, out[0], _lam(data, out[0]), codes[1])
        if not data.lam_weight > 0:
            out[3] = _lam_w(data, out[0])
        out[4] = (time.perf_counter() - t0) / data.n_runs
        return _solution_from_kernel(out, codes, work)

    def _solve_numpy(self, data: Problem2Data) -> Problem2Solution:
        t0 = time.perf_counter()
        r = data.n_runs
        S, C = pwl_terms(data)
        lo_n, hi_n, lo_r, hi_r = _intervals(data)
        ok_ramp = lo_r <= hi_r
        if ok_ramp.all():
            lo, hi, ok_any = lo_r, hi_r, ok_ramp
            fb = np.zeros(r, dtype=np.int8)
        else:
            ok_n = lo_n <= hi_n
            lo = np.where(ok_ramp, lo_r, lo_n)
            hi = np.where(ok_ramp, hi_r, hi_n)
            fb = np.where(
                ok_ramp, Fallback.NONE, np.where(ok_n, Fallback.NO_RAMP, Fallback.HOLD_SS)
            ).astype(np.int8)
            ok_any = ok_ramp | ok_n
        u = np.empty(r)
        cost = np.empty(r)
        conv = np.ones(r, dtype=bool)
        rounds = np.zeros(r, dtype=np.int64)
        sel = np.flatnonzero(ok_any)
        grid = max(2, self.grid)
        if sel.size:
            if sel.size == r:
                u, cost, conv, rounds = minimize_pwl_sum(
                    S, C, lo, hi, grid=grid, max_rounds=_MAX_ROUNDS
                )
            else:
                u[sel], cost[sel], conv[sel], rounds[sel] = minimize_pwl_sum(
                    S[sel], C[sel], lo[sel], hi[sel], grid=grid, max_rounds=_MAX_ROUNDS
                )
        hold = ~ok_any
        any_hold = not ok_any.all()
        if any_hold:
            u[hold] = hold_input(data)[hold]
        terms = (S * u[:, None, None] + C).max(axis=2)
        if any_hold:
            cost[hold] = _sum_terms(terms[hold])
        lb, lw = data.lam_bar_weight, data.lam_weight
        lam = terms[:, 3] / lb if lb > 0 else _lam(data, u)
        lam_w = terms[:, 2] / lw if lw > 0 else _lam_w(data, u)
        lam = _snap_to_ramp(data, u, lam, fb)
        status = np.where(
            ok_ramp, np.where(conv, Status.OPTIMAL, Status.INACCURATE), Status.INFEASIBLE
        )
        dt = (time.perf_counter() - t0) / r
        p, nx, n = data.P.shape[0], data.px.shape[0], data.z0.shape[1]
        n_lines = 2 * nx + 2 + 2 * (2 * p + 1)
        return Problem2Solution(
            u=u,
            lam=lam,
            lam_w=lam_w,
            cost=cost,
            status=status.astype(np.int8),
            fallback=fb,
            solve_time_s=np.full(r, dt),
            work=2 * n + 2 * p + rounds * (grid + 2) * n_lines,
        )


def _snap_to_ramp(
    data: Problem2Data, u: np.ndarray, lam: np.ndarray, fb: np.ndarray
) -> np.ndarray:
    """λ is the LP variable: where (18) binds, (22) holds to rounding (u sits on the edge of the
    interval computed from the same rows), so report λ = ramp, not ramp + a few ulp·|P z|."""
    over = lam - data.ramp
    if np.any(over > 0):
        pz, pb, _, _ = _lines(data)
        mag = np.abs(pz).max(1) + np.abs(pb).max(1) * np.abs(u) + data.v_now
        tiny = (fb == Fallback.NONE) & (over > 0) & (over <= 16.0 * _EPS * mag)
        lam = np.where(tiny, data.ramp, lam)
    return lam


_GRID_FRACTIONS: dict[int, np.ndarray] = {}


def _grid_fractions(grid: int) -> np.ndarray:
    """The multi-section points in [0, 1], exactly as :func:`minimize_pwl_sum` makes them."""
    frac = _GRID_FRACTIONS.get(grid)
    if frac is None:
        frac = _GRID_FRACTIONS[grid] = np.linspace(0.0, 1.0, grid + 1)
    return frac


_MAX_ROUNDS = 200
_SOLVE_BATCH = None


def _solve_batch():
    """The compiled batch solver, loaded on first use (kept here: a lookup per step costs)."""
    global _SOLVE_BATCH
    _SOLVE_BATCH = _kernels.load("ncsverify.control._problem2_numba").solve_batch
    return _SOLVE_BATCH


def _map_cvxpy_status(status: str) -> Status:
    import cvxpy as cp

    table = {
        cp.OPTIMAL: Status.OPTIMAL,
        cp.OPTIMAL_INACCURATE: Status.INACCURATE,
        cp.INFEASIBLE: Status.INFEASIBLE,
        cp.INFEASIBLE_INACCURATE: Status.INACCURATE,
        cp.UNBOUNDED: Status.UNBOUNDED,
        cp.UNBOUNDED_INACCURATE: Status.INACCURATE,
    }
    return table.get(status, Status.SOLVER_ERROR)


@dataclass(slots=True)
class _CvxpyLp:
    problem: Any  # cvxpy.Problem (cvxpy ships no types)
    params: dict[str, Any]
    vars: dict[str, Any]


@dataclass(frozen=True, slots=True, kw_only=True)
class CvxpySolver:
    """Reference solver: the LP of Problem 2 in cvxpy, built once per shape (DPP), Clarabel.

    Problems are cached per (n, p, nx, E, finite state-bound pattern, ramp on/off); per step only
    Parameter values change. Runs are solved one after another, each by a new Clarabel solver
    (no warm start), so an answer does not depend on the solves before it.

    Attributes
    ----------
    form : {"support", "vertices"}
        One λ_W with the support function (default), or the literal λ^1..λ^E of (23) (needs
        ``data.w_vertices``).
    solver : str
        cvxpy solver name (default ``"CLARABEL"``).
    solver_options : dict or None
        Passed to ``Problem.solve``. ``None`` means, for Clarabel, feasibility and gap tolerances
        of 1e-10 instead of the default 1e-8: with ``P`` scaled to 1e4 (docs/method.md §6 "Decision
        scale") the default tolerances leave relative cost errors of ~2e-6, too loose for a
        reference.
    """

    name: str = "cvxpy"
    form: str = "support"
    solver: str = "CLARABEL"
    solver_options: dict | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_choice("CvxpySolver.form", self.form, ("support", "vertices"))

    def build(self, n, p, nx, n_vert, lo_mask, hi_mask, with_ramp) -> _CvxpyLp:
        """Build (or fetch) the DPP problem for one shape; see the class docstring."""
        key = (n, p, nx, n_vert, tuple(lo_mask), tuple(hi_mask), with_ramp, self.form)
        if key in self._cache:
            return self._cache[key]
        import cvxpy as cp

        u = cp.Variable(name="u")
        lam = cp.Variable(nonneg=True, name="lam")
        eps = cp.Variable(4, name="eps")
        prm = {
            "pxz": cp.Parameter(nx),
            "pxb": cp.Parameter(nx),
            "qx": cp.Parameter(),
            "r": cp.Parameter(nonneg=True),
            "ru_ss": cp.Parameter(),
            "lw": cp.Parameter(nonneg=True),
            "lb": cp.Parameter(nonneg=True),
            "pz": cp.Parameter(p),
            "pb": cp.Parameter(p),
            "c0": cp.Parameter(),
            "u_min": cp.Parameter(),
            "u_max": cp.Parameter(),
            "u_prev": cp.Parameter(),
            "du": cp.Parameter(nonneg=True),
        }
        cons = [
            prm["pxz"] + prm["pxb"] * u + prm["qx"] <= eps[0],  # (25a)
            -prm["pxz"] - prm["pxb"] * u + prm["qx"] <= eps[0],
            prm["r"] * u - prm["ru_ss"] <= eps[1],  # (25b)
            -(prm["r"] * u - prm["ru_ss"]) <= eps[1],
            prm["lb"] * lam <= eps[3],  # (25d)
            prm["pz"] + prm["pb"] * u + prm["c0"] <= lam,  # (22)
            -prm["pz"] - prm["pb"] * u + prm["c0"] <= lam,
            prm["u_min"] <= u,  # (20)
            u <= prm["u_max"],
            u - prm["u_prev"] <= prm["du"],
            prm["u_prev"] - u <= prm["du"],
        ]
        var = {"u": u, "lam": lam, "eps": eps}
        if self.form == "support":
            lam_w = cp.Variable(nonneg=True, name="lam_w")
            prm["hp"], prm["hm"] = cp.Parameter(p), cp.Parameter(p)
            cons += [
                prm["lw"] * lam_w <= eps[2],  # (25c) with max_e λ^e = λ_W
                -prm["lw"] * lam_w <= eps[2],
                prm["pz"] + prm["hp"] + prm["pb"] * u + prm["c0"] <= lam_w,  # (23), support form
                -prm["pz"] + prm["hm"] - prm["pb"] * u + prm["c0"] <= lam_w,
            ]
            var["lam_w"] = lam_w
        else:
            lam_e = cp.Variable(n_vert, nonneg=True, name="lam_e")
            prm["pw"] = cp.Parameter((p, n_vert))  # P w_e, column e
            ones = np.ones((1, n_vert))
            base = prm["pz"] + prm["pb"] * u + prm["c0"]
            cons += [
                prm["lw"] * lam_e <= eps[2],  # (25c): ±Λ λ^e ≤ ε3
                -prm["lw"] * lam_e <= eps[2],
                cp.reshape(base, (p, 1), order="F") @ ones + prm["pw"]
                <= np.ones((p, 1)) @ cp.reshape(lam_e, (1, n_vert), order="F"),  # (23)
                -cp.reshape(base - 2 * prm["c0"], (p, 1), order="F") @ ones - prm["pw"]
                <= np.ones((p, 1)) @ cp.reshape(lam_e, (1, n_vert), order="F"),
            ]
            var["lam_e"] = lam_e
        n_lo, n_hi = int(np.sum(lo_mask)), int(np.sum(hi_mask))
        if n_hi:
            prm["xp_hi"], prm["b_hi"], prm["x_max"] = (cp.Parameter(n_hi) for _ in range(3))
            cons.append(prm["xp_hi"] + prm["b_hi"] * u <= prm["x_max"])
        if n_lo:
            prm["xp_lo"], prm["b_lo"], prm["x_min"] = (cp.Parameter(n_lo) for _ in range(3))
            cons.append(prm["xp_lo"] + prm["b_lo"] * u >= prm["x_min"])
        if with_ramp:
            prm["ramp"] = cp.Parameter()
            cons.append(lam <= prm["ramp"])  # (18)
        prob = cp.Problem(cp.Minimize(cp.sum(eps)), cons)
        if not prob.is_dpp():  # a construction bug, not a user error
            raise AssertionError("Problem 2 reference LP is not DPP")
        lp = _CvxpyLp(problem=prob, params=prm, vars=var)
        self._cache[key] = lp
        return lp

    def _options(self) -> dict:
        if self.solver_options is not None:
            return dict(self.solver_options)
        if self.solver == "CLARABEL":
            return {"tol_feas": 1e-10, "tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10}
        return {}

    def _solve_one(self, data: Problem2Data, i: int, with_ramp: bool):
        import cvxpy as cp

        lo_mask = np.isfinite(data.x_min[i])
        hi_mask = np.isfinite(data.x_max[i])
        verts = data.w_vertices  # the vertex form's (solve() refuses that form without them)
        n_vert = 0 if self.form == "support" or verts is None else verts.shape[1]
        lp = self.build(
            data.z0.shape[1],
            data.P.shape[0],
            data.px.shape[0],
            n_vert,
            lo_mask,
            hi_mask,
            with_ramp,
        )
        pr = lp.params
        # One run's vectors: BLAS sees the same shapes whatever the batch.
        pr["pxz"].value = data.px @ data.z0[i]
        pr["pxb"].value = data.px @ data.b[i]
        pr["qx"].value = data.qx_norm[i]
        pr["r"].value = data.r_weight
        pr["ru_ss"].value = data.r_weight * data.u_ss[i]
        pr["lw"].value = data.lam_weight
        pr["lb"].value = data.lam_bar_weight
        pr["pz"].value = data.P @ data.z0[i]
        pr["pb"].value = data.P @ data.b[i]
        pr["c0"].value = data.alpha3[i] - data.v_now[i]
        pr["u_min"].value = data.u_min[i]
        pr["u_max"].value = data.u_max[i]
        pr["u_prev"].value = data.u_prev[i]
        pr["du"].value = data.du_max[i]
        if self.form == "support":
            pr["hp"].value = data.h_plus[i]
            pr["hm"].value = data.h_minus[i]
        elif verts is not None:
            pr["pw"].value = data.P @ verts[i].T
        if hi_mask.any():
            pr["xp_hi"].value = data.x_pred0[i][hi_mask]
            pr["b_hi"].value = data.b[i][hi_mask]
            pr["x_max"].value = data.x_max[i][hi_mask]
        if lo_mask.any():
            pr["xp_lo"].value = data.x_pred0[i][lo_mask]
            pr["b_lo"].value = data.b[i][lo_mask]
            pr["x_min"].value = data.x_min[i][lo_mask]
        if with_ramp:
            pr["ramp"].value = data.ramp[i]
        try:
            with warnings.catch_warnings():
                # cvxpy warns on inaccurate solutions; the status map records them instead.
                warnings.simplefilter("ignore", UserWarning)
                # warm_start=False: cvxpy's default keeps the Clarabel object of the previous solve
                # and updates its data in place, so an answer would depend on the solves before it
                # (up to percent-level cost errors after many solves with a large P); a fresh
                # Clarabel solver per solve is a function of the data.
                lp.problem.solve(solver=self.solver, warm_start=False, **self._options())
            st = _map_cvxpy_status(lp.problem.status)
        except cp.SolverError:
            return Status.SOLVER_ERROR, math.nan, math.nan, 0
        iters = lp.problem.solver_stats.num_iters
        iters = 0 if iters is None else int(iters)
        if st != Status.OPTIMAL:
            return st, math.nan, math.nan, iters
        return st, float(lp.vars["u"].value), float(lp.problem.value), iters

    def solve(self, data: Problem2Data) -> Problem2Solution:
        r = data.n_runs
        u = np.empty(r)
        cost = np.empty(r)
        status = np.empty(r, dtype=np.int8)
        fb = np.zeros(r, dtype=np.int8)
        times = np.empty(r)
        work = np.zeros(r, dtype=np.int64)
        if self.form == "vertices" and data.w_vertices is None:
            raise ConfigError("CvxpySolver(form='vertices') needs Problem2Data.w_vertices")
        for i in range(r):
            t0 = time.perf_counter()
            with_ramp = bool(np.isfinite(data.ramp[i]))
            st, ui, ci, work[i] = self._solve_one(data, i, with_ramp)
            status[i] = st
            if st != Status.OPTIMAL:
                st2, ui, ci, extra = (
                    self._solve_one(data, i, False) if with_ramp else (st, math.nan, math.nan, 0)
                )
                work[i] += extra
                fb[i] = Fallback.NO_RAMP if st2 == Status.OPTIMAL else Fallback.HOLD_SS
            u[i], cost[i] = ui, ci
            times[i] = time.perf_counter() - t0
        hold = fb == Fallback.HOLD_SS
        if np.any(hold):
            u[hold] = hold_input(data)[hold]
        c_eval, lam, lam_w = evaluate(data, u)
        cost = np.where(hold, c_eval, cost)
        return Problem2Solution(
            u=u, lam=lam, lam_w=lam_w, cost=cost, status=status, fallback=fb, solve_time_s=times,
            work=work,
        )


#: Problem 2 solvers: what ``controller.solver`` accepts (``factory(**options)``).
SOLVERS: Registry[Entry] = Registry(
    "Problem 2 solver",
    (
        Entry(name="exact", label="exact one-step solver (sorted breakpoints)",
              factory=ExactSolver),
        Entry(name="cvxpy", label="cvxpy LP (reference)", factory=CvxpySolver),
    ),
    default="exact",
)  # fmt: skip


def get_solver(name: str, **options: Any) -> Problem2Solver:
    """The Problem 2 solver called ``name`` (a name in :data:`SOLVERS`), with its options."""
    return SOLVERS.get("solver", name).factory(**options)
