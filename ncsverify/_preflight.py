"""Checks made before a campaign simulates anything, so bad flags or an unusable environment fail
in a second with a one-line message instead of after minutes of simulation (or never).

Every check raises :class:`~ncsverify.errors.ConfigError` (a bad value: the parameter or key and
the value, parameters as :class:`~ncsverify.errors.Param` so the CLI can name its flags) or
:class:`~ncsverify.errors.EnvironmentProblem` (a place or service that does not work: where, why,
and what to do) and writes nothing that outlives it.
"""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path

from ncsverify._validation import check_int
from ncsverify.errors import ConfigError, EnvironmentProblem, Param

#: Seconds to wait for a dask scheduler to accept a connection.
SCHEDULER_TIMEOUT_S = 5.0
#: Worker processes beyond this are refused (far beyond any useful count per machine).
MAX_JOBS = 1024


def check_count(name: str, value: object, *, maximum: int | None = None) -> int | None:
    """``value`` as an int >= 1 (None stays None), else ConfigError naming parameter ``name``."""
    if value is None:
        return None
    try:
        number = check_int(name, value, minimum=1)
    except ConfigError as exc:  # "NAME must ...": the name as a parameter
        raise ConfigError(Param(name), str(exc).removeprefix(name)) from None
    if maximum is not None and number > maximum:
        raise ConfigError(Param(name), f" must be <= {maximum}, got {number}")
    return number


def _existing_ancestor(path: Path) -> Path:
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_writable_folder(folder: str | Path, what: str | Param) -> None:
    """``folder`` (existing or to be created) can take new files: a probe file is created in it,
    or in its nearest existing ancestor, and removed. ``what`` names it in messages."""
    anchor = _existing_ancestor(Path(folder))
    if not anchor.is_dir():
        raise ConfigError(
            what, f": {str(anchor)!r} is a file, not a folder; choose a path under a folder"
        )
    probe = anchor / f".ncsverify-probe-{os.getpid()}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
    except OSError as exc:
        raise EnvironmentProblem(
            what, f": cannot write in {str(anchor)!r} ({exc.strerror or exc}); choose a "
            "writable place"
        ) from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()


def check_writable_file(path: str | Path, what: str | Param) -> None:
    """A file can be written (atomically: a temp file next to it, renamed) at ``path``.
    ``what`` names it in messages (a :class:`Param` is shown with the path as its value)."""
    target = Path(path)
    named = Param(what.name, str(target)) if isinstance(what, Param) else f"{what} {str(target)!r}"
    if target.is_dir():
        raise ConfigError(named, " is a folder; give a file path")
    check_writable_folder(target.parent, named)


def check_scheduler(address: str | None) -> None:
    """A dask scheduler accepts TCP connections at ``address`` (``tcp://host:port`` or
    ``host:port``; other schemes are left to dask), within :data:`SCHEDULER_TIMEOUT_S`."""
    if not address:
        raise ConfigError(
            Param("backend", "dask"), " needs ", Param("scheduler"),
            " (the dask scheduler's address, e.g. tcp://host:8786)",
        )  # fmt: skip
    scheme, _, rest = address.rpartition("://")
    if scheme not in ("", "tcp", "tls"):
        return
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(Param("scheduler"), f" must look like tcp://HOST:PORT, got {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), SCHEDULER_TIMEOUT_S):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise EnvironmentProblem(
            Param("scheduler", address), f": no dask scheduler answers there ({reason}); start "
            "one (`dask scheduler`) or give the address it prints"
        ) from None


def available_memory_bytes() -> int | None:
    """Memory the campaign can use without swapping (Linux: MemAvailable), None if unknown."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    with contextlib.suppress(AttributeError, ValueError, OSError):
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return None


def gib(n_bytes: float) -> str:
    """A byte count for messages (``"14.6 TiB"``)."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if n_bytes >= size:
            return f"{n_bytes / size:.1f} {unit}"
    return f"{n_bytes / 2**10:.0f} KiB"
