"""Sampling designs: a campaign's sampled dimensions -> an (n_runs, d) table of inputs.

Every design first builds points in the unit cube (0, 1)^d and maps column j through dimension
j's inverse CDF (``Distribution.ppf``), so a design changes how the cube is covered, never the
marginals:

* ``monte-carlo``: i.i.d. uniform points from ``np.random.Generator.random``;
* ``latin-hypercube``: ``scipy.stats.qmc.LatinHypercube`` (each of the n equal strata of every
  column holds exactly one point);
* ``sobol``: scrambled ``scipy.stats.qmc.Sobol`` with n = 2^m points (``random_base2``), which keeps
  its balance properties (the schema rejects other n);
* ``saltelli``: SALib's Saltelli cross-sampling of a Sobol' sequence, for Sobol' indices
  (``saltelli.py``);
* ``grid``: the Cartesian product of per-dimension levels (last dimension varies fastest);
  a continuous dimension with L levels sits at the midpoints (j + 1/2)/L of L equal-probability
  strata, a ``choice`` takes each of its values once.

Randomness: the design's own stream is ``SeedSequence(seed, spawn_key=(0,))``; run i's simulation
stream is ``SeedSequence(seed, spawn_key=(1, i))`` (``expand.py``), so the design and the runs never
share draws and a run's stream does not depend on how many runs, chunks or workers there are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ncsverify._validation import _hint
from ncsverify.campaign.distributions import Choice, Distribution
from ncsverify.campaign.schema import CampaignSpec, DesignSpec
from ncsverify.errors import ConfigError

DESIGN_SPAWN_KEY = (0,)
RUNS_SPAWN_KEY = (1,)


def design_seed_sequence(seed: int) -> np.random.SeedSequence:
    """The design's stream, ``SeedSequence(seed).spawn(2)[0]`` rebuilt without spawning."""
    return np.random.SeedSequence(seed, spawn_key=DESIGN_SPAWN_KEY)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class DesignTable:
    """The sampled inputs of every run.

    Attributes
    ----------
    paths : tuple of str, length d
        Key path of each sampled dimension (``"plant.parameters.k_s"``).
    unit : (n_runs, d) float
        The unit-cube points the values came from.
    columns : tuple of d arrays, each (n_runs,)
        Values per dimension: float, or object (str) for a choice of strings.
    """

    paths: tuple[str, ...]
    unit: np.ndarray
    columns: tuple[np.ndarray, ...]

    @property
    def n_runs(self) -> int:
        return int(self.unit.shape[0])

    def row(self, index: int) -> dict[str, float | str]:
        """Run ``index``'s sampled values, path -> value (Python float or str)."""
        out: dict[str, float | str] = {}
        for path, col in zip(self.paths, self.columns, strict=True):
            v = col[index]
            out[path] = v if isinstance(v, str) else float(v)
        return out


def grid_levels(design: DesignSpec, dims: tuple[tuple[str, Distribution], ...]) -> list[int]:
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


def unit_cube(spec: CampaignSpec) -> np.ndarray:
    """The design's points in (0, 1)^d, shape (spec.runs, d), d = number of sampled dimensions."""
    dims = spec.dimensions()
    n, d = spec.runs, len(dims)
    design = spec.design
    if n < 1:
        raise ConfigError(f"runs must be >= 1 (an empty design), got {n}")
    if design.kind == "grid":
        counts = grid_levels(design, dims)
        if math.prod(counts) != n:
            raise ConfigError(f"runs = {n} disagrees with the grid size {math.prod(counts)}")
        axes = [(np.arange(k) + 0.5) / k for k in counts]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(n, d)
    if d == 0:
        return np.empty((n, 0))
    rng = np.random.default_rng(design_seed_sequence(spec.seed))
    if design.kind == "monte-carlo":
        return rng.random((n, d))
    if design.kind == "latin-hypercube":
        from scipy.stats import qmc  # here: scipy.stats costs ~0.5 s to import

        return qmc.LatinHypercube(d, scramble=design.scramble, rng=rng).random(n)
    if design.kind == "sobol":
        m = n.bit_length() - 1
        if 1 << m != n:
            raise ConfigError(f"runs must be a power of 2 for design.kind = 'sobol', got {n}")
        from scipy.stats import qmc

        return qmc.Sobol(d, scramble=design.scramble, rng=rng).random_base2(m)
    if design.kind == "saltelli":
        from ncsverify.campaign.saltelli import saltelli_unit_cube

        return saltelli_unit_cube(d, n, rng, scramble=design.scramble)
    raise ConfigError(f"design.kind {design.kind!r} is not implemented")  # unreachable: validated


def sample_design(spec: CampaignSpec) -> DesignTable:
    """Sample every dimension of ``spec`` for every run (deterministic in ``spec.seed``)."""
    dims = spec.dimensions()
    unit = unit_cube(spec)
    columns = tuple(dist.ppf(unit[:, j]) for j, (_, dist) in enumerate(dims))
    return DesignTable(paths=tuple(p for p, _ in dims), unit=unit, columns=columns)
