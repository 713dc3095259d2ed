"""User controllers in campaigns: the batched protocol, and an adapter for a per-run callable.

A campaign names a user controller by ``controller.kind`` (``"package.module:attribute"`` or
an installed ``ncsverify.controllers`` entry point; ``ncsverify.usercode`` is the trust
boundary). The object named is

* a :class:`~ncsverify.sim.controller_node.ControllerEntry` (full control: settings schema,
  factory), used as it is; or
* a factory (a class or function) returning a :class:`~ncsverify.control.base.Controller`:
  ``initial_state(n_runs, u0)`` and ``step(state, inputs: StepInput) -> (state,
  DecisionRecord)``, batched over the runs. Its keyword parameters with numeric defaults are
  the settings ``controller.settings`` may give; a parameter named ``design`` receives the
  :class:`DesignInfo` of the controller node (the sampling period, the local LQR gain ``K``
  and the CLF matrix ``P`` designed for the plant, the nominal plant).

**What a controller may know** is the :class:`~ncsverify.control.base.StepInput` of each
sample — the newest measurement received and its sample index (its age), the reference and
its steady state, the prediction model of the measured piece, the bounds and the disturbance
set W — and its own memory, which it returns as the new state each sample (explicit state:
:class:`UserState` carries anything the controller keeps). A step must be a pure function of
the state and the inputs, the same bits for a run alone or inside any batch
(``ncsverify.testing.check_controller``).

**Per-run callables** (:class:`CallableController`): ``fn(view: RunView, memory) -> (u,
memory)`` is called once per run and sample, from a Python loop over the runs. It is simple
to write and batch-independent by construction, and slower: its cost is the Python call per
run and step (measured: docs in README "Bring your own system"), against one vectorised call
per step for a batched controller.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ncsverify._validation import check_finite, check_int
from ncsverify.control.base import ControllerState, DecisionRecord, StepInput
from ncsverify.control.problem2 import Fallback, Status
from ncsverify.errors import ConfigError

__all__ = ["CallableController", "DesignInfo", "RunView", "UserState", "decision_record"]


@dataclass(frozen=True, slots=True, kw_only=True)
class DesignInfo:
    """What the controller node designed offline, for a user controller's factory.

    Attributes
    ----------
    Ts_s : float
        Sampling period, seconds.
    K : (n,) array, or (m, n) for a plant with m > 1 inputs
        The local LQR gain of the design piece (``u = u_ss + K (x − x_ss)``).
    P : (p, n) array
        The CLF matrix ``V(x) = ||P x||_∞`` (docs/method.md §6.1).
    """

    Ts_s: float
    K: np.ndarray
    P: np.ndarray


@dataclass(frozen=True, slots=True, kw_only=True)
class UserState(ControllerState):
    """A user controller's state: the simulator's fields plus its own ``memory`` (anything;
    for :class:`CallableController` a tuple with one entry per run)."""

    memory: Any = None


def decision_record(u: np.ndarray, k: np.ndarray, solve_time_s: float = 0.0) -> DecisionRecord:
    """The record of a controller without the CLF relaxation or a solver: ``u`` (R,) sent
    ((R, m) for m > 1 inputs), λ*/ramp/cost NaN (I5 and I6 do not apply), status optimal (I7
    holds: nothing to solve)."""
    r = u.shape[0]
    nan = np.full(r, np.nan)
    return DecisionRecord(
        u=u, lam=nan, ramp=nan, lam_w=nan, cost=nan,
        status=np.full(r, Status.OPTIMAL, dtype=np.int8),
        fallback=np.full(r, Fallback.NONE, dtype=np.int8),
        solve_time_s=np.full(r, solve_time_s), work=np.zeros(r, dtype=np.int64), k=k,
    )  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class RunView:
    """One run's part of the :class:`~ncsverify.control.base.StepInput`, for a per-run
    callable (``n`` states).

    Attributes
    ----------
    k : int
        Sample index (``t_k = k Ts``).
    x_hat : (n,) array
        Newest measurement received.
    meas_index : int
        Its sample index (``k − meas_index`` samples old; −1: the state before the start).
    reference : float
    reference_changed : bool
    x_ss : (n,) array; u_ss : float
        Steady state of the reference in the nominal model.
    u_prev : float
        The control this controller sent at the previous sample.
    u_min, u_max, du_max : float
        Input box and rate bound per sample.

    With m > 1 inputs ``u_ss``, ``u_prev``, ``u_min``, ``u_max`` and ``du_max`` are (m,) arrays
    and the callable returns u as m numbers (docs/method.md §6.1.2).
    """

    k: int
    x_hat: np.ndarray
    meas_index: int
    reference: float
    reference_changed: bool
    x_ss: np.ndarray
    u_ss: Any
    u_prev: Any
    u_min: Any
    u_max: Any
    du_max: Any


@dataclass(frozen=True, slots=True, kw_only=True)
class CallableController:
    """A :class:`~ncsverify.control.base.Controller` from a per-run callable (module docstring).

    Parameters
    ----------
    fn : callable
        ``fn(view: RunView, memory) -> (u: float, memory)`` (u: m numbers for m > 1 inputs);
        must not keep state of its own (the memory it returns is its state).
    init : callable
        ``init() -> memory`` before the first sample (default: ``None``).
    """

    fn: Callable[[RunView, Any], tuple[Any, Any]]
    init: Callable[[], Any] = field(default=lambda: None)

    def initial_state(self, n_runs: int, u0: float | np.ndarray) -> UserState:
        r = check_int("n_runs", n_runs, minimum=1)
        u = np.asarray(u0, dtype=float)
        # One value per run (R,), or per run and input (R, m) for several inputs.
        shape = (r, *u.shape[1:]) if u.ndim == 2 else (r,)
        return UserState(
            u_prev=np.broadcast_to(u, shape).copy(),
            lam_prev=np.full(r, np.nan), k=np.ones(r, dtype=np.int64),
            memory=tuple(self.init() for _ in range(r)),
        )  # fmt: skip

    def step(
        self, state: ControllerState, inputs: StepInput
    ) -> tuple[ControllerState, DecisionRecord]:
        t0 = time.perf_counter()
        memory = state.memory if isinstance(state, UserState) else None
        r = inputs.x_hat.shape[0]
        if memory is None or len(memory) != r:
            raise ConfigError(f"CallableController: the state holds no memory for {r} runs")
        several = state.u_prev.ndim == 2
        u = np.empty(state.u_prev.shape)
        new = []
        changed = np.broadcast_to(np.asarray(inputs.reference_changed, dtype=bool), (r,))
        for i in range(r):
            if several:  # m inputs: (m,) arrays, docs/method.md §6.1.2
                per_input = {
                    "u_ss": np.array(inputs.u_ss[i]), "u_prev": state.u_prev[i].copy(),
                    **{name: np.broadcast_to(np.asarray(getattr(inputs, name), dtype=float),
                                             u.shape[1:]).copy()
                       for name in ("u_min", "u_max", "du_max")},
                }  # fmt: skip
            else:
                per_input = {
                    "u_ss": float(inputs.u_ss[i]), "u_prev": float(state.u_prev[i]),
                    "u_min": float(inputs.u_min), "u_max": float(inputs.u_max),
                    "du_max": float(inputs.du_max),
                }  # fmt: skip
            view = RunView(
                k=int(inputs.k), x_hat=inputs.x_hat[i], meas_index=int(inputs.meas_index[i]),
                reference=float(inputs.reference[i]), reference_changed=bool(changed[i]),
                x_ss=inputs.x_ss[i], **per_input,
            )  # fmt: skip
            value, mem = self.fn(view, memory[i])
            u[i] = self._control(value, u.shape[1:])
            new.append(mem)
        k = np.where(changed, 1, state.k)
        record = decision_record(u, k, (time.perf_counter() - t0) / r)
        return UserState(u_prev=u, lam_prev=record.lam, k=k + 1, memory=tuple(new)), record


    @staticmethod
    def _control(value: Any, shape: tuple[int, ...]) -> Any:
        """The callable's u: a finite float, or ``shape`` = (m,) finite floats."""
        if not shape:
            return check_finite("CallableController: the callable's u", value)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"CallableController: the callable's u must be {shape[0]} numbers "
                              f"(one per input), got {value!r}") from exc  # fmt: skip
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            raise ConfigError(f"CallableController: the callable's u must be {shape[0]} finite "
                              f"numbers (one per input), got {value!r}")  # fmt: skip
        return arr


