"""The one exception family of ncsverify, for misuse only.

Infeasible, inaccurate, violated or diverged are *results* carried by statuses, never exceptions
(docs/develop.md rule 3).

A message that names a function's parameter holds it as a :class:`Param` among its parts
(``ConfigError(Param("n_jobs", 0), " must be >= 1")``): ``str()`` spells it as Python does
(``n_jobs=0``), and a front end with other names for the same values (the CLI's flags) spells
it its own way with :meth:`NcsVerifyError.spelled` (``--jobs 0``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping


class _NoValue:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NO_VALUE"


#: :attr:`Param.value` of a parameter named without its value.
NO_VALUE = _NoValue()


@dataclasses.dataclass(frozen=True, slots=True)
class Param:
    """A parameter named in an error message, optionally with the value given."""

    name: str
    value: object = NO_VALUE

    def spelled(self, flags: Mapping[str, str]) -> str:
        """``name`` / ``name=value`` (Python: the value's repr), or, when ``flags`` maps the
        name, ``--flag`` / ``--flag value`` (as typed; a switch given as ``True``: ``--flag``)."""
        flag = flags.get(self.name)
        if flag is None:
            return self.name if self.value is NO_VALUE else f"{self.name}={self.value!r}"
        if self.value is NO_VALUE or self.value is True:
            return flag
        return f"{flag} {self.value}"


class NcsVerifyError(Exception):
    """Base class of every error ncsverify raises on purpose.

    The arguments are the message's parts: text and :class:`Param` (see the module docstring).
    """

    def spelled(self, flags: Mapping[str, str]) -> str:
        """The message with its parameters spelled by ``flags`` (parameter name -> flag)."""
        return "".join(
            part.spelled(flags) if isinstance(part, Param) else str(part) for part in self.args
        )

    def __str__(self) -> str:
        return self.spelled({})


class ConfigError(NcsVerifyError, ValueError):
    """A parameter, argument or file value is invalid; the message names the field and value."""


class EnvironmentProblem(NcsVerifyError, RuntimeError):
    """A required optional dependency, file or service is missing."""


class ConformanceError(NcsVerifyError, AssertionError):
    """A user's plant, controller, delay process or invariant breaks its protocol
    (``ncsverify.testing.check_*``); the message says what, with the shapes or values seen."""
