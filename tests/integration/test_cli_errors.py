"""The error contract of the command line: every failure is one line on stderr naming the file,
key or flag and the fix, with exit 2 (bad input or environment), 4 (internal error, traceback in
a file), 130 (interrupted) or 141 (stdout closed); no traceback, and nothing written."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _smoke import short_smoke_text

from ncsverify.campaign import load_campaign
from ncsverify.cli import main
from ncsverify.errors import ConfigError, NcsVerifyError
from ncsverify.results import chunk_files
from ncsverify.runner import run_campaign

ROOT = Path(__file__).resolve().parents[2]


def _campaign_text(name: str = "cli-errors", runs: int = 2) -> str:
    return short_smoke_text(name, runs=runs, duration_s=0.3)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """A campaign file and a complete results folder of it (simulated once)."""
    folder = tmp_path_factory.mktemp("cli-errors")
    path = folder / "campaign.toml"
    path.write_text(_campaign_text())
    run_campaign(load_campaign(path), out_dir=folder / "results", progress=False)
    return path, folder / "results"


@pytest.fixture
def copy(results, tmp_path):
    """A private copy of the results folder."""
    _, folder = results
    target = tmp_path / "results"
    shutil.copytree(folder, target)
    return target


@pytest.fixture
def readonly(tmp_path):
    """A folder this process cannot write in (root ignores permission bits: /sys then)."""
    folder = tmp_path / "readonly"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        (folder / "probe").write_text("x")
    except OSError:
        yield folder
        folder.chmod(0o755)
        return
    (folder / "probe").unlink()
    folder.chmod(0o755)
    try:
        Path("/sys/ncsverify-probe").write_text("x")
    except OSError:
        yield Path("/sys")
        return
    pytest.skip("no folder this process cannot write in")


def _snapshot(*folders: Path) -> dict[str, float]:
    out = {}
    for folder in folders:
        for p in folder.rglob("*"):
            out[str(p)] = p.stat().st_mtime_ns if p.is_file() else 0
    return out


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _one_line(err: str, *needles: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


# ------------------------------------------------------------------------------------------
# Bad flags of `run`: exit 2 naming the flag, before anything is written.
@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--jobs", "0"], "--jobs"),
        (["--jobs", "-1"], "--jobs"),
        (["--jobs", "100000"], "--jobs"),
        (["--jobs", "two"], "--jobs"),
        (["--runs", "0"], "--runs"),
        (["--runs", "-1"], "--runs"),
        (["--runs", "1.5"], "--runs"),
        (["--runs", str(10**12)], "runs"),
        (["--runs", str(10**8)], "runs"),
        (["--chunk-runs", "0"], "--chunk-runs"),
        (["--chunk-runs", "-1"], "--chunk-runs"),
        (["--chunk-runs", str(10**9), "--runs", str(10**6)], "--chunk-runs"),
        (["--backend", "threads"], "--backend"),
        (["--backend", "dask"], "--scheduler"),
        (["--backend", "dask", "--scheduler", "nonsense"], "--scheduler"),
        (["--backend", "dask", "--scheduler", "tcp://127.0.0.1:1"], "tcp://127.0.0.1:1"),
        (["--no-such-flag"], "--no-such-flag"),
    ],
)
def test_bad_run_flags(capsys, results, tmp_path, flags, named):
    path, _ = results
    before = _snapshot(tmp_path)
    t0 = time.monotonic()
    code, _, err = _cli(capsys, "run", path, "--out", tmp_path / "out", *flags)
    assert code == 2
    _one_line(err, named)
    # The CLI names its flags, never the Python parameters behind them.
    assert not any(name in err for name in ("n_jobs", "chunk_runs", "out_dir", "scheduler=")), err
    assert time.monotonic() - t0 < 10  # refused up front (the scheduler within its timeout)
    assert _snapshot(tmp_path) == before and not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("options", "named"),
    [
        ({"n_jobs": 0}, "n_jobs must be >= 1, got 0"),
        ({"n_jobs": -1}, "n_jobs must be >= 1"),
        ({"n_jobs": 100000}, "n_jobs must be <= 1024"),
        ({"n_jobs": "two"}, "n_jobs must be an integer"),
        ({"runs": 0}, "runs must be >= 1"),
        ({"runs": 1.5}, "runs must be an integer"),
        ({"runs": 10**12}, "runs"),
        ({"chunk_runs": 0}, "chunk_runs must be >= 1"),
        ({"chunk_runs": 10**9, "runs": 10**6}, "chunk_runs"),
        ({"backend": "threads"}, "backend must be one of"),
        ({"backend": "dask"}, "backend='dask' needs scheduler"),
        ({"backend": "dask", "scheduler": "nonsense"}, "scheduler must look like"),
        ({"backend": "dask", "scheduler": "tcp://127.0.0.1:1"}, "scheduler='tcp://127.0.0.1:1'"),
    ],
)
def test_bad_run_campaign_arguments_name_the_python_parameters(results, tmp_path, options, named):
    """The same bad values as test_bad_run_flags, given to run_campaign: the error names the
    parameter (``n_jobs``), not the CLI's flag (``--jobs``)."""
    path, _ = results
    with pytest.raises(NcsVerifyError) as info:
        run_campaign(load_campaign(path), out_dir=tmp_path / "out", progress=False, **options)
    message = str(info.value)
    assert named in message and "--" not in message, message
    assert not (tmp_path / "out").exists()


