"""One run's objects from its plain data: plant, controller design, delays, reference profile.

Everything here is a function of the :class:`RunSpec` alone (docs/develop.md rule 6). Plants and
controller designs are frozen and cached: equal configurations share one object, so a chunk of a
thousand runs builds its drivetrain and its design once.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from ncsverify.campaign import RunSpec
from ncsverify.campaign.expand import absolute_overrides
from ncsverify.disturbance_pwa import FEEDBACK_SETS
from ncsverify.errors import ConfigError
from ncsverify.network import delay_process_from_config
from ncsverify.plant.base import Plant
from ncsverify.plant.registry import PLANTS, make_plant, nominal_parameters
from ncsverify.sim.controller_node import ControllerDesign, design_controller
from ncsverify.sim.engine import DEFAULT_SUBSTEP_S
from ncsverify.sim.references import ReferenceProfile, profile_from_config

__all__ = [
    "DEFAULT_SUBSTEP_S",
    "batch_key",
    "build_plant",
    "controller_design",
    "design_for_key",
    "design_key",
    "n_steps",
    "reference_profile",
    "run_delays",
    "substep_s",
]

def build_plant(plant: Mapping[str, Any], *, nominal: bool = False) -> Plant:
    """The simulated plant of a run (``nominal=True``: without the run's perturbations).

    Plants are frozen, so equal configurations share one object (building a drivetrain
    validates its parameters and pieces: ~2 ms, paid once instead of once per run).
    """
    return _build_plant_cached(json.dumps(dict(plant), sort_keys=True, default=str), nominal)


@functools.lru_cache(maxsize=4096)
def _build_plant_cached(key: str, nominal: bool) -> Plant:
    return _build_plant(json.loads(key), nominal=nominal)


def _build_plant(plant: Mapping[str, Any], *, nominal: bool = False) -> Plant:
    entry = PLANTS.get("plant.kind", plant["kind"])
    gear = None if plant.get("gear") is None else int(plant["gear"])
    model = plant.get("model")
    overrides: dict[str, float] = {}
    if not nominal and (plant.get("overrides") or plant.get("relative")):
        values = nominal_parameters(entry, gear, model)
        if values is None:
            raise ConfigError(f"plant.parameters are not supported for plant.kind={entry.name!r}")
        overrides = absolute_overrides(plant, values)
    return make_plant(entry, gear, model, overrides)


def reference_profile(run: RunSpec) -> ReferenceProfile:
    """The run's reference profile (its ``reference`` table)."""
    return profile_from_config(dict(run.reference))


def n_steps(run: RunSpec) -> int:
    """Samples the run is simulated for: ``simulation.duration_s`` (default: the reference
    profile's duration) over ``Ts_s``, rounded."""
    duration = run.simulation.get("duration_s") or reference_profile(run).duration_s
    return round(float(duration) / float(run.simulation["Ts_s"]))


def substep_s(run: RunSpec) -> float:
    """The run's plant integration sub-step (seconds; :data:`DEFAULT_SUBSTEP_S` if unset)."""
    return float(run.simulation.get("substep_s") or DEFAULT_SUBSTEP_S)


def design_key(run: RunSpec) -> str:
    """Runs with the same key share one controller design (nominal model, P, Wu): JSON of the
    plant kind and gear, the controller table, the design τmax, Ts and the design reference."""
    design_tau = run.network["design_tau_max_s"]
    return json.dumps(
        {
            "plant": _design_plant(run.plant),
            "controller": run.controller,
            "tau": [design_tau["sensor_to_controller"], design_tau["controller_to_actuator"]],
            "Ts_s": run.simulation["Ts_s"],
            "design_reference": max(reference_profile(run).values),
        },
        sort_keys=True,
    )


def _design_plant(plant: Mapping[str, Any]) -> dict[str, Any]:
    """What the design depends on of a run's plant: kind, gear and a model kind's table."""
    out = {"kind": plant["kind"], "gear": plant.get("gear")}
    if plant.get("model") is not None:
        out["model"] = plant["model"]
    return out


def controller_design(run: RunSpec) -> ControllerDesign:
    """The controller design ``run`` is simulated with (built once per :func:`design_key`)."""
    return design_for_key(design_key(run))


@functools.lru_cache(maxsize=16)
def design_for_key(key: str) -> ControllerDesign:
    """The controller design of a :func:`design_key` (cached: built once per process)."""
    spec = json.loads(key)
    tau_sc, tau_ca = spec["tau"]
    return design_controller(
        build_plant(spec["plant"], nominal=True),
        Ts_s=spec["Ts_s"],
        design_reference=spec["design_reference"],
        tau_max_sc_s=tau_sc,
        tau_max_ca_s=tau_ca,
        kind=spec["controller"]["kind"],
        solver=spec["controller"]["solver"],
        settings=spec["controller"].get("settings") or None,
        feedback_set=spec["controller"].get("feedback_set", FEEDBACK_SETS.default),
    )


def batch_key(run: RunSpec) -> tuple:
    """Runs with the same key can be simulated in lockstep: the design key, the fidelity, Ts,
    the sub-step and the number of samples."""
    sim = run.simulation
    return (design_key(run), sim["fidelity"], float(sim["Ts_s"]), substep_s(run), n_steps(run))


def run_delays(run: RunSpec, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Both channels' delays of one run, ``(n_steps,)`` each in seconds (``inf`` = lost), drawn
    from the run's own seed stream (order fixed: sensor-to-controller, then
    controller-to-actuator)."""
    rng = run.rng()
    base = run.network.get("base_dir")
    out = []
    for channel in ("sensor_to_controller", "controller_to_actuator"):
        process = delay_process_from_config(
            run.network[channel], where=f"network.{channel}", base_dir=base
        )
        out.append(process.sample(rng, 1, n_steps)[0])
    return out[0], out[1]
