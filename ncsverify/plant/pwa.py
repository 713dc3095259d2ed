"""A user PWA plant from a table of affine pieces and linear-inequality guards.

Piece ``i`` is ``ẋ = A_i x + B_i u + f_i`` on the polyhedron ``G_i x ≤ h_i`` (its guard); the
output is one row ``y = C x`` for all pieces. ``piece_of(x)`` is the first piece (in table
order) whose guard holds, so points on a shared boundary belong to the earlier piece and the
assignment is a function (docs/method.md §2: total and unique for finite states).

**Totality and uniqueness are checked on samples** when the plant is built: ``n_check``
points drawn uniformly in the state box (the finite state bounds, else ±``check_scale``) plus
each piece's own sample points must each satisfy some guard (total), and no point may lie
strictly inside two guards by more than ``1e-9`` (unique up to shared boundaries). A sampled
check cannot prove either property; it catches the usual table mistakes (a gap between two
pieces, overlapping guards, a flipped inequality). The draws use their own fixed generator
(seed 0), so a plant's check does not depend on anything else.

Campaign table (``[plant.model]``, :func:`pwa_from_config`): ``C``, the bounds and names of
the LTI model table (:mod:`ncsverify.plant.lti`), and ``pieces``: a list of tables with ``A``,
``B`` (a column), ``f`` (default 0), ``G``, ``h`` (the guard; both omitted: everywhere),
``mode`` (default: its position, from 1) and ``name``. No reset maps (the state is continuous
across guards).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ncsverify._linalg import rows_dot_in_order
from ncsverify._validation import _fmt, check_array, check_finite, check_int, check_known_keys
from ncsverify.errors import ConfigError
from ncsverify.plant.affine import AffinePiece
from ncsverify.plant.base import Constraints, Signals, SteadyState, bound_unit
from ncsverify.plant.lti import COMMON_KEYS, _names, _one_input, _one_output, model_bounds

__all__ = ["PIECE_KEYS", "PwaPlant", "pwa_from_config"]

PIECE_KEYS = ("A", "B", "f", "G", "h", "mode", "name")
_BOUNDARY_TOL = 1e-9


@dataclass(frozen=True, slots=True, kw_only=True)
class PwaPlant:
    """A PWA plant given by pieces and guards ``G_i x ≤ h_i`` (module docstring).

    Parameters
    ----------
    pieces : tuple of AffinePiece
        One input each.
    guards : tuple of (G (m_i, n), h (m_i,)) pairs
    modes : tuple of int
        The mode number of each piece (several pieces may share one).
    C : (n,) output row
    constraints : Constraints
    state_names, input_name, output_name, output_unit, input_unit, label, state_units
        As :class:`~ncsverify.plant.linear.LinearPlant`.
    n_check : int
        Sample points for the totality/uniqueness check.
    check_scale : float
        Half-width of the sampled box along unbounded states.
    """

    pieces: tuple[AffinePiece, ...]
    guards: tuple[tuple[np.ndarray, np.ndarray], ...]
    modes: tuple[int, ...]
    C: np.ndarray
    constraints: Constraints
    state_names: tuple[str, ...]
    input_name: str = "u"
    output_name: str = "y"
    output_unit: str = ""
    input_unit: str = ""
    label: str = "user PWA plant"
    state_units: tuple[str, ...] = ()
    n_check: int = 20000
    check_scale: float = 100.0
    n_x: int = field(init=False)
    n_u: int = field(init=False)
    mode_of_piece: np.ndarray = field(init=False)
    reset_on_exit: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        if not self.pieces:
            raise ConfigError("plant.model.pieces must list at least one piece")
        n = self.pieces[0].n_x
        for i, p in enumerate(self.pieces):
            if p.n_x != n or p.n_u != 1:
                raise ConfigError(
                    f"plant.model.pieces[{i}]: every piece needs {n} states and one input, got "
                    f"A {p.A.shape}, B {p.B.shape}"
                )
        if len(self.guards) != len(self.pieces) or len(self.modes) != len(self.pieces):
            raise ConfigError("PwaPlant needs one guard and one mode per piece")
        guards = []
        for i, (G, h) in enumerate(self.guards):
            G = check_array(f"plant.model.pieces[{i}].G", G, shape=(None, n)).copy()
            h = check_array(f"plant.model.pieces[{i}].h", h, shape=(G.shape[0],)).copy()
            G.setflags(write=False)
            h.setflags(write=False)
            guards.append((G, h))
        C = check_array("plant.model.C", self.C, shape=(n,)).copy()
        C.setflags(write=False)
        modes = np.array([check_int("plant.model.pieces.mode", m, minimum=1) for m in self.modes])
        modes.setflags(write=False)
        no_reset = np.zeros(len(self.pieces), dtype=bool)
        no_reset.setflags(write=False)
        if len(self.state_names) != n or self.constraints.x_min.shape != (n,):
            raise ConfigError(f"plant.model: state_names and state bounds must have {n} entries")
        if self.state_units and len(self.state_units) != n:
            raise ConfigError(f"plant.model.state_units must have {n} units, got "
                              f"{self.state_units}")  # fmt: skip
        object.__setattr__(self, "state_units", tuple(str(u) for u in self.state_units))
        for name, value in (("guards", tuple(guards)), ("C", C), ("n_x", n), ("n_u", 1),
                            ("mode_of_piece", modes), ("reset_on_exit", no_reset),
                            ("state_names", tuple(self.state_names))):  # fmt: skip
            object.__setattr__(self, name, value)
        self._check_partition()

    # ------------------------------------------------------------------ the partition
    def _slack(self, x: np.ndarray) -> np.ndarray:
        """(R, n) -> (R, pieces) the smallest ``h − G x`` of each guard (≥ 0: inside)."""
        x = np.asarray(x, dtype=float)
        out = np.empty((x.shape[0], len(self.pieces)))
        for i, (G, h) in enumerate(self.guards):
            if G.shape[0] == 0:
                out[:, i] = np.inf
            else:
                out[:, i] = (h[None, :] - rows_dot_in_order(x, G)).min(axis=1)
        return out

    def _check_partition(self) -> None:
        n = self.n_x
        lo = np.where(np.isfinite(self.constraints.x_min), self.constraints.x_min,
                      -self.check_scale)  # fmt: skip
        hi = np.where(np.isfinite(self.constraints.x_max), self.constraints.x_max,
                      self.check_scale)  # fmt: skip
        rng = np.random.default_rng(0)
        x = lo + (hi - lo) * rng.random((check_int("n_check", self.n_check, minimum=1), n))
        slack = self._slack(x)
        outside = ~(slack >= 0).any(axis=1)
        if outside.any():
            p = x[np.flatnonzero(outside)[0]]
            raise ConfigError(
                f"plant.model.pieces: the guards are not total: the state {_fmt(p.tolist())} "
                f"satisfies no guard (a gap between pieces?)"
            )
        inside = (slack > _BOUNDARY_TOL).sum(axis=1)
        if (inside > 1).any():
            row = int(np.flatnonzero(inside > 1)[0])
            both = np.flatnonzero(slack[row] > _BOUNDARY_TOL)[:2].tolist()
            raise ConfigError(
                f"plant.model.pieces: the guards of pieces {both} overlap: the state "
                f"{_fmt(x[row].tolist())} lies strictly inside both"
            )

    @property
    def signals(self) -> Signals:
        """Output and input names and units; the modes named after their first piece."""
        names: dict[int, str] = {}
        for p, mode in zip(self.pieces, self.mode_of_piece.tolist(), strict=True):
            names.setdefault(int(mode), p.name)
        return Signals(output=self.output_name, output_unit=self.output_unit,
                       input=self.input_name, input_unit=self.input_unit,
                       mode_names=tuple(sorted(names.items())),
                       bound_unit=bound_unit(self.state_units, self.constraints))  # fmt: skip

    def piece_of(self, x: np.ndarray) -> np.ndarray:
        """(R, n) -> (R,) the first piece whose guard holds (module docstring).

        Raises ConfigError for a state no guard holds (the sampled totality check missed it).
        """
        slack = self._slack(np.atleast_2d(x))
        ok = slack >= 0
        if not ok.any(axis=1).all():
            bad = np.atleast_2d(x)[np.flatnonzero(~ok.any(axis=1))[0]]
            raise ConfigError(f"PwaPlant: the state {_fmt(bad.tolist())} satisfies no guard")
        return ok.argmax(axis=1)

    def mode_of(self, x: np.ndarray) -> np.ndarray:
        """(R, n) -> (R,) the mode of each state's piece."""
        return self.mode_of_piece[self.piece_of(x)]

    def reset(self, x: np.ndarray, piece_from: np.ndarray, piece_to: np.ndarray) -> np.ndarray:
        """Identity: the table declares no reset maps."""
        return np.array(x, dtype=float, copy=True)

    def output(self, x: np.ndarray) -> np.ndarray:
        """(R, n) -> (R,) ``x @ C`` summed in order (row-independent bits)."""
        return rows_dot_in_order(np.asarray(x, dtype=float), self.C[None, :])[:, 0]

    def steady_state(self, reference: float) -> SteadyState:
        """The equilibrium with ``C x_ss = reference`` of the first piece whose guard holds at
        it (docs/method.md §6.3); ConfigError when no piece has one inside its guard."""
        r = check_finite("reference", reference)
        n = self.n_x
        for i, p in enumerate(self.pieces):
            M = np.zeros((n + 1, n + 1))
            M[:n, :n] = p.A
            M[:n, n] = p.B[:, 0]
            M[n, :n] = self.C
            if np.linalg.matrix_rank(M) < n + 1:
                continue
            sol = np.linalg.solve(M, np.concatenate([-p.f, [r]]))
            if int(self.piece_of(sol[None, :n])[0]) == i:
                return SteadyState(x_ss=sol[:n], u_ss=float(sol[n]), piece=i,
                                   mode=int(self.mode_of_piece[i]), reference=r)  # fmt: skip
        raise ConfigError(
            f"reference={r}: no piece of the PWA plant has a unique equilibrium inside its guard"
        )

    def physical_scales(self, output_tolerance: float) -> None:
        """``None``: no physical scales are known (give ``lqr_x_scale``/``lqr_u_scale``)."""
        return None

    def kernel_regions(self) -> None:
        """``None``: the numpy loop propagates it."""
        return None

    def trace_columns(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """None besides the states and the output."""
        return {}


def pwa_from_config(
    model: Mapping[str, Any], overrides: Mapping[str, float] | None = None, *,
    where: str = "plant.model",
) -> PwaPlant:  # fmt: skip
    """The PWA plant of a ``[plant.model]`` table (module docstring). ``overrides`` is not
    supported (a PWA table takes no sampled parameters)."""
    check_known_keys(where, model, ("pieces", *COMMON_KEYS))
    if overrides:
        raise ConfigError(f"plant.parameters are not supported for a PWA table, got {overrides}")
    raw = model.get("pieces")
    if not isinstance(raw, (list, tuple)) or not raw:
        raise ConfigError(f"{where}.pieces must be a list of piece tables, got {_fmt(raw)}")
    pieces, guards, modes = [], [], []
    n = None
    for i, item in enumerate(raw):
        pw = f"{where}.pieces[{i}]"
        if not isinstance(item, Mapping):
            raise ConfigError(f"{pw} must be a table, got {_fmt(item)}")
        check_known_keys(pw, item, PIECE_KEYS)
        if "A" not in item or "B" not in item:
            raise ConfigError(f"{pw} needs A and B")
        A = check_array(f"{pw}.A", item["A"], shape=(None, None))
        n = A.shape[0] if n is None else n
        if A.shape != (n, n):
            raise ConfigError(f"{pw}.A must be {n}x{n}, got shape {A.shape}")
        B = _one_input(pw, item["B"], n)
        f = check_array(f"{pw}.f", item.get("f", np.zeros(n)), shape=(n,))
        G = check_array(f"{pw}.G", item.get("G", np.zeros((0, n))), shape=(None, n))
        h = check_array(f"{pw}.h", item.get("h", np.zeros(G.shape[0])), shape=(G.shape[0],))
        name = item.get("name", f"piece {i}")
        pieces.append(AffinePiece(A=A, B=B.reshape(n, 1), f=f, name=str(name)))
        guards.append((G, h))
        modes.append(item.get("mode", i + 1))
    assert n is not None
    if "C" not in model:
        raise ConfigError(f"{where}.C is required (the tracked output row)")
    C = _one_output(where, model["C"], n)
    names = _names(where, {"label": "user PWA plant", **model}, n)
    return PwaPlant(
        pieces=tuple(pieces), guards=tuple(guards), modes=tuple(modes), C=C,
        constraints=model_bounds(where, n, model), **names,
    )  # fmt: skip
