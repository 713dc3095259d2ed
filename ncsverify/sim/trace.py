"""Traces of a batch of closed-loop runs: every array an invariant or a report needs.

Shapes: ``R`` runs, ``K`` samples, ``n`` states. Per-step arrays are indexed by the sample ``k``
(the interval ``[t_k, t_{k+1})``); states ``X`` by the instant ``t_0 .. t_K``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ncsverify.control.base import DecisionRecord
from ncsverify.errors import ConfigError
from ncsverify.plant.base import Plant, input_shape

__all__ = [
    "CHUNK_MEMORY_BUDGET_BYTES",
    "INPUT_ARRAYS",
    "VERIFICATION_VECTORS",
    "BatchTrace",
    "TraceRecorder",
    "trace_bytes",
    "worst_input",
]

#: Trace memory one worker may hold for a chunk of runs (bytes). A run's full trace takes ~530
#: bytes per sample (drivetrain, n = 5): 1.1 MB for a 10 s run, so 256 runs of 10 s fit in
#: ~270 MB.
CHUNK_MEMORY_BUDGET_BYTES = 300 * 2**20
_BYTES_PER_STATE_STEP = 96  # the (R, K, n) float vectors and X, rounded up
_BYTES_PER_STEP = 160  # the (R, K) scalars, rounded up


def trace_bytes(n_steps: int, n_x: int, n_u: int = 1) -> int:
    """Memory of one run's :class:`BatchTrace` of ``n_steps`` samples, ``n_x`` states and
    ``n_u`` inputs (each input past the first adds the :data:`INPUT_ARRAYS` and a column of
    ``Bd_hat``)."""
    per_input = 8 * (len(INPUT_ARRAYS) + n_x)
    return n_steps * (_BYTES_PER_STEP + _BYTES_PER_STATE_STEP * n_x + (n_u - 1) * per_input)

_STEP_SCALARS = {
    # name: dtype; one value per run and sample
    "u": float, "u_applied": float, "ud_lo": float, "ud_hi": float, "u_ss": float,
    "lam": float, "ramp": float, "lam_w": float, "cost": float,
    "status": np.int8, "fallback": np.int8, "ramp_k": np.int64, "solver_work": np.int64,
    "meas_index": np.int64, "ctrl_index": np.int64, "meas_of_ctrl": np.int64,
    "piece_hat": np.int64, "piece": np.int64, "frozen": bool,
}  # fmt: skip
_STEP_VECTORS = ("x_hat", "xd", "wxc_lo", "wxc_hi", "x_ss", "Bd_hat")
#: Per-step arrays with one value per input: (R, K) for one input, (R, K, m) for m > 1
#: (:func:`~ncsverify.plant.base.input_shape`); ``Bd_hat`` is (R, K, n) or (R, K, n, m).
INPUT_ARRAYS = ("u", "u_applied", "ud_lo", "ud_hi", "u_ss")
#: Whole-run arrays, stored when the loop ends.
_RUN_ARRAYS = ("X", "reference", "tau_sc_s", "tau_ca_s", "u0")
#: Per-step vectors only the verifier needs: derived from the recorded loop afterwards
#: (:func:`ncsverify.sim.verification.add_verification`), never by the loop itself.
VERIFICATION_VECTORS = ("wx_lo", "wx_hi", "pred_error")
def worst_input(values: np.ndarray, n_u: int) -> np.ndarray:
    """Per-input margins reduced to the worst input: ``values`` unchanged for one input, the
    minimum over the trailing input axis for m > 1 (docs/method.md §6.1.2)."""
    return values if n_u == 1 else values.min(axis=-1)


_DECISION_FIELDS = {
    "lam": "lam", "ramp": "ramp", "lam_w": "lam_w", "cost": "cost",
    "status": "status", "fallback": "fallback", "ramp_k": "k", "solver_work": "work",
}  # fmt: skip
_ARRAYS = (*_STEP_SCALARS, *_STEP_VECTORS, *_RUN_ARRAYS, *VERIFICATION_VECTORS)


@dataclass(slots=True, kw_only=True)
class BatchTrace:
    """Recorded loop of R runs (made by :func:`ncsverify.sim.engine.simulate_loop` through a
    :class:`TraceRecorder`; the :data:`VERIFICATION_VECTORS` filled in by
    :func:`ncsverify.sim.verification.add_verification`).

    Per step (R, K): ``u`` computed control u_k; ``u_applied`` input held at t_k; ``ud_lo``,
    ``ud_hi`` the range of ``u^d`` (2) over every value applied in the interval; ``lam`` λ*_k,
    ``ramp`` the bound (18), ``lam_w`` max_e λ^e, ``cost``, ``status``, ``fallback``,
    ``solver_work`` (the solver's deterministic work measure, ``Problem2Solution.work``; 0
    without a solver), ``ramp_k`` (steps since re-initialisation); ``meas_index`` m_k,
    ``ctrl_index`` j_k, ``meas_of_ctrl`` m_{j_k} (−1 = pre-start); ``piece_hat`` the piece of
    x̂_k in the controller's model, ``piece`` the simulated plant's piece at t_{k+1};
    ``frozen`` whether the open-mode prediction (docs/method.md §6.5) was used; ``u_ss``.
    Per step (R, K, n): ``x_hat``; ``xd`` the realised x^d (7); ``wxc_lo``/``wxc_hi`` the
    controller's box (11); ``x_ss``; ``Bd_hat`` the input vector of the controller's prediction
    model; derived afterwards (``None`` until then): ``wx_lo``/``wx_hi`` the box (11) from the
    true history and ``pred_error`` the realised error of the one-step prediction
    x_{k+1} − (A_d x̂_k + B_d u_k + f_d) (I8).
    ``X`` (R, K+1, n): states at t_0..t_K. ``reference`` (R, K). ``tau_sc_s``,
    ``tau_ca_s`` (R, K) realised delays (inf = lost). ``u0`` (R,) the pre-start input u_{-1}.
    ``wu`` the half-width of Wu.

    With m > 1 inputs the :data:`INPUT_ARRAYS` and ``u0`` have a trailing input axis
    ((R, K, m), (R, m)), ``Bd_hat`` is (R, K, n, m) and ``wu`` the (m,) half-widths of the box
    Wu (docs/method.md §6.1.2).
    """

    Ts_s: float
    fidelity: str
    wu: Any
    u: np.ndarray
    u_applied: np.ndarray
    ud_lo: np.ndarray
    ud_hi: np.ndarray
    u_ss: np.ndarray
    lam: np.ndarray
    ramp: np.ndarray
    lam_w: np.ndarray
    cost: np.ndarray
    status: np.ndarray
    fallback: np.ndarray
    ramp_k: np.ndarray
    solver_work: np.ndarray
    meas_index: np.ndarray
    ctrl_index: np.ndarray
    meas_of_ctrl: np.ndarray
    piece_hat: np.ndarray
    piece: np.ndarray
    frozen: np.ndarray
    x_hat: np.ndarray
    xd: np.ndarray
    wxc_lo: np.ndarray
    wxc_hi: np.ndarray
    x_ss: np.ndarray
    Bd_hat: np.ndarray
    X: np.ndarray
    reference: np.ndarray
    tau_sc_s: np.ndarray
    tau_ca_s: np.ndarray
    u0: np.ndarray
    wx_lo: np.ndarray | None = None
    wx_hi: np.ndarray | None = None
    pred_error: np.ndarray | None = None

    @classmethod
    def from_arrays(
        cls, *, Ts_s: float, fidelity: str, wu: Any, arrays: Mapping[str, np.ndarray]
    ) -> BatchTrace:
        """A trace of named arrays (every field; the :data:`VERIFICATION_VECTORS` optional)."""
        unknown = sorted(set(arrays) - set(_ARRAYS))
        if unknown:
            raise ConfigError(f"BatchTrace has no arrays {unknown}; known: {list(_ARRAYS)}")
        return cls(Ts_s=Ts_s, fidelity=fidelity, wu=wu, **arrays)

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        """Every array present, by name (the same objects, not copies)."""
        out = {}
        for name in _ARRAYS:
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out

    def verification_vectors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(wx_lo, wx_hi, pred_error)``; an error if they were not derived."""
        if self.wx_lo is None or self.wx_hi is None or self.pred_error is None:
            raise ConfigError(
                "BatchTrace.wx_lo/wx_hi/pred_error are not derived: simulate() derives them "
                "(ncsverify.sim.verification.add_verification), simulate_loop() does not"
            )
        return self.wx_lo, self.wx_hi, self.pred_error

    @property
    def n_runs(self) -> int:
        return self.u.shape[0]

    @property
    def n_steps(self) -> int:
        return self.u.shape[1]

    @property
    def n_u(self) -> int:
        """Number of inputs (the trailing axis of ``u`` when there are several)."""
        return 1 if self.u.ndim == 2 else int(self.u.shape[2])

    @property
    def t_s(self) -> np.ndarray:
        """Sampling instants t_0..t_{K-1}, seconds, (K,)."""
        return np.arange(self.n_steps) * self.Ts_s

    @property
    def a(self) -> np.ndarray:
        """Realised forward delay in samples a_k = k − j_k (R, K)."""
        return np.arange(self.n_steps)[None, :] - self.ctrl_index

    @property
    def b(self) -> np.ndarray:
        """Realised feedback delay of the applied control, j_k − m_{j_k} (R, K)."""
        return self.ctrl_index - self.meas_of_ctrl

    @property
    def ctrl_age_s(self) -> np.ndarray:
        """Age at t_k of the control the actuator holds, t_k − t_{j_k}, seconds (R, K).

        Lost and discarded messages count: it is the newest control *received*. In the
        ``on-arrival`` fidelity it is the oldest value applied during step k (newer arrivals
        only replace it); the pre-start input u0 is index −1.
        """
        return (np.arange(self.n_steps)[None, :] - self.ctrl_index) * self.Ts_s

    @property
    def meas_age_s(self) -> np.ndarray:
        """Age at t_k of the measurement the controller uses, t_k − t_{m_k}, seconds (R, K)."""
        return (np.arange(self.n_steps)[None, :] - self.meas_index) * self.Ts_s

    def select(self, runs: np.ndarray | list[int]) -> BatchTrace:
        """The trace of a subset of runs (copies)."""
        idx = np.asarray(runs, dtype=int)
        return BatchTrace.from_arrays(
            Ts_s=self.Ts_s, fidelity=self.fidelity, wu=self.wu,
            arrays={name: np.array(value[idx]) for name, value in self.arrays.items()},
        )  # fmt: skip

    def run_frame(self, run: int, *, plant: Plant | None = None) -> pd.DataFrame:
        """One run's trace as a table, one row per sample (for storage and plots).

        With the run's ``plant``, also its tracked ``output``, its
        :meth:`~ncsverify.plant.base.Plant.trace_columns` (drivetrain: ``axle_wrap``) and the
        paper's ``mode`` of each sample's piece.
        """
        a = self.arrays
        wx_lo, wx_hi, pred_error = self.verification_vectors()
        X = a["X"][run]
        data: dict[str, np.ndarray] = {"t_s": self.t_s, "reference": a["reference"][run]}
        for name in _STEP_SCALARS:
            if name in INPUT_ARRAYS and self.n_u > 1:
                # One column per input, numbered from 1 as the states are.
                for i in range(self.n_u):
                    data[f"{name}{i + 1}"] = a[name][run][:, i]
            else:
                data[name] = a[name][run]
        n = X.shape[1]
        for i in range(n):
            data[f"x{i + 1}"] = X[:-1, i]
            for name, vector in (("xd", self.xd), ("wx_lo", wx_lo), ("wx_hi", wx_hi),
                                 ("pred_error", pred_error)):  # fmt: skip
                data[f"{name}{i + 1}"] = vector[run, :, i]
        data["a"] = self.a[run]
        data["b"] = self.b[run]
        data["tau_sc_s"] = a["tau_sc_s"][run]
        data["tau_ca_s"] = a["tau_ca_s"][run]
        data["ctrl_age_s"] = self.ctrl_age_s[run]
        data["meas_age_s"] = self.meas_age_s[run]
        if plant is not None:
            data["output"] = plant.output(X[:-1])
            data.update(plant.trace_columns(X[:-1]))
            data["mode"] = np.asarray(plant.mode_of_piece)[a["piece"][run]]
        return pd.DataFrame(data)


