"""Baseline controller for comparison: saturated, rate-limited LQR with steady-state feedforward.

``u_k = clip_box(clip_rate(u_ss + K (x̂_k − x_ss)))`` with the same box (3) and rate bound (5) as
the MPC (the box wins when the two conflict, as in the MPC's fallback). No disturbance model, no
CLF constraint: it shows what Problem 2's delay compensation adds. It implements
:class:`ncsverify.control.base.Controller` and reads only part of the
:class:`~ncsverify.control.base.StepInput` (not the prediction model or ``W``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ncsverify._linalg import rows_dot_in_order
from ncsverify._validation import check_int
from ncsverify.control.base import ControllerState, DecisionRecord, StepInput
from ncsverify.control.problem2 import Fallback, Status
from ncsverify.errors import ConfigError

__all__ = ["SaturatedLqr"]


@dataclass(frozen=True, slots=True, kw_only=True)
class SaturatedLqr:
    """Saturated, rate-limited state feedback around the reference's steady state.

    Attributes
    ----------
    K : ndarray (n,)
        Gain with ``u = u_ss + K (x − x_ss)`` (e.g. ``ClfDesign.K``).
    """

    K: np.ndarray

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.ndim != 1 or not np.all(np.isfinite(K)):
            raise ConfigError(f"SaturatedLqr.K must be a finite (n,) vector, got {self.K!r}")
        object.__setattr__(self, "K", K)

    def initial_state(self, n_runs: int, u0: float | np.ndarray) -> ControllerState:
        r = check_int("n_runs", n_runs, minimum=1)
        return ControllerState(
            u_prev=np.broadcast_to(np.asarray(u0, dtype=float), (r,)).copy(),
            lam_prev=np.full(r, np.nan),
            k=np.ones(r, dtype=np.int64),
        )

    def step(
        self, state: ControllerState, inputs: StepInput
    ) -> tuple[ControllerState, DecisionRecord]:
        """One batched step; see the module docstring. Reads ``x_hat``, ``x_ss``, ``u_ss``, the
        box and rate bound and ``reference_changed`` of ``inputs``."""
        t0 = time.perf_counter()
        x_hat = np.atleast_2d(np.asarray(inputs.x_hat, dtype=float))
        r = x_hat.shape[0]
        u_min, u_max, du = (
            np.broadcast_to(np.asarray(v, dtype=float), (r,))
            for v in (inputs.u_min, inputs.u_max, inputs.du_max)
        )
        u_ss = np.broadcast_to(np.asarray(inputs.u_ss, dtype=float), (r,))
        # Summed in index order, not by BLAS (whose blocking depends on R): a run's u is then
        # the same bits in any batch.
        raw = u_ss + rows_dot_in_order(x_hat - inputs.x_ss, self.K[None, :])[:, 0]
        u = np.clip(np.clip(raw, state.u_prev - du, state.u_prev + du), u_min, u_max)
        changed = np.broadcast_to(np.asarray(inputs.reference_changed, dtype=bool), (r,))
        k = np.where(changed, 1, state.k)
        nan = np.full(r, np.nan)
        dt = (time.perf_counter() - t0) / r
        record = DecisionRecord(
            u=u,
            lam=nan,
            ramp=nan,
            lam_w=nan,
            cost=nan,
            status=np.full(r, Status.OPTIMAL, dtype=np.int8),
            fallback=np.full(r, Fallback.NONE, dtype=np.int8),
            solve_time_s=np.full(r, dt),
            work=np.zeros(r, dtype=np.int64),
            k=k,
        )
        return ControllerState(u_prev=u, lam_prev=nan, k=k + 1), record
