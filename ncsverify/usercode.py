"""Loading user code named by a campaign: ``"module:attribute"`` references and entry points.

**Trust boundary.** A campaign file is data, and nothing in it is imported implicitly: user
code runs only where a campaign *names* it — a ``"package.module:attribute"`` reference in a
key that takes one (``plant.model.statespace``, a ``kind``), or an entry point the campaign
selects by its name in one of the groups :data:`GROUPS`. Importing it runs that package's code
with the rights of the process, exactly like ``import`` in a script: run campaigns only from
sources you would run as code. A campaign's own folder is not put on ``sys.path``; the module
must be importable (installed, or on ``PYTHONPATH``).

A reference that cannot be resolved (no such module, an import that raises, no such
attribute, an entry point that is not installed or does not load) is a ConfigError naming the
campaign key and the reference (exit 2), with the exception's one-line reason.
"""

from __future__ import annotations

import importlib
import re
from importlib.metadata import entry_points
from typing import Any

from ncsverify._validation import _fmt
from ncsverify.errors import ConfigError

__all__ = [
    "GROUPS", "has_entry_point", "is_reference", "is_user_kind", "load_entry_point", "load_object",
]  # fmt: skip

#: Entry-point groups a user package may declare its extensions in.
GROUPS = ("ncsverify.plants", "ncsverify.controllers", "ncsverify.invariants", "ncsverify.delays")

_REFERENCE = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")


def is_reference(value: Any) -> bool:
    """Whether ``value`` has the form ``"package.module:attribute"``."""
    return isinstance(value, str) and _REFERENCE.match(value) is not None


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def load_object(where: str, reference: Any) -> Any:
    """The object ``reference`` (``"package.module:attribute"``) names.

    Raises ConfigError naming ``where`` when it is malformed, its module cannot be imported
    (missing, or raises while importing) or lacks the attribute.
    """
    if not is_reference(reference):
        raise ConfigError(
            f"{where} must be a reference 'package.module:attribute', got {_fmt(reference)}"
        )
    module_name, attr = str(reference).split(":", 1)
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise ConfigError(
            f"{where} = {reference!r}: module {exc.name or module_name!r} not found (install the "
            f"package or put it on PYTHONPATH)"
        ) from exc
    except Exception as exc:  # the user's module raised while importing
        raise ConfigError(
            f"{where} = {reference!r}: importing {module_name!r} failed ({_reason(exc)})"
        ) from exc
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as exc:
            raise ConfigError(
                f"{where} = {reference!r}: {module_name!r} has no attribute {attr!r}"
            ) from exc
    return obj


def is_user_kind(name: str) -> bool:
    """Whether a kind names user code: a reference, or an installed entry point of any group."""
    return is_reference(name) or any(has_entry_point(group, name) for group in GROUPS)


def has_entry_point(group: str, name: str) -> bool:
    """Whether an installed distribution declares the entry point ``name`` in ``group``."""
    return any(ep.name == name for ep in entry_points(group=group))


def load_entry_point(where: str, group: str, name: str) -> Any:
    """The object the installed entry point ``name`` of ``group`` loads.

    Raises ConfigError naming ``where`` when the group is unknown, no installed distribution
    declares ``name`` in it (the message lists those that do) or loading it fails.
    """
    if group not in GROUPS:
        raise ConfigError(
            f"{where}: entry-point group must be one of {list(GROUPS)}, got {group!r}"
        )
    found = entry_points(group=group)
    matches = [ep for ep in found if ep.name == name]
    if not matches:
        names = sorted(ep.name for ep in found)
        raise ConfigError(
            f"{where} = {name!r}: no installed entry point of that name in group {group!r} "
            f"(installed: {names or 'none'})"
        )
    try:
        return matches[0].load()
    except Exception as exc:
        raise ConfigError(
            f"{where} = {name!r}: loading entry point {matches[0].value!r} failed ({_reason(exc)})"
        ) from exc