class TraceRecorder:
    """What the loop fills step by step (:func:`ncsverify.sim.engine.simulate_loop`): the
    per-step arrays, allocated once; :meth:`finish` adds the whole-run arrays and gives the
    :class:`BatchTrace` (without the :data:`VERIFICATION_VECTORS`)."""

    def __init__(
        self, *, R: int, K: int, n: int, Ts_s: float, fidelity: str, n_u: int = 1
    ) -> None:
        self.Ts_s = float(Ts_s)
        self.fidelity = fidelity
        self.arrays = {name: np.empty((R, K), dtype=dtype) for name, dtype in _STEP_SCALARS.items()}
        self.arrays.update({name: np.empty((R, K, n)) for name in _STEP_VECTORS})
        if n_u > 1:
            shape = input_shape(n_u)
            self.arrays.update({name: np.empty((R, K, *shape)) for name in INPUT_ARRAYS})
            self.arrays["Bd_hat"] = np.empty((R, K, n, *shape))

    def record(self, k: int, *, decision: DecisionRecord, **values: np.ndarray) -> None:
        """Store step ``k``: the controller's decision record and the loop's quantities."""
        for name, attr in _DECISION_FIELDS.items():
            self.arrays[name][:, k] = getattr(decision, attr)
        for name, value in values.items():
            self.arrays[name][:, k] = value

    def finish(
        self,
        *,
        X: np.ndarray,
        reference: np.ndarray,
        tau_sc_s: np.ndarray,
        tau_ca_s: np.ndarray,
        u0: np.ndarray,
        wu: Any,
    ) -> BatchTrace:
        """The recorded trace with the whole-run arrays (``wu`` a float, or (m,))."""
        return BatchTrace.from_arrays(
            Ts_s=self.Ts_s, fidelity=self.fidelity,
            wu=float(wu) if np.ndim(wu) == 0 else np.asarray(wu, dtype=float),
            arrays={
                **self.arrays, "X": np.asarray(X), "u0": np.asarray(u0, dtype=float),
                "reference": np.asarray(reference, dtype=float),
                "tau_sc_s": np.asarray(tau_sc_s, dtype=float),
                "tau_ca_s": np.asarray(tau_ca_s, dtype=float),
            },
        )  # fmt: skip