def settings_of(factory: Any) -> dict[str, float]:
    """The keyword parameters with numeric defaults of a user factory (its settings)."""
    try:
        params = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return {}
    return {
        p.name: float(p.default)
        for p in params
        if isinstance(p.default, (int, float)) and not isinstance(p.default, bool)
    }


def build_user_controller(
    where: str, name: str, factory: Any, design: DesignInfo, cfg: Mapping[str, Any]
) -> Any:
    """``factory(**settings, design=...)``, checked to be a Controller."""
    own = settings_of(factory)
    kwargs: dict[str, Any] = {key: cfg[key] for key in own if key in cfg}
    try:
        if "design" in inspect.signature(factory).parameters:
            kwargs["design"] = design
    except (TypeError, ValueError):
        pass
    try:
        controller = factory(**kwargs)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(
            f"{where} = {name!r}: building the controller raised {type(exc).__name__}: {exc}"
        ) from exc
    for member in ("initial_state", "step"):
        if not callable(getattr(controller, member, None)):
            raise ConfigError(
                f"{where} = {name!r}: {type(controller).__name__} has no method {member!r} "
                f"(the Controller protocol, ncsverify.control.base)"
            )
    return controller


def with_name(entry: Any, name: str) -> Any:
    """``entry`` (a frozen dataclass entry) renamed."""
    return replace(entry, name=name)
