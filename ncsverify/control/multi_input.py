"""Problem 2 for a plant with several inputs, through the cvxpy/Clarabel path (docs/method.md
§6.1.2).

What generalises from one input to ``m`` (the reasons are in docs/method.md §6.1.2):

* **Wu (4)/(6), per input.** Each input's delayed value differs from the computed one by at
  most its own span and its own rate bound times ``a``, so Wu is the box
  ``Π_i [−w_i, w_i]``, ``w_i = min(u_max,i − u_min,i, a·uΔ_i)`` (:func:`forward_box`).
* **Wx (11)** from the known history: for every admissible pair ``(a', b')`` the feedback
  disturbance is ``(I − A_d^{b'}) x_{k−a'−b'} − Σ_{i<b'} A_d^i (B_d (u_{k−a'−i−1} + u^d) +
  f_d)`` with ``u^d`` in the box Wu, whose interval radius is ``Σ_{i<b'} |A_d^i B_d| w``
  (:func:`feedback_box_inputs`, the hull over the pairs as for one input, §5).
* **W (12) = B_d Wu ⊕ Wx.** Its support is ``h_W(c) = Σ_i |c·B_d,i| w_i + Σ_l max(c_l lo_l,
  c_l hi_l)``: the support of a Minkowski sum is the sum of the supports, and the image of a
  box under ``B_d`` is a sum of segments (:func:`support_w`).
* **The CLF (§6.1).** The LQR of ``(A_d, B_d)`` with an ``m × m`` input weight gives ``K``
  (m, n); the ∞-norm ``P`` of ``A_d + B_d K`` and its LP certificate ``ρ_V`` do not depend on
  the number of inputs (:func:`synthesize_clf_inputs`).
* **Problem 2 (24)–(25)** is the same LP in ``u ∈ R^m``: the constraints (20) hold per input,
  and (25b) is ``±R (u_i − u_ss,i) ≤ ε2`` for every input — the ∞-norm of ``R (u − u_ss)``, as
  every other cost term of (25) is an ∞-norm. With ``Λ = c·I`` one ``λ_W`` with the support of
  W replaces ``λ^1..λ^E`` exactly as for one input (docs/method.md §6, "one λ_W").
* **The steady state (§6.3).** With ``m`` inputs and one tracked output the equilibria with
  ``C x = r`` form an affine set; the one with the least-norm input ``||u_ss||_2`` is tracked
  (:func:`steady_state_inputs`; unique when ``[A B; C 0]`` has full row rank, refused
  otherwise). :func:`design_inputs` refuses, with the reason, the assumptions that fail.

What does not: the exact solver (its interval of the scalar ``u``, §6.2) — several inputs are
solved by cvxpy/Clarabel only (:class:`VectorCvxpySolver`). Campaigns run such plants through
:class:`VectorMpcController` (``ncsverify.sim.vector_node``, which refuses what is not derived).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import null_space, solve_discrete_are

from ncsverify._validation import check_array, check_nonnegative, check_positive
from ncsverify.control.base import ControllerState, DecisionRecord, StepInput
from ncsverify.control.clf import ClfDesign, certified_matrix, unreachable_modes
from ncsverify.control.problem2 import (
    Fallback,
    Problem2Weights,
    Status,
    _map_cvxpy_status,
    ramp_bound,
)
from ncsverify.disturbance import delay_steps, forward_set
from ncsverify.errors import ConfigError

__all__ = [
    "VectorCvxpySolver",
    "VectorDesign",
    "VectorMpcController",
    "VectorMpcState",
    "VectorOneStepMpc",
    "VectorProblem2",
    "VectorSolution",
    "build_vector_problem2",
    "design_inputs",
    "evaluate_vector",
    "feedback_box_inputs",
    "forward_box",
    "hold_input_vector",
    "lqr_gain_inputs",
    "steady_state_inputs",
    "support_w",
    "synthesize_clf_inputs",
]


def forward_box(u_min: Any, u_max: Any, du_max: Any, a_max: int) -> np.ndarray:
    """(m,) half-widths ``w_i = min(u_max,i − u_min,i, a·uΔ_i)`` of the box Wu (4)/(6) per input
    (module docstring); 0 where ``a = 0``."""
    return np.atleast_1d(np.asarray(forward_set(u_min, u_max, du_max, a_max), dtype=float))


def support_w(
    directions: Any, Bd: Any, wu: Any, box_lo: Any, box_hi: Any
) -> np.ndarray:  # fmt: skip
    """Support ``h_W(c)`` of ``W = B_d Wu ⊕ [lo, hi]`` along each row ``c`` of ``directions``.

    Parameters
    ----------
    directions : (d, n)
    Bd : (n, m)
    wu : (m,) half-widths of the box Wu
    box_lo, box_hi : (n,) the box Wx (11)

    Returns
    -------
    (d,) ``Σ_i |c·B_d,i| w_i + Σ_l max(c_l lo_l, c_l hi_l)`` (module docstring).
    """
    c = np.asarray(directions, dtype=float)
    B = np.asarray(Bd, dtype=float)
    w = np.asarray(wu, dtype=float)
    lo, hi = np.asarray(box_lo, dtype=float), np.asarray(box_hi, dtype=float)
    return np.abs(c @ B) @ w + np.maximum(c * lo, c * hi).sum(axis=1)


def feedback_box_inputs(
    Ad: Any, Bd: Any, fd: Any, x_hist: Any, u_hist: Any, k: int, a_max: int, b_max: int,
    wu: Any,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The box ``Wx_k`` (11) of one run with ``m`` inputs: the interval hull of the feedback
    disturbance over every pair ``(a', b') ∈ {0..a} × {0..b}`` (module docstring), with the
    pairs whose state or controls are unknown (NaN, or before index 0) skipped as for one input
    (``ncsverify.disturbance.feedback_box``, docs/method.md §5).

    Parameters
    ----------
    Ad : (n, n); Bd : (n, m); fd : (n,)
    x_hist : (N, n), ``x_hist[j] = x_j`` (NaN where unknown); N ≥ k
    u_hist : (N, m), the computed controls ``u_j`` (NaN where unknown)
    k : int, the current step; a_max, b_max : int, ``a`` and ``b`` in samples
    wu : (m,) half-widths of the box Wu

    Returns
    -------
    lo, hi : (n,) the corners of ``Wx_k`` (0 is always inside: pairs with ``b' = 0``).
    """
    A = np.asarray(Ad, dtype=float)
    n = A.shape[0]
    B = np.asarray(Bd, dtype=float).reshape(n, -1)
    f = np.asarray(fd, dtype=float)
    x = np.asarray(x_hist, dtype=float)
    u = np.asarray(u_hist, dtype=float)
    u = u.reshape(-1, 1) if u.ndim == 1 else u
    w = np.asarray(wu, dtype=float)
    lo, hi = np.zeros(n), np.zeros(n)
    power = np.eye(n)
    powers = [power]  # A_d^i, i = 0..b
    for _ in range(b_max):
        power = power @ A
        powers.append(power)
    for bp in range(1, b_max + 1):
        for ap in range(a_max + 1):
            j = k - ap - bp
            steps = [k - ap - i - 1 for i in range(bp)]
            if j < 0 or min(steps) < 0:
                continue
            if not (np.all(np.isfinite(x[j])) and all(np.all(np.isfinite(u[s])) for s in steps)):
                continue
            center = (np.eye(n) - powers[bp]) @ x[j]
            radius = np.zeros(n)
            for i, s in enumerate(steps):
                center = center - powers[i] @ (B @ u[s] + f)
                radius = radius + np.abs(powers[i] @ B) @ w
            lo, hi = np.minimum(lo, center - radius), np.maximum(hi, center + radius)
    return lo, hi


