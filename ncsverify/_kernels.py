"""The one switch between the compiled (numba) kernels and their numpy references.

Every per-step hot path with a compiled kernel (the exact Problem 2 solver, the box (11) and the
support of ``W`` (12), the drivetrain's sub-stepping and piece lookup, the verifier's boxes (11)
and invariants I4 and I8) asks :func:`use_numba`
at call time. Each kernel performs the same floating-point operations in the same order as its
numpy reference, so the choice changes speed only, never a bit of a results table (tests run a
campaign both ways).

The choice comes from the environment variable ``NCSVERIFY_KERNELS`` (``numba`` or ``numpy``),
read once, at import; unset, numba is used when it is installed. Worker processes inherit it (the
variable for spawned workers, the module state for forked ones). :func:`kernels` switches it
for a block of code (tests).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterator
from contextlib import contextmanager

from ncsverify.errors import EnvironmentProblem

__all__ = ["CHOICES", "ENV_VAR", "active", "kernels", "load", "use_numba"]

ENV_VAR = "NCSVERIFY_KERNELS"
CHOICES = ("numba", "numpy")


def _numba_installed() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _resolve(value: str | None) -> str:
    if value is None or value == "":
        return "numba" if _numba_installed() else "numpy"
    if value not in CHOICES:
        raise EnvironmentProblem(f"{ENV_VAR} must be one of {list(CHOICES)}, got {value!r}")
    if value == "numba" and not _numba_installed():
        raise EnvironmentProblem(f"{ENV_VAR}=numba needs numba: pip install numba")
    return value


_CHOICE: str | None = None  # resolved on first use, so a bad value is reported where it matters
_LOADED: dict[str, object] = {}


def active() -> str:
    """``"numba"`` or ``"numpy"``: the kernels in use."""
    global _CHOICE
    if _CHOICE is None:
        _CHOICE = _resolve(os.environ.get(ENV_VAR))
    return _CHOICE


def use_numba() -> bool:
    """True when the compiled kernels are in use (cheap: called on every step)."""
    return (_CHOICE or active()) == "numba"


def load(module: str):
    """The compiled kernel module ``module`` (imported on first use: compile or cache-load cost).

    Only called when :func:`use_numba` is true, so numba is installed."""
    mod = _LOADED.get(module)
    if mod is None:
        mod = _LOADED[module] = importlib.import_module(module)
    return mod


@contextmanager
def kernels(choice: str) -> Iterator[None]:
    """Use ``choice`` (``"numba"`` or ``"numpy"``) inside the block, in this process and in any
    worker process started inside it; the previous choice is restored afterwards."""
    global _CHOICE
    new = _resolve(choice)
    old_choice, old_env = _CHOICE, os.environ.get(ENV_VAR)
    _CHOICE = new
    os.environ[ENV_VAR] = new
    try:
        yield
    finally:
        _CHOICE = old_choice
        if old_env is None:
            os.environ.pop(ENV_VAR, None)
        else:
            os.environ[ENV_VAR] = old_env
