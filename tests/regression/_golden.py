"""Golden results tables of the shipped campaigns: a fixed subset of each campaign's runs,
simulated and checked through the public runner path, written as CSV with every float in its
shortest round-trip form (``repr``), so equal files mean bit-identical tables.

``python tests/regression/_golden.py`` rewrites the golden files; do that only for a change that
is meant to change results, and say why in the commit.
"""

from __future__ import annotations

import io
from pathlib import Path

import pandas as pd

from ncsverify.campaign import expand, load_campaign
from ncsverify.results import results_frame
from ncsverify.runner import invariant_options, simulate_runs

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = Path(__file__).resolve().parent / "golden"
CAMPAIGNS = sorted(p.stem for p in (ROOT / "campaigns").glob("*.toml"))
RUNS_PER_CAMPAIGN = 6


def run_indices(total: int) -> list[int]:
    """``RUNS_PER_CAMPAIGN`` indices spread over the campaign (the first and the last included),
    so a grid campaign's subset spans its grid."""
    n = min(RUNS_PER_CAMPAIGN, total)
    return sorted({round(i * (total - 1) / max(n - 1, 1)) for i in range(n)})


def table(name: str) -> pd.DataFrame:
    spec = load_campaign(ROOT / "campaigns" / f"{name}.toml")
    runs = expand(spec, run_indices(spec.runs))
    rows = simulate_runs(runs, invariant_options(spec))
    return results_frame(rows, sampled_paths=list(spec.sampled_paths()))


def table_text(frame: pd.DataFrame) -> str:
    """The table as CSV; floats via ``repr`` (round-trip exact), missing cells as ``NA``, and
    the clone's absolute path (run specs record the campaign's folder) as ``<repository>``."""
    out = frame.copy()
    for column in out.columns:
        if pd.api.types.is_float_dtype(out[column]):
            out[column] = [repr(float(v)) if pd.notna(v) else "NA" for v in out[column]]
    buffer = io.StringIO()
    out.to_csv(buffer, index=False, na_rep="NA", lineterminator="\n")
    return buffer.getvalue().replace(str(ROOT), "<repository>")


def golden_path(name: str) -> Path:
    return GOLDEN / f"{name}.csv"


if __name__ == "__main__":
    for campaign in CAMPAIGNS:
        golden_path(campaign).write_text(table_text(table(campaign)))
        print(f"wrote {golden_path(campaign)}")
