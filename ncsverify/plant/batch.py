"""A batch of plants of one kind with per-run parameters, simulated in lockstep.

Campaigns perturb plant parameters per run (docs/develop.md "Performance shape": per-run
differences are arrays). :class:`PlantBatch` stacks the runs' affine pieces into (R, P, ...)
arrays and evaluates the piece of every run against that run's own region boundaries in one
vectorised call, so :class:`~ncsverify.plant.propagate.Propagator` can advance R different plants
without a Python loop over runs.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np

from ncsverify.errors import ConfigError
from ncsverify.plant.affine import augmented_matrix
from ncsverify.plant.base import Plant
from ncsverify.plant.drivetrain import REGION_PARAMETERS, Drivetrain, piece_of_regions

__all__ = ["PlantBatch"]


class PlantBatch:
    """R plants of the same kind and piece structure.

    Parameters
    ----------
    plants : sequence of Plant
        One per run, all of the same type with the same pieces layout (``mode_of_piece``).

    Attributes
    ----------
    generators : (R, P, n+2, n+2)
        Augmented generators ``[[A, B, f], [0, 0, 0], [0, 0, 0]]`` of every run's pieces.
    """

    def __init__(self, plants: Sequence[Plant]) -> None:
        plants = tuple(plants)
        if not plants:
            raise ConfigError("PlantBatch needs at least one plant, got none")
        first = plants[0]
        for i, plant in enumerate(plants):
            if type(plant) is not type(first) or not np.array_equal(
                plant.mode_of_piece, first.mode_of_piece
            ):
                raise ConfigError(
                    f"PlantBatch plants[{i}] is a {type(plant).__name__} with pieces "
                    f"{list(plant.mode_of_piece)}; every plant must match plants[0] "
                    f"({type(first).__name__}, {list(first.mode_of_piece)})"
                )
        self.plants = plants
        self.template = first
        self.n_runs = len(plants)
        self.n_x = first.n_x
        self.n_u = first.n_u
        self.pieces = first.pieces
        self.mode_of_piece = first.mode_of_piece
        self.generators = np.stack(
            [np.stack([augmented_matrix(p.A, p.B, p.f) for p in plant.pieces]) for plant in plants]
        )
        self._regions: dict[str, np.ndarray] | None = None
        # Drivetrain boundaries depend on the parameters: each run's own (every plant is of
        # plants[0]'s type, checked above).
        drivetrains = [plant for plant in plants if isinstance(plant, Drivetrain)]
        if drivetrains:
            self._regions = {
                name: np.array([plant.region_parameters()[name] for plant in drivetrains])
                for name in REGION_PARAMETERS
            }

    def kernel_regions(self) -> np.ndarray | None:
        """(R, ·) every run's :meth:`~ncsverify.plant.base.Plant.kernel_regions`, or ``None``
        when the compiled kernel does not cover these plants."""
        regions = [plant.kernel_regions() for plant in self.plants]
        if any(r is None for r in regions):
            return None
        return np.stack([r for r in regions if r is not None])

    def piece_of(self, x: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """(k, n) states of runs ``rows`` (default all, k = R) -> (k,) piece indices."""
        x = np.asarray(x, dtype=float)
        if self._regions is None:  # boundaries do not depend on the parameters
            return self.template.piece_of(x)
        regions = self._regions if rows is None else {k: v[rows] for k, v in self._regions.items()}
        return piece_of_regions(x, SimpleNamespace(**regions))

    def reset(self, x: np.ndarray, piece_from: np.ndarray, piece_to: np.ndarray) -> np.ndarray:
        """The reset maps (29) are structural (which states are zeroed), shared by all runs."""
        return self.template.reset(x, piece_from, piece_to)

    def output(self, X: np.ndarray) -> np.ndarray:
        """(R, T, n) trajectories -> (R, T) each run's tracked quantity with its own parameters."""
        return np.stack([plant.output(X[r]) for r, plant in enumerate(self.plants)])
