"""Plant kinds (``ncsverify.registry``): what ``[plant] kind`` accepts and how each is built.

An entry's factory builds the plant from its gear (``None`` for a plant without gears) and the
*absolute* values of its perturbed parameters; ``nominal(gear)`` gives the parameter set the
perturbations apply to (its dataclass fields are the names ``plant.parameters`` accepts), or
``None`` for a plant that takes no parameters.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, cast

from ncsverify._validation import check_int
from ncsverify.errors import ConfigError
from ncsverify.plant.base import Plant
from ncsverify.plant.drivetrain import Drivetrain
from ncsverify.plant.linear import dc_servo, double_integrator
from ncsverify.plant.params import load_drivetrain_params
from ncsverify.registry import Registry, Setting

__all__ = ["PLANTS", "PlantEntry", "parameter_names"]


def _check_gear(name: str, value: Any) -> int:
    return check_int(name, value, minimum=1)


@dataclass(frozen=True, slots=True, kw_only=True)
class PlantEntry:
    """A plant kind.

    Attributes
    ----------
    name, label : str
    unit : str
        Unit of the tracked output and of the reference (drivetrain: km/h).
    factory : callable
        ``factory(gear, overrides)`` -> the plant; ``overrides`` maps parameter names to
        absolute values (empty: nominal). Raises ConfigError for invalid values.
    settings : tuple of Setting
        The ``[plant]`` keys besides ``kind`` and ``parameters`` (the drivetrain's ``gear``).
    nominal : callable, optional
        ``nominal(gear)`` -> the nominal parameter set (a dataclass); None: no parameters.
    n_x : int
        State dimension (trace memory is sized from it before any plant is built).
    """

    name: str
    label: str
    factory: Callable[[int | None, Mapping[str, float]], Plant]
    unit: str = ""
    settings: tuple[Setting, ...] = ()
    nominal: Callable[[int | None], Any] | None = None
    n_x: int = 2

    @property
    def takes_gear(self) -> bool:
        """Whether ``plant.gear`` applies to this kind."""
        return any(s.key == "gear" for s in self.settings)


def _drivetrain(gear: int | None, overrides: Mapping[str, float]) -> Plant:
    params = load_drivetrain_params(gear=gear or 1, overrides=dict(overrides))
    return cast(Plant, Drivetrain(params=params))


def _drivetrain_nominal(gear: int | None) -> Any:
    return load_drivetrain_params(gear=gear or 1)


def _fixed(
    build: Callable[[], Any], name: str
) -> Callable[[int | None, Mapping[str, float]], Plant]:
    def factory(gear: int | None, overrides: Mapping[str, float]) -> Plant:
        if overrides:
            raise ConfigError(f"plant.parameters are not supported for plant.kind={name!r}")
        return cast(Plant, build())

    return factory


#: Plant kinds, the default first.
PLANTS: Registry[PlantEntry] = Registry(
    "plant kind",
    (
        PlantEntry(name="drivetrain", label="three-inertia PWA drivetrain (docs/method.md §2)",
                   unit="km/h", factory=_drivetrain, nominal=_drivetrain_nominal, n_x=5,
                   settings=(Setting(key="gear", check=_check_gear, default=1, sampled=False,
                                     doc="gear of the parameter set (drivetrain.toml)"),)),
        PlantEntry(name="dc-servo", label="DC servo (linear)", unit="position units",
                   factory=_fixed(dc_servo, "dc-servo")),
        PlantEntry(name="double-integrator", label="double integrator (linear)",
                   unit="position units",
                   factory=_fixed(double_integrator, "double-integrator")),
    ),
    default="drivetrain",
)  # fmt: skip


def parameter_names(entry: PlantEntry, gear: int | None) -> list[str]:
    """The names ``plant.parameters`` accepts for ``entry`` (empty without parameters)."""
    if entry.nominal is None:
        return []
    return [f.name for f in dataclasses.fields(entry.nominal(gear)) if f.name != "gear"]
