"""The shipped smoke campaign, shortened, as the integration tests' campaign file."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def short_smoke_text(
    name: str, *, runs: int, duration_s: float = 0.6, replace: Mapping[str, str] | None = None
) -> str:
    """``campaigns/smoke.toml`` named ``name`` with ``runs`` runs of ``duration_s`` seconds (the
    step at 0.1 s), then each ``old -> new`` of ``replace`` applied (every ``old`` must occur)."""
    text = (ROOT / "campaigns" / "smoke.toml").read_text()
    edits = {
        'name = "smoke"': f'name = "{name}"', "runs = 4": f"runs = {runs}",
        "duration_s = 3.0": f"duration_s = {duration_s}", "at_s = 0.5": "at_s = 0.1",
        **(replace or {}),
    }  # fmt: skip
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new)
    return text + "\n"
