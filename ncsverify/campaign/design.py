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

from dataclasses import dataclass

import numpy as np

from ncsverify.campaign.designs import DESIGNS, grid_levels
from ncsverify.campaign.schema import CampaignSpec
from ncsverify.errors import ConfigError

__all__ = [
    "DESIGN_SPAWN_KEY", "RUNS_SPAWN_KEY", "DesignTable", "design_seed_sequence", "grid_levels",
    "sample_design", "unit_cube",
]  # fmt: skip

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


def unit_cube(spec: CampaignSpec) -> np.ndarray:
    """The design's points in (0, 1)^d, shape (spec.scenarios, d), d = number of sampled
    dimensions; the point set is the design entry's (:data:`ncsverify.campaign.designs.DESIGNS`)."""
    dims = spec.dimensions()
    n = spec.scenarios
    if n < 1:
        raise ConfigError(f"runs must be >= 1 (an empty design), got {n}")
    entry = DESIGNS.get("design.kind", spec.design.kind)
    if not dims and not entry.levels:
        return np.empty((n, 0))
    rng = np.random.default_rng(design_seed_sequence(spec.seed))
    return entry.factory(rng, n, dims, spec.design)


def sample_design(spec: CampaignSpec) -> DesignTable:
    """Sample every dimension of ``spec`` for every scenario (deterministic in ``spec.seed``):
    one row per run, or per group of runs when controllers are compared
    (:attr:`CampaignSpec.scenarios`)."""
    dims = spec.dimensions()
    unit = unit_cube(spec)
    columns = tuple(dist.ppf(unit[:, j]) for j, (_, dist) in enumerate(dims))
    return DesignTable(paths=tuple(p for p, _ in dims), unit=unit, columns=columns)
