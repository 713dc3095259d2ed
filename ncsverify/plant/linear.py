"""Linear (single-piece) plants implementing :class:`~ncsverify.plant.base.Plant`.

Two factories serve as small reference cases: the TrueTime DC servo ``G(s) = 1000/(s(s+1))`` and
the double integrator ``G(s) = 1/s²``. Both use the states (position, velocity); the output is the
position, so ``steady_state(r)`` is ``x_ss = (r, 0)``, ``u_ss = 0`` (both plants have a pole at the
origin, hence zero input holds any position).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ncsverify._linalg import rows_dot_in_order
from ncsverify._validation import check_array, check_finite
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import AffinePiece
from ncsverify.plant.base import Constraints, Signals, SteadyState, bound_unit, input_unit_of

__all__ = ["LinearPlant", "dc_servo", "double_integrator"]


@dataclass(frozen=True, slots=True, kw_only=True)
class LinearPlant:
    """A plant with one affine piece ``ẋ = A x + B u + f`` and output ``y = C x``.

    Parameters
    ----------
    piece : AffinePiece
        The single piece; ``B`` has one column per input.
    C : (n,) array
        Output row (``output(x) = x @ C``).
    state_names : tuple of str
    input_name : str
    constraints : Constraints
    output_name : str
        What the output is, for plots and tables (the reference is in the same unit).
    output_unit, input_unit : str
        Units of the output (and reference) and of the input, for labels ("" when none).
    label : str
        What the plant is, for reports.
    state_units : tuple of str
        The unit of each state ("" each when not declared); the state-bound margin (I2) is
        shown in the unit the bounded states share.
    input_names, input_units : tuple of str
        Per input, for a plant with several inputs (docs/method.md §6.1.2); empty for one
        input (``input_name``, ``input_unit``).
    """

    piece: AffinePiece
    C: np.ndarray
    state_names: tuple[str, ...]
    input_name: str
    constraints: Constraints
    output_name: str = "position"
    output_unit: str = ""
    input_unit: str = ""
    label: str = "linear plant"
    state_units: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    n_x: int = field(init=False)
    n_u: int = field(init=False)
    pieces: tuple[AffinePiece, ...] = field(init=False)
    mode_of_piece: np.ndarray = field(init=False)
    reset_on_exit: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n = self.piece.n_x
        m = self.piece.n_u
        if m != self.constraints.n_u:
            raise ConfigError(f"LinearPlant.constraints must bound {m} inputs, got "
                              f"{self.constraints.n_u}")  # fmt: skip
        for name in ("input_names", "input_units"):
            value = tuple(str(v) for v in getattr(self, name))
            if value and (m == 1 or len(value) != m):
                raise ConfigError(f"LinearPlant.{name} must list {m} entries for {m} inputs "
                                  f"(none for one input), got {value}")  # fmt: skip
            object.__setattr__(self, name, value)
        C = check_array("LinearPlant.C", self.C, shape=(n,)).copy()
        C.setflags(write=False)
        if len(self.state_names) != n:
            raise ConfigError(
                f"LinearPlant.state_names must have {n} names, got {self.state_names}"
            )
        if self.constraints.x_min.shape != (n,):
            raise ConfigError(f"LinearPlant.constraints must bound {n} states")
        if self.state_units and len(self.state_units) != n:
            raise ConfigError(f"LinearPlant.state_units must have {n} units, got "
                              f"{self.state_units}")  # fmt: skip
        object.__setattr__(self, "state_units", tuple(str(u) for u in self.state_units))
        modes = np.ones(1, dtype=int)
        modes.setflags(write=False)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "n_x", n)
        object.__setattr__(self, "n_u", m)
        object.__setattr__(self, "pieces", (self.piece,))
        object.__setattr__(self, "mode_of_piece", modes)
        no_reset = np.zeros(1, dtype=bool)
        no_reset.setflags(write=False)
        object.__setattr__(self, "reset_on_exit", no_reset)

    def physical_scales(self, output_tolerance: float) -> None:
        """``None``: a linear plant knows no physical scales (give the controller explicit
        ``lqr_x_scale``/``lqr_u_scale`` instead)."""
        return None

    def kernel_regions(self) -> None:
        """``None``: the numpy loop propagates a linear plant."""
        return None

    def trace_columns(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """None besides the states and the output."""
        return {}

    @property
    def signals(self) -> Signals:
        """Output and input names and units for plots (one mode: no mode panel)."""
        # Several inputs: the unit of the input margins (I1, I3) is their common unit, else a
        # fraction of each input's range (docs/method.md §6.1.2).
        input_unit = input_unit_of(self.input_units) if self.input_names else self.input_unit
        return Signals(output=self.output_name, output_unit=self.output_unit,
                       input=self.input_name, input_unit=input_unit,
                       input_names=self.input_names, input_units=self.input_units,
                       bound_unit=bound_unit(self.state_units, self.constraints))  # fmt: skip

    def piece_of(self, x: np.ndarray) -> np.ndarray:
        """(R, n) -> (R,) zeros: one piece covers the whole state space."""
        return np.zeros(np.asarray(x).shape[0], dtype=int)

    def mode_of(self, x: np.ndarray) -> np.ndarray:
        """(R, n) -> (R,) ones (mode 1)."""
        return np.ones(np.asarray(x).shape[0], dtype=int)

    def reset(self, x: np.ndarray, piece_from: np.ndarray, piece_to: np.ndarray) -> np.ndarray:
        """Identity: a linear plant has no reset map."""
        return np.array(x, dtype=float, copy=True)

    def output(self, x: np.ndarray) -> np.ndarray:
        """(R, n) -> (R,) ``x @ C``, summed left to right (not BLAS: the same bits for a row
        whatever the rows around it)."""
        return rows_dot_in_order(np.asarray(x, dtype=float), self.C[None, :])[:, 0]

    def steady_state(self, reference: float) -> SteadyState:
        """Equilibrium with ``C x_ss = reference``: solve ``[A B; C 0] [x; u] = [-f; r]``
        (several inputs: the one with the least-norm input, docs/method.md §6.1.2).

        Raises ConfigError when that square system is singular (no unique equilibrium).
        """
        r = check_finite("reference", reference)
        A, B, f = self.piece.A, self.piece.B, self.piece.f
        if self.n_u > 1:
            # Several inputs: the least-norm input of the affine set of equilibria.
            from ncsverify.control.multi_input import steady_state_inputs

            x_ss, u_ss = steady_state_inputs(A, B, f, self.C, r)
            return SteadyState(x_ss=x_ss, u_ss=u_ss, piece=0, mode=1, reference=r)
        n = self.n_x
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = A
        M[:n, n] = B[:, 0]
        M[n, :n] = self.C
        rhs = np.concatenate([-f, [r]])
        if np.linalg.matrix_rank(M) < n + 1:
            raise ConfigError(
                f"reference={r}: the equilibrium of this plant is not unique ([A B; C 0] singular)"
            )
        sol = np.linalg.solve(M, rhs)
        return SteadyState(x_ss=sol[:n], u_ss=float(sol[n]), piece=0, mode=1, reference=r)


def _position_velocity(
    A, b, *, name: str, input_name: str, u_min: float, u_max: float, du_max_per_s: float
) -> LinearPlant:
    """A second-order plant with states (position, velocity), output the position, the input
    box and rate bound given and the states unbounded."""
    piece = AffinePiece(A=np.array(A), B=np.array(b).reshape(2, 1), f=np.zeros(2), name=name)
    constraints = Constraints(
        u_min=u_min, u_max=u_max, du_max_per_s=du_max_per_s,
        x_min=np.full(2, -np.inf), x_max=np.full(2, np.inf),
    )  # fmt: skip
    return LinearPlant(
        piece=piece,
        C=np.array([1.0, 0.0]),
        state_names=("position", "velocity"),
        input_name=input_name,
        constraints=constraints,
    )


def dc_servo(
    *, gain: float = 1000.0, u_min: float = -1.0, u_max: float = 1.0, du_max_per_s: float = np.inf
) -> LinearPlant:
    """TrueTime's DC servo ``gain/(s(s+1))``: ``ẋ1 = x2``, ``ẋ2 = −x2 + gain·u``.

    States (position, velocity); output the position. Input bounds default to ±1 (a normalised
    voltage, our choice: the servo example is unconstrained), no rate bound.
    """
    k = check_finite("gain", gain)
    return _position_velocity(
        [[0.0, 1.0], [0.0, -1.0]], [0.0, k], name="dc servo", input_name="voltage",
        u_min=u_min, u_max=u_max, du_max_per_s=du_max_per_s,
    )  # fmt: skip


def double_integrator(
    *, u_min: float = -1.0, u_max: float = 1.0, du_max_per_s: float = np.inf
) -> LinearPlant:
    """Double integrator ``ẋ1 = x2``, ``ẋ2 = u``; states (position, velocity), output position."""
    return _position_velocity(
        [[0.0, 1.0], [0.0, 0.0]], [0.0, 1.0], name="double integrator", input_name="force",
        u_min=u_min, u_max=u_max, du_max_per_s=du_max_per_s,
    )  # fmt: skip
