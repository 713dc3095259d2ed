"""Optimisers over the unit cube [0, 1]^dim, as ask/tell: each generation is one batch.

* ``cma``: CMA-ES from the ``cma`` package (bounds [0, 1] by its boundary transformation). Its
  normal draws come from the trial's Generator (option ``randn``), so a trial is reproducible and
  the global NumPy state is never touched. When it has converged (``stop()``) it restarts from a
  uniformly drawn point.
* ``cross-entropy``: the cross-entropy method with one Beta law per coordinate, started at
  Beta(1, 1): the uniform law, which the coordinates map to the campaign's own distributions (the
  design dimensions through their inverse CDFs; uniform delays); each generation refits the
  laws to the best ``ELITE`` fraction by moments, smoothed with weight ``SMOOTHING``.
* ``random``: uniform points (the baseline; its encoding is one coordinate per message).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ncsverify.errors import ConfigError

OPTIMIZERS = ("cma", "cross-entropy", "random")
ELITE = 0.2
SMOOTHING = 0.7
#: The cross-entropy laws' smallest variance (keeps a coordinate from freezing at one value).
MIN_VARIANCE = 1e-4
CMA_SIGMA0 = 0.3
CMA_REFINED_SIGMA0 = 0.15


@dataclass(slots=True, kw_only=True, eq=False)
class RandomSearch:
    dim: int
    rng: np.random.Generator
    population: int

    def ask(self) -> np.ndarray:
        return self.rng.random((self.population, self.dim))

    def tell(self, z: np.ndarray, scores: np.ndarray) -> None:
        return None


@dataclass(slots=True, kw_only=True, eq=False)
class CrossEntropy:
    dim: int
    rng: np.random.Generator
    population: int
    mean: np.ndarray = field(default_factory=lambda: np.empty(0))
    var: np.ndarray = field(default_factory=lambda: np.empty(0))

    def __post_init__(self) -> None:
        if self.mean.size == 0:
            self.mean = np.full(self.dim, 0.5)
            self.var = np.full(self.dim, 1.0 / 12.0)  # Beta(1, 1)

    def _ab(self) -> tuple[np.ndarray, np.ndarray]:
        m = np.clip(self.mean, 1e-6, 1 - 1e-6)
        v = np.clip(self.var, MIN_VARIANCE, m * (1 - m) * 0.999)
        k = m * (1 - m) / v - 1
        return m * k, (1 - m) * k

    def ask(self) -> np.ndarray:
        a, b = self._ab()
        return self.rng.beta(a, b, size=(self.population, self.dim))

    def tell(self, z: np.ndarray, scores: np.ndarray) -> None:
        n = max(2, int(np.ceil(ELITE * len(scores))))
        elite = z[np.argsort(scores, kind="stable")[:n]]
        self.mean = SMOOTHING * elite.mean(axis=0) + (1 - SMOOTHING) * self.mean
        self.var = SMOOTHING * elite.var(axis=0) + (1 - SMOOTHING) * self.var

    def refined(self, repeat: Any) -> CrossEntropy:
        """The same laws on a refined encoding (``repeat`` maps a coordinate vector)."""
        mean, var = repeat(self.mean), repeat(self.var)
        return CrossEntropy(
            dim=mean.size, rng=self.rng, population=self.population, mean=mean, var=var
        )


@dataclass(slots=True, kw_only=True, eq=False)
class CMAES:
    dim: int
    rng: np.random.Generator
    population: int
    x0: np.ndarray | None = None
    sigma0: float = CMA_SIGMA0
    es: Any = None

    def __post_init__(self) -> None:
        self._start(self.rng.random(self.dim) if self.x0 is None else self.x0, self.sigma0)

    def _start(self, x0: np.ndarray, sigma0: float) -> None:
        import cma

        rng = self.rng
        options = {
            "bounds": [0.0, 1.0],
            "popsize": self.population,
            "randn": lambda lam, n: rng.standard_normal((lam, n)),
            "seed": np.nan,  # never seed (or read) NumPy's global generator
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
        }
        x = np.clip(np.asarray(x0, dtype=float), 1e-9, 1 - 1e-9)
        self.es = cma.CMAEvolutionStrategy(x, sigma0, options)

    def ask(self) -> np.ndarray:
        if self.es.stop():
            self._start(self.rng.random(self.dim), CMA_SIGMA0)
        return np.clip(np.array(self.es.ask(), dtype=float), 0.0, 1.0)

    def tell(self, z: np.ndarray, scores: np.ndarray) -> None:
        self.es.tell(list(z), [float(s) for s in scores])


def make_optimizer(
    name: str, *, dim: int, rng: np.random.Generator, population: int, x0: np.ndarray | None = None
) -> RandomSearch | CrossEntropy | CMAES:
    if name == "cma":
        return CMAES(
            dim=dim, rng=rng, population=population, x0=x0,
            sigma0=CMA_SIGMA0 if x0 is None else CMA_REFINED_SIGMA0,
        )  # fmt: skip
    if name == "cross-entropy":
        return CrossEntropy(dim=dim, rng=rng, population=population)
    if name == "random":
        return RandomSearch(dim=dim, rng=rng, population=population)
    raise ConfigError(f"--optimizer must be one of {list(OPTIMIZERS)}, got {name!r}")
