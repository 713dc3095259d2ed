"""Expansion of a validated campaign into one plain-data :class:`RunSpec` per run.

A RunSpec holds everything the runner needs to build the run's objects (plant overrides, the
delay-process tables of both channels with numbers filled in, the reference table, controller
settings, fidelity, Ts, sub-step, duration) as plain data, so it can be stored next to the results
and replayed. Randomness inside a run (delay draws, ...) comes only from the run's own stream
``SeedSequence(seed, spawn_key=(1, i))`` = ``SeedSequence(seed).spawn(2)[1].spawn(n)[i]``, which
does not depend on the number of runs, the chunking, the worker count or the order of execution
(docs/develop.md rule 6). Sampled inputs come from the design stream (``design.py``). When a
campaign compares controllers (``controller.kind`` a choice of k kinds), ``i`` is the scenario
``run // k``: the k runs of a scenario share its design point and its delay stream, and differ
only in the controller (``run % k``), which draws nothing from the stream.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ncsverify._validation import check_int
from ncsverify.campaign.design import RUNS_SPAWN_KEY, DesignTable, sample_design
from ncsverify.campaign.distributions import DIST_TYPES, Constant, UniformRelative
from ncsverify.campaign.schema import (
    CHANNELS,
    CampaignSpec,
    Leaf,
    _check_fidelity,
    realise_reference_table,
)
from ncsverify.disturbance_pwa import FEEDBACK_SETS
from ncsverify.errors import ConfigError
from ncsverify.sim.controller_node import CONTROLLERS


def run_seed_sequence(seed: int, index: int) -> np.random.SeedSequence:
    """Run ``index``'s stream: equal to ``SeedSequence(seed).spawn(2)[1].spawn(n)[index]``."""
    return np.random.SeedSequence(seed, spawn_key=(*RUNS_SPAWN_KEY, index))


@dataclass(frozen=True, slots=True, kw_only=True)
class RunSpec:
    """One run of a campaign, as plain data (dicts hold only str/float/int/bool/None/lists).

    Attributes
    ----------
    index : int
        Run index 0 .. runs-1.
    seed_entropy, seed_spawn_key :
        ``np.random.SeedSequence(seed_entropy, spawn_key=seed_spawn_key)`` is the run's stream.
    sampled : dict
        Sampled design values, key path -> float | str (e.g. ``"plant.parameters.k_s"``,
        ``"reference"`` for a choice of profiles, ``"simulation.fidelity"``). For a
        ``uniform-relative`` plant parameter the recorded value is the relative perturbation δ.
    plant : dict
        ``{"kind", "gear", "overrides": {name: absolute value}, "relative": {name: δ}}``; a
        relative perturbation means ``nominal·(1 + δ)`` (see :func:`absolute_overrides`).
    network : dict
        ``{"sensor_to_controller": table, "controller_to_actuator": table,
        "design_tau_max_s": {channel: seconds}}``; each table is ``{"kind": ..., numbers}`` for
        ``ncsverify.network.delay_process_from_config``.
    reference : dict
        A concrete table for ``ncsverify.sim.references.profile_from_config``.
    controller : dict
        ``{"kind", "solver", "settings": {name: value}}`` (only the overrides given).
    simulation : dict
        ``{"fidelity", "Ts_s", "substep_s", "duration_s"}`` (substep_s may be None).
    campaign_hash : str
        Hash of the campaign this run belongs to, to refuse replaying against another campaign.
    """

    index: int
    seed_entropy: int
    seed_spawn_key: tuple[int, ...]
    sampled: dict[str, float | str]
    plant: dict[str, Any]
    network: dict[str, Any]
    reference: dict[str, Any]
    controller: dict[str, Any]
    simulation: dict[str, Any]
    campaign_hash: str

    def __post_init__(self) -> None:
        check_int("RunSpec.index", self.index, minimum=0)
        check_int("RunSpec.seed_entropy", self.seed_entropy, minimum=0)

    def seed_sequence(self) -> np.random.SeedSequence:
        """The run's SeedSequence (a fresh object each call)."""
        return np.random.SeedSequence(self.seed_entropy, spawn_key=self.seed_spawn_key)

    def rng(self) -> np.random.Generator:
        """A fresh Generator on the run's stream."""
        return np.random.default_rng(self.seed_sequence())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready plain data (a deep copy)."""
        out = {f.name: copy.deepcopy(getattr(self, f.name)) for f in dataclasses.fields(self)}
        out["seed_spawn_key"] = list(self.seed_spawn_key)
        return out

    def to_json(self) -> str:
        """:meth:`to_dict` as canonical JSON (sorted keys, no NaN), without the deep copy."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["seed_spawn_key"] = list(self.seed_spawn_key)
        return json.dumps(data, sort_keys=True, allow_nan=False)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunSpec:
        """Inverse of :meth:`to_dict`."""
        kwargs = {k: copy.deepcopy(v) for k, v in data.items()}
        kwargs["seed_spawn_key"] = tuple(int(x) for x in kwargs["seed_spawn_key"])
        return cls(**kwargs)


def absolute_overrides(plant: Mapping[str, Any], nominal: Any) -> dict[str, float]:
    """Plant overrides as absolute values: ``overrides`` plus ``nominal·(1 + δ)`` per relative δ.

    Parameters
    ----------
    plant : mapping
        ``RunSpec.plant``.
    nominal : mapping or object
        The nominal parameters (a mapping, or e.g. the dataclass returned by
        ``ncsverify.plant.load_drivetrain_params(gear=...)``; attributes are read by name).
    """
    out = {k: float(v) for k, v in plant["overrides"].items()}
    for name, delta in plant["relative"].items():
        base = nominal[name] if isinstance(nominal, Mapping) else getattr(nominal, name)
        out[name] = float(base) * (1.0 + float(delta))
    return out


