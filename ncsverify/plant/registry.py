"""Plant kinds (``ncsverify.registry``): what ``[plant] kind`` accepts and how each is built.

An entry's factory builds the plant from its gear (``None`` for a plant without gears) and the
*absolute* values of its perturbed parameters; ``nominal(gear)`` gives the parameter set the
perturbations apply to (its dataclass fields are the names ``plant.parameters`` accepts), or
``None`` for a plant that takes no parameters.

A *model* kind (``lti``, ``pwa``: the user's own plant) is built from a ``[plant.model]`` table
instead: ``check_model`` normalises the table when the campaign is parsed (a python-control
reference becomes its matrices there, so runs need no user code), ``from_model(model,
overrides)`` builds the plant and ``model_nominal(model)`` names its perturbable parameters.
Code outside this module builds plants through :func:`make_plant`, :func:`nominal_parameters`
and :func:`dimensions`, which serve both forms.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, cast

from ncsverify._validation import check_int
from ncsverify.errors import ConfigError
from ncsverify.plant.base import Plant, signals_of
from ncsverify.plant.drivetrain import Drivetrain
from ncsverify.plant.linear import dc_servo, double_integrator
from ncsverify.plant.lti import lti_from_config, lti_nominal, resolve_statespace
from ncsverify.plant.params import load_drivetrain_params
from ncsverify.plant.pwa import pwa_from_config
from ncsverify.registry import Registry, Setting
from ncsverify.usercode import has_entry_point, is_reference, load_entry_point, load_object

__all__ = [
    "PLANTS",
    "PlantEntry",
    "dimensions",
    "make_plant",
    "nominal_parameters",
    "parameter_names",
    "plant_entry_of",
]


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
        State dimension (trace memory is sized from it before any plant is built); a model
        kind's is its model's (:func:`dimensions`).
    check_model : callable, optional
        ``check_model(where, table)`` -> the normalised JSON-able model table; set for the kinds
        built from ``[plant.model]`` (then ``from_model`` is set too).
    from_model : callable, optional
        ``from_model(model, overrides)`` -> the plant.
    model_nominal : callable, optional
        ``model_nominal(model)`` -> the perturbable parameters by name (None: none).
    """

    name: str
    label: str
    factory: Callable[[int | None, Mapping[str, float]], Plant]
    unit: str = ""
    settings: tuple[Setting, ...] = ()
    nominal: Callable[[int | None], Any] | None = None
    n_x: int = 2
    check_model: Callable[[str, Any], dict[str, Any]] | None = None
    from_model: Callable[[Mapping[str, Any], Mapping[str, float]], Plant] | None = None
    model_nominal: Callable[[Mapping[str, Any]], Mapping[str, float]] | None = None

    @property
    def takes_model(self) -> bool:
        """Whether the kind is built from a ``[plant.model]`` table."""
        return self.check_model is not None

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


def _user_plant(where: str, name: str) -> PlantEntry | None:
    """The entry of a user plant named by a campaign (``ncsverify.usercode``): a
    ``"package.module:attribute"`` reference or an installed ``ncsverify.plants`` entry point;
    None when ``name`` is neither (then it is an unknown kind)."""
    if is_reference(name):
        obj = load_object(where, name)
    elif has_entry_point("ncsverify.plants", name):
        obj = load_entry_point(where, "ncsverify.plants", name)
    else:
        return None
    return plant_entry_of(where, name, obj)


