"""The allocator setting for campaign processes (ncsverify._malloc)."""

from __future__ import annotations

import ctypes
import subprocess
import sys

import pytest

from ncsverify._malloc import reuse_freed_memory


def _glibc() -> bool:
    try:
        return bool(ctypes.CDLL(None).gnu_get_libc_version)
    except (OSError, AttributeError):
        return False


@pytest.mark.skipif(not (sys.platform.startswith("linux") and _glibc()), reason="glibc only")
def test_thresholds_are_raised_once_per_process():
    # In a fresh process: the first call tunes glibc, later calls report the same.
    code = (
        "from ncsverify._malloc import reuse_freed_memory as r, _TUNED\n"
        "assert r() is True and r() is True and _TUNED == [True]\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_never_raises():
    assert reuse_freed_memory() in (True, False)
