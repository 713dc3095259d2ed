"""Replaying one stored run: re-simulated from its seed, checked and traced again."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pandas as pd

from ncsverify.campaign import RunSpec
from ncsverify.errors import ConfigError, Param
from ncsverify.results import MANIFEST, read_manifest, read_results
from ncsverify.runner.batch import simulate_runs, trace_runs

__all__ = ["replay"]


def replay(results_dir: str | Path, run_index: int) -> tuple[RunSpec, dict[str, Any], pd.DataFrame]:
    """Re-simulate one run of a results folder from its seed.

    Returns the run, its recomputed results row and its full trace. The row equals the stored
    one except measured times (wall time, solve times and I7).
    """
    manifest = read_manifest(results_dir)
    table = read_results(results_dir)
    if table.empty:
        raise ConfigError(f"{results_dir} holds no results (no chunks/*.parquet)")
    match = table[table["run_index"] == run_index]
    if match.empty:
        raise ConfigError(
            Param("run_index", run_index), f" is not in {results_dir} (runs "
            f"{int(table['run_index'].min())}..{int(table['run_index'].max())})"
        )
    run = RunSpec.from_dict(json.loads(match.iloc[0]["run_spec_json"]))
    if run.campaign_hash != manifest["campaign_hash"]:
        raise ConfigError(
            f"run {run_index} of {results_dir} belongs to campaign {run.campaign_hash[:12]}, "
            f"the folder's manifest to {manifest['campaign_hash'][:12]}: not a consistent folder"
        )
    if "invariants" not in manifest:
        raise ConfigError(
            f"{Path(results_dir) / MANIFEST} has no key 'invariants': restore it, or run the "
            "campaign again with ", Param("resume", True), " (which rewrites it)"
        )
    invariants = manifest["invariants"]
    row = simulate_runs([run], invariants)[0]
    ((_, frame),) = trace_runs([run])
    return run, row, frame
