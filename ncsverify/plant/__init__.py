"""Plants: affine pieces, ZOH, linear plants, the PWA drivetrain (docs/method.md §2–§3).

Public API (re-exported here): :class:`AffinePiece`, :class:`DiscreteAffine`,
:func:`discretize_zoh`, the :class:`Plant` protocol with :class:`Constraints` and
:class:`SteadyState`, :class:`LinearPlant` with :func:`dc_servo` and :func:`double_integrator`,
:class:`Drivetrain` with :class:`DrivetrainParams` / :func:`load_drivetrain_params`, and the
exact continuous-time :class:`Propagator`.
"""

from ncsverify.plant.affine import AffinePiece, DiscreteAffine, augmented_matrix, discretize_zoh
from ncsverify.plant.base import Constraints, Plant, SteadyState
from ncsverify.plant.drivetrain import CLUTCH_PIECES, WHEEL_PIECES, Drivetrain, drivetrain
from ncsverify.plant.linear import LinearPlant, dc_servo, double_integrator
from ncsverify.plant.params import DrivetrainParams, available_gears, load_drivetrain_params
from ncsverify.plant.propagate import Propagator

__all__ = [
    "CLUTCH_PIECES",
    "WHEEL_PIECES",
    "AffinePiece",
    "Constraints",
    "DiscreteAffine",
    "Drivetrain",
    "DrivetrainParams",
    "LinearPlant",
    "Plant",
    "Propagator",
    "SteadyState",
    "augmented_matrix",
    "available_gears",
    "dc_servo",
    "discretize_zoh",
    "double_integrator",
    "drivetrain",
    "load_drivetrain_params",
]
