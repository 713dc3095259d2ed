"""The runner's public API: everything it exports is there and documented, and nothing outside
the package reaches for its private names."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import ncsverify.runner as api

ROOT = Path(__file__).resolve().parents[2]
#: An attribute of the runner (or of one of its modules) whose name starts with an underscore,
#: reached or imported.
PRIVATE_USE = re.compile(
    r"runner(\.[a-z]+)?\._[a-z]|from ncsverify\.runner(\.[a-z]+)? import (\([^)]*|[^\n]*)\b_[a-z]"
)


def test_every_exported_name_exists_and_is_documented():
    exported = api.__all__
    assert len(exported) == len(set(exported))
    for name in exported:
        obj = getattr(api, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert inspect.getdoc(obj), f"ncsverify.runner.{name} has no docstring"


def test_no_module_outside_the_runner_uses_its_private_names():
    offenders = []
    for folder in ("ncsverify", "tests", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.parent.name == "runner" and path.parent.parent.name == "ncsverify":
                continue
            text = path.read_text(encoding="utf-8")
            offenders += [
                f"{path.relative_to(ROOT)}: {m.group(0)}" for m in PRIVATE_USE.finditer(text)
            ]
    assert offenders == []
