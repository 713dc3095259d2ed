"""Keep freed heap memory for reuse in the processes that run campaign chunks (glibc only).

A chunk allocates and frees (R, K) and (R, K, n) temporaries of a few MB over and over (the
invariant checks above all). With glibc's default, dynamically adjusted thresholds many of them
are mmapped or trimmed back to the kernel when freed, and the next one is faulted in (and zeroed)
page by page again, which costs system time on every run. Raising the mmap and trim thresholds
keeps that memory in the heap for the next temporary (figures: docs/performance.md); peak RSS is
unchanged, because what is kept is what the chunk needs anyway.

The same call asks numpy not to advise the kernel to back its large arrays (4 MB and more) with
transparent huge pages: where the kernel's THP policy is ``madvise``, the first chunk of a
process then faults its arrays in as huge pages, at several times the system time of ordinary
pages and with no gain in the computation's own time (figures: docs/performance.md). Both are
process-wide settings, so the runner applies them only in its own worker processes and in the
process that runs a campaign in-process; neither changes a result.
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1  # glibc <malloc.h>
_M_MMAP_THRESHOLD = -3
#: Allocations below this come from the heap (glibc's cap for the dynamic threshold is 32 MB).
MMAP_THRESHOLD_BYTES = 256 * 2**20
#: Free memory at the top of the heap kept instead of returned to the kernel.
TRIM_THRESHOLD_BYTES = 512 * 2**20

_TUNED: list[bool] = []


def reuse_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds once per process; ``False`` where that is not
    possible (another C library or platform), which only costs speed."""
    if _TUNED:
        return _TUNED[0]
    ok = False
    if sys.platform.startswith("linux"):
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):
            mallopt = None
        if mallopt is not None:
            ok = (
                mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
                and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
            )
    _TUNED.append(ok)
    _no_huge_pages_for_arrays()
    return ok


def _no_huge_pages_for_arrays() -> None:
    """numpy's switch for ``madvise(MADV_HUGEPAGE)`` on large arrays (what its
    ``NUMPY_MADVISE_HUGEPAGE=0`` sets at import), turned off where numpy has it."""
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2
        from numpy.core import multiarray  # type: ignore[no-redef]
    switch = getattr(multiarray, "_set_madvise_hugepage", None)
    if switch is not None:
        switch(False)