def lqr_gain_inputs(Ad: Any, Bd: Any, Q: Any = None, R: Any = 1.0) -> np.ndarray:
    """Discrete LQR gain ``K`` (m, n) of ``(A_d, B_d)`` with ``B_d`` (n, m), ``u = K x``.

    ``Q`` (n, n) defaults to identity; ``R`` is a scalar (times identity) or an (m, m) positive
    definite weight.
    """
    A = np.asarray(Ad, dtype=float)
    B = np.asarray(Bd, dtype=float)
    n, m = B.shape
    Qm = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    Rm = np.asarray(R, dtype=float)
    Rm = check_positive("R", float(Rm)) * np.eye(m) if Rm.ndim == 0 else Rm
    if Rm.shape != (m, m) or np.linalg.eigvalsh((Rm + Rm.T) / 2).min() <= 0:
        raise ConfigError(f"R must be a positive scalar or a positive definite ({m}, {m}) matrix")
    X = solve_discrete_are(A, B, Qm, Rm)
    gain: np.ndarray = -np.linalg.solve(Rm + B.T @ X @ B, B.T @ X @ A)
    return gain


def synthesize_clf_inputs(
    Ad: Any, Bd: Any, *, Q: Any = None, R: Any = 1.0, rho_target: float | None = None,
    max_entry: float = 1e4, max_sides: int = 4096,
) -> ClfDesign:  # fmt: skip
    """The local LQR ``K`` (m, n) and a certified ∞-norm Lyapunov matrix ``P`` of
    ``A_d + B_d K`` for ``B_d`` (n, m) (docs/method.md §6.1; ``P`` and ``ρ_V`` exactly as
    :func:`ncsverify.control.clf.synthesize_clf` makes them for one input).

    Raises ConfigError naming an unstable mode no input reaches.
    """
    A = check_array("Ad", Ad, shape=(None, None))
    B = check_array("Bd", Bd, shape=(A.shape[0], None))
    bad = unreachable_modes(A, B)
    if bad:
        raise ConfigError(
            f"the mode λ = {bad[0]:.6g} (|λ| ≥ 1) is not reachable from any input, so no "
            f"feedback stabilises it and no CLF certificate rho_V < 1 exists (docs/method.md "
            f"§6.1)"
        )
    K = lqr_gain_inputs(A, B, Q, R)
    a_cl = A + B @ K
    P, rho, sides, radius = certified_matrix(a_cl, rho_target=rho_target, max_entry=max_entry,
                                             max_sides=max_sides)  # fmt: skip
    return ClfDesign(K=K, P=P, rho_v=rho, a_cl=a_cl, sides=sides, spectral_radius=radius)


