"""One registry per extension point (docs/develop.md rule 11).

Every extension point — plants, controllers, Problem 2 solvers, delay processes, references,
actuator fidelities, sampling designs and invariants — keeps its entries in one
:class:`Registry`, next to its implementation (``plant/registry.py``, ``sim/controller_node.py``,
``control/problem2.py``, ``network/delays.py``, ``sim/references.py``, ``sim/engine.py``,
``campaign/designs.py``, ``invariants.py``). An entry declares its name, a label for people, its
unit where it has one, the settings a campaign may give it (:class:`Setting`: key, check,
default) and its factory. The campaign schema (accepted kinds, settings, defaults), the CLI's
``choices=``, the report's labels and units, JUnit names and the docs read the registries, so a
new entry is accepted everywhere at once, and a kind is named nowhere else
(``tests/unit/test_registries.py`` scans the package for lists of registered names).

This module is a leaf: it imports only the error family and the argument checks, so every layer
can declare its entries here without importing upwards.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

from ncsverify._validation import _fmt, check_choice, check_known_keys
from ncsverify.errors import ConfigError

__all__ = [
    "Entry", "Named", "Registry", "Setting", "check_bool", "check_settings", "settings_defaults",
]  # fmt: skip

#: A check: ``check(where, value)`` returns the value (converted) or raises ConfigError naming
#: ``where`` (the ``ncsverify._validation`` checks have this shape).
Check = Callable[[str, Any], Any]


def check_bool(name: str, value: Any) -> bool:
    """``value`` if it is a bool, else a ConfigError naming ``name``."""
    if not isinstance(value, bool):
        raise ConfigError(f"{name} must be true or false, got {_fmt(value)}")
    return value


@dataclass(frozen=True, slots=True, kw_only=True)
class Setting:
    """One key an entry accepts in a campaign (or from Python).

    Attributes
    ----------
    key : str
    check : callable
        ``check(where, value)`` -> the checked value; raises ConfigError naming ``where``.
    default : object
        The value used when the key is not given (``None``: the entry's own rule, stated in
        ``doc``).
    doc : str
        One line: what it is and its unit.
    sampled : bool
        Whether a campaign may give a distribution table for it (numbers only).
    required : bool
        Whether it must be given (then ``default`` is unused).
    is_list : bool
        A list of values, each passing ``check``.
    """

    key: str
    check: Check
    default: Any = None
    doc: str = ""
    sampled: bool = True
    required: bool = False
    is_list: bool = False


class Named(Protocol):
    """What a registry holds: an entry with a name and a label."""

    @property
    def name(self) -> str: ...

    @property
    def label(self) -> str: ...


@dataclass(frozen=True, slots=True, kw_only=True)
class Entry:
    """A plain registry entry: name, label, unit, settings schema and factory.

    Extension points whose entries need more (a plant's state count, a controller's CLF flag)
    declare their own frozen entry class with these fields first.
    """

    name: str
    label: str
    factory: Callable[..., Any]
    unit: str = ""
    settings: tuple[Setting, ...] = ()


E = TypeVar("E", bound=Named)


class Registry(Generic[E]):
    """Entries of one extension point, by name, in registration order.

    Iterating yields the names (so a registry serves as argparse ``choices=`` and in
    ``check_choice``); ``registry[name]`` is the entry, with a did-you-mean error naming the
    extension point for an unknown name.

    Parameters
    ----------
    point : str
        What the entries are, for messages (``"plant kind"``).
    entries : iterable of entries
    default : str, optional
        The name used when a campaign does not give one.
    resolve : callable, optional
        ``resolve(where, name)`` -> an entry for a name that is not registered (a user's
        ``"package.module:attribute"`` reference or an installed entry point,
        ``ncsverify.usercode``), or None when ``name`` is neither; a resolved entry is
        registered under ``name`` for the rest of the process. Without it an unknown name is an
        error.
    """

    def __init__(
        self,
        point: str,
        entries: tuple[E, ...] = (),
        *,
        default: str | None = None,
        resolve: Callable[[str, str], E | None] | None = None,
    ):
        self.point = point
        self.resolve = resolve
        self._entries: dict[str, E] = {}
        for entry in entries:
            self.register(entry)
        if default is not None and default not in self._entries:
            raise ValueError(f"default {default!r} of the {point} registry is not registered")
        self.default = default

    # ---------------------------------------------------------------- registration
    def register(self, entry: E) -> E:
        """Add ``entry`` (its name must be new); returns it."""
        if entry.name in self._entries:
            raise ValueError(f"{self.point} {entry.name!r} is registered twice")
        self._entries[entry.name] = entry
        return entry

    def unregister(self, name: str) -> None:
        """Remove the entry ``name`` (it must not be the default)."""
        if name == self.default:
            raise ValueError(f"the default {self.point} {name!r} cannot be removed")
        del self._entries[name]

    @contextmanager
    def temporarily(self, entry: E) -> Iterator[E]:
        """``entry`` registered inside the ``with`` block only (for tests and experiments)."""
        self.register(entry)
        try:
            yield entry
        finally:
            self.unregister(entry.name)

    # ---------------------------------------------------------------- lookup
    @property
    def names(self) -> tuple[str, ...]:
        """Registered names, in registration order (read now: registration may add some)."""
        return tuple(self._entries)

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(self._entries))

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def __getitem__(self, name: str) -> E:
        return self.get(self.point, name)

    def get(self, where: str, name: Any) -> E:
        """The entry ``name``; a ConfigError naming ``where`` (a key path) if there is none
        (after trying ``resolve`` on a name that is not registered)."""
        if name not in self._entries and self.resolve is not None and isinstance(name, str):
            entry = self.resolve(where, name)
            if entry is not None:
                if entry.name != name:
                    raise ConfigError(
                        f"{where} = {name!r}: the user entry it names is called {entry.name!r}"
                    )
                return self.register(entry)
        return self._entries[check_choice(where, name, self._entries)]

    def entries(self) -> tuple[E, ...]:
        """The entries, in registration order."""
        return tuple(self._entries.values())

    def label(self, name: str) -> str:
        """The label of ``name``, or ``name`` itself if it is not registered (old results)."""
        entry = self._entries.get(name)
        return entry.label if entry is not None else name

    def __repr__(self) -> str:
        return f"Registry({self.point!r}, {list(self._entries)})"


# ------------------------------------------------------------------------- settings schemas
def settings_defaults(settings: tuple[Setting, ...]) -> dict[str, Any]:
    """``{key: default}`` of a settings schema."""
    return {s.key: s.default for s in settings}


def check_settings(
    where: str, values: Mapping[str, Any], settings: tuple[Setting, ...]
) -> dict[str, Any]:
    """``values`` checked against a settings schema: unknown keys are errors with a
    did-you-mean hint, and each value passes its setting's check (``where.key`` in messages)."""
    by_key = {s.key: s for s in settings}
    check_known_keys(where, values, by_key)
    return {key: by_key[key].check(f"{where}.{key}", value) for key, value in values.items()}
