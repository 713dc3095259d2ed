"""The Saltelli design (``design.kind = "saltelli"``): points for Sobol' indices.

SALib's Saltelli cross-sampling of a Sobol' sequence (``SALib.sample.sobol.sample``, without
second-order indices; Saltelli et al. 2010, Comput. Phys. Commun. 181(2)): from N base points of
a 2d-dimensional scrambled Sobol' sequence, split into the matrices A and B (d columns each), the
design holds, per base point i, the rows ``A_i, AB_i^(1), …, AB_i^(d), B_i``, where ``AB^(j)`` is
A with column j taken from B. So ``runs = N·(d + 2)`` for d sampled dimensions, and N must be a
power of 2 (the Sobol' sequence's balance properties, which SALib warns about otherwise). The
rows stay in SALib's order, so the results table in run order is the output vector that
``SALib.analyze.sobol.analyze`` reads (``ncsverify.sensitivity.sobol_indices``).

The points are drawn in the unit cube and mapped through each dimension's inverse CDF like every
other design (``design.py``), with the design's own stream as SALib's seed.
"""

from __future__ import annotations

import numpy as np

from ncsverify.errors import ConfigError


def saltelli_base_samples(runs: int, d: int) -> int:
    """N of a Saltelli design of ``runs`` runs over ``d`` dimensions (ConfigError unless
    ``runs = N·(d + 2)`` with N a power of 2)."""
    if d < 1:
        raise ConfigError(
            "design.kind = 'saltelli' needs at least one sampled dimension (a distribution in "
            "the campaign): Sobol' indices apportion the variance among sampled inputs"
        )
    n, rest = divmod(runs, d + 2)
    if rest == 0 and n >= 1 and n & (n - 1) == 0:
        return n
    low = 1 << max(0, max(n, 1).bit_length() - 1)
    options = sorted({low * (d + 2), 2 * low * (d + 2)} - {runs})
    raise ConfigError(
        f"runs must be N·(d + 2) = N·{d + 2} with N a power of 2 for design.kind = 'saltelli' "
        f"({d} sampled dimensions), got {runs}; use "
        + " or ".join(str(x) for x in options)
    )


def saltelli_unit_cube(
    d: int, runs: int, rng: np.random.Generator, *, scramble: bool = True
) -> np.ndarray:
    """The design's (runs, d) points in the unit cube, in SALib's row order."""
    from SALib.sample import sobol  # here: SALib imports pandas and matplotlib helpers

    n = saltelli_base_samples(runs, d)
    problem = {"num_vars": d, "names": [f"x{j}" for j in range(d)], "bounds": [[0.0, 1.0]] * d}
    points = sobol.sample(problem, n, calc_second_order=False, scramble=scramble, seed=rng)
    return np.asarray(points, dtype=float)