def steady_state_inputs(
    A: Any, B: Any, f: Any, C: Any, reference: float
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The equilibrium ``A x + B u + f = 0``, ``C x = r`` with the least-norm input
    (module docstring, docs/method.md §6.3): ``x_ss`` (n,), ``u_ss`` (m,).

    Raises ConfigError when ``[A B; C 0]`` does not have full row rank (then some reference has
    no equilibrium, or the states of one are not determined).
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    B = np.asarray(B, dtype=float).reshape(n, -1)
    m = B.shape[1]
    M = np.zeros((n + 1, n + m))
    M[:n, :n], M[:n, n:], M[n, :n] = A, B, np.asarray(C, dtype=float).reshape(n)
    if np.linalg.matrix_rank(M) < n + 1:
        raise ConfigError(
            f"reference={reference}: [A B; C 0] has rank below {n + 1}, so the equilibria of "
            f"this plant with its output at the reference are not determined"
        )
    rhs = np.concatenate([-np.asarray(f, dtype=float).reshape(n), [float(reference)]])
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)  # one solution of the full-row-rank system
    # Every solution is sol + N c (N: the null space of M); the least-norm input minimises
    # ||u_sol + N_u c|| over c.
    null = null_space(M)
    if null.size:
        coef, *_ = np.linalg.lstsq(null[n:], -sol[n:], rcond=None)
        sol = sol + null @ coef
    return sol[:n], sol[n:]


@dataclass(frozen=True, slots=True, kw_only=True)
class VectorProblem2:
    """One run's Problem 2 with ``m`` inputs (docs/method.md §6.1.2). Build it with
    :func:`build_vector_problem2`.

    Attributes
    ----------
    P : (p, n); px : (nx, n)
        CLF matrix and the cost weight of (25a).
    z0 : (n,)
        ``A_d x̂ + f_d − x_ss``, the predicted deviation at ``u = 0``.
    Bd : (n, m)
    x_pred0 : (n,)
        ``A_d x̂ + f_d`` (the state constraints (20)).
    x_min, x_max : (n,)
        State bounds of (20), ``±inf`` where unbounded.
    qx_norm, v_now, alpha3 : float
        ``||Qx (x̂ − x_ss)||_∞``, ``||P (x̂ − x_ss)||_∞`` and ``α3``.
    u_ss, u_min, u_max, du_max, u_prev : (m,)
        Steady-state input, box (3), rate bound per sample (5), previous computed control.
    ramp : float
        Bound (18) on λ (``inf``: none).
    h_plus, h_minus : (p,)
        ``h_W(P_j)`` and ``h_W(−P_j)``.
    r_weight, lam_weight, lam_bar_weight : float
        ``R``, ``Λ`` (``Λ = c·I``) and ``Λ̄``.
    """

    P: np.ndarray
    px: np.ndarray
    z0: np.ndarray
    Bd: np.ndarray
    x_pred0: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    qx_norm: float
    v_now: float
    alpha3: float
    u_ss: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    du_max: np.ndarray
    u_prev: np.ndarray
    ramp: float
    h_plus: np.ndarray
    h_minus: np.ndarray
    r_weight: float
    lam_weight: float
    lam_bar_weight: float

    def __post_init__(self) -> None:
        p, n = self.P.shape
        m = self.Bd.shape[1] if self.Bd.ndim == 2 else -1
        if self.Bd.shape != (n, m) or m < 1:
            raise ConfigError(f"VectorProblem2.Bd must have shape ({n}, m), got {self.Bd.shape}")
        for name in ("z0", "x_pred0", "x_min", "x_max"):
            if np.shape(getattr(self, name)) != (n,):
                raise ConfigError(f"VectorProblem2.{name} must have shape ({n},)")
        for name in ("u_ss", "u_min", "u_max", "du_max", "u_prev"):
            if np.shape(getattr(self, name)) != (m,):
                raise ConfigError(f"VectorProblem2.{name} must have shape ({m},), got "
                                  f"{np.shape(getattr(self, name))}")  # fmt: skip
        for name in ("h_plus", "h_minus"):
            if np.shape(getattr(self, name)) != (p,):
                raise ConfigError(f"VectorProblem2.{name} must have shape ({p},)")
        if not (np.all(np.isfinite(self.u_min)) and np.all(np.isfinite(self.u_max))):
            raise ConfigError("VectorProblem2.u_min and u_max must be finite (the box (3))")
        if np.any(self.du_max < 0):
            raise ConfigError(f"VectorProblem2.du_max must be >= 0, got {self.du_max!r}")

    @property
    def n_inputs(self) -> int:
        return int(self.Bd.shape[1])