def expand(spec: CampaignSpec, indices: Iterable[int] | None = None) -> tuple[RunSpec, ...]:
    """One :class:`RunSpec` per run of ``spec`` (or per index in ``indices``), in that order."""
    table = sample_design(spec)
    digest = spec.campaign_hash()
    wanted = range(spec.runs) if indices is None else indices
    return tuple(_build(spec, table, i, digest) for i in wanted)


def expand_one(spec: CampaignSpec, index: int) -> RunSpec:
    """Run ``index`` alone; equal to ``expand(spec)[index]`` (the design is deterministic)."""
    check_int("index", index, minimum=0)
    if index >= spec.runs:
        raise ConfigError(f"index must be < runs = {spec.runs}, got {index}")
    return _build(spec, sample_design(spec), index, spec.campaign_hash())


def run_from_sampled(spec: CampaignSpec, sampled: Mapping[str, float | str], index: int) -> RunSpec:
    """Run ``index`` of ``spec`` with the sampled dimensions set to ``sampled`` (path -> value)
    instead of the design's row, e.g. a point chosen by a search (``ncsverify.falsify``)."""
    check_int("index", index, minimum=0)
    return _build(spec, _FixedRow(dict(sampled)), index, spec.campaign_hash())


@dataclass(frozen=True, slots=True)
class _FixedRow:
    values: dict[str, float | str]

    def row(self, index: int) -> dict[str, float | str]:
        return dict(self.values)


def _build(
    spec: CampaignSpec, table: DesignTable | _FixedRow, index: int, digest: str
) -> RunSpec:
    # Compared controllers are crossed with the design: run ``index`` is scenario
    # ``index // k`` (its design point and its delay stream) under controller ``index % k``,
    # so every controller meets the same delays (a paired comparison).
    kinds = spec.controller.kinds
    scenario, kind = divmod(index, len(kinds))
    sampled = table.row(scenario)

    def value_of(path: str, leaf: Leaf) -> Any:
        if isinstance(leaf, Constant):
            return leaf.value
        if isinstance(leaf, DIST_TYPES):
            return sampled[path]
        return leaf

    try:
        plant = _plant(spec, value_of)
        network = _network(spec, value_of)
        reference = _reference(spec, sampled, value_of)
        controller = _controller(spec, kinds[kind], value_of)
        simulation = _simulation(spec, reference, value_of)
    except ConfigError as exc:
        raise ConfigError(f"run {index}: {exc}") from exc
    if len(kinds) > 1:
        sampled["controller.kind"] = kinds[kind]
    ss = run_seed_sequence(spec.seed, scenario)
    return RunSpec(
        index=index,
        seed_entropy=int(spec.seed),  # the stream's entropy (run_seed_sequence)
        seed_spawn_key=tuple(ss.spawn_key),
        sampled=sampled,
        plant=plant,
        network=network,
        reference=reference,
        controller=controller,
        simulation=simulation,
        campaign_hash=digest,
    )


def _plant(spec: CampaignSpec, value_of: Any) -> dict[str, Any]:
    overrides: dict[str, float] = {}
    relative: dict[str, float] = {}
    for name, dist in spec.plant.parameters:
        value = float(value_of(f"plant.parameters.{name}", dist))
        (relative if isinstance(dist, UniformRelative) else overrides)[name] = value
    out: dict[str, Any] = {
        "kind": spec.plant.kind,
        "gear": spec.plant.gear,
        "overrides": overrides,
        "relative": relative,
    }
    if spec.plant.model:
        out["model"] = spec.plant.model_table
    return out


def _network(spec: CampaignSpec, value_of: Any) -> dict[str, Any]:
    out: dict[str, Any] = {ch: spec.network.channel(ch).realise(value_of) for ch in CHANNELS}
    out["design_tau_max_s"] = {ch: spec.network.design_bound(ch) for ch in CHANNELS}
    out["base_dir"] = spec.network.base_dir
    return out


def _reference(spec: CampaignSpec, sampled: Mapping[str, Any], value_of: Any) -> dict[str, Any]:
    ref = spec.reference
    if ref.kind != "choice":
        return realise_reference_table(ref, value_of)
    label = sampled["reference"] if len(ref.options) > 1 else ref.labels[0]
    i = ref.labels.index(label)
    return realise_reference_table(ref.options[i], value_of, f"reference.options[{i}]")


def _controller(spec: CampaignSpec, kind: str, value_of: Any) -> dict[str, Any]:
    checks = {s.key: s.check for s in CONTROLLERS[kind].settings}
    settings = {}
    for key, leaf in spec.controller.settings:
        path = f"controller.settings.{key}"
        settings[key] = checks[key](path, value_of(path, leaf))
    out = {"kind": kind, "solver": spec.controller.solver, "settings": settings}
    # Written only when chosen, so a run of a campaign that does not choose one (and its design
    # key) stays what it was.
    if spec.controller.feedback_set != FEEDBACK_SETS.default:
        out["feedback_set"] = spec.controller.feedback_set
    return out


def _simulation(spec: CampaignSpec, reference: dict[str, Any], value_of: Any) -> dict[str, Any]:
    sim = spec.simulation
    fidelity = _check_fidelity("simulation.fidelity", value_of("simulation.fidelity", sim.fidelity))
    from ncsverify.sim.references import profile_from_config

    # Building the profile also validates the realised reference (orderings, counts).
    profile = profile_from_config(dict(reference))
    duration = sim.duration_s if sim.duration_s is not None else float(profile.duration_s)
    return {
        "fidelity": fidelity,
        "Ts_s": sim.Ts_s,
        "substep_s": sim.substep_s,
        "duration_s": duration,
    }
