"""The local worker pool: loky's reusable process executor (the one joblib uses), with
single-threaded workers, owned here so the runner can stop it when a campaign ends.

Every call asks for the executor with the same arguments, so loky hands back the running one
and its workers keep their imports, compiled kernels and cached controller designs between the
campaign's chunks and its kept-trace pass.
"""

from __future__ import annotations

import os

from joblib.externals.loky import get_reusable_executor

#: Thread-count variables of the BLAS/OpenMP/numba runtimes (the ones joblib sets for its loky
#: workers too): with one process per core, threads inside a worker only oversubscribe.
_THREAD_VARIABLES = (
    "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS",
)  # fmt: skip
#: Seconds an idle worker waits for work before loky stops it.
IDLE_TIMEOUT_S = 300


_CURRENT: list = []  # the executor handed out last, for stop_workers


def local_pool(n_jobs: int):
    """The executor with ``n_jobs`` worker processes."""
    threads = str(max(1, (os.cpu_count() or 1) // n_jobs))
    pool = get_reusable_executor(
        max_workers=n_jobs, timeout=IDLE_TIMEOUT_S, env=dict.fromkeys(_THREAD_VARIABLES, threads)
    )
    _CURRENT[:] = [pool]
    return pool


def stop_workers() -> None:
    """Stop the pool's workers, if any, at once: they would hold their last chunk's memory, and
    a graceful stop at interpreter exit costs a few tenths of a second more."""
    while _CURRENT:
        _CURRENT.pop().shutdown(wait=True, kill_workers=True)
