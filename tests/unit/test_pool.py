"""The supervised worker pool: a dead worker is replaced, its task retried once, then given up;
task exceptions reach the caller; a stop request finishes the tasks in flight."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from ncsverify import _pool
from ncsverify._pool import WorkerError, WorkerPool


def _square(x: int) -> int:
    return x * x


def _die_unless_marked(marker: str, x: int) -> int:
    """Kills its own worker the first time it runs (as the OOM killer would), then works."""
    path = Path(marker)
    if not path.exists():
        path.write_text("died once")
        os.kill(os.getpid(), signal.SIGKILL)
    return x + 100


def _always_die(x: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return x


def _raise(x: int) -> int:
    raise ValueError(f"bad task {x}")


@pytest.fixture
def pool():
    p = WorkerPool(2)
    yield p
    p.shutdown()


def test_results_of_every_task(pool):
    assert sorted(pool.imap_unordered(_square, [(i,) for i in range(7)])) == [
        i * i for i in range(7)
    ]
    assert len(pool.pids) == 2


def test_a_killed_worker_is_replaced_and_its_task_retried(pool, tmp_path):
    first = set(pool.pids) or None
    tasks = [(str(tmp_path / "marker"), 1), *[(str(tmp_path / "other"), i) for i in (2, 3)]]
    (tmp_path / "other").write_text("never dies")
    out = sorted(pool.imap_unordered(_die_unless_marked, tasks))
    assert out == [101, 102, 103]
    assert len(pool.pids) == 2 and (first is None or set(pool.pids) != first)


def test_a_task_whose_worker_dies_twice_is_given_up_and_the_others_go_on(pool):
    lost = []

    def on_lost(task, cause):
        lost.append((task, cause))
        return "lost"

    tasks = [(1,), (2,), (3,)]
    results = list(pool.imap_unordered(_always_die, tasks[:1], on_lost=on_lost))
    assert results == ["lost"]
    (task, cause), *_ = lost
    assert task == (1,) and "SIGKILL" in cause and "retried once" in cause
    # the pool still works afterwards
    assert sorted(pool.imap_unordered(_square, tasks)) == [1, 4, 9]
    with pytest.raises(WorkerError, match="SIGKILL"):
        list(pool.imap_unordered(_always_die, [(4,)]))


def test_task_exceptions_reach_the_caller(pool):
    with pytest.raises(ValueError, match="bad task 5"):
        list(pool.imap_unordered(_raise, [(5,)]))
    assert sorted(pool.imap_unordered(_square, [(2,), (3,)])) == [4, 9]


def test_a_stop_request_finishes_the_tasks_in_flight_then_interrupts(pool):
    got = []
    requested = {"stop": False}

    def stop():
        return requested["stop"]

    with pytest.raises(KeyboardInterrupt):
        for value in pool.imap_unordered(_square, [(i,) for i in range(10)], stop=stop):
            got.append(value)
            requested["stop"] = True  # as the first SIGINT/SIGTERM does
    # the task that finished and the one still running were yielded, no new one was started
    assert sorted(got) == [0, 1]


def test_workers_start_with_the_parent_death_signal():
    # PR_SET_PDEATHSIG is read back with PR_GET_PDEATHSIG (2) inside a worker.
    if not _pool.sys.platform.startswith("linux"):
        pytest.skip("the parent-death signal is Linux only (a watchdog thread elsewhere)")
    p = WorkerPool(1)
    try:
        (sig,) = list(p.imap_unordered(_pdeathsig, [()]))
    finally:
        p.shutdown()
    assert sig == signal.SIGKILL


def _pdeathsig() -> int:
    import ctypes

    libc = ctypes.CDLL(None)
    value = ctypes.c_int(0)
    libc.prctl(2, ctypes.byref(value), 0, 0, 0)
    return value.value


def test_a_worker_killed_while_idle_is_replaced(pool):
    assert sorted(pool.imap_unordered(_square, [(1,), (2,)])) == [1, 4]
    victim = pool.pids[0]
    os.kill(victim, signal.SIGKILL)
    time.sleep(0.2)  # dead before the next tasks are handed out
    assert sorted(pool.imap_unordered(_square, [(i,) for i in range(5)])) == [0, 1, 4, 9, 16]
    assert victim not in pool.pids and len(pool.pids) == 2
