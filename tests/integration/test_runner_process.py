"""A library caller's process is left as it is: run_campaign from Python changes neither the
allocator (glibc's mmap/trim thresholds, numpy's huge-page advice), nor the multiprocessing start
method, nor the signal handlers, and spawns its workers; ``configure_process`` (which the CLI
calls) opts in to all three, with the same results table. Each case runs in a fresh
interpreter, since the allocator setting cannot be undone."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from _smoke import short_smoke_text

from ncsverify.results import read_results

ROOT = Path(__file__).resolve().parents[2]

#: Runs a campaign in a fresh interpreter (from Python, or through the CLI's ``main``) and prints
#: what the process looked like: the allocator setting, the global start method, the start
#: method of the worker pool and the SIGINT handler while a chunk ran in this process.
SCRIPT = """
import json, multiprocessing, signal, sys
from numpy._core import multiarray
from ncsverify import _malloc, _pool
def huge_pages():  # numpy's madvise switch (the setter returns the old value)
    old = multiarray._set_madvise_hugepage(False)
    multiarray._set_madvise_hugepage(old)
    return old
huge_pages_at_start = huge_pages()
import ncsverify.runner.backends as backends
from ncsverify.campaign import load_campaign
from ncsverify.runner import run_campaign

seen = {"pools": [], "sigint_in_chunk": []}
init = _pool.WorkerPool.__init__
def recording_init(self, n_jobs, **kw):
    init(self, n_jobs, **kw)
    seen["pools"].append(self._ctx.get_start_method())
_pool.WorkerPool.__init__ = recording_init
# What a chunk calls (patched here only: a spawned worker imports its own, unpatched copy).
real = backends.simulate_runs
def recording_runs(*args):
    handler = signal.getsignal(signal.SIGINT)
    seen["sigint_in_chunk"].append(handler is signal.default_int_handler)
    return real(*args)
backends.simulate_runs = recording_runs

path, out, mode = sys.argv[1:]
if mode == "cli":
    from ncsverify.cli import main
    code = main(["run", path, "--out", out + "-1", "--no-report"])
    code = main(["run", path, "--out", out + "-2", "--jobs", "2", "--chunk-runs", "1",
                 "--no-report"])
else:
    spec = load_campaign(path)
    run_campaign(spec, out_dir=out + "-1", progress=False)
    run_campaign(spec, out_dir=out + "-2", n_jobs=2, chunk_runs=1, progress=False)
seen["tuned"] = list(_malloc._TUNED)
seen["huge_pages"] = [huge_pages_at_start, huge_pages()]
seen["start_method"] = multiprocessing.get_start_method(allow_none=True)
print(json.dumps(seen))
"""


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("process") / "process.toml"
    path.write_text(short_smoke_text("process", runs=2, duration_s=0.3))
    return path


def _run(campaign: Path, out: Path, mode: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(campaign), str(out), mode], cwd=ROOT, env=env,
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork and glibc: Linux")
def test_run_campaign_leaves_the_callers_process_alone_and_the_cli_opts_in(campaign, tmp_path):
    library = _run(campaign, tmp_path / "library", "python")
    assert library["tuned"] == []  # glibc's thresholds were never touched
    assert library["huge_pages"][1] == library["huge_pages"][0]  # numpy's switch neither
    assert library["start_method"] is None  # the global start method was never set
    assert library["pools"] == ["spawn"]  # workers are fresh interpreters, not forks
    assert set(library["sigint_in_chunk"]) == {True}  # Python's own handler while simulating

    cli = _run(campaign, tmp_path / "cli", "cli")
    assert cli["tuned"] == [True]
    assert cli["huge_pages"][1] is False  # no transparent huge pages for large arrays
    assert cli["start_method"] is None  # the pool's own fork context, not a global setting
    assert cli["pools"] == ["fork"]
    assert set(cli["sigint_in_chunk"]) == {False}  # the deferred-interrupt handler

    # The process settings change no result.
    for folder in ("-1", "-2"):
        pd.testing.assert_frame_equal(
            read_results(f"{tmp_path / 'library'}{folder}"),
            read_results(f"{tmp_path / 'cli'}{folder}"),
        )


#: The search commands' process: the allocator setting only (they simulate their populations
#: here; their pools, if any, keep spawning and Python's own SIGINT handling).
SEARCH_SCRIPT = """
import json, sys
from ncsverify import _malloc
from ncsverify.cli import main
from ncsverify.runner import process_settings
import ncsverify.falsify.command as falsify_command
import ncsverify.estimate.campaign as estimate_campaign
seen = {}
def stop(name):
    def record(*args, **kwargs):
        seen[name] = [list(_malloc._TUNED), process_settings().fork_workers,
                      process_settings().handle_signals]
        raise SystemExit(0)
    return record
falsify_command.main = stop(sys.argv[2])
estimate_campaign.estimate_campaign = stop(sys.argv[2])
try:
    main([sys.argv[2], sys.argv[1], "--out", sys.argv[3], "--invariant", "I4"])
except SystemExit:
    pass
print(json.dumps(seen))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc: Linux")
@pytest.mark.parametrize("command", ["falsify", "estimate"])
def test_search_commands_keep_freed_memory_only(campaign, tmp_path, command):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", SEARCH_SCRIPT, str(campaign), command, str(tmp_path / "out")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen == {command: [[True], False, False]}