def build_vector_problem2(
    weights: Problem2Weights,
    *,
    x_hat: Any,
    Ad: Any,
    Bd: Any,
    fd: Any,
    x_ss: Any,
    u_ss: Any,
    u_min: Any,
    u_max: Any,
    du_max: Any,
    x_min: Any,
    x_max: Any,
    wu: Any = None,
    wx_lo: Any = None,
    wx_hi: Any = None,
    u_prev: Any,
    q: float,
    ramp: float = math.inf,
    support: Any = None,
) -> VectorProblem2:
    """One step's Problem 2 for one run with ``m`` inputs: the measurement ``x_hat`` (n,), the
    prediction model ``Ad`` (n, n), ``Bd`` (n, m), ``fd`` (n,), the steady state (``x_ss`` (n,),
    ``u_ss`` (m,)), the box (3), the rate per sample (5) (each a scalar or (m,)), the state
    bounds (20) ((n,), ``±inf`` allowed), ``W`` as the half-widths ``wu`` (m,) of Wu and the box
    ``[wx_lo, wx_hi]`` (n,) of Wx (11) — or directly as its ``support`` (2p,) in the rows +P
    then −P (:func:`support_w`) —, the previous control ``u_prev`` (m,), ``q`` of
    ``α3 = q·||P (x̂ − x_ss)||_∞`` and the ramp (18)."""
    P = weights.P
    x = np.asarray(x_hat, dtype=float)
    A = np.asarray(Ad, dtype=float)
    B = np.asarray(Bd, dtype=float)
    if B.ndim != 2:
        raise ConfigError(f"Bd must have shape (n, m), got {B.shape}")
    m = B.shape[1]

    def inputs(name: str, value: Any) -> np.ndarray:
        try:
            return np.broadcast_to(np.asarray(value, dtype=float), (m,)).copy()
        except ValueError as exc:
            raise ConfigError(f"{name} must be a number or have {m} entries") from exc

    xs = np.asarray(x_ss, dtype=float)
    x_pred0 = A @ x + np.asarray(fd, dtype=float)
    dev = x - xs
    v_now = float(np.abs(P @ dev).max())
    if support is None:
        support = support_w(np.vstack([P, -P]), B, inputs("wu", wu), wx_lo, wx_hi)
    support = np.asarray(support, dtype=float)
    p = P.shape[0]
    return VectorProblem2(
        P=P, px=weights.px, z0=x_pred0 - xs, Bd=B, x_pred0=x_pred0,
        x_min=np.broadcast_to(np.asarray(x_min, dtype=float), x.shape).copy(),
        x_max=np.broadcast_to(np.asarray(x_max, dtype=float), x.shape).copy(),
        qx_norm=float(np.abs(weights.qx @ dev).max()), v_now=v_now,
        alpha3=float(check_nonnegative("q", q)) * v_now, u_ss=inputs("u_ss", u_ss),
        u_min=inputs("u_min", u_min), u_max=inputs("u_max", u_max),
        du_max=inputs("du_max", du_max), u_prev=inputs("u_prev", u_prev), ramp=float(ramp),
        h_plus=support[:p], h_minus=support[p:], r_weight=weights.r_weight,
        lam_weight=weights.lam_weight, lam_bar_weight=weights.lam_bar_weight,
    )  # fmt: skip


def evaluate_vector(problem: VectorProblem2, u: Any) -> tuple[float, float, float]:
    """``(cost (24), λ, λ_W)`` of Problem 2 at the input ``u`` (m,), with the λ's minimised out
    (``λ = max(0, ·)`` of (22) and (23)); the ramp and the constraints are not checked."""
    d = problem
    z = d.z0 + d.Bd @ np.asarray(u, dtype=float)
    pz = d.P @ z
    lam = max(0.0, float(np.abs(pz).max()) - d.v_now + d.alpha3)
    g = max(float((pz + d.h_plus).max()), float((-pz + d.h_minus).max()))
    lam_w = max(0.0, g - d.v_now + d.alpha3)
    eps1 = float(np.abs(d.px @ z).max()) + d.qx_norm
    eps2 = d.r_weight * float(np.abs(np.asarray(u, dtype=float) - d.u_ss).max())
    return eps1 + eps2 + d.lam_weight * lam_w + d.lam_bar_weight * lam, lam, lam_w


