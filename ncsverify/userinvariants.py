"""User invariants: a function from the typed trace to signed margins, with a unit and a role.

A user invariant is declared with :func:`user_invariant` around a function ``margins(trace:
BatchTrace, context: InvariantContext) -> (R, K) array``: the signed margin of every run at
every sample (> 0 holds, < 0 violated, NaN where it does not apply), in the declared unit. It
is reduced exactly like a built-in invariant (:func:`evaluate`: the worst margin over time, its
time, pass when ``margin ≥ −tolerance``; docs/method.md §8), so its per-run results have the
same form as I1–I10's. ``ncsverify.testing.check_invariant`` checks a declaration on simulated
traces (shape, dtype, determinism, independence from the batch, a unit).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ncsverify._validation import check_choice, check_nonnegative
from ncsverify.errors import ConfigError
from ncsverify.invariants import ROLE_NAMES, InvariantContext, InvariantResult, _result

if TYPE_CHECKING:
    from ncsverify.sim.trace import BatchTrace

__all__ = ["UserInvariant", "evaluate", "load_user_invariant", "user_invariant"]

Margins = Callable[["BatchTrace", InvariantContext], np.ndarray]


@dataclass(frozen=True, slots=True, kw_only=True)
class UserInvariant:
    """A user's invariant (module docstring).

    Attributes
    ----------
    name : str
    unit : str
        Unit of the margin (required: a margin without a unit cannot be read).
    label : str
        One line for tables.
    role : {"assumption", "guarantee", "requirement"}
        A user's invariant is a requirement unless it says otherwise.
    margins : callable
        ``margins(trace, context) -> (R, K)`` signed margins.
    """

    name: str
    unit: str
    margins: Margins
    label: str = ""
    role: str = "requirement"

    def __post_init__(self) -> None:
        if not isinstance(self.unit, str) or not self.unit.strip():
            raise ConfigError(f"user invariant {self.name!r}: unit must be a non-empty string")
        check_choice(f"user invariant {self.name!r} role", self.role, ROLE_NAMES)


def user_invariant(
    *, unit: str, label: str = "", role: str = "requirement", name: str | None = None
) -> Callable[[Margins], UserInvariant]:
    """Decorator: ``@user_invariant(unit="A")`` on ``def current(trace, context)``."""

    def wrap(fn: Margins) -> UserInvariant:
        return UserInvariant(name=name or fn.__name__, unit=unit, margins=fn,
                             label=label or (fn.__doc__ or "").strip().split("\n")[0],
                             role=role)  # fmt: skip

    return wrap


def evaluate(
    inv: UserInvariant, trace: BatchTrace, context: InvariantContext, *, tolerance: float = 0.0
) -> InvariantResult:
    """The per-run result of ``inv`` on ``trace``, reduced like the built-in invariants.

    Raises ConfigError naming the invariant when its margins are not an (R, K) float array.
    """
    tol = check_nonnegative(f"{inv.name}.tolerance", tolerance)
    r, k = trace.u.shape
    step = np.asarray(inv.margins(trace, context))
    if step.shape != (r, k):
        raise ConfigError(
            f"user invariant {inv.name!r}: margins must have shape (runs, samples) = {(r, k)}, "
            f"got {step.shape}"
        )
    if not np.issubdtype(step.dtype, np.floating):
        raise ConfigError(f"user invariant {inv.name!r}: margins must be floats, got {step.dtype}")
    return _result(step.astype(float), trace.Ts_s, tol)


_LOADED: dict[str, UserInvariant] = {}
#: The entry-point group a user package declares its invariants in.
GROUP = "ncsverify.invariants"


def load_user_invariant(where: str, name: str, reference: str) -> UserInvariant:
    """The UserInvariant ``reference`` names — a ``"package.module:attribute"`` reference or
    the name of an installed ``ncsverify.invariants`` entry point — as invariant ``name`` of
    the campaign (cached per process), registered with the invariants' tables (role, label,
    unit: ``ncsverify.invariants.register_user``) so statistics, JUnit and the CLI read it like
    a built-in one. Raises ConfigError naming ``where``."""
    from ncsverify.invariants import register_user
    from ncsverify.usercode import has_entry_point, is_reference, load_entry_point, load_object

    key = f"{name}={reference}"
    if key not in _LOADED:
        if not name.isidentifier():
            raise ConfigError(f"{where}: a user invariant's name must be an identifier, got "
                              f"{name!r}")  # fmt: skip
        if is_reference(reference):
            obj = load_object(where, reference)
        elif isinstance(reference, str) and has_entry_point(GROUP, reference):
            obj = load_entry_point(where, GROUP, reference)
        else:
            raise ConfigError(
                f"{where} = {reference!r}: expected a 'package.module:attribute' reference or "
                f"the name of an installed entry point in group {GROUP!r}"
            )
        if not isinstance(obj, UserInvariant):
            raise ConfigError(f"{where} = {reference!r}: expected a UserInvariant "
                              f"(@user_invariant), got {type(obj).__name__}")  # fmt: skip
        inv = UserInvariant(name=name, unit=obj.unit, margins=obj.margins, label=obj.label,
                            role=obj.role)  # fmt: skip
        register_user(name, role=inv.role, label=inv.label or name, unit=inv.unit)
        _LOADED[key] = inv
    return _LOADED[key]
