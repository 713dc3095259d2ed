"""The local worker pool for campaign chunks: supervised worker processes, one pipe each.

With ``fork=True`` on Linux the workers are forked from the campaign's process
(``multiprocessing``'s ``fork`` context; the global start method is left alone), so they start
with everything it has imported already (numpy, scipy, pandas, numba, the package, which a
spawned worker would import again). That is safe only in a process that forks from its main
thread before starting any thread of its own (the CLI's; the libraries that keep thread pools,
OpenBLAS and Arrow, re-create them in a forked child), so the caller decides. Otherwise, and
elsewhere (macOS, Windows: no safe ``fork``), the workers are spawned, single-threaded.

Each worker has its own pipe and runs one task at a time, so the supervisor always knows which
task a worker held when it died (SIGKILL, the out-of-memory killer): that worker is replaced and
its task retried once on a fresh worker; if it dies again the caller's ``on_lost`` turns the task
into a result (the campaign records its runs as errored) and the other tasks go on. Workers exit
when the campaign's process dies (the parent-death signal on Linux, a watchdog thread elsewhere),
so a killed campaign never leaves workers behind; they ignore SIGINT, so a Ctrl-C on the terminal
reaches the campaign, which decides (:func:`deferred_interrupts`).

One pool per process and worker count, reused between a campaign's chunks and its kept-trace
pass (the workers keep their compiled kernels and cached controller designs), and stopped when
the campaign ends.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import wait
from typing import Any, cast

#: Thread-count variables of the BLAS/OpenMP/numba runtimes (the ones joblib sets for its loky
#: workers too): with one process per core, threads inside a worker only oversubscribe.
_THREAD_VARIABLES = (
    "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS",
)  # fmt: skip
#: Times a task is started on a fresh worker after the worker running it died.
RETRIES_AFTER_WORKER_DEATH = 1
#: Seconds a stopping worker gets to exit before it is killed.
_STOP_GRACE_S = 5.0
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

_CURRENT: dict[tuple[int, bool], WorkerPool] = {}


def _use_fork() -> bool:
    return sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()


def will_fork(fork: bool) -> bool:
    """Whether a pool asked for ``fork`` would fork its workers here (Linux) or spawn them."""
    return fork and _use_fork()


# ------------------------------------------------------------------------------------------
# Inside a worker.
def _exit_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` does (it would otherwise block on its pipe,
    holding its memory, forever)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
                # The parent may have died before prctl took effect.
                if os.getppid() != parent_pid:
                    os._exit(1)
                return

    def watchdog() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watchdog, name="ncsverify-parent-watchdog", daemon=True).start()


def _worker_main(conn: Any, parent_pid: int, forked: bool, threads: str) -> None:
    """A worker's loop: ``(fn, args)`` in, ``(True, result)`` or ``(False, exc, text)`` out."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _exit_with_parent(parent_pid)
    if forked:
        # The BLAS pools were sized in the parent (one thread per core), and the variables
        # below are read only at their start: with one worker per core, resize them here, or
        # each small product (the expm of the plant maps) spins threads against the other
        # workers.
        from threadpoolctl import threadpool_limits

        threadpool_limits(int(threads))
    else:  # before numpy is imported by the first task's function
        for name in _THREAD_VARIABLES:
            os.environ.setdefault(name, threads)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        fn, args = message
        try:
            reply: tuple = (True, fn(*args))
        except BaseException as exc:  # reported to the parent, which re-raises
            reply = (False, exc, traceback.format_exc())
        try:
            conn.send(reply)
        except Exception:  # e.g. an exception that cannot be pickled
            conn.send((False, None, reply[2] if not reply[0] else traceback.format_exc()))


# ------------------------------------------------------------------------------------------
# In the campaign's process.
class WorkerError(RuntimeError):
    """A task raised in a worker and its exception could not be sent back as it was."""