def test_results_folder_errors_name_out_dir_from_python_and_out_from_the_cli(
    capsys, results, copy, tmp_path
):
    path, _ = results
    a_file = tmp_path / "a-file"
    a_file.write_text("mine")
    with pytest.raises(ConfigError, match=f"^out_dir='{a_file}' is a file"):
        run_campaign(load_campaign(path), out_dir=a_file, progress=False)
    chunk_files(copy)[0].unlink()  # incomplete: neither reused nor overwritten
    with pytest.raises(ConfigError, match="; use resume=True to complete them") as info:
        run_campaign(load_campaign(path), out_dir=copy, progress=False)
    assert str(info.value).startswith(f"out_dir='{copy}' already holds results")
    assert "--" not in str(info.value)
    code, _, err = _cli(capsys, "run", path, "--out", a_file, "--no-report")
    assert code == 2
    _one_line(err, f"--out {a_file} is a file")


def test_out_is_a_file_or_read_only_or_a_foreign_folder(capsys, results, tmp_path, readonly):
    path, _ = results
    a_file = tmp_path / "a-file"
    a_file.write_text("mine")
    foreign = tmp_path / "site"
    foreign.mkdir()
    (foreign / "index.html").write_text("<p>my page</p>")
    cases = [
        (a_file, "is a file"),
        (a_file / "below", "is a file"),
        (readonly / "out", "cannot write"),
        (foreign, "not an ncsverify results folder"),
    ]
    for out, needle in cases:
        before = _snapshot(tmp_path)
        code, _, err = _cli(capsys, "run", path, "--out", out, "--no-report")
        assert code == 2, err
        _one_line(err, "--out", needle)
        assert _snapshot(tmp_path) == before
    assert (foreign / "index.html").read_text() == "<p>my page</p>"


def test_unwritable_junit_is_refused_before_simulating(capsys, results, tmp_path, readonly):
    path, _ = results
    for junit, needle in ((readonly / "junit.xml", "cannot write"), (tmp_path, "is a folder")):
        code, _, err = _cli(capsys, "run", path, "--out", tmp_path / "out", "--junit", junit)
        assert code == 2
        _one_line(err, "--junit", needle)
        assert not (tmp_path / "out").exists()