def hold_input_vector(problem: VectorProblem2) -> np.ndarray:
    """The fallback input (docs/method.md §6.4) per input: closest to ``u_ss`` within the rate
    bound, then the box (the box wins when the two conflict)."""
    d = problem
    return np.clip(np.clip(d.u_ss, d.u_prev - d.du_max, d.u_prev + d.du_max), d.u_min, d.u_max)


@dataclass(frozen=True, slots=True, kw_only=True)
class VectorSolution:
    """One run's answer: the input ``u`` (m,), ``λ*``, ``λ_W``, the cost, the status of the
    original problem, the fallback used and Clarabel's iterations."""

    u: np.ndarray
    lam: float
    lam_w: float
    cost: float
    status: Status
    fallback: Fallback
    work: int


@dataclass(slots=True)
class _Lp:
    problem: Any  # cvxpy.Problem (cvxpy ships no types)
    params: dict[str, Any]
    u: Any


@dataclass(frozen=True, slots=True, kw_only=True)
class VectorCvxpySolver:
    """Problem 2 with ``m`` inputs in cvxpy (DPP, built once per shape), solved by a fresh
    Clarabel solver per call (no warm start: an answer is a function of its data), with the
    fallback of docs/method.md §6.4. Tolerances as
    :class:`ncsverify.control.problem2.CvxpySolver`'s."""

    solver: str = "CLARABEL"
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def build(self, n: int, m: int, p: int, nx: int, lo_mask: tuple, hi_mask: tuple,
              with_ramp: bool) -> _Lp:  # fmt: skip
        """The DPP problem of one shape (cached)."""
        key = (n, m, p, nx, lo_mask, hi_mask, with_ramp)
        if key in self._cache:
            return self._cache[key]
        import cvxpy as cp

        u = cp.Variable(m, name="u")
        lam = cp.Variable(nonneg=True, name="lam")
        lam_w = cp.Variable(nonneg=True, name="lam_w")
        eps = cp.Variable(4, name="eps")
        prm = {
            "pxz": cp.Parameter(nx), "pxb": cp.Parameter((nx, m)), "qx": cp.Parameter(),
            "r": cp.Parameter(nonneg=True), "ru_ss": cp.Parameter(m),
            "lw": cp.Parameter(nonneg=True), "lb": cp.Parameter(nonneg=True),
            "pz": cp.Parameter(p), "pb": cp.Parameter((p, m)), "c0": cp.Parameter(),
            "hp": cp.Parameter(p), "hm": cp.Parameter(p), "u_min": cp.Parameter(m),
            "u_max": cp.Parameter(m), "u_prev": cp.Parameter(m),
            "du": cp.Parameter(m, nonneg=True),
        }  # fmt: skip
        pu = prm["pz"] + prm["pb"] @ u
        cons = [
            prm["pxz"] + prm["pxb"] @ u + prm["qx"] <= eps[0],  # (25a)
            -prm["pxz"] - prm["pxb"] @ u + prm["qx"] <= eps[0],
            prm["r"] * u - prm["ru_ss"] <= eps[1],  # (25b), per input
            -(prm["r"] * u - prm["ru_ss"]) <= eps[1],
            prm["lw"] * lam_w <= eps[2],  # (25c) with max_e λ^e = λ_W
            prm["lb"] * lam <= eps[3],  # (25d)
            pu + prm["c0"] <= lam,  # (22)
            -pu + prm["c0"] <= lam,
            pu + prm["hp"] + prm["c0"] <= lam_w,  # (23), support form
            -pu + prm["hm"] + prm["c0"] <= lam_w,
            prm["u_min"] <= u,  # (20), per input
            u <= prm["u_max"],
            u - prm["u_prev"] <= prm["du"],
            prm["u_prev"] - u <= prm["du"],
        ]
        n_lo, n_hi = sum(lo_mask), sum(hi_mask)
        if n_hi:
            prm["xp_hi"], prm["x_max"] = cp.Parameter(n_hi), cp.Parameter(n_hi)
            prm["b_hi"] = cp.Parameter((n_hi, m))
            cons.append(prm["xp_hi"] + prm["b_hi"] @ u <= prm["x_max"])
        if n_lo:
            prm["xp_lo"], prm["x_min"] = cp.Parameter(n_lo), cp.Parameter(n_lo)
            prm["b_lo"] = cp.Parameter((n_lo, m))
            cons.append(prm["xp_lo"] + prm["b_lo"] @ u >= prm["x_min"])
        if with_ramp:
            prm["ramp"] = cp.Parameter()
            cons.append(lam <= prm["ramp"])  # (18)
        prob = cp.Problem(cp.Minimize(cp.sum(eps)), cons)
        if not prob.is_dpp():  # a construction bug, not a user error
            raise AssertionError("the several-input Problem 2 LP is not DPP")
        lp = _Lp(problem=prob, params=prm, u=u)
        self._cache[key] = lp
        return lp

    def _solve_once(self, d: VectorProblem2, with_ramp: bool) -> tuple[Status, np.ndarray, int]:
        import cvxpy as cp

        lo_mask = tuple(bool(v) for v in np.isfinite(d.x_min))
        hi_mask = tuple(bool(v) for v in np.isfinite(d.x_max))
        lp = self.build(d.z0.shape[0], d.n_inputs, d.P.shape[0], d.px.shape[0], lo_mask,
                        hi_mask, with_ramp)  # fmt: skip
        pr = lp.params
        values = {
            "pxz": d.px @ d.z0, "pxb": d.px @ d.Bd, "qx": d.qx_norm, "r": d.r_weight,
            "ru_ss": d.r_weight * d.u_ss, "lw": d.lam_weight, "lb": d.lam_bar_weight,
            "pz": d.P @ d.z0,
            "pb": d.P @ d.Bd, "c0": d.alpha3 - d.v_now, "hp": d.h_plus, "hm": d.h_minus,
            "u_min": d.u_min, "u_max": d.u_max, "u_prev": d.u_prev, "du": d.du_max,
        }  # fmt: skip
        lo, hi = np.array(lo_mask, dtype=bool), np.array(hi_mask, dtype=bool)
        if hi.any():
            values.update(xp_hi=d.x_pred0[hi], b_hi=d.Bd[hi], x_max=d.x_max[hi])
        if lo.any():
            values.update(xp_lo=d.x_pred0[lo], b_lo=d.Bd[lo], x_min=d.x_min[lo])
        if with_ramp:
            values["ramp"] = d.ramp
        for name, value in values.items():
            pr[name].value = value
        nan = np.full(d.n_inputs, np.nan)
        try:
            with warnings.catch_warnings():
                # cvxpy warns on inaccurate solutions; the status map records them instead.
                warnings.simplefilter("ignore", UserWarning)
                lp.problem.solve(solver=self.solver, warm_start=False, tol_feas=1e-10,
                                 tol_gap_abs=1e-10, tol_gap_rel=1e-10)  # fmt: skip
        except cp.SolverError:
            return Status.SOLVER_ERROR, nan, 0
        status = _map_cvxpy_status(lp.problem.status)
        iters = int(lp.problem.solver_stats.num_iters or 0)
        if status != Status.OPTIMAL:
            return status, nan, iters
        u = np.asarray(lp.u.value, dtype=float).reshape(d.n_inputs)
        # The interior-point answer meets (20) to Clarabel's feasibility tolerance only; the
        # box (3) and the rate bound (5) are hard (I1), so u is projected on them (a move
        # within that tolerance; the box wins where the two conflict, as in §6.4's fallback).
        u = np.clip(np.clip(u, d.u_prev - d.du_max, d.u_prev + d.du_max), d.u_min, d.u_max)
        return status, u, iters

    def solve(self, problem: VectorProblem2) -> VectorSolution:
        """Solve Problem 2; when it is not solved to optimality, the same problem without the
        ramp (18), and then the hold input (docs/method.md §6.4). The status is the original
        problem's."""
        with_ramp = bool(np.isfinite(problem.ramp))
        status, u, work = self._solve_once(problem, with_ramp)
        fallback = Fallback.NONE
        if status != Status.OPTIMAL:
            second, u, extra = (self._solve_once(problem, False) if with_ramp
                                else (status, u, 0))  # fmt: skip
            work += extra
            fallback = Fallback.NO_RAMP if second == Status.OPTIMAL else Fallback.HOLD_SS
            if fallback == Fallback.HOLD_SS:
                u = hold_input_vector(problem)
        cost, lam, lam_w = evaluate_vector(problem, u)
        return VectorSolution(u=u, lam=lam, lam_w=lam_w, cost=cost, status=status,
                              fallback=fallback, work=work)  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class VectorMpcState:
    """The several-input MPC's memory: the last control ``u_prev`` (m,), ``λ*_{k−1}`` and the
    steps ``k`` since the ramp's re-initialisation (docs/method.md §6, ramp (18))."""

    u_prev: np.ndarray
    lam_prev: float = 0.0
    k: int = 1


