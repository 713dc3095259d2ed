"""The one exception family of ncsverify, for misuse only.

Infeasible, inaccurate, violated or diverged are *results* carried by statuses, never exceptions
(docs/develop.md rule 3).
"""


class NcsVerifyError(Exception):
    """Base class of every error ncsverify raises on purpose."""


class ConfigError(NcsVerifyError, ValueError):
    """A parameter, argument or file value is invalid; the message names the field and value."""


class EnvironmentProblem(NcsVerifyError, RuntimeError):
    """A required optional dependency, file or service is missing."""
