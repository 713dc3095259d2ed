"""Rare violation probabilities far below 1/runs: cross-entropy importance sampling and subset
simulation on an invariant's margin, with exact likelihood ratios (README, "Rare violations")."""

from ncsverify.estimate.core import (
    METHODS,
    Estimate,
    LimitState,
    Stage,
    cross_entropy,
    subset_simulation,
    weight_diagnostics,
)

__all__ = [
    "METHODS",
    "Estimate",
    "LimitState",
    "Stage",
    "cross_entropy",
    "subset_simulation",
    "weight_diagnostics",
]
