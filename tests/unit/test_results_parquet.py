"""Results tables: fixed columns, atomic Parquet chunks, read/resume, manifest."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pandas as pd
import pytest

from ncsverify import results
from ncsverify.campaign import expand, load_campaign
from ncsverify.errors import ConfigError
from ncsverify.results import (
    InvariantRecord,
    chunk_files,
    finished_runs,
    make_row,
    read_manifest,
    read_results,
    results_columns,
    results_frame,
    write_chunk,
    write_manifest,
)

ROOT = Path(__file__).parents[2]


@pytest.fixture(scope="module")
def smoke():
    return load_campaign(ROOT / "campaigns" / "smoke.toml")


def _rows(spec, *, fail_runs=(), error_runs=()):
    rows = []
    for run in expand(spec):
        records = {}
        for j, name in enumerate(results.INVARIANT_NAMES):
            bad = run.index in fail_runs and name == "I3"
            margin = -0.5 - run.index if bad else 1.0 + run.index + j
            records[name] = InvariantRecord(
                margin=margin, t_worst_s=0.1 * run.index, passed=not bad
            )
        records["I8"] = None  # not checked
        error = "Traceback: boom" if run.index in error_runs else None
        rows.append(make_row(run, records, error=error))
    return rows


def _frame(spec, **kw):
    return results_frame(_rows(spec, **kw), sampled_paths=[p for p, _ in spec.dimensions()])


def test_fixed_column_order_and_dtypes(smoke):
    df = _frame(smoke, fail_runs={1}, error_runs={2})
    paths = [p for p, _ in smoke.dimensions()]
    assert list(df.columns) == results_columns(paths)
    assert list(df.columns[:3]) == ["run_index", "seed_entropy", "seed_spawn_key"]
    assert list(df.columns[3:5]) == paths
    assert list(df.columns[5:8]) == ["I1_margin", "I1_t_worst_s", "I1_pass"]
    assert str(df["I3_pass"].dtype) == "boolean"
    assert df["outcome"].tolist() == ["pass", "fail", "error", "pass"]
    assert df["I8_pass"].isna().all()
    assert df.loc[2, ["I1_pass", "I3_pass"]].isna().all()  # an errored run checked nothing
    assert df.loc[1, "I3_margin"] < 0 and not df.loc[1, "I3_pass"]
    assert json.loads(df.loc[0, "run_spec_json"])["index"] == 0


def test_unknown_column_and_bad_outcome_rejected(smoke):
    rows = _rows(smoke)
    rows[0]["I11_margin"] = 1.0
    with pytest.raises(ConfigError, match="unknown column 'I11_margin'"):
        results_frame(rows, sampled_paths=[p for p, _ in smoke.dimensions()])
    rows = _rows(smoke)
    rows[0]["outcome"] = "ok"
    with pytest.raises(ConfigError, match="outcome"):
        results_frame(rows, sampled_paths=[p for p, _ in smoke.dimensions()])


def test_chunks_roundtrip_sorted(tmp_path, smoke):
    df = _frame(smoke, fail_runs={3}, error_runs={0})
    write_chunk(tmp_path, 1, df.iloc[2:].reset_index(drop=True))
    write_chunk(tmp_path, 0, df.iloc[:2].reset_index(drop=True))
    back = read_results(tmp_path)
    pd.testing.assert_frame_equal(back, df)
    assert finished_runs(tmp_path) == frozenset(range(smoke.runs))
    assert [p.name for p in chunk_files(tmp_path)] == [
        "chunk-000000.parquet",
        "chunk-000001.parquet",
    ]


def test_finished_runs_partial_and_empty(tmp_path, smoke):
    assert finished_runs(tmp_path) == frozenset()
    assert read_results(tmp_path).empty
    df = _frame(smoke)
    write_chunk(tmp_path, 3, df.iloc[[1, 3]].reset_index(drop=True))
    assert finished_runs(tmp_path) == {1, 3}


def test_crash_mid_write_leaves_no_chunk(tmp_path, smoke, monkeypatch):
    df = _frame(smoke)
    write_chunk(tmp_path, 0, df.iloc[:1].reset_index(drop=True))

    def crash(src, dst):
        raise OSError("power cut")

    # Chunks are published by an exclusive link (never replacing a finished chunk).
    monkeypatch.setattr(os, "link", crash)
    with pytest.raises(OSError, match="power cut"):
        write_chunk(tmp_path, 1, df.iloc[1:].reset_index(drop=True))
    monkeypatch.undo()
    assert [p.name for p in (tmp_path / "chunks").iterdir()] == ["chunk-000000.parquet"]
    assert finished_runs(tmp_path) == {0}


def test_orphan_temp_file_is_invisible(tmp_path, smoke):
    df = _frame(smoke)
    write_chunk(tmp_path, 0, df.iloc[:2].reset_index(drop=True))
    # a writer killed after writing its temp file but before renaming it
    orphan = tmp_path / "chunks" / ".chunk-000001.parquet.x1y2.tmp"
    df.iloc[2:].to_parquet(orphan)
    (tmp_path / "chunks" / ".chunk-000002.parquet.z.tmp").write_bytes(b"PAR1\x00partial")
    assert finished_runs(tmp_path) == {0, 1}
    # Text columns are typed string in every chunk, so even one without errors reads back as
    # text (an all-None column in memory is of dtype object).
    expected = df.iloc[:2].reset_index(drop=True).astype({"error": "str"})
    pd.testing.assert_frame_equal(read_results(tmp_path), expected)


def test_duplicate_runs_across_chunks_rejected(tmp_path, smoke):
    df = _frame(smoke)
    write_chunk(tmp_path, 0, df.iloc[:2].reset_index(drop=True))
    write_chunk(tmp_path, 1, df.iloc[1:].reset_index(drop=True))
    with pytest.raises(ConfigError, match="appear in two chunks"):
        read_results(tmp_path)
    with pytest.raises(ConfigError, match="repeat a run_index"):
        write_chunk(tmp_path, 2, pd.concat([df.iloc[:1], df.iloc[:1]]))


def test_manifest(tmp_path, smoke):
    path = write_manifest(
        tmp_path,
        campaign_hash=smoke.campaign_hash(),
        seed=smoke.seed,
        campaign_text=smoke.text,
        command_line=["ncsverify", "run", "x"],
        timings={"total_s": 1.5},
        extra={"n_jobs": 2},
        cwd=ROOT,
    )
    assert path == tmp_path / "manifest.json"
    m = read_manifest(tmp_path)
    assert m["campaign_hash"] == smoke.campaign_hash() and m["seed"] == smoke.seed
    assert m["campaign_text"] == smoke.text
    assert m["command_line"] == ["ncsverify", "run", "x"]
    assert m["timings_s"] == {"total_s": 1.5} and m["n_jobs"] == 2
    for pkg in ("numpy", "scipy", "cvxpy", "clarabel", "pandas", "pyarrow", "ncsverify"):
        assert pkg in m["versions"]
    import numpy

    assert m["versions"]["numpy"] == numpy.__version__
    if (ROOT / ".git").exists():
        assert len(m["git"]["commit"]) == 40
    # outside a checkout: no failure, commit None
    other = tmp_path / "not-a-repo"
    other.mkdir()
    write_manifest(other, campaign_hash="h", seed=1, campaign_text="", command_line=[], cwd=other)
    assert read_manifest(other)["git"]["commit"] is None
    assert list(tmp_path.glob(".*.tmp")) == []