@dataclass(frozen=True, slots=True, kw_only=True)
class VectorOneStepMpc:
    """The robust one-step MPC (Problem 2 with the ramp (18)) for ``m`` inputs, one run.

    ``weights`` holds ``P`` and the cost weights; ``rho``, ``delta``, ``m_horizon`` the ramp
    (18), ``q`` of ``α3 = q·||P (x̂ − x_ss)||_∞`` (docs/method.md §6 "Decision α3").
    """

    weights: Problem2Weights
    rho: float = 0.99
    delta: float = 15000.0
    m_horizon: int = 5
    q: float = 0.02
    solver: VectorCvxpySolver = field(default_factory=VectorCvxpySolver)

    def step(
        self, state: VectorMpcState, *, reference_changed: bool = False, **problem: Any
    ) -> tuple[VectorMpcState, VectorSolution, VectorProblem2]:
        """One sample: re-initialise the ramp where the reference changed, build and solve
        Problem 2 (``problem``: the keywords of :func:`build_vector_problem2` besides
        ``u_prev``, ``q`` and ``ramp``), and advance the ramp."""
        k = 1 if reference_changed else state.k
        lam_prev = 0.0 if reference_changed else state.lam_prev
        ramp = float(ramp_bound(np.array([lam_prev]), np.array([k]), rho=self.rho,
                                m=self.m_horizon, delta=self.delta)[0])  # fmt: skip
        data = build_vector_problem2(self.weights, u_prev=state.u_prev, q=self.q, ramp=ramp,
                                     **problem)  # fmt: skip
        sol = self.solver.solve(data)
        return VectorMpcState(u_prev=sol.u, lam_prev=sol.lam, k=k + 1), sol, data


