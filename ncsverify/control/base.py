"""The controller contract: what a controller is given each sample and what it returns.

The closed-loop simulator (:func:`ncsverify.sim.engine.simulate_loop`) calls a
:class:`Controller` once per sampling instant ``t_k`` for all ``R`` runs at once: it hands over a
:class:`StepInput` (what the controller node may know at ``t_k``: the newest measurement it
received and that measurement's sample index, the reference, the prediction model the node's
offline design picked for the measured piece, the constraints and the disturbance set ``W``)
together with the controller's own memory (:class:`ControllerState`, returned by the previous
step), and gets back the new memory and a :class:`DecisionRecord` (the control to send and what
the verifier checks about it). A step must be pure: the same state and inputs give the same
decision, bit for bit, whatever the other runs in the batch (docs/develop.md "Bit identity").

Implementations: :class:`ncsverify.control.mpc.OneStepMpc` (Problem 2) and
:class:`ncsverify.control.baseline.SaturatedLqr` (the smallest example).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["Controller", "ControllerState", "DecisionRecord", "StepInput"]


@dataclass(frozen=True, slots=True, kw_only=True)
class StepInput:
    """What the controller may know at sample ``k``, arrays over runs ``R`` (``n`` states).

    Built by the simulator each sample (no checks here: it runs in the inner loop).

    Attributes
    ----------
    k : int
        The sample index (``t_k = k Ts``).
    x_hat : (R, n)
        The newest measurement received, ``x̂_k = x(t_{m_k})``, as the controller predicts from
        it (the open-mode reading of docs/method.md §6.5 applied in the pieces the plant's
        ``reset_on_exit`` marks, when the design uses it).
    meas_index : (R,) int
        Its sample index ``m_k`` (−1: the state before the start); its age is ``k − m_k``
        samples, at most ``⌈τsc/Ts⌉`` when no message is lost (docs/method.md §4).
    reference : (R,)
        The reference at ``t_k`` (drivetrain: vehicle speed in km/h).
    reference_changed : (R,) bool
        Whether the reference differs from the one at ``t_{k−1}`` (false at ``k = 0``).
    x_ss, u_ss : (R, n), (R,)
        Steady state of the reference in the nominal model (docs/method.md §6.3).
    Ad, Bd, fd : (R, n, n), (R, n), (R, n)
        Discrete prediction model of the measured piece (docs/method.md §3), open-mode reading
        applied.
    u_min, u_max : float
        Input box (3).
    du_max : float
        Rate bound per sample ``uΔ`` (5).
    x_min, x_max : (n,)
        State bounds (20), ``±inf`` where unbounded.
    w_support : (R, 2p) or None
        Support of ``W`` (12) in the rows ``+P_j`` then ``−P_j`` of the design's CLF matrix
        (:func:`ncsverify.disturbance.w_support_pm`); ``None``: ``W = {0}``.
    w_vertices : (R, E, n) or None
        Vertices of ``W`` when known (the cvxpy vertex form and tests; the simulator passes
        ``None``).

    With m > 1 inputs (docs/method.md §6.1.2) ``u_ss`` is (R, m), ``Bd`` (R, n, m) and
    ``u_min``, ``u_max``, ``du_max`` are (m,) arrays; a controller returns ``u`` (R, m).
    """

    k: int
    x_hat: np.ndarray
    meas_index: np.ndarray
    reference: np.ndarray
    reference_changed: np.ndarray
    x_ss: np.ndarray
    u_ss: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    fd: np.ndarray
    u_min: float
    u_max: float
    du_max: float
    x_min: np.ndarray
    x_max: np.ndarray
    w_support: np.ndarray | None = None
    w_vertices: np.ndarray | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerState:
    """Controller memory between steps, arrays over runs ``R``.

    Attributes
    ----------
    u_prev : ndarray (R,)
        Last computed control ``u_{k−1}`` (rate bound (5)).
    lam_prev : ndarray (R,)
        ``λ*_{k−1}`` for the ramp (18) (NaN for controllers without one).
    k : ndarray (R,) int
        Step index since the last re-initialisation to use at the next step (≥ 1).
    """

    u_prev: np.ndarray
    lam_prev: np.ndarray
    k: np.ndarray


@dataclass(frozen=True, slots=True, kw_only=True)
class DecisionRecord:
    """What the controller decided at one step, arrays over runs ``R``.

    Attributes
    ----------
    u : ndarray (R,)
        Control sent, input units.
    lam : ndarray (R,)
        λ*_k of (22) (NaN for the baseline).
    ramp : ndarray (R,)
        Bound (18) in force at this step (NaN for the baseline).
    lam_w : ndarray (R,)
        ``max_e λ^e`` of (23) (support form, see problem2).
    cost : ndarray (R,)
        Objective (24) at ``u``.
    status, fallback : ndarray (R,) int8
        :class:`~ncsverify.control.problem2.Status` and ``Fallback`` codes.
    solve_time_s : ndarray (R,)
        Solver wall time per run.
    work : ndarray (R,) int64
        Deterministic work of the solve (``Problem2Solution.work``; 0 for a controller
        without a solver).
    k : ndarray (R,) int
        Steps since the last re-initialisation (1 = re-initialised at this step).
    """

    u: np.ndarray
    lam: np.ndarray
    ramp: np.ndarray
    lam_w: np.ndarray
    cost: np.ndarray
    status: np.ndarray
    fallback: np.ndarray
    solve_time_s: np.ndarray
    work: np.ndarray
    k: np.ndarray


class Controller(Protocol):
    """What the simulator calls: an initial state, then one batched step per sample."""

    def initial_state(self, n_runs: int, u0: float | np.ndarray) -> ControllerState:
        """Memory before the first step; ``u0`` (scalar or (R,)) is ``u_{−1}``."""
        ...

    def step(
        self, state: ControllerState, inputs: StepInput
    ) -> tuple[ControllerState, DecisionRecord]:
        """One sample for every run: the new memory and the decision."""
        ...
