"""The local worker pool for campaign chunks: forked workers on Linux, loky elsewhere.

On Linux the workers are forked from the campaign's process (``concurrent.futures`` with the
``fork`` start method), so they start with everything it has imported already (numpy, scipy,
pandas, numba, the package: ~0.7 s per worker otherwise, measured 1-2 s off a 20 s two-worker
campaign). That is safe here because the runner creates the pool before its process has started
any thread of its own, and the libraries below that keep thread pools (OpenBLAS, Arrow) re-create
them in a forked child. Elsewhere (macOS, Windows: no safe ``fork``) loky's reusable executor,
the one joblib uses, with single-threaded workers.

One pool per process and worker count, reused between a campaign's chunks and its kept-trace
pass (the workers keep their compiled kernels and cached controller designs), and stopped when
the campaign ends.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import sys

#: Thread-count variables of the BLAS/OpenMP/numba runtimes (the ones joblib sets for its loky
#: workers too): with one process per core, threads inside a worker only oversubscribe.
_THREAD_VARIABLES = (
    "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS",
)  # fmt: skip
#: Seconds an idle loky worker waits for work before it stops.
IDLE_TIMEOUT_S = 300

_CURRENT: dict[int, concurrent.futures.Executor] = {}


def _use_fork() -> bool:
    return sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()


def local_pool(n_jobs: int) -> concurrent.futures.Executor:
    """The executor with ``n_jobs`` worker processes (created on first use)."""
    pool = _CURRENT.get(n_jobs)
    if pool is not None:
        return pool
    if _use_fork():
        pool = concurrent.futures.ProcessPoolExecutor(
            n_jobs, mp_context=multiprocessing.get_context("fork")
        )
    else:
        from joblib.externals.loky import get_reusable_executor

        threads = str(max(1, (os.cpu_count() or 1) // n_jobs))
        pool = get_reusable_executor(
            max_workers=n_jobs, timeout=IDLE_TIMEOUT_S,
            env=dict.fromkeys(_THREAD_VARIABLES, threads),
        )  # fmt: skip
    _CURRENT[n_jobs] = pool
    return pool


def stop_workers() -> None:
    """Stop every pool's workers: they would hold their last chunk's memory until then."""
    while _CURRENT:
        _, pool = _CURRENT.popitem()
        if isinstance(pool, concurrent.futures.ProcessPoolExecutor):
            pool.shutdown(wait=True, cancel_futures=True)
        else:
            pool.shutdown(wait=True, kill_workers=True)