class _Worker:
    __slots__ = ("conn", "process", "task")

    def __init__(self, ctx: Any, *, threads: str) -> None:
        parent_end, child_end = ctx.Pipe(duplex=True)
        self.process = ctx.Process(
            target=_worker_main,
            args=(child_end, os.getpid(), ctx.get_start_method() == "fork", threads),
            daemon=True,
            name="ncsverify-worker",
        )
        unset = multiprocessing.get_start_method(allow_none=True) is None
        self.process.start()
        if unset:  # starting a spawned process fixes the global default: leave it unset
            multiprocessing.set_start_method(None, force=True)
        child_end.close()
        self.conn = parent_end
        self.task: int | None = None

    def kill(self) -> None:
        with contextlib.suppress(Exception):
            self.process.kill()
        self.process.join(_STOP_GRACE_S)
        self.conn.close()


def death_cause(exitcode: int | None, pid: int | None) -> str:
    """Why a worker process ended, in words (negative exit codes are signals)."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = " (as the out-of-memory killer does)" if name == "SIGKILL" else ""
        return f"worker process {pid} was killed by {name}{hint}"
    return f"worker process {pid} exited with status {exitcode}"


class WorkerPool:
    """``n_jobs`` supervised worker processes, forked when ``fork`` and the platform allow it,
    else spawned (see the module docstring)."""

    def __init__(self, n_jobs: int, *, fork: bool = True) -> None:
        self.n_jobs = n_jobs
        self._ctx = multiprocessing.get_context("fork" if will_fork(fork) else "spawn")
        self._threads = str(max(1, (os.cpu_count() or 1) // n_jobs))
        self._workers: list[_Worker] = []

    @property
    def pids(self) -> list[int]:
        """Process ids of the live workers."""
        return [w.process.pid for w in self._workers if w.process.pid is not None]

    def _spawn(self) -> _Worker:
        worker = _Worker(self._ctx, threads=self._threads)
        self._workers.append(worker)
        return worker

    def _drop(self, worker: _Worker) -> None:
        self._workers.remove(worker)
        worker.kill()

    def _send(self, worker: _Worker, fn: Callable[..., Any], task: tuple) -> bool:
        """Give ``worker`` a task; False (and the worker dropped) if it is dead."""
        if worker.process.is_alive():
            try:
                worker.conn.send((fn, task))
                return True
            except (BrokenPipeError, ConnectionResetError):
                worker.process.join(_STOP_GRACE_S)
        _warn(f"{death_cause(worker.process.exitcode, worker.process.pid)} while idle; replaced")
        self._drop(worker)
        return False

    def imap_unordered(
        self,
        fn: Callable[..., Any],
        tasks: Sequence[tuple],
        *,
        on_lost: Callable[[tuple, str], Any] | None = None,
        stop: Callable[[], bool] = lambda: False,
        tick: Callable[[], None] | None = None,
    ) -> Iterator[Any]:
        """``fn(*task)`` for every task, results in completion order.

        A task whose worker died twice yields ``on_lost(task, cause)`` (re-raises the death as
        :class:`WorkerError` without ``on_lost``). Once ``stop()`` is true no task is started;
        the ones running are awaited and yielded, then KeyboardInterrupt is raised. ``tick`` is
        called about once a second while waiting.
        """
        queue = list(range(len(tasks)))
        deaths = [0] * len(tasks)
        while len(self._workers) < min(self.n_jobs, len(tasks)):
            self._spawn()
        try:
            while queue or any(w.task is not None for w in self._workers):
                stopping = stop()
                for worker in list(self._workers):
                    if worker.task is not None or not queue or stopping:
                        continue
                    index = queue.pop(0)
                    if not self._send(worker, fn, tasks[index]):
                        # Died while idle: nothing was lost; a fresh worker takes the task.
                        worker = self._spawn()
                        if not self._send(worker, fn, tasks[index]):
                            raise WorkerError("a new worker process died before its first task")
                    worker.task = index
                busy = [w for w in self._workers if w.task is not None]
                if not busy:
                    break  # stopping with nothing left in flight
                ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy], 1.0)
                if tick is not None:
                    tick()
                for worker in busy:
                    if worker.conn in ready:
                        try:
                            reply = worker.conn.recv()
                        except (EOFError, OSError):
                            reply = None  # died while sending
                        if reply is not None:
                            worker.task = None
                            if not reply[0]:
                                if reply[1] is None:
                                    raise WorkerError(reply[2])
                                raise reply[1] from WorkerError(reply[2])
                            yield reply[1]
                            continue
                    if worker.process.sentinel in ready or worker.conn in ready:
                        index, pid = cast(int, worker.task), worker.process.pid  # busy
                        worker.process.join(_STOP_GRACE_S)
                        cause = death_cause(worker.process.exitcode, pid)
                        worker.task = None
                        self._drop(worker)
                        if len(self._workers) < min(self.n_jobs, len(tasks)):
                            self._spawn()
                        deaths[index] += 1
                        if deaths[index] <= RETRIES_AFTER_WORKER_DEATH:
                            _warn(f"{cause}; its task is started again on a new worker")
                            queue.insert(0, index)
                        elif on_lost is None:
                            raise WorkerError(cause)
                        else:
                            yield on_lost(tasks[index], f"{cause}; retried once, died again")
            if stop():
                raise KeyboardInterrupt
        finally:
            # Workers still holding a task (an exception, the consumer gave up, a second
            # interrupt) are in an unknown state: killed, not reused.
            for worker in [w for w in self._workers if w.task is not None]:
                self._drop(worker)

    def shutdown(self) -> None:
        """Ask idle workers to exit, kill busy or stuck ones, and wait for all of them."""
        workers, self._workers = self._workers, []
        for worker in workers:
            if worker.task is None:
                with contextlib.suppress(OSError, ValueError):
                    worker.conn.send(None)
        deadline = time.monotonic() + _STOP_GRACE_S
        for worker in workers:
            worker.process.join(max(0.0, deadline - time.monotonic()))
            if worker.process.is_alive():
                worker.kill()
            else:
                worker.conn.close()


def _warn(message: str) -> None:
    with contextlib.suppress(OSError, ValueError):
        print(f"warning: {message}", file=sys.stderr, flush=True)


def local_pool(n_jobs: int, *, fork: bool = True) -> WorkerPool:
    """The pool with ``n_jobs`` worker processes (its workers start on first use)."""
    pool = _CURRENT.get((n_jobs, fork))
    if pool is None:
        pool = _CURRENT[n_jobs, fork] = WorkerPool(n_jobs, fork=fork)
    return pool


def stop_workers() -> None:
    """Stop every pool's workers: they would hold their last chunk's memory until then."""
    while _CURRENT:
        _, pool = _CURRENT.popitem()
        pool.shutdown()


# ------------------------------------------------------------------------------------------
# Interrupts.
class StopRequest:
    """Set by the first SIGINT/SIGTERM inside :func:`deferred_interrupts`."""

    __slots__ = ("requested",)

    def __init__(self) -> None:
        self.requested = False

    def __call__(self) -> bool:
        return self.requested


@contextlib.contextmanager
def deferred_interrupts(message: str) -> Iterator[StopRequest]:
    """Turn the first SIGINT or SIGTERM into a stop request (work in flight is finished and
    saved, ``message`` is printed to stderr); a second one raises KeyboardInterrupt at once.

    Outside the main thread (where signal handlers cannot be installed) nothing changes.
    """
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum: int, frame: Any) -> None:
        if request.requested:
            raise KeyboardInterrupt
        request.requested = True
        with contextlib.suppress(Exception):
            print(f"\n{signal.Signals(signum).name}: {message}", file=sys.stderr, flush=True)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield request
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
