"""Distributions of a campaign's sampled inputs, as tagged tables (``{dist = "uniform", ...}``).

A distribution is always a table with a ``dist`` tag, never inferred from the shape of a value
(a bare list is not "uniform between two numbers"). Every distribution maps a unit-cube coordinate
``u`` in (0, 1) to a value through its inverse CDF (:meth:`ppf`), so Monte Carlo, Latin hypercube,
Sobol and grid designs (``design.py``) share one code path.

Kinds (all numbers SI or the unit of the field they replace):

* ``{dist = "constant", value = X}``: always ``X`` (number or string); not a sampled dimension.
* ``{dist = "uniform", low = A, high = B}``: uniform on [A, B], A < B.
* ``{dist = "normal", mean = M, std = S}``: Gaussian, S > 0 (unbounded: not allowed where the field
  has a sign or range constraint; use ``truncnormal``).
* ``{dist = "truncnormal", mean, std, low, high}``: Gaussian truncated to [low, high].
* ``{dist = "loguniform", low = A, high = B}``: log-uniform on [A, B], 0 < A < B.
* ``{dist = "choice", values = [...], weights = [...]}``: one of ``values`` (all numbers or all
  strings), equally likely unless ``weights`` (positive, normalised here) are given.
* ``{dist = "uniform-relative", low = a, high = b}``: a relative perturbation δ uniform on [a, b]
  with a > -1; the realised value is ``nominal·(1 + δ)``. Only for plant parameters, whose nominal
  value belongs to the plant model; the sampled δ is what is recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from ncsverify._validation import _fmt, check_choice, check_finite, check_known_keys
from ncsverify.errors import ConfigError

# Unit-cube samples are clipped into the open interval so that unbounded inverse CDFs stay finite
# (rng.random() can return exactly 0.0; a scrambled Sobol point can too).
_U_EPS = 2.0**-53


def _open_unit(u: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(u, dtype=float), _U_EPS, 1.0 - _U_EPS)


@runtime_checkable
class Distribution(Protocol):
    """What a design needs from a distribution."""

    kind: ClassVar[str]

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Inverse CDF; ``u`` shape (n,) in (0, 1) -> values shape (n,)."""
        ...

    def contains(self, x: Any) -> bool:
        """Whether ``x`` lies in the support."""
        ...

    def bounds(self) -> list[tuple[str, Any]] | None:
        """The (field, value) pairs that bound the support, or None if unbounded."""
        ...

    def to_config(self) -> dict[str, Any]:
        """The tagged table this distribution was built from (canonical form)."""
        ...


@dataclass(frozen=True, slots=True, kw_only=True)
class Constant:
    """Always ``value``."""

    kind: ClassVar[str] = "constant"
    value: float | str

    def ppf(self, u: np.ndarray) -> np.ndarray:
        return np.full(
            np.shape(u), self.value, dtype=object if isinstance(self.value, str) else float
        )

    def contains(self, x: Any) -> bool:
        return x == self.value

    def bounds(self) -> list[tuple[str, Any]]:
        return [("value", self.value)]

    def to_config(self) -> dict[str, Any]:
        return {"dist": self.kind, "value": self.value}


@dataclass(frozen=True, slots=True, kw_only=True)
class _UniformOn:
    """An interval [low, high] with the uniform inverse CDF (shared by the uniform,
    uniform-relative and log-uniform forms; log-uniform overrides ``ppf``)."""

    kind: ClassVar[str]
    low: float
    high: float

    def ppf(self, u: np.ndarray) -> np.ndarray:
        return np.clip(self.low + _open_unit(u) * (self.high - self.low), self.low, self.high)

    def contains(self, x: Any) -> bool:
        return self.low <= float(x) <= self.high

    def bounds(self) -> list[tuple[str, Any]]:
        return [("low", self.low), ("high", self.high)]

    def to_config(self) -> dict[str, Any]:
        return {"dist": self.kind, "low": self.low, "high": self.high}


@dataclass(frozen=True, slots=True, kw_only=True)
class Uniform(_UniformOn):
    """Uniform on [low, high]."""

    kind: ClassVar[str] = "uniform"


@dataclass(frozen=True, slots=True, kw_only=True)
class UniformRelative(_UniformOn):
    """Relative perturbation δ uniform on [low, high]; realised value ``nominal·(1 + δ)``."""

    kind: ClassVar[str] = "uniform-relative"