def plant_entry_of(where: str, name: str, obj: Any) -> PlantEntry:
    """A :class:`PlantEntry` named ``name`` for a user object: a PlantEntry as it is, or a
    plant class (or factory) whose keyword arguments are its parameters — ``obj()`` is the
    nominal plant and ``obj(**values)`` a perturbed one; the parameters ``plant.parameters``
    may sample are the numeric fields of a dataclass plant class, or else the keyword
    parameters with numeric defaults of the factory."""
    if isinstance(obj, PlantEntry):
        return dataclasses.replace(obj, name=name)
    if not callable(obj):
        raise ConfigError(
            f"{where} = {name!r}: expected a PlantEntry or a plant class, got "
            f"{type(obj).__name__}"
        )
    try:
        plant = obj()
    except ConfigError as exc:
        raise ConfigError(f"{where} = {name!r}: building the nominal plant failed: {exc}") from exc
    except Exception as exc:
        raise ConfigError(
            f"{where} = {name!r}: building the nominal plant raised {type(exc).__name__}: {exc}"
        ) from exc
    for member in ("n_x", "n_u", "pieces", "piece_of", "steady_state", "constraints"):
        if not hasattr(plant, member):
            raise ConfigError(f"{where} = {name!r}: {type(plant).__name__} has no Plant "
                              f"member {member!r} (see ncsverify.testing.check_plant)")  # fmt: skip
    nominal: dict[str, float] = {}
    if dataclasses.is_dataclass(plant) and isinstance(obj, type):
        values = {f.name: getattr(plant, f.name) for f in dataclasses.fields(plant) if f.init}
    else:
        try:
            values = {p.name: p.default for p in inspect.signature(obj).parameters.values()}
        except (TypeError, ValueError):  # no signature to read: no parameters
            values = {}
    for key, value in values.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            nominal[key] = float(value)

    def factory(gear: int | None, overrides: Mapping[str, float]) -> Plant:
        return cast(Plant, obj(**overrides)) if overrides else cast(Plant, plant)

    return PlantEntry(
        name=name, label=f"user plant {name}", unit=signals_of(plant).output_unit,
        factory=factory, nominal=(lambda gear: nominal) if nominal else None, n_x=int(plant.n_x),
    )  # fmt: skip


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
    resolve=_user_plant,
)  # fmt: skip


def parameter_names(
    entry: PlantEntry, gear: int | None, model: Mapping[str, Any] | None = None
) -> list[str]:
    """The names ``plant.parameters`` accepts for ``entry`` (empty without parameters)."""
    nominal = nominal_parameters(entry, gear, model)
    if nominal is None:
        return []
    if isinstance(nominal, Mapping):
        return list(nominal)
    return [f.name for f in dataclasses.fields(nominal) if f.name != "gear"]


def nominal_parameters(
    entry: PlantEntry, gear: int | None, model: Mapping[str, Any] | None = None
) -> Any:
    """The nominal parameter set the perturbations of ``plant.parameters`` apply to (a
    dataclass or a mapping by name), or None when the kind takes no parameters."""
    if entry.takes_model:
        if entry.model_nominal is None:
            return None
        return entry.model_nominal(_model(entry, model))
    return None if entry.nominal is None else entry.nominal(gear)


def make_plant(
    entry: PlantEntry,
    gear: int | None,
    model: Mapping[str, Any] | None,
    overrides: Mapping[str, float],
) -> Plant:
    """The plant of ``entry`` with absolute parameter values ``overrides``."""
    if entry.takes_model:
        assert entry.from_model is not None
        return entry.from_model(_model(entry, model), overrides)
    return entry.factory(gear, overrides)


def dimensions(entry: PlantEntry, model: Mapping[str, Any] | None = None) -> tuple[int, int]:
    """The state and input dimensions ``(n_x, n_u)`` of ``entry``'s plants (a model kind: its
    model's; the other kinds have one input)."""
    if entry.takes_model:
        plant = make_plant(entry, None, model, {})
        return plant.n_x, plant.n_u
    return entry.n_x, 1


def _model(entry: PlantEntry, model: Mapping[str, Any] | None) -> Mapping[str, Any]:
    if model is None:
        raise ConfigError(f"plant.model is required for plant.kind = {entry.name!r}")
    return model


def _check_table(where: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where} must be a table, got {type(value).__name__}")
    return dict(value)


def _check_lti(where: str, value: Any) -> dict[str, Any]:
    model = resolve_statespace(_check_table(where, value), where=where)
    lti_from_config(model, where=where)  # every check the plant makes, at parse time
    return model


def _check_pwa(where: str, value: Any) -> dict[str, Any]:
    model = _check_table(where, value)
    pwa_from_config(model, where=where)
    return model


def _lti(model: Mapping[str, Any], overrides: Mapping[str, float]) -> Plant:
    return cast(Plant, lti_from_config(model, overrides))


def _pwa(model: Mapping[str, Any], overrides: Mapping[str, float]) -> Plant:
    return cast(Plant, pwa_from_config(model, overrides))


def _no_factory(gear: int | None, overrides: Mapping[str, float]) -> Plant:
    raise ConfigError("plant.model is required for this plant kind")


PLANTS.register(PlantEntry(
    name="lti", label="user LTI plant (plant.model: matrices or a python-control StateSpace)",
    unit="output units", factory=_no_factory, check_model=_check_lti, from_model=_lti,
    model_nominal=lti_nominal,
))  # fmt: skip
PLANTS.register(PlantEntry(
    name="pwa", label="user PWA plant (plant.model: pieces and guards)", unit="output units",
    factory=_no_factory, check_model=_check_pwa, from_model=_pwa,
))  # fmt: skip