@dataclass(frozen=True, slots=True, kw_only=True)
class VectorMpcController:
    """:class:`VectorOneStepMpc` as a batched :class:`~ncsverify.control.base.Controller`
    (what the closed-loop simulator calls): per sample, Problem 2 of every run from the
    :class:`~ncsverify.control.base.StepInput` with an input axis (``Bd`` (R, n, m),
    ``u_ss`` (R, m), the box and rate (m,), the support of W (R, 2p)), solved run by run (a
    fresh Clarabel solve each: an answer is a function of its run's data, whatever the batch).
    Its memory is :class:`~ncsverify.control.base.ControllerState` with ``u_prev`` (R, m)."""

    weights: Problem2Weights
    rho: float = 0.99
    delta: float = 15000.0
    m_horizon: int = 5
    q: float = 0.02
    solver: VectorCvxpySolver = field(default_factory=VectorCvxpySolver)

    def initial_state(self, n_runs: int, u0: Any) -> ControllerState:
        """``u_prev`` = ``u0`` (R, m), the ramp re-initialised (``k = 1``, ``λ*_0 = 0``)."""
        u = np.atleast_2d(np.asarray(u0, dtype=float))
        return ControllerState(
            u_prev=np.broadcast_to(u, (n_runs, u.shape[-1])).copy(), lam_prev=np.zeros(n_runs),
            k=np.ones(n_runs, dtype=np.int64),
        )  # fmt: skip

    def step(
        self, state: ControllerState, inputs: StepInput
    ) -> tuple[ControllerState, DecisionRecord]:
        """One sample for every run: the ramp (18) re-initialised where the reference
        changed, Problem 2 built and solved per run (:class:`VectorOneStepMpc`'s steps)."""
        R = inputs.x_hat.shape[0]
        changed = np.broadcast_to(np.asarray(inputs.reference_changed, dtype=bool), (R,))
        k = np.where(changed, 1, state.k)
        lam_prev = np.where(changed, 0.0, state.lam_prev)
        ramp = ramp_bound(lam_prev, k, rho=self.rho, m=self.m_horizon, delta=self.delta)
        if inputs.w_support is None:
            raise ConfigError("VectorMpcController needs the support of W (StepInput.w_support)")
        m = state.u_prev.shape[1]
        u = np.empty((R, m))
        lam, lam_w, cost = np.empty(R), np.empty(R), np.empty(R)
        status, fallback = np.empty(R, dtype=np.int8), np.empty(R, dtype=np.int8)
        work, seconds = np.zeros(R, dtype=np.int64), np.zeros(R)
        for r in range(R):
            t0 = time.perf_counter()
            data = build_vector_problem2(
                self.weights, x_hat=inputs.x_hat[r], Ad=inputs.Ad[r], Bd=inputs.Bd[r],
                fd=inputs.fd[r], x_ss=inputs.x_ss[r], u_ss=inputs.u_ss[r], u_min=inputs.u_min,
                u_max=inputs.u_max, du_max=inputs.du_max, x_min=inputs.x_min,
                x_max=inputs.x_max, u_prev=state.u_prev[r], q=self.q, ramp=float(ramp[r]),
                support=inputs.w_support[r],
            )  # fmt: skip
            sol = self.solver.solve(data)
            seconds[r] = time.perf_counter() - t0
            u[r], lam[r], lam_w[r], cost[r] = sol.u, sol.lam, sol.lam_w, sol.cost
            status[r], fallback[r], work[r] = int(sol.status), int(sol.fallback), sol.work
        record = DecisionRecord(u=u, lam=lam, ramp=ramp, lam_w=lam_w, cost=cost,
                                status=status, fallback=fallback, solve_time_s=seconds,
                                work=work, k=k)  # fmt: skip
        return ControllerState(u_prev=u, lam_prev=lam, k=k + 1), record


