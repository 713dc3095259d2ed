"""Argument checks whose messages name the field, the value and a fix (docs/develop.md rule 1)."""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from ncsverify.errors import ConfigError


def _fmt(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def check_finite(name: str, value: Any) -> float:
    """Return ``value`` as a float, or raise naming ``name`` if it is not a finite real number."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{name} must be a real number, got {_fmt(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(f"{name} must be finite, got {_fmt(value)}")
    return number


def check_positive(name: str, value: Any) -> float:
    """A finite number > 0."""
    number = check_finite(name, value)
    if number <= 0:
        raise ConfigError(f"{name} must be > 0, got {_fmt(value)}")
    return number


def check_nonnegative(name: str, value: Any) -> float:
    """A finite number >= 0."""
    number = check_finite(name, value)
    if number < 0:
        raise ConfigError(f"{name} must be >= 0, got {_fmt(value)}")
    return number


def check_in_range(name: str, value: Any, low: float, high: float, *, closed: bool = True) -> float:
    """A finite number in [low, high] (or (low, high) when ``closed`` is False)."""
    number = check_finite(name, value)
    ok = low <= number <= high if closed else low < number < high
    if not ok:
        bounds = f"[{low}, {high}]" if closed else f"({low}, {high})"
        raise ConfigError(f"{name} must lie in {bounds}, got {_fmt(value)}")
    return number


def check_int(name: str, value: Any, *, minimum: int | None = None) -> int:
    """An integer (bool excluded), optionally >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f"{name} must be an integer, got {_fmt(value)}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{name} must be >= {minimum}, got {_fmt(value)}")
    return int(value)


def check_choice(name: str, value: Any, choices: Iterable[str]) -> str:
    """One of ``choices``; otherwise an error with a did-you-mean hint."""
    options = list(choices)
    if value not in options:
        raise ConfigError(
            f"{name} must be one of {options}, got {_fmt(value)}{_hint(value, options)}"
        )
    return value


def check_array(
    name: str, value: Any, *, shape: tuple[int | None, ...] | None = None, finite: bool = True
) -> np.ndarray:
    """A float array of the given shape (``None`` entries match any length), all finite."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a numeric array, got {_fmt(value)}") from exc
    if shape is not None:
        ok = array.ndim == len(shape) and all(
            want is None or want == got for want, got in zip(shape, array.shape, strict=True)
        )
        if not ok:
            raise ConfigError(f"{name} must have shape {shape}, got {array.shape}")
    if finite and not np.all(np.isfinite(array)):
        raise ConfigError(f"{name} must be finite everywhere, got {_fmt(value)}")
    return array


def check_known_keys(where: str, mapping: Mapping[str, Any], known: Iterable[str]) -> None:
    """Reject keys not in ``known`` with a did-you-mean hint (docs/develop.md rule 8)."""
    options = list(known)
    for key in mapping:
        if key not in options:
            # A key from a file may hold control characters: shown escaped, never raw.
            shown = key if isinstance(key, str) and key.isprintable() else repr(key)
            raise ConfigError(
                f"unknown key {where}.{shown}{_hint(key, options)}".replace("..", ".")
            )


def _hint(value: Any, options: list[str]) -> str:
    if not isinstance(value, str):
        return ""
    close = difflib.get_close_matches(value, options, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""
