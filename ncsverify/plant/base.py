"""The :class:`Plant` interface and its small data objects (constraints, steady states).

A plant is a piecewise-affine (PWA) system in continuous time: a tuple of
:class:`~ncsverify.plant.affine.AffinePiece` and a total, unique assignment ``piece_of(x)`` of
every finite state to one piece. The paper's clutch *modes* (27)–(28) are coarser than pieces
(a mode may hold several affine pieces, e.g. closed+ and closed−); ``mode_of_piece`` maps them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ncsverify._validation import check_array, check_finite, check_int
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import AffinePiece

__all__ = [
    "INPUT_RANGE_UNIT",
    "Constraints",
    "Plant",
    "Signals",
    "SteadyState",
    "bound_unit",
    "input_margin_scale",
    "input_shape",
    "input_unit_of",
    "signals_of",
]


def input_shape(n_u: int) -> tuple[int, ...]:
    """The shape of one run's input at one instant: ``()`` for one input (every scalar-input
    array keeps its shape, (R,), (R, K)), ``(m,)`` for m > 1 inputs (a trailing input axis:
    (R, m), (R, K, m)), numpy's convention for a scalar and a vector space, so shared code
    broadcasts with ``...`` (docs/method.md §6.1.2)."""
    return () if n_u == 1 else (int(n_u),)


@dataclass(frozen=True, slots=True, kw_only=True)
class Constraints:
    """Input and state constraints (30)–(32).

    Parameters
    ----------
    u_min, u_max : float, or (m,) arrays for a plant with several inputs
        Input bounds (30), in input units (drivetrain: Nm).
    du_max_per_s : float or (m,)
        Input rate bound (input units per second, may be ``inf``); the discrete bound of (5)
        is ``uΔ = du_max_per_s · Ts`` (:meth:`du_max`). With several inputs every bound is an
        (m,) array (scalars broadcast), one input keeps floats (docs/method.md §6.1.2).
    x_min, x_max : (n,) arrays
        State bounds (31)–(32), ``±inf`` where unbounded.
    """

    u_min: Any
    u_max: Any
    du_max_per_s: Any
    x_min: np.ndarray
    x_max: np.ndarray

    def __post_init__(self) -> None:
        if any(np.ndim(v) for v in (self.u_min, self.u_max, self.du_max_per_s)):
            self._input_arrays()
        else:
            u_min = check_finite("Constraints.u_min", self.u_min)
            u_max = check_finite("Constraints.u_max", self.u_max)
            if not u_min < u_max:
                raise ConfigError(f"Constraints.u_max must exceed u_min={u_min}, got {u_max}")
            rate = float(self.du_max_per_s)
            if not rate > 0 or np.isnan(rate):
                raise ConfigError(
                    f"Constraints.du_max_per_s must be > 0 (inf allowed), got {rate}"
                )
            object.__setattr__(self, "u_min", u_min)
            object.__setattr__(self, "u_max", u_max)
            object.__setattr__(self, "du_max_per_s", rate)
        x_min = check_array("Constraints.x_min", self.x_min, shape=(None,), finite=False)
        x_max = check_array("Constraints.x_max", self.x_max, shape=x_min.shape, finite=False)
        if np.any(np.isnan(x_min)) or np.any(np.isnan(x_max)) or np.any(x_min >= x_max):
            raise ConfigError(f"Constraints need x_min < x_max elementwise, got {x_min}, {x_max}")
        for name, value in (("x_min", x_min), ("x_max", x_max)):
            value = value.copy()
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def _input_arrays(self) -> None:
        """Several inputs: each bound an (m,) read-only array (a scalar is broadcast)."""
        try:
            u_min, u_max, rate = (np.array(v, dtype=float) for v in np.broadcast_arrays(
                self.u_min, self.u_max, self.du_max_per_s))  # fmt: skip
        except ValueError as exc:
            raise ConfigError(
                f"Constraints.u_min, u_max and du_max_per_s must have one entry per input, got "
                f"{np.shape(self.u_min)}, {np.shape(self.u_max)}, {np.shape(self.du_max_per_s)}"
            ) from exc
        if u_min.ndim != 1:
            raise ConfigError(f"Constraints.u_min must be a number or (m,), got {u_min.shape}")
        if not (np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max))):
            raise ConfigError(f"Constraints.u_min and u_max must be finite, got {u_min}, {u_max}")
        if not np.all(u_min < u_max):
            raise ConfigError(f"Constraints.u_max must exceed u_min per input, got {u_min}, "
                              f"{u_max}")  # fmt: skip
        if not np.all(rate > 0):
            raise ConfigError(f"Constraints.du_max_per_s must be > 0 (inf allowed), got {rate}")
        for name, value in (("u_min", u_min), ("u_max", u_max), ("du_max_per_s", rate)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_u(self) -> int:
        """Number of inputs (1 when the bounds are scalars)."""
        return int(np.size(self.u_min)) if np.ndim(self.u_min) else 1

    def du_max(self, ts_s: float) -> Any:
        """The discrete rate bound ``uΔ`` of (5) for sample period ``ts_s`` seconds (a float,
        or (m,) for several inputs)."""
        return self.du_max_per_s * float(ts_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class SteadyState:
    """An equilibrium ``A x_ss + B u_ss + f = 0`` of one piece (docs/method.md §6.3).

    Parameters
    ----------
    x_ss : (n,) array
    u_ss : float, or (m,) for a plant with several inputs
    piece : int
        Index into ``plant.pieces``; ``plant.piece_of(x_ss) == piece``.
    mode : int
        The paper's mode number of that piece.
    reference : float
        The reference it was computed for (drivetrain: vehicle speed in km/h; linear plants:
        output/position).
    drifting_states : tuple of int
        State indices whose derivative is *not* zero at ``x_ss`` by construction. Empty except
        for the drivetrain at rest: in the open mode the clutch angle x1 keeps growing at the
        idle speed until the reset (29) discards it (docs/method.md §6.5), so x1 has no equilibrium.
    """

    x_ss: np.ndarray
    u_ss: Any
    piece: int
    mode: int
    reference: float
    drifting_states: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        x = check_array("SteadyState.x_ss", self.x_ss, shape=(None,))
        x = x.copy()
        x.setflags(write=False)
        object.__setattr__(self, "x_ss", x)
        if np.ndim(self.u_ss):  # several inputs: (m,)
            u_ss = check_array("SteadyState.u_ss", self.u_ss, shape=(None,)).copy()
            u_ss.setflags(write=False)
            object.__setattr__(self, "u_ss", u_ss)
        else:
            object.__setattr__(self, "u_ss", check_finite("SteadyState.u_ss", self.u_ss))
        object.__setattr__(self, "piece", check_int("SteadyState.piece", self.piece, minimum=0))
        object.__setattr__(self, "mode", check_int("SteadyState.mode", self.mode, minimum=1))
        object.__setattr__(self, "reference", check_finite("SteadyState.reference", self.reference))


@runtime_checkable
class Plant(Protocol):
    """A PWA plant in continuous time with one input.

    Members are read-only (a frozen dataclass's fields satisfy them). Besides its dynamics a
    plant declares two capabilities that code outside the plant would otherwise guess from its
    type: which pieces the controller may predict from a reset first state
    (:attr:`reset_on_exit`) and physical scales for the controller's weights
    (:meth:`physical_scales`); whether a compiled propagation kernel covers it
    (:meth:`kernel_regions`); and what its trace tables show besides the states
    (:meth:`trace_columns`). A plant without such a capability says so (all false, ``None``,
    empty).
    """

    @property
    def n_x(self) -> int:
        """State dimension."""
        ...

    @property
    def n_u(self) -> int:
        """Input dimension (1 for every shipped plant; user LTI plants may have several,
        docs/method.md §6.1.2)."""
        ...

    @property
    def state_names(self) -> tuple[str, ...]:
        """Length ``n_x``."""
        ...

    @property
    def input_name(self) -> str: ...

    @property
    def pieces(self) -> tuple[AffinePiece, ...]:
        """Every affine piece."""
        ...

    @property
    def mode_of_piece(self) -> np.ndarray:
        """(n_pieces,) int: the paper's mode number of each piece."""
        ...

    @property
    def constraints(self) -> Constraints: ...

    @property
    def reset_on_exit(self) -> np.ndarray:
        """(n_pieces,) bool: pieces on whose exit the reset map sets the first state to 0.

        The first state is meaningless inside them (drivetrain: the clutch torsion x1 while the
        clutch is open, reset (29)), so the controller may predict from ``x1 := 0``
        (docs/method.md §6.5). All false for a plant without such a reset.
        """
        ...

    def physical_scales(self, output_tolerance: float) -> tuple[np.ndarray, float] | None:
        """Scales of the states (n_x,) and the input for Bryson's-rule weights, given the
        acceptable error of the tracked output in its units; ``None`` when the plant knows none
        (docs/method.md §6.1)."""
        ...

    def kernel_regions(self) -> np.ndarray | None:
        """The region parameters of the compiled sub-stepping kernel, in its order, or
        ``None`` when no compiled kernel covers this plant (the numpy loop propagates it)."""
        ...

    def trace_columns(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """(K, n_x) states of one run -> extra per-sample quantities for its trace table and
        plots, by column name (drivetrain: ``axle_wrap``); empty when the plant has none."""
        ...

    def piece_of(self, x: np.ndarray) -> np.ndarray:
        """(R, n_x) -> (R,) int index into ``pieces``; total and unique for finite ``x``."""
        ...

    def mode_of(self, x: np.ndarray) -> np.ndarray:
        """(R, n_x) -> (R,) int paper mode number."""
        ...

    def reset(self, x: np.ndarray, piece_from: np.ndarray, piece_to: np.ndarray) -> np.ndarray:
        """Apply the reset map on the switch ``piece_from -> piece_to`` (R,) to ``x`` (R, n_x)."""
        ...

    def output(self, x: np.ndarray) -> np.ndarray:
        """(R, n_x) -> (R,) the tracked quantity."""
        ...

    def steady_state(self, reference: float) -> SteadyState:
        """The equilibrium consistent with ``reference`` (docs/method.md §6.3)."""
        ...


@dataclass(frozen=True, slots=True, kw_only=True)
class Signals:
    """How a plant's signals are named in plots and tables (docs/method.md §2 for the
    drivetrain's).

    Attributes
    ----------
    output, output_unit : str
        The tracked output (and reference) and its unit ("" when none).
    input, input_unit : str
        The input and its unit.
    input_names, input_units : tuple of str
        Per input, for a plant with several inputs (empty for one input: ``input``,
        ``input_unit``).
    mode_names : tuple of (mode number, name)
        The modes a "mode" panel shows; empty (or one mode) draws no mode panel.
    mode_title : str
        The mode panel's title.
    bound_unit : str
        The unit of the bounded states (31)–(32), in which the margin of the state bounds
        (I2) is measured; "" when they have none in common (:func:`bound_unit`).
    """

    output: str
    output_unit: str = ""
    input: str = "input"
    input_unit: str = ""
    input_names: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    mode_names: tuple[tuple[int, str], ...] = ()
    mode_title: str = "mode"
    bound_unit: str = ""

    def label(self, what: str) -> str:
        """``"name (unit)"`` of ``what`` ("output" or "input")."""
        name, unit = (self.output, self.output_unit) if what == "output" else (
            self.input, self.input_unit)  # fmt: skip
        return f"{name} ({unit})" if unit else name

    def input_labels(self) -> list[str]:
        """``"name (unit)"`` of every input (one for a one-input plant)."""
        if not self.input_names:
            return [self.label("input")]
        units = self.input_units or ("",) * len(self.input_names)
        return [f"{n} ({u})" if u else n for n, u in zip(self.input_names, units, strict=True)]


def bound_unit(state_units: tuple[str, ...], constraints: Constraints) -> str:
    """The unit the states with a finite bound share ("" when they have none in common, or
    no unit is declared): the unit of the state-bound margin (I2), the smallest distance of a
    bounded state to its bound."""
    if not state_units:
        return ""
    bounded = np.isfinite(constraints.x_min) | np.isfinite(constraints.x_max)
    units = {state_units[i] for i in np.flatnonzero(bounded)}
    return units.pop() if len(units) == 1 else ""


#: The unit of the I1/I3 margins of a plant whose inputs have different units.
INPUT_RANGE_UNIT = "fraction of input range"


def input_unit_of(units: tuple[str, ...]) -> str:
    """The unit the input margins (I1, I3) of a plant with several inputs are in: the inputs'
    common unit, else :data:`INPUT_RANGE_UNIT` (docs/method.md §6.1.2)."""
    return units[0] if len(set(units)) == 1 else INPUT_RANGE_UNIT


def input_margin_scale(signals: Signals, constraints: Constraints) -> np.ndarray | None:
    """What each input's I1/I3 margin is divided by (:func:`input_unit_of`): ``None`` for one
    input, ones when every input has the same unit, else each input's range
    ``u_max,i − u_min,i``."""
    if constraints.n_u == 1:
        return None
    units = signals.input_units or ("",) * constraints.n_u
    if len(set(units)) == 1:
        return np.ones(constraints.n_u)
    return np.asarray(constraints.u_max, dtype=float) - np.asarray(constraints.u_min, dtype=float)


def signals_of(plant: object) -> Signals:
    """The plant's :class:`Signals`: its ``signals`` member when it declares one (every
    shipped and table plant does), else names from ``state_names``/``input_name`` (a user
    plant class that declares none)."""
    declared = getattr(plant, "signals", None)
    if isinstance(declared, Signals):
        return declared
    return Signals(output="output", input=str(getattr(plant, "input_name", "input")))