@dataclass(frozen=True, slots=True, kw_only=True)
class VectorDesign:
    """The offline design of the method for a plant with ``m`` inputs (:func:`design_inputs`).

    Attributes
    ----------
    clf : ClfDesign
        ``K`` (m, n), ``P`` and ``ρ_V`` (docs/method.md §6.1).
    wu : (m,)
        Half-widths of the box Wu (4)/(6).
    a_max, b_max : int
        ``⌈τmax/Ts⌉`` of the actuator and the sensor channel.
    """

    clf: ClfDesign
    wu: np.ndarray
    a_max: int
    b_max: int


def design_inputs(
    Ad: Any, Bd: Any, *, Ts_s: float, x_ss: Any, u_ss: Any, u_min: Any, u_max: Any,
    du_max_per_s: Any = math.inf, x_min: Any = -math.inf, x_max: Any = math.inf,
    tau_max_sc_s: float, tau_max_ca_s: float, Q: Any = None, R: Any = 1.0,
    max_entry: float = 1e4,
) -> VectorDesign:  # fmt: skip
    """Design the method offline for the ZOH model ``Ad`` (n, n), ``Bd`` (n, m) at ``Ts_s``
    (``ncsverify.plant.affine.discretize_zoh``) and the design reference's steady state
    (:func:`steady_state_inputs`), refusing with the reason where an assumption fails
    (docs/method.md §6.1.2): an unstable mode no input reaches (no CLF certificate), and a
    steady state outside the input box or the state bounds (Problem 2 tracks it; one the input
    cannot hold can never be reached, docs/method.md §6.3).

    ``u_min``, ``u_max``, ``du_max_per_s`` are scalars or (m,) (the rate in input units per
    second); ``x_min``, ``x_max`` scalars or (n,); the delay bounds in seconds.
    """
    A = check_array("Ad", Ad, shape=(None, None))
    n = A.shape[0]
    B = check_array("Bd", np.asarray(Bd, dtype=float).reshape(n, -1), shape=(n, None))
    m = B.shape[1]
    ts = check_positive("Ts_s", Ts_s)
    box = {name: np.broadcast_to(np.asarray(v, dtype=float), (m,)).copy()
           for name, v in (("u_min", u_min), ("u_max", u_max), ("du_max_per_s", du_max_per_s))}
    bounds = {name: np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy()
              for name, v in (("x_min", x_min), ("x_max", x_max))}  # fmt: skip
    if not (np.all(np.isfinite(box["u_min"])) and np.all(box["u_min"] < box["u_max"])):
        raise ConfigError(f"u_min must be finite and below u_max per input, got "
                          f"{box['u_min']}, {box['u_max']}")  # fmt: skip
    clf = synthesize_clf_inputs(A, B, Q=Q, R=R, max_entry=max_entry)
    xs = check_array("x_ss", x_ss, shape=(n,))
    us = check_array("u_ss", u_ss, shape=(m,))
    outside = np.flatnonzero((us < box["u_min"]) | (us > box["u_max"]))
    if outside.size:
        i = int(outside[0])
        raise ConfigError(
            f"the steady state needs input {i} at u_ss = {us[i]:.6g}, outside its box "
            f"[{box['u_min'][i]:g}, {box['u_max'][i]:g}]; the method tracks a steady state the "
            f"input can hold (docs/method.md §6.3)"
        )
    outside = np.flatnonzero((xs < bounds["x_min"]) | (xs > bounds["x_max"]))
    if outside.size:
        i = int(outside[0])
        raise ConfigError(
            f"the steady state has state {i} = {xs[i]:.6g}, outside the state bounds "
            f"[{bounds['x_min'][i]:g}, {bounds['x_max'][i]:g}]"
        )
    a_max = delay_steps(tau_max_ca_s, ts)
    b_max = delay_steps(tau_max_sc_s, ts)
    wu = forward_box(box["u_min"], box["u_max"], box["du_max_per_s"] * ts, a_max)
    return VectorDesign(clf=clf, wu=wu, a_max=a_max, b_max=b_max)