def test_the_default_folder_stays_inside_reports(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("../../escaped", "/tmp/absolute", "a/b", ".."):
        path = tmp_path / "campaign.toml"
        path.write_text(_campaign_text(name=name))
        code, _, err = _cli(capsys, "run", path, "--no-report")
        assert code == 2, err
        _one_line(err, "name")
    assert list(tmp_path.iterdir()) == [tmp_path / "campaign.toml"]
    assert not Path("/tmp/absolute").exists()


def test_an_existing_results_folder_of_another_campaign_is_refused(capsys, copy, tmp_path):
    other = tmp_path / "other.toml"
    other.write_text(_campaign_text(name="other").replace("seed = 20120601", "seed = 7"))
    before = _snapshot(copy)
    code, _, err = _cli(capsys, "run", other, "--out", copy, "--no-report")
    assert code == 2
    _one_line(err, "--resume")
    code, _, err = _cli(capsys, "run", other, "--out", copy, "--resume", "--no-report")
    assert code == 2
    _one_line(err, "another campaign")
    assert _snapshot(copy) == before


def test_running_a_complete_campaign_again_reuses_its_results(
    capsys, results, tmp_path, monkeypatch
):
    # Outside a git checkout the code is identified by the package versions alone.
    monkeypatch.chdir(tmp_path)
    path, _ = results
    out = tmp_path / "out"
    first, out1, _ = _cli(capsys, "run", path, "--out", out, "--no-report")
    chunks = _snapshot(out / "chunks")
    second, out2, err = _cli(capsys, "run", path, "--out", out)
    assert second == first and "reusing" in err
    assert out2.splitlines()[:2] == out1.splitlines()[:2]  # same folder, same verdict
    assert _snapshot(out / "chunks") == chunks and (out / "index.html").is_file()


# ------------------------------------------------------------------------------------------
# Results folders that are damaged or are not results folders.
def _without(mapping: dict, key: str) -> dict:
    return {k: v for k, v in mapping.items() if k != key}


def _edit_manifest(folder: Path, edit) -> None:
    path = folder / "manifest.json"
    path.write_text(edit(path.read_text()))


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda t: t[: len(t) // 2], "not valid JSON"),  # truncated
        (lambda t: "", "not valid JSON"),
        (lambda t: "[1, 2]", "JSON object"),
        (lambda t: json.dumps(_without(json.loads(t), "campaign_hash")), "'campaign_hash'"),
        (lambda t: json.dumps({**json.loads(t), "seed": "twelve"}), "'seed'"),
        (lambda t: json.dumps({**json.loads(t), "invariants": [1]}), "'invariants'"),
        (lambda t: json.dumps({**json.loads(t), "format": 99}), "format"),
    ],
)
def test_a_damaged_manifest_is_named_by_report_and_replay(capsys, copy, tmp_path, edit, needle):
    _edit_manifest(copy, edit)
    before = _snapshot(copy)
    code, _, err = _cli(capsys, "report", copy, "-o", tmp_path / "r.html")
    assert code == 2
    _one_line(err, "manifest.json", needle)
    code, _, err = _cli(capsys, "replay", copy, "--run", "0")
    assert code == 2
    _one_line(err, "manifest.json", needle)
    assert _snapshot(copy) == before and not (tmp_path / "r.html").exists()


def test_a_manifest_without_invariants_is_named_by_replay(capsys, copy):
    _edit_manifest(copy, lambda t: json.dumps(_without(json.loads(t), "invariants")))
    code, _, err = _cli(capsys, "replay", copy, "--run", "0")
    assert code == 2
    _one_line(err, "'invariants'")


def test_resume_rewrites_a_truncated_manifest(capsys, results, copy):
    path, _ = results
    _edit_manifest(copy, lambda t: t[:100])
    code, _, err = _cli(capsys, "run", path, "--out", copy, "--resume", "--no-report")
    assert code in (0, 1, 3), err
    assert json.loads((copy / "manifest.json").read_text())["runs"] == 2