@dataclass(frozen=True, slots=True, kw_only=True)
class Normal:
    """Gaussian N(mean, std²)."""

    kind: ClassVar[str] = "normal"
    mean: float
    std: float

    def ppf(self, u: np.ndarray) -> np.ndarray:
        from scipy import stats  # here: scipy.stats costs ~0.5 s to import (workers)

        return stats.norm.ppf(_open_unit(u), loc=self.mean, scale=self.std)

    def contains(self, x: Any) -> bool:
        return math.isfinite(float(x))

    def bounds(self) -> None:
        return None

    def to_config(self) -> dict[str, Any]:
        return {"dist": self.kind, "mean": self.mean, "std": self.std}


@dataclass(frozen=True, slots=True, kw_only=True)
class TruncNormal:
    """Gaussian N(mean, std²) truncated to [low, high]."""

    kind: ClassVar[str] = "truncnormal"
    mean: float
    std: float
    low: float
    high: float

    def _frozen(self) -> Any:
        a, b = (self.low - self.mean) / self.std, (self.high - self.mean) / self.std
        from scipy import stats

        return stats.truncnorm(a, b, loc=self.mean, scale=self.std)

    def ppf(self, u: np.ndarray) -> np.ndarray:
        return np.clip(self._frozen().ppf(_open_unit(u)), self.low, self.high)

    def contains(self, x: Any) -> bool:
        return self.low <= float(x) <= self.high

    def bounds(self) -> list[tuple[str, Any]]:
        return [("low", self.low), ("high", self.high)]

    def to_config(self) -> dict[str, Any]:
        return {
            "dist": self.kind,
            "mean": self.mean,
            "std": self.std,
            "low": self.low,
            "high": self.high,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class LogUniform(_UniformOn):
    """Log-uniform on [low, high], 0 < low < high."""

    kind: ClassVar[str] = "loguniform"

    def ppf(self, u: np.ndarray) -> np.ndarray:
        lo, hi = math.log(self.low), math.log(self.high)
        return np.clip(np.exp(lo + _open_unit(u) * (hi - lo)), self.low, self.high)


@dataclass(frozen=True, slots=True, kw_only=True)
class Choice:
    """One of ``values`` (all numbers or all strings); ``weights`` None means equally likely."""

    kind: ClassVar[str] = "choice"
    values: tuple[float | str, ...]
    weights: tuple[float, ...] | None = None

    def index(self, u: np.ndarray) -> np.ndarray:
        """Index of the chosen value for each ``u``; shape (n,) int."""
        u = _open_unit(u)
        k = len(self.values)
        if self.weights is None:
            # floor(u k) exactly: n stratified u's (LHS, grid midpoints) then hit each value once.
            return np.minimum((u * k).astype(np.int64), k - 1)
        cum = np.cumsum(self.weights)
        return np.minimum(np.searchsorted(cum / cum[-1], u, side="right"), k - 1)

    @property
    def is_text(self) -> bool:
        return isinstance(self.values[0], str)

    def ppf(self, u: np.ndarray) -> np.ndarray:
        table = np.array(self.values, dtype=object if self.is_text else float)
        return table[self.index(u)]

    def contains(self, x: Any) -> bool:
        return x in self.values

    def bounds(self) -> list[tuple[str, Any]]:
        return [(f"values[{i}]", v) for i, v in enumerate(self.values)]

    def to_config(self) -> dict[str, Any]:
        out: dict[str, Any] = {"dist": self.kind, "values": list(self.values)}
        if self.weights is not None:
            out["weights"] = list(self.weights)
        return out


_KEYS: dict[str, tuple[str, ...]] = {
    "constant": ("value",),
    "uniform": ("low", "high"),
    "uniform-relative": ("low", "high"),
    "normal": ("mean", "std"),
    "truncnormal": ("mean", "std", "low", "high"),
    "loguniform": ("low", "high"),
    "choice": ("values", "weights"),
}
DIST_KINDS: tuple[str, ...] = tuple(_KEYS)


def is_distribution_table(value: Any) -> bool:
    """A mapping carrying a ``dist`` tag."""
    return isinstance(value, dict) and "dist" in value


def _require(where: str, table: dict[str, Any], key: str) -> Any:
    if key not in table:
        raise ConfigError(f"{where}.{key} is required for dist = {table['dist']!r}")
    return table[key]


def _scalar(where: str, value: Any) -> float | str:
    if isinstance(value, str):
        if not value:
            raise ConfigError(f"{where} must not be an empty string")
        return value
    return check_finite(where, value)


def parse_distribution(
    where: str, table: Any, *, allow_relative: bool = False, allow_text: bool = False
) -> Distribution:
    """Validate a tagged distribution table and build the distribution.

    Parameters
    ----------
    where : str
        Full key path of the table, used in every error message.
    table : mapping
        ``{dist = KIND, ...}``.
    allow_relative : bool
        Whether ``uniform-relative`` is allowed here (plant parameters only).
    allow_text : bool
        Whether string values are allowed (``choice``/``constant`` of strings).
    """
    if not is_distribution_table(table):
        raise ConfigError(
            f'{where} must be a distribution table such as {{dist = "uniform", low = ..., '
            f"high = ...}}, got {_fmt(table)}"
        )
    kinds = [k for k in DIST_KINDS if allow_relative or k != "uniform-relative"]
    kind = check_choice(f"{where}.dist", table["dist"], kinds)
    check_known_keys(where, table, ("dist", *_KEYS[kind]))
    if kind == "constant":
        value = _scalar(f"{where}.value", _require(where, table, "value"))
        if isinstance(value, str) and not allow_text:
            raise ConfigError(f"{where}.value must be a real number, got {_fmt(value)}")
        return Constant(value=value)
    if kind == "choice":
        values = _require(where, table, "values")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}.values must be a non-empty list, got {_fmt(values)}")
        parsed = tuple(_scalar(f"{where}.values[{i}]", v) for i, v in enumerate(values))
        text = [isinstance(v, str) for v in parsed]
        if any(text) and not all(text):
            raise ConfigError(
                f"{where}.values must be all numbers or all strings, got {_fmt(values)}"
            )
        if text[0] and not allow_text:
            raise ConfigError(f"{where}.values must be numbers here, got {_fmt(values)}")
        if len(set(parsed)) != len(parsed):
            raise ConfigError(f"{where}.values must not repeat a value, got {_fmt(values)}")
        weights = table.get("weights")
        if weights is not None:
            if not isinstance(weights, list) or len(weights) != len(parsed):
                raise ConfigError(
                    f"{where}.weights must be a list of {len(parsed)} numbers, got {_fmt(weights)}"
                )
            w = tuple(check_finite(f"{where}.weights[{i}]", x) for i, x in enumerate(weights))
            for i, x in enumerate(w):
                if x <= 0:
                    raise ConfigError(f"{where}.weights[{i}] must be > 0, got {x!r}")
            total = sum(w)
            weights = tuple(x / total for x in w)
        return Choice(values=parsed, weights=weights)
    nums = {k: check_finite(f"{where}.{k}", _require(where, table, k)) for k in _KEYS[kind]}
    if "std" in nums and nums["std"] <= 0:
        raise ConfigError(f"{where}.std must be > 0, got {nums['std']!r}")
    if "low" in nums and not nums["low"] < nums["high"]:
        raise ConfigError(
            f"{where}.low must be < {where}.high, "
            f"got low = {nums['low']!r}, high = {nums['high']!r}"
        )
    if kind == "loguniform" and nums["low"] <= 0:
        raise ConfigError(
            f"{where}.low must be > 0 for a log-uniform distribution, got {nums['low']!r}"
        )
    if kind == "uniform-relative" and nums["low"] <= -1:
        raise ConfigError(
            f"{where}.low must be > -1 (the value is nominal·(1 + δ)), got {nums['low']!r}"
        )
    cls = {
        "uniform": Uniform,
        "uniform-relative": UniformRelative,
        "normal": Normal,
        "truncnormal": TruncNormal,
        "loguniform": LogUniform,
    }[kind]
    return cls(**nums)


def is_sampled(dist: Distribution) -> bool:
    """Whether ``dist`` is a design dimension (everything but a constant)."""
    return not isinstance(dist, Constant)


# Concrete classes for fast isinstance checks (a runtime_checkable Protocol check is ~50x slower,
# and expansion does it for every leaf of every run).
DIST_TYPES = (
    Constant,
    Uniform,
    UniformRelative,
    Normal,
    TruncNormal,
    LogUniform,
    Choice,
)
