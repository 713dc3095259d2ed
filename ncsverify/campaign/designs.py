"""Sampling designs (``ncsverify.registry``): how the unit cube of the sampled dimensions is
covered (``campaign/design.py`` maps the points through each dimension's inverse CDF).

An entry's factory takes the design's own Generator, the number of points n, the sampled
dimensions ``(path, distribution)`` and the validated ``[design]`` table (``DesignSpec``), and
returns the (n, d) points in (0, 1)^d. Its flags say what the schema checks: ``levels`` (the
number of runs is the product of the per-dimension levels, :func:`grid_levels`),
``power_of_two`` (n must be 2^m) and ``sequential`` (point i depends on i alone, so runs can be
added a batch at a time: sequential stopping).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ncsverify._validation import _hint, check_int
from ncsverify.campaign.distributions import Choice, Distribution
from ncsverify.errors import ConfigError
from ncsverify.registry import Registry, Setting, check_bool

__all__ = ["DESIGNS", "DesignEntry", "grid_levels"]

Dims = tuple[tuple[str, Distribution], ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class DesignEntry:
    """A sampling design kind (see the module docstring for ``factory`` and the flags)."""

    name: str
    label: str
    factory: Callable[[np.random.Generator, int, Dims, Any], np.ndarray]
    unit: str = ""
    settings: tuple[Setting, ...] = ()
    levels: bool = False
    power_of_two: bool = False
    sequential: bool = False
    #: Checks the number of runs against the number of sampled dimensions (ConfigError).
    check_runs: Callable[[int, int], object] | None = None
    #: Its points are Saltelli's cross-sampling, from which Sobol' indices can be estimated.
    variance_based: bool = False


def _levels_table(name: str, value: Any) -> dict[str, int]:
    if not isinstance(value, dict):
        raise ConfigError(f"{name} must be a table of dimension path -> levels, got {value!r}")
    return {str(k): check_int(f"{name}.{k}", v, minimum=1) for k, v in value.items()}


def _optional_levels(name: str, value: Any) -> int | None:
    return None if value is None else check_int(name, value, minimum=1)


_SCRAMBLE = Setting(key="scramble", check=check_bool, default=True, sampled=False,
                    doc="randomise the points with the design stream")  # fmt: skip


def _monte_carlo(rng: np.random.Generator, n: int, dims: Dims, design: Any) -> np.ndarray:
    # Row-major from one stream: point i is draws i·d .. i·d + d − 1, whatever n is.
    return rng.random((n, len(dims)))


def _latin_hypercube(rng: np.random.Generator, n: int, dims: Dims, design: Any) -> np.ndarray:
    from scipy.stats import qmc  # here: scipy.stats costs ~0.5 s to import

    return qmc.LatinHypercube(len(dims), scramble=design.scramble, rng=rng).random(n)


def _sobol(rng: np.random.Generator, n: int, dims: Dims, design: Any) -> np.ndarray:
    m = n.bit_length() - 1
    if 1 << m != n:
        raise ConfigError(f"runs must be a power of 2 for design.kind = 'sobol', got {n}")
    from scipy.stats import qmc

    return qmc.Sobol(len(dims), scramble=design.scramble, rng=rng).random_base2(m)


def _saltelli(rng: np.random.Generator, n: int, dims: Dims, design: Any) -> np.ndarray:
    from ncsverify.campaign.saltelli import saltelli_unit_cube

    return saltelli_unit_cube(len(dims), n, rng, scramble=design.scramble)


def _saltelli_runs(runs: int, d: int) -> object:
    from ncsverify.campaign.saltelli import saltelli_base_samples

    return saltelli_base_samples(runs, d)


def _grid(rng: np.random.Generator, n: int, dims: Dims, design: Any) -> np.ndarray:
    counts = grid_levels(design, dims)
    if math.prod(counts) != n:
        raise ConfigError(f"runs = {n} disagrees with the grid size {math.prod(counts)}")
    axes = [(np.arange(k) + 0.5) / k for k in counts]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(n, len(dims))


#: Sampling designs: what ``design.kind`` accepts, the default first.
DESIGNS: Registry[DesignEntry] = Registry(
    "design kind",
    (
        DesignEntry(name="monte-carlo", label="Monte Carlo (i.i.d. points)", factory=_monte_carlo,
                    sequential=True),
        DesignEntry(name="latin-hypercube", label="Latin hypercube", factory=_latin_hypercube,
                    settings=(_SCRAMBLE,)),
        DesignEntry(name="sobol", label="scrambled Sobol' sequence", factory=_sobol,
                    settings=(_SCRAMBLE,), power_of_two=True),
        DesignEntry(name="grid", label="full factorial grid", factory=_grid, levels=True,
                    settings=(Setting(key="levels", check=_levels_table, default={},
                                      sampled=False, doc="levels per dimension path"),
                              Setting(key="default_levels", check=_optional_levels,
                                      sampled=False,
                                      doc="levels of a continuous dimension not listed"))),
        DesignEntry(name="saltelli", label="Saltelli's Sobol' cross-sampling (SALib)",
                    factory=_saltelli, settings=(_SCRAMBLE,), check_runs=_saltelli_runs,
                    variance_based=True),
    ),
    default="monte-carlo",
)  # fmt: skip


def grid_levels(design: Any, dims: tuple[tuple[str, Distribution], ...]) -> list[int]:
    """Number of levels of each dimension of a grid design, checking ``design.levels``."""
    if not dims:
        raise ConfigError(
            "design.kind = 'grid' needs at least one sampled dimension (a distribution in the "
            "campaign); an empty grid has no runs"
        )
    paths = [p for p, _ in dims]
    given = dict(design.levels)
    for path in given:
        if path not in paths:
            raise ConfigError(
                f"design.levels.{path} is not a sampled dimension{_hint(path, paths)}; "
                f"dimensions: {paths}"
            )
    counts = []
    for path, dist in dims:
        if isinstance(dist, Choice):
            if dist.weights is not None:
                raise ConfigError(
                    f"{path}: a grid takes every value of a choice once, so weights are "
                    f"meaningless there; remove {path}.weights"
                )
            k = len(dist.values)
            if path in given and given[path] != k:
                raise ConfigError(
                    f"design.levels.{path} must equal the number of values of its choice ({k}), "
                    f"got {given[path]}"
                )
            counts.append(k)
        elif path in given:
            counts.append(given[path])
        elif design.default_levels is not None:
            counts.append(design.default_levels)
        else:
            raise ConfigError(
                f"design.levels.{path} is required for a grid over the continuous dimension "
                f"{path} (or set design.default_levels)"
            )
    return counts