def test_a_damaged_summary_or_kept_trace_is_named_by_report(capsys, copy, tmp_path):
    summary = copy / "summary.json"
    text = summary.read_text()
    summary.write_text(text[: len(text) // 2])
    code, _, err = _cli(capsys, "report", copy, "-o", tmp_path / "r.html")
    assert code == 2
    _one_line(err, "summary.json", "--resume")
    summary.write_text(text)
    trace = sorted((copy / "traces").glob("*.parquet"))[0]
    trace.write_bytes(trace.read_bytes()[:100])
    code, _, err = _cli(capsys, "report", copy, "-o", tmp_path / "r.html")
    assert code == 2
    _one_line(err, trace.name, "--resume")
    assert not (tmp_path / "r.html").exists()


def test_replay_and_report_on_folders_that_are_not_results(capsys, tmp_path, copy):
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("hello")
    for args in (["replay", plain, "--run", "0"], ["report", plain, "-o", tmp_path / "r.html"],
                 ["replay", tmp_path / "missing", "--run", "0"]):  # fmt: skip
        code, _, err = _cli(capsys, *args)
        assert code == 2
        _one_line(err, "results folder")
    shutil.rmtree(copy / "chunks")
    code, _, err = _cli(capsys, "replay", copy, "--run", "0")
    assert code == 2
    _one_line(err, "no results")
    code, _, err = _cli(capsys, "replay", plain, "--run", "x")
    assert code == 2
    _one_line(err, "--run")


def test_unwritable_report_output(capsys, copy, readonly, tmp_path):
    for target, needle in ((readonly / "r.html", "cannot write"), (tmp_path, "is a folder")):
        code, _, err = _cli(capsys, "report", copy, "-o", target)
        assert code == 2
        _one_line(err, "-o", needle)
    code, _, err = _cli(capsys, "replay", copy, "--run", "0", "--out", readonly / "replay")
    assert code == 2
    _one_line(err, "--out", "cannot write")


# ------------------------------------------------------------------------------------------
# Internal errors, interrupts, closed pipes.
def test_an_internal_error_is_one_line_and_a_traceback_file(capsys, results, tmp_path, monkeypatch):
    path, _ = results

    def broken(*args, **kwargs):
        raise RuntimeError("a bug in the runner")

    monkeypatch.setattr("ncsverify.runner.run_campaign", broken)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    code, _, err = _cli(capsys, "run", path, "--out", tmp_path / "out")
    assert code == 4
    line = _one_line(err, "internal error", "RuntimeError", "a bug in the runner")
    log = Path(line.split("full traceback in ", 1)[1].split(";", 1)[0])
    assert log.parent == tmp_path and "Traceback" in log.read_text()


def test_an_internal_error_in_a_results_folder_leaves_its_traceback_there(
    capsys, copy, monkeypatch
):
    def broken(*args, **kwargs):
        raise KeyError("unexpected")

    monkeypatch.setattr("ncsverify.report.render_report", broken)
    code, _, err = _cli(capsys, "report", copy, "-o", copy / "index.html")
    assert code == 4
    line = _one_line(err, "KeyError")
    log = Path(line.split("full traceback in ", 1)[1].split(";", 1)[0])
    assert log.parent == copy and "KeyError" in log.read_text()


def test_an_interrupt_says_what_is_saved_and_how_to_resume(capsys, results, tmp_path, monkeypatch):
    path, _ = results

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("ncsverify.runner.run_campaign", interrupted)
    code, _, err = _cli(capsys, "run", path, "--out", tmp_path / "out", "--jobs", "2")
    assert code == 130
    _one_line(err, "0 of 2 runs are saved", f"--out {tmp_path / 'out'} --jobs 2 --resume")


@pytest.mark.parametrize("args", [["plant"], ["validate", "campaigns/nightly.toml"]])
def test_a_closed_stdout_exits_quietly(args):
    proc = subprocess.Popen(
        [sys.executable, "-m", "ncsverify", *args], cwd=ROOT, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )  # fmt: skip
    proc.stdout.close()  # as `| head` does once it has its lines
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 141, err
    assert err == b""
