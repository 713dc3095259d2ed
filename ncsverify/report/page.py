"""Writing a page: the jinja2 environment, the embedded JSON block and the atomic write.

Every piece of user text goes through jinja2's autoescaping; the machine-readable block is JSON
escaped for a ``<script type="application/json">`` element (never executed).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jinja2

from ncsverify.report.data import fmt

__all__ = ["TEMPLATES", "environment", "json_for_script", "write_page"]

TEMPLATES = Path(__file__).with_name("templates")


def _finite_or_none(value: Any) -> Any:
    """JSON has no NaN/inf: such numbers become null (as in summary.json)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    return value


def json_for_script(data: Any) -> str:
    """``data`` as JSON that is safe inside a ``<script type="application/json">``."""
    text = json.dumps(_finite_or_none(data), sort_keys=True, allow_nan=False, ensure_ascii=True)
    # Inside <script> only "</" could end the element; escape the characters HTML cares about.
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(TEMPLATES)),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["fmt"] = fmt
    env.filters["pct"] = lambda x: "n/a" if x is None else f"{float(x):.0%}"
    return env


def write_page(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (parent folders are created)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out)
    return out
