"""Reading the text files users give ncsverify (campaigns, bus files, delay traces) safely.

Every failure is one :class:`~ncsverify.errors.ConfigError` line naming the file and the problem
(missing, a folder, too large, binary, not UTF-8, TOML syntax, nested too deeply); no message
echoes the file's content, which may be binary or hostile (docs/develop.md rule 1).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from ncsverify.errors import ConfigError

MIB = 2**20
# Nesting deeper than this is no campaign or bus file (the deepest real table, a delay process
# inside a loss process inside a Markov-modulated process inside a choice, is ~6 levels); it
# also keeps the recursive validators far from Python's recursion limit.
MAX_TOML_DEPTH = 32


def read_text_file(path: str | Path, *, what: str, max_bytes: int) -> str:
    """The UTF-8 text of the regular file ``path`` (at most ``max_bytes`` bytes).

    ``what`` names the file's role in messages (``"campaign file"``, ``"delay trace"``).
    """
    path = Path(path)
    label = f"{what} {str(path)!r}"
    try:
        if not path.exists():
            raise ConfigError(f"{label}: no such file")
        if path.is_dir():
            raise ConfigError(f"{label} is a folder, not a file")
        if not path.is_file():
            raise ConfigError(f"{label} is not a regular file")
        with path.open("rb") as handle:
            data = handle.read(max_bytes + 1)
    except OSError as exc:
        raise ConfigError(f"{label}: cannot read: {exc.strerror or type(exc).__name__}") from None
    if len(data) > max_bytes:
        raise ConfigError(f"{label} is larger than {max_bytes // MIB} MiB (the most accepted)")
    if b"\x00" in data:
        raise ConfigError(f"{label} is a binary file (it contains NUL bytes), not text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{label} is not UTF-8 text (invalid byte at offset {exc.start})"
        ) from None


def parse_toml(text: str, *, label: str) -> dict[str, Any]:
    """``tomllib.loads(text)``, with syntax errors (tomllib names line and column, never the
    content) and excessive nesting reported as ConfigError prefixed by ``label``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{label}: TOML syntax error: {exc}") from None
    except RecursionError:
        raise ConfigError(
            f"{label}: nested deeper than {MAX_TOML_DEPTH} levels (the most accepted)"
        ) from None
    _check_depth(data, label, "", 0)
    return data


def _check_depth(value: Any, label: str, path: str, depth: int) -> None:
    if depth > MAX_TOML_DEPTH:
        shown = path if len(path) <= 60 else path[:57] + "..."
        raise ConfigError(
            f"{label}: {shown!r} is nested deeper than {MAX_TOML_DEPTH} levels (the most accepted)"
        )
    if isinstance(value, dict):
        for key, item in value.items():
            _check_depth(item, label, f"{path}.{key}" if path else str(key), depth + 1)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _check_depth(item, label, f"{path}[{i}]", depth + 1)
