"""The one-step-ahead robust MPC of the paper (Algorithm 1, Problem 2, ramp (18)), batched.

The caller (the closed-loop simulator) owns timing, the mode of ``x̂`` and the disturbance set; per
step it hands over the prediction model of the current mode, the steady state of the reference and
the support of ``W`` (12). The open-mode decision of docs/method.md §6.5 is the caller's too
(:func:`freeze_state_in_prediction` helps).

**Ramp (18), decisions.** ``k`` counts steps since the last re-initialisation (``k = 1`` on the
first step after it). The ramp is re-initialised at the first step and at every step whose
``reference_changed`` is true, with ``λ*_0 := 0``: the bound restarts at ``ρ^{1/M} Δ``
independently of the relaxation used for the old reference (``Δ`` is sized for the jump of ``V``
that a new steady state causes), so a segment's ramp depends only on that segment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from ncsverify._linalg import rows_times
from ncsverify._validation import check_in_range, check_int, check_nonnegative
from ncsverify.control.base import ControllerState, DecisionRecord, StepInput
from ncsverify.control.problem2 import (
    Problem2Data,
    Problem2Solver,
    Problem2Weights,
    build_problem2,
    get_solver,
    ramp_bound,
)
from ncsverify.errors import ConfigError

__all__ = ["OneStepMpc", "freeze_state_in_prediction"]


def _mat(name: str, value: npt.ArrayLike, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = arr * np.eye(n)
    if arr.ndim != 2 or arr.shape[1] != n:
        raise ConfigError(
            f"OneStepMpc.{name} must be a scalar or have shape (·, {n}), got {arr.shape}"
        )
    return arr


@dataclass(frozen=True, slots=True, kw_only=True)
class OneStepMpc:
    """Robust one-step MPC with the flexible CLF ``V = ||P x||_∞`` (Problem 2, docs/method.md §6).

    Attributes
    ----------
    P : ndarray (p, n)
        CLF matrix (:func:`ncsverify.control.clf.synthesize_clf`).
    px, qx : float or ndarray (·, n)
        Cost weights of (25a); a scalar means that times identity. Paper: 1e-4, 2e-3.
    r_weight : float
        ``R`` of (25b). Paper: 0.25.
    lam_weight : float
        ``Λ = lam_weight·I`` of (25c). Paper: 0.01.
    lam_bar_weight : float
        ``Λ̄`` of (25d). Paper: 1.
    rho, delta, m_horizon
        ``ρ``, ``Δ``, ``M`` of (18). Paper: 0.99, 15000, 5.
    q : float
        ``α3 = q·||P (x̂ − x_ss)||_∞`` (docs/method.md §6 "Decision α3"), default 0.02.
    solver : str
        ``"exact"`` (default) or ``"cvxpy"``.
    """

    P: np.ndarray
    px: np.ndarray | float = 1e-4
    qx: np.ndarray | float = 2e-3
    r_weight: float = 0.25
    lam_weight: float = 0.01
    lam_bar_weight: float = 1.0
    rho: float = 0.99
    delta: float = 15000.0
    m_horizon: int = 5
    q: float = 0.02
    solver: str = "exact"
    _solver: Problem2Solver = field(init=False, repr=False, compare=False)
    _weights: Problem2Weights = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        P = np.asarray(self.P, dtype=float)
        if P.ndim != 2 or np.linalg.matrix_rank(P) < P.shape[1]:
            raise ConfigError(f"OneStepMpc.P must be (p, n) with full column rank, got {P.shape}")
        n = P.shape[1]
        # Private read-only copies: the design is frozen.
        mats = {"P": P, "px": _mat("px", self.px, n), "qx": _mat("qx", self.qx, n)}
        own = {}
        for name, value in mats.items():
            own[name] = np.array(value, dtype=float)
            own[name].setflags(write=False)
            object.__setattr__(self, name, own[name])
        for name in ("r_weight", "lam_weight", "lam_bar_weight", "delta"):
            check_nonnegative(f"OneStepMpc.{name}", getattr(self, name))
        check_in_range("OneStepMpc.rho", self.rho, 0.0, 1.0)
        if self.rho >= 1.0:
            raise ConfigError(f"OneStepMpc.rho must be < 1 (Lemma 1), got {self.rho}")
        check_int("OneStepMpc.m_horizon", self.m_horizon, minimum=1)
        check_in_range("OneStepMpc.q", self.q, 0.0, 1.0)
        object.__setattr__(self, "_solver", get_solver(self.solver))
        object.__setattr__(self, "_weights", Problem2Weights(
            P=own["P"], px=own["px"], qx=own["qx"], r_weight=self.r_weight,
            lam_weight=self.lam_weight, lam_bar_weight=self.lam_bar_weight,
        ))  # fmt: skip

    @property
    def n_x(self) -> int:
        return self.P.shape[1]

    def kernel_problem(self) -> dict[str, Any] | None:
        """What the compiled closed loop (``ncsverify.sim._loop_numba``) needs to take this
        controller's steps itself, or ``None`` where it cannot reproduce :meth:`step` bit for
        bit: a solver without a compiled per-run kernel (``kernel_settings``), or a zero
        weight of λ or λ_W (the exact solver then completes λ in numpy).

        Keys: ``P``, ``px``, ``qx``, ``q_alpha`` (α3 = q V_now), ``rw``, ``lw``, ``lb`` (the
        weights of (25b)–(25d)), ``root`` (ρ^{1/M} of (18), as :func:`ramp_bound` computes
        it), ``delta``, ``frac`` and ``max_rounds`` (the solver's grid).
        """
        settings = getattr(self._solver, "kernel_settings", None)
        w = self._weights
        if settings is None or not (w.lam_weight > 0 and w.lam_bar_weight > 0):
            return None
        frac, max_rounds = settings()
        return {
            "P": w.P, "px": w.px, "qx": w.qx, "q_alpha": float(self.q),
            "rw": float(w.r_weight), "lw": float(w.lam_weight), "lb": float(w.lam_bar_weight),
            "root": self.rho ** (1.0 / self.m_horizon), "delta": float(self.delta),
            "frac": frac, "max_rounds": int(max_rounds),
        }  # fmt: skip

    def initial_state(self, n_runs: int, u0: float | np.ndarray) -> ControllerState:
        """State before the first step: ramp re-initialised (``k = 1``, ``λ*_0 = 0``)."""
        r = check_int("n_runs", n_runs, minimum=1)
        return ControllerState(
            u_prev=np.broadcast_to(np.asarray(u0, dtype=float), (r,)).copy(),
            lam_prev=np.zeros(r),
            k=np.ones(r, dtype=np.int64),
        )

    def problem(
        self, state: ControllerState, inputs: StepInput
    ) -> tuple[Problem2Data, np.ndarray, np.ndarray]:
        """This step's Problem 2 for every run, with the ramp (18) re-initialised where asked.

        Reads from ``inputs`` the measurement ``x_hat``, the prediction model ``Ad, Bd, fd``
        of its piece, the steady state ``x_ss, u_ss``, the box (3) and rate bound (5), the state
        bounds (20), ``reference_changed`` (re-initialise the ramp) and ``W`` (``w_support``, or
        ``w_vertices``; neither: ``W = {0}``).

        Returns
        -------
        data : Problem2Data
        ramp : (R,) the bound (18) in ``data``
        k : (R,) int, steps since the ramp's re-initialisation
        """
        x_hat = np.atleast_2d(np.asarray(inputs.x_hat, dtype=float))
        r = x_hat.shape[0]
        if state.u_prev.shape != (r,):
            raise ConfigError(f"state holds {state.u_prev.shape[0]} runs, x_hat has {r}")
        changed = np.broadcast_to(np.asarray(inputs.reference_changed, dtype=bool), (r,))
        k = np.where(changed, 1, state.k)
        lam_prev = np.where(changed, 0.0, state.lam_prev)
        ramp = ramp_bound(lam_prev, k, rho=self.rho, m=self.m_horizon, delta=self.delta)
        x_ss = np.broadcast_to(np.asarray(inputs.x_ss, dtype=float), (r, self.n_x))
        v_now = np.abs(rows_times(x_hat - x_ss, self.P)).max(axis=1)  # α3 is made of it
        data = build_problem2(
            self._weights, inputs, u_prev=state.u_prev, alpha3=self.q * v_now, ramp=ramp,
            v_now=v_now,
        )  # fmt: skip
        return data, ramp, k

    def step(
        self, state: ControllerState, inputs: StepInput
    ) -> tuple[ControllerState, DecisionRecord]:
        """Solve :meth:`problem` for every run and advance the ramp."""
        data, ramp, k = self.problem(state, inputs)
        sol = self._solver.solve(data)
        record = DecisionRecord(
            u=sol.u,
            lam=sol.lam,
            ramp=ramp,
            lam_w=sol.lam_w,
            cost=sol.cost,
            status=sol.status,
            fallback=sol.fallback,
            solve_time_s=sol.solve_time_s,
            work=sol.work,
            k=k,
        )
        new_state = ControllerState(u_prev=sol.u, lam_prev=sol.lam, k=k + 1)
        return new_state, record


def freeze_state_in_prediction(
    x_hat: npt.ArrayLike,
    Ad: npt.ArrayLike,
    Bd: npt.ArrayLike,
    fd: npt.ArrayLike,
    *,
    index: int = 0,
    mask: npt.ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Prediction model with state ``index`` reset to 0 and frozen (docs/method.md §6.5, open mode).

    For runs in ``mask`` (default all): ``x̂[index] := 0``, row ``index`` of ``A_d`` becomes the
    unit row, and ``B_d[index] = f_d[index] = 0``, so the prediction keeps that state at 0 (the
    clutch torsion x1 treated as already reset (29) while the clutch is open).

    Returns
    -------
    x_hat, Ad, Bd, fd : copies with shapes (R, n), (R, n, n), (R, n), (R, n)
    """
    x = np.atleast_2d(np.array(x_hat, dtype=float))
    r, n = x.shape
    A = np.broadcast_to(np.asarray(Ad, dtype=float), (r, n, n)).copy()
    B = np.broadcast_to(np.asarray(Bd, dtype=float), (r, n)).copy()
    f = np.broadcast_to(np.asarray(fd, dtype=float), (r, n)).copy()
    m = np.ones(r, dtype=bool) if mask is None else np.broadcast_to(np.asarray(mask, bool), (r,))
    x[m, index] = 0.0
    A[m, index, :] = 0.0
    A[m, index, index] = 1.0
    B[m, index] = 0.0
    f[m, index] = 0.0
    return x, A, B, f
