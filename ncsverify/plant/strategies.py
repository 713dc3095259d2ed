"""Hypothesis strategies for plants (re-exported by :mod:`ncsverify.testing`).

* :func:`drivetrain_params` — valid random override mappings for
  :func:`~ncsverify.plant.params.load_drivetrain_params` (every draw builds without error).
* :func:`drivetrain_states` — finite (R, 5) drivetrain states, with values placed on and around
  the region boundaries (28) so that piece assignment is exercised where it is delicate.
* :func:`finite_states` — arbitrary finite (R, n) states, extremes included.
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from ncsverify.plant.params import DrivetrainParams

__all__ = ["drivetrain_params", "drivetrain_states", "finite_states"]


def _factor(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


@st.composite
def drivetrain_params(draw) -> dict[str, float]:
    """A valid random ``overrides`` mapping (field -> value) for ``load_drivetrain_params``.

    Inertias, stiffnesses and dampings within a factor ~2-3 of the defaults, clutch angles with
    θ2 > θ1 on both sides, stop ratio in [1, 50], closing speed between idle and 2000 rpm.
    """
    theta1_d = draw(_factor(0.01, 0.3))
    theta1_c = draw(_factor(0.01, 0.3))
    idle = draw(_factor(600.0, 900.0))
    return {
        "je_kgm2": draw(_factor(0.1, 0.4)),
        "jt_base_kgm2": draw(_factor(0.003, 0.02)),
        "mass_kg": draw(_factor(800.0, 2500.0)),
        "k_c1": draw(_factor(5.0, 100.0)),
        "theta1_drive_rad": theta1_d,
        "theta1_coast_rad": theta1_c,
        "theta2_drive_rad": theta1_d + draw(_factor(0.01, 0.8)),
        "theta2_coast_rad": theta1_c + draw(_factor(0.01, 0.8)),
        "k_c2_drive": draw(_factor(100.0, 2000.0)),
        "k_c2_coast": draw(_factor(100.0, 2000.0)),
        "stop_stiffness_ratio": draw(_factor(1.0, 50.0)),
        "c_c": draw(_factor(0.0, 5.0)),
        "k_s": draw(_factor(2000.0, 20000.0)),
        "c_s": draw(_factor(0.0, 20.0)),
        "b_e": draw(_factor(0.0, 0.3)),
        "b_t": draw(_factor(0.0, 0.3)),
        "b_w": draw(_factor(0.0, 0.5)),
        "roll_c0": draw(_factor(0.0, 0.03)),
        "idle_speed_rpm": idle,
        "closing_speed_rpm": idle + draw(_factor(20.0, 1000.0)),
    }


def finite_states(n: int, *, max_runs: int = 8) -> st.SearchStrategy[np.ndarray]:
    """Arbitrary finite (R, n) float arrays, 1 <= R <= ``max_runs`` (huge values included)."""
    element = st.floats(allow_nan=False, allow_infinity=False, width=64)
    return st.integers(min_value=1, max_value=max_runs).flatmap(
        lambda r: st.lists(st.lists(element, min_size=n, max_size=n), min_size=r, max_size=r).map(
            lambda rows: np.array(rows, dtype=float)
        )
    )


@st.composite
def drivetrain_states(draw, params: DrivetrainParams, *, max_runs: int = 8) -> np.ndarray:
    """(R, 5) drivetrain states; each coordinate is either random or exactly on a boundary.

    x1 hits ±θ1, ±θ2 and 0, ωe the closing speed, ωw 0, so that boundary conventions of
    ``piece_of`` are exercised as well as interiors.
    """
    p = params
    r = draw(st.integers(min_value=1, max_value=max_runs))
    x1_special = [0.0, p.theta1_drive_rad, p.theta2_drive_rad, -p.theta1_coast_rad,
                  -p.theta2_coast_rad]  # fmt: skip
    rows = []
    for _ in range(r):
        x1 = draw(st.one_of(st.sampled_from(x1_special), _factor(-3.0, 3.0)))
        x2 = draw(st.one_of(st.just(0.0), _factor(-0.1, 0.1)))
        we = draw(st.one_of(st.just(p.closing_speed_rad_s), _factor(-100.0, 800.0)))
        wt = draw(st.one_of(st.just(0.0), _factor(-100.0, 300.0)))
        ww = draw(st.one_of(st.just(0.0), _factor(-10.0, 60.0)))
        rows.append([x1, x2, we, wt, ww])
    return np.array(rows, dtype=float)
