"""Invariants of docs/method.md §8: a batch trace in, signed margins per run out.

Every invariant gives, per step, a signed margin (> 0 holds, < 0 violated) and, per run, the worst
margin over time with its time. A run's invariant holds when its worst margin is ≥ −tolerance.
:data:`REGISTRY` declares each invariant once: its role, the assumptions it depends on, a one-line
label and the unit of its margin (the CLI, the results table and the report read them from here).
Margins:

===========  ===================================================================  ============
I1           input within (30) and rate (5): min(u − u_min, u_max − u, uΔ − |Δu|)   input unit
I2           bounded states within (31)–(32): min over the finite bounds of x       state unit
I3           realised u^d (2) in Wu (4)/(6): w − |u^d| over every applied value     input unit
I4           realised x^d (7) in the box Wx_k (11) from the true history            box widths
I5           0 ≤ λ*_k ≤ ramp (18): min(λ*, ramp − λ*)                               λ units
I6           λ*_k below ``lambda_tolerance`` in the last ``window_s`` of every
             reachable reference segment: (tol − λ*)/tol                            relative
I6_tracking  |output − reference| below ``tracking_tolerance`` in the last
             ``window_s`` of every reachable segment: (tol − |e|)/tol               relative
I7           Problem 2 solved to optimality at every step: +1 optimal, −1 not       status
I8           realised one-step prediction error in W = B_d Wu ⊕ Wx_k (12), the
             controller's own set                                                   box widths
I9           age of the applied control and of the used measurement within the
             design's a, b samples: min(a Ts − age_ca, b Ts − age_sc)               seconds
I10          each reference segment judged by I6/I6_tracking reachable at the input
             bounds: segment duration − time needed                                 seconds
===========  ===================================================================  ============

"Box widths": the signed distance to the nearest face of the box, divided by the box's width in
that coordinate, so state coordinates with different units compare (see :func:`_box_margin` for a
box that never opens).

Roles (:data:`ROLES`). An *assumption* is a condition the method's claims are made under; a
*guarantee* is what the method claims under its assumptions; a *requirement* is a performance
target of the user's that the method does not claim. A guarantee violated on a run where its
assumptions (:data:`DEPENDS_ON`) held is a finding about the method (or a bug); violated where an
assumption failed, it says nothing about the method. The choices:

* **I9, assumption.** (6) and (11) are derived for a_k ≤ a and b_k ≤ b, a = ⌈τmax_ca/Ts⌉,
  b = ⌈τmax_sc/Ts⌉ (docs/method.md §5). What matters is the age of what the loop *uses*, not the
  delays of messages that arrived: a lost control leaves the actuator holding an older one, a
  burst of losses makes it older still, and an overtaken message is discarded. I9 therefore
  checks at every sample that the control the actuator holds at t_k was computed at t_{k−a} or
  later (in the ``on-arrival`` fidelity it is the oldest value applied during step k, since
  newer ones only replace it) and that the measurement the controller uses at t_k was taken at
  t_{k−b} or later; margins in seconds against a Ts and b Ts. A delivered delay in
  (τmax, a Ts] leaves every age within the design, so it is no violation: (6) and (11) still
  cover it. Delays from the CAN bus simulation (``can_bus``) enter the loop like every other
  process, as per-message delays (``inf`` = lost, e.g. wrapped in a loss process), so they feed
  the same check.
* **I10, assumption** (of the scenario): the plant can reach each reference segment within the
  segment's duration at the input bounds (:mod:`ncsverify.sim.reachability`); margin = duration
  − time needed (``−inf``: not within ``horizon_s``). It is evaluated for the segments I6 and
  I6_tracking judge, those at least as long as the shorter of their windows
  (:func:`reach_segment_s`); a shorter one has no settled part that could depend on it.
* **I1, guarantee, no assumption:** (20) imposes the box and the rate bound on u_k in every LP
  and every fallback keeps the box (docs/method.md §6.4), whatever the network did.
* **I3, I4, guarantees under I9:** (6) and (11) are exactly the bounds for a_k ≤ a, b_k ≤ b.
* **I8, guarantee under I9:** the paper's model W (12) of the one-step disturbance; docs/method.md
  §8 expects it to fail where I3 and I4 hold (the prediction starts from the stale x̂_k), a
  finding.
* **I2, I5, I7, guarantees under I9:** (20) constrains the *nominal* prediction and (18) bounds
  λ in every LP, so they hold whenever Problem 2 is feasible, and the feasibility argument
  (input-to-state stability with the disturbance in W) needs the delay bound. I7 is the
  solver's status only; the paper's computation claim (< 2 ms per sample) is measured apart, in
  wall time, by the runner's latency pass.
* **I6, guarantee under I9, on reachable segments:** the paper's claim λ*_k → 0, checked at the
  end of every segment long enough for ``window_s`` (the end of the run included).
* **I6_tracking, requirement under I9, on reachable segments:** the method claims stability, not
  a settling time; tolerance and window are the user's.

I6 and I6_tracking skip the segments I10 finds unreachable (margin < −I10 tolerance) instead of
depending on I10 run-wise (:data:`SEGMENT_ASSUMPTION`): a run whose 10 km/h coast-down is out of
reach still has its other segments checked. The reachability comes with the context
(``InvariantContext.reach_time_s``); without it every segment is checked.

**Decision, NaN.** A margin is NaN only where the invariant does not apply (I5 and I6 for a
controller without the ramp (18), I6/I6_tracking outside their windows, I8 where every coordinate
is frozen, I10 outside segment starts). A NaN that comes from the *data* (a NaN input, state, λ*,
bound or set half-width) is a violation of unknown size: margin ``−inf``. A verifier must never
pass a run because a quantity could not be computed.

A run where an invariant never applies (I5 for the baseline; I6 when no reference segment is at
least ``window_s`` long, since a shorter one has no settled part) is *not checked* for it: it
adds no evidence either way (``InvariantResult.applies``).

Scope notes. I1 checks the computed control u_k; the actuator may jump from u_{k−a} to u_k, and
that jump is the forward disturbance u^d that I3 bounds. I7 checks the solver's status only; its
latency is measured after the runs, unbatched, and reported beside the verdict (``runner``'s
latency pass), so nothing here depends on wall time. In the ``on-arrival`` fidelity I3 checks
every value applied in an interval, I4 the control held at t_k.

I8 may fail where I3 and I4 hold: the controller predicts from the stale x̂_k, so its true error
is A_d (x_k − x̂_k) + B_d u^d_k, not B_d u^d_k + x^d_k (docs/method.md §8).
This module imports no Problem 2 solver (I8 with several inputs solves one small LP per step
with scipy's HiGHS).

**Several inputs** (docs/method.md §6.1.2). I1 and I3 are checked per input and a run's margin
is the worst input's; when every input has the same unit the margins are in that unit, otherwise
each input's margin is divided by its own range u_max,i − u_min,i ("fraction of input range",
:func:`ncsverify.plant.base.input_margin_scale`). I8 checks the prediction error against
W = B_d Wu ⊕ Wx_k with the box Wu of every input (:func:`_i8_inputs`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from ncsverify import _kernels
from ncsverify.control.problem2 import Status
from ncsverify.disturbance import delay_steps
from ncsverify.plant.base import Signals
from ncsverify.sim.references import segment_bounds
from ncsverify.sim.trace import worst_input

if TYPE_CHECKING:
    from ncsverify.sim.trace import BatchTrace

__all__ = [
    "CLF_ONLY",
    "DEFAULTS",
    "DEPENDS_ON",
    "INVARIANTS",
    "LABELS",
    "MEANINGS",
    "REGISTRY",
    "ROLES",
    "ROLE_NAMES",
    "SEGMENT_ASSUMPTION",
    "UNITS",
    "InvariantContext",
    "InvariantDeclaration",
    "InvariantResult",
    "check_invariants",
    "invariant_defaults",
    "margin_text",
    "option_keys",
    "reach_segment_s",
    "resolve_options",
    "shown_margin",
    "shown_unit",
]

ROLE_NAMES = ("assumption", "guarantee", "requirement")


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantDeclaration:
    """One invariant: its role, the assumptions it is claimed under, its label and unit.

    Attributes
    ----------
    name : str
    role : {"assumption", "guarantee", "requirement"}
    label : str
        One line for tables and the CLI.
    unit : str
        Unit of the stored margin.
    depends_on : tuple of str
        Assumptions under which a guarantee or requirement is claimed (run-wise).
    shown_unit, shown_scale : str, float
        How people read the margin: ``margin * shown_scale`` in ``shown_unit`` (default: as
        stored), the same in the CLI, JUnit and the report.
    signal_unit : str
        The field of the plant's :class:`~ncsverify.plant.base.Signals` that names the unit of
        the margin on that plant (``input_unit`` for I1 and I3, ``bound_unit`` for I2); the
        generic ``unit`` is shown where the plant declares none.
    meaning : str
        The invariant as a clause of a sentence ("On all n runs <meaning>"), for the report.
    gate, hard : bool
        Campaign defaults: whether it decides the verdict, and whether one violation fails it
        (``[invariants] IN = {gate = ..., hard = ...}`` overrides them). An assumption never
        gates by default (the guarantees are judged where it held).
    worst_row_lag : int
        Its worst time is stamped this many samples after the trace row that produced it (I2
        judges the state reached at t_{k+1}).
    window_set : str
        The paper's equation of the set it checks against, when that set is built from the
        a + b samples before t_k ((11), (12)); empty otherwise. The report relates failures to
        piece changes inside that window.
    rests_on_clf : bool
        Whether it rests on the CLF's certified decrease (§6.1), so that the report shows the
        certificate next to its failures.
    """

    name: str
    role: str
    label: str
    unit: str
    depends_on: tuple[str, ...] = ()
    shown_unit: str = ""
    shown_scale: float = 1.0
    signal_unit: str = ""
    meaning: str = ""
    gate: bool = True
    hard: bool = False
    worst_row_lag: int = 0
    window_set: str = ""
    rests_on_clf: bool = False


#: Every invariant, in the order of results tables and reports (reasons: module docstring).
REGISTRY: tuple[InvariantDeclaration, ...] = (
    # I1 holds by construction of Problem 2 whatever the network does (the input box and rate
    # bound are constraints of every LP and every fallback keeps the box, docs/method.md §6):
    # any violation is a bug, so one counterexample fails it. With several inputs I1 and I3
    # are per input, the worst input's margin in the inputs' common unit, else as a fraction of
    # each input's range (module docstring; the unit comes from the plant's Signals).
    InvariantDeclaration(name="I1", role="guarantee", unit="input units", hard=True,
                         signal_unit="input_unit",
                         label="input within the box (30) and rate bound (5)",
                         meaning="the input stays within its bounds (30) and its rate within "
                         "(5)"),
    # The drivetrain's bounded states (31)–(32) are the engine and wheel speeds (rad/s).
    InvariantDeclaration(name="I2", role="guarantee", unit="state units", depends_on=("I9",),
                         worst_row_lag=1, signal_unit="bound_unit",
                         label="bounded states within (31)–(32)",
                         meaning="the bounded states stay within (31)–(32)"),
    InvariantDeclaration(name="I3", role="guarantee", unit="input units", depends_on=("I9",),
                         signal_unit="input_unit",
                         label="realised forward disturbance u^d (2) inside Wu (4)/(6)",
                         meaning="the realised input disturbance u^d (2) stays in Wu (4)/(6)"),
    InvariantDeclaration(name="I4", role="guarantee", unit="box widths", depends_on=("I9",),
                         window_set="(11)", rests_on_clf=True,
                         label="realised feedback disturbance x^d (7) inside the box Wx_k (11)",
                         meaning="the realised state disturbance x^d (7) stays in the box Wx_k "
                         "(11)"),
    # λ* relaxes the decrease of V (18), so it is measured in units of V.
    InvariantDeclaration(name="I5", role="guarantee", unit="V units", depends_on=("I9",),
                         rests_on_clf=True,
                         label="0 ≤ λ*_k ≤ ramp (18)",
                         meaning="the relaxation λ*_k of Problem 2 stays between 0 and the ramp "
                         "(18)"),
    InvariantDeclaration(name="I6", role="guarantee", unit="relative", depends_on=("I9",),
                         rests_on_clf=True,
                         label="λ*_k → 0 at the end of every reachable reference segment",
                         meaning="λ*_k falls below its tolerance at the end of every reachable "
                         "reference segment"),
    InvariantDeclaration(name="I6_tracking", role="requirement", unit="relative",
                         depends_on=("I9",),
                         label="tracking settled at the end of every reachable reference segment",
                         meaning="the tracking error falls below its tolerance at the end of "
                         "every reachable reference segment"),
    InvariantDeclaration(name="I7", role="guarantee", unit="status (+1 optimal, −1 not)",
                         depends_on=("I9",), label="Problem 2 solved to optimality",
                         meaning="every step's Problem 2 is solved to optimality"),
    # I8 checks the model (12) itself and may fail where I3 and I4 hold (docs/method.md §8): a
    # finding to report, so it does not gate by default.
    InvariantDeclaration(name="I8", role="guarantee", unit="box widths", depends_on=("I9",),
                         window_set="(12)", rests_on_clf=True,
                         gate=False,
                         label="realised one-step prediction error inside W (12)",
                         meaning="the controller's realised one-step prediction error stays in "
                         "its set W (12)"),
    InvariantDeclaration(name="I9", role="assumption", unit="s", shown_unit="ms", shown_scale=1e3,
                         label="applied control and used measurement no older than the design "
                         "bound",
                         meaning="the control the actuator applies and the measurement the "
                         "controller uses are never older than the design's ⌈τmax/Ts⌉ samples "
                         "(lost and discarded messages count)"),
    InvariantDeclaration(name="I10", role="assumption", unit="s",
                         label="reference segment reachable at the input bounds",
                         meaning="the plant can reach every reference segment within its "
                         "duration at the input bounds"),
)  # fmt: skip

INVARIANTS = tuple(d.name for d in REGISTRY)
ROLES: dict[str, str] = {d.name: d.role for d in REGISTRY}
DEPENDS_ON: dict[str, tuple[str, ...]] = {d.name: d.depends_on for d in REGISTRY}
LABELS: dict[str, str] = {d.name: d.label for d in REGISTRY}
UNITS: dict[str, str] = {d.name: d.unit for d in REGISTRY}
MEANINGS: dict[str, str] = {d.name: d.meaning for d in REGISTRY}
DECLARATIONS: dict[str, InvariantDeclaration] = {d.name: d for d in REGISTRY}


def register_user(name: str, *, role: str, label: str, unit: str) -> None:
    """Declare a user invariant in this process's tables (:data:`ROLES`, :data:`LABELS`,
    :data:`UNITS`, ...), so everything that reads a declaration by name reads it
    (``ncsverify.userinvariants.load_user_invariant``). It depends on no assumption, gates by
    default and is not hard; :data:`INVARIANTS` (the built-in names) does not change."""
    if name in INVARIANTS:
        raise ValueError(f"user invariant {name!r} would shadow a built-in one")
    d = InvariantDeclaration(name=name, role=role, label=label, unit=unit,
                             meaning=f"the user invariant {name} holds")  # fmt: skip
    DECLARATIONS[name] = d
    ROLES[name], LABELS[name], UNITS[name] = role, label, unit
    DEPENDS_ON[name], MEANINGS[name] = (), d.meaning
    DEFAULTS.setdefault(name, {"tolerance": 0.0})


def shown_unit(name: str, signals: Signals | None = None) -> str:
    """The unit a margin of ``name`` is shown in, on the plant whose :class:`Signals` are
    ``signals`` if known (the declaration's ``signal_unit``, else its generic unit)."""
    d = DECLARATIONS[name]
    declared = str(getattr(signals, d.signal_unit, "") or "") if d.signal_unit else ""
    return d.shown_unit or declared or d.unit


def shown_margin(name: str, value: float) -> float:
    """A stored margin of ``name`` in its shown unit (:func:`shown_unit`)."""
    return float(value) * DECLARATIONS[name].shown_scale


def margin_text(
    name: str, value: float | None, *, unit: str | None = None, digits: int = 4
) -> str:
    """``"<margin> <unit>"`` as the CLI, JUnit and the report print it (``n/a`` for None/NaN);
    ``unit`` as :func:`shown_unit` gives it on the campaign's plant (default: the generic
    one)."""
    if value is None or value != value:
        return "n/a"
    return f"{shown_margin(name, value):.{digits}g} {unit or shown_unit(name)}"
#: Invariants judged per reference segment only where this assumption holds for the segment.
SEGMENT_ASSUMPTION: dict[str, str] = {"I6": "I10", "I6_tracking": "I10"}

#: Invariants about λ* and the ramp (18): they cannot apply to a controller without them
#: (entries of ``ncsverify.sim.controller_node.CONTROLLERS`` without ``clf``), which then do
#: not gate on them.
CLF_ONLY = frozenset({"I5", "I6"})

#: Default options per invariant (a campaign's ``[invariants]`` table overrides them).
DEFAULTS: dict[str, dict[str, float]] = {
    "I1": {"tolerance": 1e-9},
    "I2": {"tolerance": 1e-9},
    "I3": {"tolerance": 1e-9},
    "I4": {"tolerance": 1e-9},
    "I5": {"tolerance": 1e-6},
    # λ* in units of V (P scaled to max |P_ij| = 1e4): 1 is a 1e-4 rad torsion error.
    "I6": {"tolerance": 0.0, "window_s": 1.0, "lambda_tolerance": 1.0},
    "I6_tracking": {"tolerance": 0.0, "window_s": 1.0, "tracking_tolerance": 1.0},
    "I7": {"tolerance": 0.0},
    "I8": {"tolerance": 1e-9},
    "I9": {"tolerance": 0.0},
    # 30 s covers a coast-down from 30 km/h in 1st gear (≈ 8 s to 10 km/h).
    "I10": {"tolerance": 0.0, "horizon_s": 30.0},
}


def option_keys(name: str) -> tuple[str, ...]:
    """The options of invariant ``name`` beyond the common ones (gate, tolerance, ...): the keys
    of its :data:`DEFAULTS` besides ``tolerance`` (I6's window and λ tolerance, ...)."""
    return tuple(k for k in DEFAULTS[DECLARATIONS[name].name] if k != "tolerance")


def invariant_defaults(name: str) -> dict[str, bool]:
    """``{"gate", "hard"}`` of invariant ``name`` when a campaign does not say: an assumption
    is reported, not gated, unless the campaign says it must hold (e.g. delays it samples
    within the design bound); the guarantees are judged where it held."""
    d = DECLARATIONS[name]
    return {"gate": d.gate and d.role != "assumption", "hard": d.hard}


def reach_segment_s(opts: Mapping[str, Mapping[str, float]]) -> float:
    """Shortest segment whose reachability I10 evaluates: the shorter window of I6 and
    I6_tracking (resolved options), i.e. every segment those checks judge."""
    return min(opts["I6"]["window_s"], opts["I6_tracking"]["window_s"])

_TINY = 1e-12
# I2 judges the state reached at t_{k+1} (the end of interval k): its worst time is stamped there.
_LAG = {"I2": 1}
_WIDTH_FLOOR = 1e-9  # relative to the state's magnitude, for a coordinate whose box never opens
# A coordinate whose box never opens (W = {0} when a = b = 0) is measured in units of its own
# state magnitude instead: the realised error there is rounding, ~1e-16..1e-14 of the state, and
# must read far inside the 1e-9 tolerance; a real violation above ~1e-13 of the state still fails.
_STATE_FLOOR = 1e-4


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantContext:
    """What the invariants compare the trace against (the controller's design data).

    Attributes
    ----------
    u_min, u_max, du_max : float, or (m,) for m > 1 inputs
        Input box (30) and rate bound per sample uΔ (5).
    x_min, x_max : (n,) arrays
        State bounds (31)–(32), ±inf where unbounded.
    tau_max_sc_s, tau_max_ca_s : float
        Design delay bounds per channel, seconds (I9).
    output : (R, K+1) array
        The tracked quantity at t_0..t_K (drivetrain: vehicle speed, km/h) for I6_tracking.
    reach_time_s : (R, K) array, optional
        At the first sample of each reference segment, the time the plant needs to reach the
        segment's reference at the input bounds (:func:`ncsverify.sim.reachability.
        segment_reach_times`), NaN elsewhere and for segments not evaluated (I10; I6 and
        I6_tracking skip unreachable segments). ``None``: not computed, I10 does not apply.
    input_scale : (m,) array, optional
        With m > 1 inputs, what each input's I1/I3 margin is divided by before the worst input
        is taken (:func:`ncsverify.plant.base.input_margin_scale`: ones when every input has
        the same unit, else each input's range); ``None`` for one input.
    """

    u_min: Any
    u_max: Any
    du_max: Any
    x_min: np.ndarray
    x_max: np.ndarray
    tau_max_sc_s: float
    tau_max_ca_s: float
    output: np.ndarray
    reach_time_s: np.ndarray | None = None
    input_scale: np.ndarray | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantResult:
    """One invariant over a batch: per-step margins and the per-run verdict.

    Attributes
    ----------
    step_margin : (R, K)
        Margin per step (NaN where the invariant does not apply, e.g. I6 outside its windows).
    margin, t_worst_s : (R,)
        Worst margin over time and its time in seconds (``+inf``/NaN if it never applies).
    passed : (R,) bool
        ``margin >= -tolerance``.
    applies : (R,) bool
        Whether the invariant applied at any step of the run (e.g. I5 never applies to a
        controller without the ramp (18)); a run where it never applied was not checked.
    """

    step_margin: np.ndarray
    margin: np.ndarray
    t_worst_s: np.ndarray
    passed: np.ndarray
    applies: np.ndarray


def _result(step: np.ndarray, Ts: float, tolerance: float, *, lag: int = 0) -> InvariantResult:
    """Worst step per run; ``lag`` = 1 for margins about the state reached at t_{k+1}."""
    filled = np.where(np.isnan(step), np.inf, step)
    worst = filled.argmin(axis=1)
    margin = filled[np.arange(step.shape[0]), worst]
    # NaN time only when the invariant never applied (+inf); a −inf (NaN data) has a time.
    t_worst = np.where(margin < np.inf, (worst + lag) * Ts, np.nan)
    return InvariantResult(
        step_margin=step, margin=margin, t_worst_s=t_worst, passed=margin >= -tolerance,
        applies=~np.all(np.isnan(step), axis=1),
    )  # fmt: skip


def _masked(raw: np.ndarray, applies: npt.ArrayLike | None = None) -> np.ndarray:
    """Step margins with the NaN decision (module docstring): NaN data -> −inf, then NaN where
    the invariant does not apply (``applies`` False)."""
    out = np.where(np.isnan(raw), -np.inf, raw)
    return out if applies is None else np.where(applies, out, np.nan)


_KERNEL_MODULE = "ncsverify._invariants_numba"


def _frozen_coordinates(tr: BatchTrace) -> np.ndarray:
    """(R, K, n) mask of coordinates the open-mode prediction does not model: x1 where the
    open-mode reading was used (docs/method.md §6.5; the compiled kernels skip the same)."""
    return tr.frozen[..., None] & (np.arange(tr.xd.shape[2]) == 0)


def _state_magnitude(tr: BatchTrace) -> np.ndarray:
    """(R, 1, n): each state coordinate's largest finite magnitude over the run."""
    if _kernels.use_numba():
        return _kernels.load(_KERNEL_MODULE).state_magnitude(tr.X)[:, None, :]
    return np.abs(np.where(np.isfinite(tr.X), tr.X, 0.0)).max(axis=1, keepdims=True)


class _Shared:
    """What several invariants of one :func:`check_invariants` call read, computed once: the
    state magnitudes (I4, I8), each sample's reference segment (I6, I6_tracking, I10) and the
    segments I10 finds unreachable (I6, I6_tracking)."""

    def __init__(self, tr: BatchTrace) -> None:
        self.tr = tr
        self._state: np.ndarray | None = None
        self._segments: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._unreachable: dict[float, np.ndarray] = {}

    def unreachable(self, ctx: InvariantContext, tolerance: float) -> np.ndarray:
        if tolerance not in self._unreachable:
            self._unreachable[tolerance] = _unreachable(self.tr, ctx, tolerance, self)
        return self._unreachable[tolerance]

    def state(self) -> np.ndarray:
        if self._state is None:
            self._state = _state_magnitude(self.tr)
        return self._state

    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._segments is None:
            self._segments = _segment_duration_s(self.tr)
        return self._segments


def _box_margin(value, lo, hi, skip, width=None, state=None) -> np.ndarray:
    """Signed distance to the nearest face of ``[lo, hi]``: (R, K, n) -> (R, K).

    Each coordinate's distance is divided by that coordinate's largest box width over the run
    (``width``, default ``hi − lo``), so coordinates in different units compare and a box that
    is momentarily degenerate does not turn rounding noise into a huge margin. A coordinate whose
    box never opens is divided by ``_STATE_FLOOR`` times its largest state magnitude ``state``
    (R, 1, n) instead (at least ``_WIDTH_FLOOR (1 + |value|)``), so rounding of a state of size 100
    reads as ~1e-12, not ~1e-5. Coordinates in ``skip`` are ignored.
    """
    scale = _coordinate_scale(value, hi - lo if width is None else width, skip, state)
    per = np.where(skip, np.inf, np.minimum(value - lo, hi - value) / scale)
    # + 0.0: a zero margin is +0 whatever order the reduction took (the kernels do the same).
    return per.min(axis=-1) + 0.0


def _coordinate_scale(value, width, skip, state=None) -> np.ndarray:
    """(R, 1, n) divisor of :func:`_box_margin`: the largest width over the run, floored."""
    scale = np.max(np.where(skip, 0.0, width), axis=1, keepdims=True)
    magnitude = np.max(np.abs(np.where(skip, 0.0, value)), axis=1, keepdims=True)
    floor = _WIDTH_FLOOR * (1.0 + magnitude)
    if state is not None:
        floor = np.maximum(floor, _STATE_FLOOR * state)
    return np.maximum(scale, floor)


def _worst_input(tr: BatchTrace, ctx: InvariantContext, per_input: np.ndarray) -> np.ndarray:
    """(R, K) margins from per-input ones: unchanged for one input; for m > 1 each input's
    margin over ``ctx.input_scale`` and the worst input (docs/method.md §6.1.2). A NaN of any
    input stays NaN (a violation of unknown size, :func:`_masked`)."""
    if per_input.ndim == 2:  # (R, K): one input
        return per_input
    n_u = per_input.shape[-1]
    scale = np.ones(n_u) if ctx.input_scale is None else ctx.input_scale
    scaled = per_input / scale
    return np.where(np.isnan(scaled).any(axis=-1), np.nan, worst_input(scaled, n_u))


def _i1(tr: BatchTrace, ctx: InvariantContext) -> np.ndarray:
    u = tr.u
    # The rate bound (5) of the first step is measured from the pre-start input u_{-1} = u0.
    u_prev = np.concatenate([tr.u0[:, None], u[:, :-1]], axis=1)
    rate = ctx.du_max - np.abs(u - u_prev)
    return _masked(_worst_input(tr, ctx, np.minimum(np.minimum(u - ctx.u_min, ctx.u_max - u),
                                                    rate)))  # fmt: skip


def _i2(tr: BatchTrace, ctx: InvariantContext) -> np.ndarray:
    X = tr.X[:, 1:]  # states at t_1..t_K, reached over each interval
    if _kernels.use_numba():
        x_min, x_max = (np.asarray(b, dtype=float) for b in (ctx.x_min, ctx.x_max))
        return _masked(_kernels.load(_KERNEL_MODULE).state_bounds_margin(X, x_min, x_max))
    with np.errstate(invalid="ignore"):  # x − (−inf) at x = −inf: an unbounded side, inf below
        lower = np.where(np.isfinite(ctx.x_min), X - ctx.x_min, np.inf)
        upper = np.where(np.isfinite(ctx.x_max), ctx.x_max - X, np.inf)
    # + 0.0: a zero margin is +0 whatever order the reduction took (as the kernel).
    return _masked(np.minimum(lower, upper).min(axis=2) + 0.0)


def _i3(tr: BatchTrace, ctx: InvariantContext) -> np.ndarray:
    return _masked(_worst_input(tr, ctx, tr.wu - np.maximum(np.abs(tr.ud_lo), np.abs(tr.ud_hi))))


def _i4(tr: BatchTrace, shared: _Shared) -> np.ndarray:
    wx_lo, wx_hi, _ = tr.verification_vectors()
    if _kernels.use_numba():
        kernel = _kernels.load(_KERNEL_MODULE)
        state = shared.state()[:, 0, :]
        scale = kernel.coordinate_scale(tr.xd, wx_lo, wx_hi, wx_lo, 0.0, False, tr.frozen, state,
                                        _WIDTH_FLOOR, _STATE_FLOOR)  # fmt: skip
        return _masked(kernel.box_margin(tr.xd, wx_lo, wx_hi, tr.frozen, scale))
    return _masked(
        _box_margin(tr.xd, wx_lo, wx_hi, _frozen_coordinates(tr), state=shared.state())
    )


def _has_ramp(tr: BatchTrace) -> np.ndarray:
    """(R, K) bool: the controller has the ramp (18) at this step (the baseline's ramp is NaN)."""
    return ~np.isnan(tr.ramp)


def _i5(tr: BatchTrace) -> np.ndarray:
    lam, ramp = tr.lam, tr.ramp
    # A NaN λ* under a finite ramp is a broken decision (data NaN -> -inf), not "no ramp".
    return _masked(np.minimum(lam, ramp - lam), _has_ramp(tr))


def _segment_duration_s(tr: BatchTrace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample: its segment's first and last sample and the segment's duration, seconds."""
    start, end = segment_bounds(tr.reference)
    return start, end, (end - start + 1) * tr.Ts_s


def _unreachable(
    tr: BatchTrace, ctx: InvariantContext, tolerance: float, shared: _Shared
) -> np.ndarray:
    """(R, K) bool: the sample's segment is one I10 finds unreachable (margin < −tolerance)."""
    if ctx.reach_time_s is None:
        return np.zeros(tr.reference.shape, dtype=bool)
    start, _, duration = shared.segments()
    need = np.take_along_axis(np.asarray(ctx.reach_time_s, dtype=float), start, axis=1)
    with np.errstate(invalid="ignore"):
        return ~np.isnan(need) & ~(duration - need >= -tolerance)


def _settled_window(
    tr: BatchTrace, ctx: InvariantContext, window_s: float, reach_tolerance: float,
    shared: _Shared,
) -> np.ndarray:
    """(R, K) bool: the last ``window_s`` of every reachable segment at least that long.

    A segment shorter than the window has no settled part to check; one I10 finds unreachable
    is out of the actuator's authority (module docstring).
    """
    window = max(1, round(window_s / tr.Ts_s))
    start, end, _ = shared.segments()
    idx = np.arange(tr.reference.shape[1])
    in_window = ((end - idx) < window) & ((end - start + 1) >= window)
    return in_window & ~shared.unreachable(ctx, reach_tolerance)


def _i6(
    tr: BatchTrace, ctx: InvariantContext, opts, reach_tolerance: float, shared: _Shared
) -> np.ndarray:
    tol = opts["lambda_tolerance"]
    lam_margin = (tol - tr.lam) / max(tol, _TINY)
    # The baseline has no λ* (no ramp): I6 does not apply to it.
    applies = _settled_window(tr, ctx, opts["window_s"], reach_tolerance, shared) & _has_ramp(tr)
    return _masked(lam_margin, applies)


def _i6_tracking(
    tr: BatchTrace, ctx: InvariantContext, opts, reach_tolerance: float, shared: _Shared
) -> np.ndarray:
    tol = opts["tracking_tolerance"]
    track_margin = (tol - np.abs(ctx.output[:, 1:] - tr.reference)) / max(tol, _TINY)
    window = _settled_window(tr, ctx, opts["window_s"], reach_tolerance, shared)
    return _masked(track_margin, window)


def _i7(tr: BatchTrace) -> np.ndarray:
    # Deterministic by design: the solver's wall time is measured apart (the runner's latency
    # pass), so the table and the verdict do not depend on the machine's load.
    return _masked(np.where(tr.status == Status.OPTIMAL, 1.0, -1.0))


_I8_BLOCK_ELEMENTS = 2_000_000


def _i8(tr: BatchTrace, shared: _Shared) -> np.ndarray:
    """Max over s ∈ [−w, w] of the box margin of e − B_d s: e ∈ W iff it is ≥ 0.

    Per coordinate the distances to the two faces are lines in s, so the margin is the lower
    envelope of 2n lines, a concave function; its maximum over the interval lies at an end or
    where two lines cross. Evaluating the envelope at those candidates is exact (no bisection
    tolerance). The numpy reference below works in blocks of steps to bound memory; the
    compiled kernel (:mod:`ncsverify._invariants_numba`) step by step per run, the same bits.
    """
    e, lo, hi = tr.verification_vectors()[2], tr.wxc_lo, tr.wxc_hi
    Bd = tr.Bd_hat
    w = tr.wu
    if np.ndim(w) > 0:  # the box Wu of several inputs, (m,)
        return _i8_inputs(tr, shared)
    if _kernels.use_numba():
        kernel = _kernels.load(_KERNEL_MODULE)
        scale = kernel.coordinate_scale(e, lo, hi, Bd, float(w), True, tr.frozen,
                                        shared.state()[:, 0, :], _WIDTH_FLOOR, _STATE_FLOOR)
        best = kernel.i8_maximin(e, lo, hi, Bd, float(w), tr.frozen, scale)  # fmt: skip
        return _masked(best, None if e.shape[2] > 1 else ~tr.frozen)
    frozen = _frozen_coordinates(tr)
    # W = B_d Wu ⊕ box: its extent per coordinate, for the scale of _box_margin.
    scale = _coordinate_scale(e, hi - lo + 2 * w * np.abs(Bd), frozen, shared.state())
    R, K, n = e.shape
    L = 2 * n
    i, j = np.triu_indices(L, 1)
    best = np.empty((R, K))
    # Blocks of steps sized so the (R, steps, candidates, lines) envelope stays ~16 MB.
    block = max(1, _I8_BLOCK_ELEMENTS // max(1, R * (len(i) + 2) * L))
    for k0 in range(0, K, block):
        ks = slice(k0, k0 + block)
        c, fz = scale, frozen[:, ks]  # scale is (R, 1, n): one per run
        # Lines a + b s: lower face (e − lo − Bd s)/c and upper face (hi − e + Bd s)/c.
        with np.errstate(invalid="ignore"):
            ak = np.concatenate([(e[:, ks] - lo[:, ks]) / c, (hi[:, ks] - e[:, ks]) / c], axis=-1)
            bk = np.concatenate([-Bd[:, ks] / c, Bd[:, ks] / c], axis=-1)
        skip = np.concatenate([fz, fz], axis=-1)
        ak = np.where(skip, np.inf, np.where(np.isnan(ak), -np.inf, ak))  # NaN data: a violation
        bk = np.where(skip, 0.0, bk)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            cross = (ak[..., j] - ak[..., i]) / (bk[..., i] - bk[..., j])
        cross = np.clip(np.where(np.isfinite(cross), cross, 0.0), -w, w)
        ends = np.broadcast_to(np.array([-w, w]), (*ak.shape[:2], 2))
        cand = np.concatenate([ends, cross], axis=-1)  # (R, k, C)
        with np.errstate(invalid="ignore"):
            envelope = (ak[..., None, :] + bk[..., None, :] * cand[..., :, None]).min(axis=-1)
        best[:, ks] = envelope.max(axis=-1) + 0.0  # a zero margin is +0 (as in _box_margin)
    return _masked(best, np.asarray(~frozen.all(axis=-1)))


def _i8_inputs(tr: BatchTrace, shared: _Shared) -> np.ndarray:
    """I8 with m > 1 inputs: ``max_{s ∈ Wu} min_l`` of the box margins of ``e − B_d s`` (each
    face's distance over the coordinate's scale), the LP ``max t`` s.t. ``t ≤ (e_l − lo_l −
    B_d,l s)/c_l``, ``t ≤ (hi_l − e_l + B_d,l s)/c_l``, ``−w ≤ s ≤ w``, solved by HiGHS per
    step: ≥ 0 iff e ∈ W (12). The same scale as for one input, with W's extent per
    coordinate ``hi − lo + 2 |B_d| w``."""
    from scipy.optimize import linprog

    e, lo, hi = tr.verification_vectors()[2], tr.wxc_lo, tr.wxc_hi
    Bd, w = tr.Bd_hat, np.asarray(tr.wu, dtype=float)
    R, K, n = e.shape
    m = w.size
    skip = np.zeros((R, K, n), dtype=bool)  # no open-mode reading for an LTI plant
    scale = _coordinate_scale(e, hi - lo + 2 * np.abs(Bd) @ w, skip, shared.state())
    best = np.empty((R, K))
    cost = np.zeros(m + 1)
    cost[-1] = -1.0  # maximise t
    bounds = [(-wi, wi) for wi in w] + [(None, None)]
    for r in range(R):
        c = scale[r, 0]
        for k in range(K):
            a_lo, a_hi = (e[r, k] - lo[r, k]) / c, (hi[r, k] - e[r, k]) / c
            if not (np.all(np.isfinite(a_lo)) and np.all(np.isfinite(a_hi))):
                best[r, k] = np.nan  # NaN data: a violation of unknown size (_masked)
                continue
            b = Bd[r, k] / c[:, None]  # (n, m)
            # t + (B s)_l/c_l ≤ a_lo_l and t − (B s)_l/c_l ≤ a_hi_l.
            lhs = np.block([[b, np.ones((n, 1))], [-b, np.ones((n, 1))]])
            res = linprog(cost, A_ub=lhs, b_ub=np.concatenate([a_lo, a_hi]), bounds=bounds,
                          method="highs")  # fmt: skip
            best[r, k] = -res.fun + 0.0 if res.status == 0 else np.nan
    return _masked(best)


def _i9(tr: BatchTrace, ctx: InvariantContext) -> np.ndarray:
    # Ages at t_k of what the loop uses, against the a, b samples (6) and (11) cover.
    a = delay_steps(ctx.tau_max_ca_s, tr.Ts_s)
    b = delay_steps(ctx.tau_max_sc_s, tr.Ts_s)
    ca = a * tr.Ts_s - tr.ctrl_age_s
    sc = b * tr.Ts_s - tr.meas_age_s
    return _masked(np.minimum(ca, sc))


def _i10(tr: BatchTrace, ctx: InvariantContext, shared: _Shared) -> np.ndarray:
    if ctx.reach_time_s is None:
        return np.full(tr.reference.shape, np.nan)
    need = np.asarray(ctx.reach_time_s, dtype=float)
    _, _, duration = shared.segments()
    # Margin at each evaluated segment's first sample; a segment never reached reads −inf.
    return np.where(np.isnan(need), np.nan, duration - need)


def resolve_options(
    options: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, dict[str, float]]:
    """:data:`DEFAULTS` overridden by ``options`` (``None`` values and unknown keys ignored)."""
    opts = {name: dict(values) for name, values in DEFAULTS.items()}
    for name, values in (options or {}).items():
        opts[name].update({k: v for k, v in values.items() if v is not None and k in opts[name]})
    return opts


def check_invariants(
    trace: BatchTrace,
    context: InvariantContext,
    *,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    enabled: tuple[str, ...] = INVARIANTS,
) -> dict[str, InvariantResult]:
    """Evaluate the enabled invariants on a batch trace.

    Parameters
    ----------
    trace : BatchTrace
    context : InvariantContext
    options : mapping name -> options
        Overrides of :data:`DEFAULTS` (``None`` values keep the default).
    enabled : tuple of str
        Which invariants to evaluate.
    """
    opts = resolve_options(options)
    reach_tol = opts["I10"]["tolerance"]
    shared = _Shared(trace)
    compute = {
        "I1": lambda: _i1(trace, context),
        "I2": lambda: _i2(trace, context),
        "I3": lambda: _i3(trace, context),
        "I4": lambda: _i4(trace, shared),
        "I5": lambda: _i5(trace),
        "I6": lambda: _i6(trace, context, opts["I6"], reach_tol, shared),
        "I6_tracking": lambda: _i6_tracking(
            trace, context, opts["I6_tracking"], reach_tol, shared
        ),
        "I7": lambda: _i7(trace),
        "I8": lambda: _i8(trace, shared),
        "I9": lambda: _i9(trace, context),
        "I10": lambda: _i10(trace, context, shared),
    }
    return {
        name: _result(compute[name](), trace.Ts_s, opts[name]["tolerance"], lag=_LAG.get(name, 0))
        for name in enabled
    }
