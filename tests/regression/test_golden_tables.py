"""Regression tier: every shipped campaign's results table is bit-identical to its golden copy.

The golden tables (``golden/*.csv``) were recorded before the architecture refactoring and pin
that structural changes keep behaviour and figures: a difference in any cell, in the last bit of
any float, fails. A change meant to alter results regenerates them (``_golden.py``).
"""

from __future__ import annotations

import difflib

import pytest
from _golden import CAMPAIGNS, golden_path, table, table_text


def test_every_shipped_campaign_has_a_golden_table():
    assert CAMPAIGNS, "no shipped campaigns found"
    missing = [c for c in CAMPAIGNS if not golden_path(c).is_file()]
    assert not missing, f"no golden table for {missing}: run python tests/regression/_golden.py"


@pytest.mark.parametrize("campaign", CAMPAIGNS)
def test_results_table_is_bit_identical_to_the_golden_one(campaign):
    expected = golden_path(campaign).read_text()
    got = table_text(table(campaign))
    if got != expected:
        diff = "".join(difflib.unified_diff(
            expected.splitlines(keepends=True), got.splitlines(keepends=True),
            "golden", "now", n=0,
        ))  # fmt: skip
        pytest.fail(f"{campaign}: results differ from the golden table\n{diff[:4000]}")
