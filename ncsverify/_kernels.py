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

numba caches each compiled kernel next to its source (``__pycache__``) and checks only that
source file's time stamp and size, so a kernel that calls into another kernel module would keep
its old machine code when only the callee changed (after a ``git pull``, say): the first time
the compiled kernels are chosen, :func:`_drop_stale_caches` compares one digest of every kernel
module's source with the one the caches were built from and deletes the caches when they differ.
"""

from __future__ import annotations

import hashlib
import importlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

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
    global _CACHES_CHECKED
    if value is None or value == "":
        value = "numba" if _numba_installed() else "numpy"
    if value not in CHOICES:
        raise EnvironmentProblem(f"{ENV_VAR} must be one of {list(CHOICES)}, got {value!r}")
    if value == "numba" and not _numba_installed():
        raise EnvironmentProblem(f"{ENV_VAR}=numba needs numba: pip install numba")
    if value == "numba" and not _CACHES_CHECKED:
        _drop_stale_caches()
        _CACHES_CHECKED = True
    return value


_CHOICE: str | None = None  # resolved on first use, so a bad value is reported where it matters
_CACHES_CHECKED = False  # _drop_stale_caches runs once per process
_LOADED: dict[str, object] = {}


def _drop_stale_caches(root: Path = Path(__file__).parent) -> bool:
    """Delete numba's caches of the kernel modules (``_*numba.py`` below ``root``) unless they
    were built from these sources (module docstring); True when it deleted them.

    The digest is kept in ``root/__pycache__``; where that folder cannot be written numba
    cannot cache there either, so there is nothing stale to find."""
    sources = sorted(root.rglob("_*numba.py"))
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in sources)).hexdigest()
    stamp = root / "__pycache__" / "kernels-source.sha256"
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    for source in sources:
        for cached in (source.parent / "__pycache__").glob(f"{source.stem}.*.nb[ci]"):
            cached.unlink(missing_ok=True)
    try:
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        pass
    return True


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
