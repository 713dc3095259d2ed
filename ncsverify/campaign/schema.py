"""The campaign TOML schema as frozen, validated dataclasses (data only).

A campaign file names everything a Monte Carlo verification campaign varies: the design, the
plant and its parameter perturbations, the delay process of each channel (Fig. 1, docs/method.md
§4), the reference, the controller settings (docs/method.md §6), the simulation fidelity and the
invariants with their gates (docs/method.md §8). ``parse_campaign`` checks every value and names the
full key path in each error (``network.sensor_to_controller.tau_max_s must be > 0, got -0.001``);
unknown keys at any level get a did-you-mean hint. The spec is deeply immutable (tuples, frozen
dataclasses): expansion and results never write into it.

Numbers vs distributions: a numeric field of the network, reference and controller tables holds
either a number (fixed for every run) or a tagged distribution table ``{dist = ...}``
(``distributions.py``); a table is never guessed from its shape. Plant parameter overrides are
always distribution tables (``{dist = "constant", value = X}`` for a fixed override), so the
``parameters`` table reads as "what varies, and how".

Compact example::

    name = "example"
    seed = 1
    runs = 64
    design = {kind = "latin-hypercube"}
    [plant]
    kind = "drivetrain"
    gear = 1
    parameters.k_s = {dist = "uniform-relative", low = -0.1, high = 0.1}
    [network]
    design_tau_max_s = 0.017
    sensor_to_controller.kind = "uniform"
    sensor_to_controller.tau_max_s = {dist = "uniform", low = 0.005, high = 0.017}
    controller_to_actuator = {kind = "choice", options = [
        {kind = "uniform", tau_max_s = 0.017},
        {kind = "bernoulli_loss", p_loss = 0.01, inner = {kind = "uniform", tau_max_s = 0.017}}]}
    [reference]
    kind = "choice"
    options = [{kind = "named", name = "acceleration"}, {kind = "named", name = "tip-in-out"}]
    [simulation]
    fidelity = {dist = "choice", values = ["sampled", "on-arrival"]}
    [invariants]
    I7_latency = {budget_s = 0.002}
    I8 = {gate = false}
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ncsverify._textfile import MIB, parse_toml, read_text_file
from ncsverify._validation import (
    _fmt,
    _hint,
    check_choice,
    check_finite,
    check_in_range,
    check_int,
    check_known_keys,
    check_nonnegative,
    check_positive,
)
from ncsverify.campaign.designs import DESIGNS
from ncsverify.campaign.distributions import (
    DIST_TYPES,
    Choice,
    Constant,
    Distribution,
    Normal,
    is_distribution_table,
    parse_distribution,
)
from ncsverify.control.problem2 import SOLVERS
from ncsverify.disturbance_pwa import FEEDBACK_SETS
from ncsverify.errors import ConfigError
from ncsverify.invariants import INVARIANTS, invariant_defaults, option_keys
from ncsverify.network.delays import delay_process_from_config, setting_check
from ncsverify.plant.registry import PLANTS, make_plant, nominal_parameters, parameter_names
from ncsverify.registry import Setting, check_bool
from ncsverify.sim.controller_node import CONTROLLERS
from ncsverify.sim.engine import FIDELITIES
from ncsverify.sim.references import REFERENCES, profile_from_config
from ncsverify.userinvariants import load_user_invariant

# The accepted kinds are the registries' (``ncsverify.registry``): DESIGNS, PLANTS, CONTROLLERS,
# SOLVERS, FIDELITIES, REFERENCES, the delay processes of ``ncsverify.network`` and the
# invariants of ``ncsverify.invariants``; nothing here lists them.
CHANNELS = ("sensor_to_controller", "controller_to_actuator")
INVARIANT_NAMES = INVARIANTS
SIDED = ("one-sided", "two-sided")

# A leaf of a parametric table: a fixed value or a distribution to sample.
Leaf = Any  # float | int | str | bool | Distribution
Check = Callable[[str, Any], Any]


def _check_probability_open_top(name: str, value: Any) -> float:
    number = check_in_range(name, value, 0.0, 1.0)
    if number >= 1.0:
        raise ConfigError(f"{name} must be < 1, got {_fmt(value)}")
    return number


def _check_probability_open_bottom(name: str, value: Any) -> float:
    number = check_in_range(name, value, 0.0, 1.0)
    if number <= 0.0:
        raise ConfigError(f"{name} must be > 0, got {_fmt(value)}")
    return number


_check_bool = check_bool


def check_campaign_name(name: str, value: Any) -> str:
    """A campaign name usable as one folder name (:data:`NAME_PATTERN`)."""
    if not isinstance(value, str) or NAME_PATTERN.fullmatch(value) is None:
        raise ConfigError(
            f"{name} must be 1-64 characters from A-Z a-z 0-9 . _ - starting with a letter or "
            f"digit (it names the results folder reports/<name>), got {_fmt(value)}"
        )
    return value


def check_runs(name: str, value: Any) -> int:
    """A number of runs in 1 .. :data:`MAX_RUNS`."""
    runs = check_int(name, value, minimum=1)
    if runs > MAX_RUNS:
        raise ConfigError(
            f"{name} must be <= {MAX_RUNS} (10**7, the most one campaign runs; split a larger "
            f"study into campaigns with different seeds), got {runs}"
        )
    return runs


def _check_text(name: str, value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{name} must be a non-empty string, got {_fmt(value)}")
    return value


def _table(where: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a table, got {_fmt(value)}")
    return value


# Delay process tables (docs/method.md §4) belong to ncsverify.network: a channel's table is exactly
# what ``ncsverify.network.delay_process_from_config`` takes (``{kind = "uniform", tau_max_s =
# 0.017}``, nested ``good``/``bad``/``inner`` tables, ...), except that any number in it may be a
# distribution table. Every number is checked by its key (``ncsverify.network.delays.
# setting_check``), then the network module validates the structure (kinds, unknown keys,
# orderings) at the median and at both corners of the sampled ranges.
DELAY_NESTED_KEYS = ("good", "bad", "inner", "interferer")
# Invariant options (docs/method.md §8): the common ones, and per invariant the keys of its
# defaults (``ncsverify.invariants.option_keys``). ``tolerance`` is an absolute slack on the
# signed margin (in the invariant's units); None means the invariants module's own default.
_INVARIANT_COMMON = ("enabled", "gate", "target_p", "hard", "tolerance")
#: The latency measurement's key in ``[invariants]``: it is not a per-run invariant (it is
#: measured after the runs, in wall time), so it has its own spec (:class:`LatencySpec`).
LATENCY_KEY = "I7_latency"
# Options that belong elsewhere now: (invariant, key) -> (where they are, why). A pointer, not
# a guess.
_MOVED_OPTIONS = {
    ("I6", "tracking_tolerance"): ("invariants.I6_tracking", "tracking is its own invariant"),
    ("I7", "budget_s"): (
        f"invariants.{LATENCY_KEY}",
        "I7 checks that Problem 2 is solved to optimality; the latency is measured apart, and "
        "gates only with gate = true",
    ),
}
DEFAULT_TARGET_P = 0.01
# Upper bounds that keep a campaign file from exhausting the machine before any check runs.
MAX_CAMPAIGN_FILE_BYTES = 1 * MIB  # the largest shipped campaign is ~3 KiB
# runs <= 10**7: a results table of 10**7 rows is already ~10**11 bytes of run specs and rows
# (see ncsverify.campaign.limits.BYTES_PER_RUN); larger studies are split into campaigns by seed.
MAX_RUNS = 10**7
# ``name`` labels the campaign and names the default results folder ``reports/<name>``, so it is
# a slug: letters, digits, '.', '_' and '-', starting with a letter or digit (so never '.', '..',
# a path, an absolute path or an option-like '-x'), at most 64 characters.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
DEFAULT_I7_BUDGET_S = 0.002  # the paper's "< 2 ms" per step (Section 5)
STOPPING = ("fixed", "sequential")


# ----------------------------------------------------------------------------------- leaves
def _parse_leaf(where: str, value: Any, check: Check, *, allow_text: bool = False) -> Leaf:
    """A fixed value (checked) or a distribution whose whole support passes ``check``."""
    if is_distribution_table(value):
        dist = parse_distribution(where, value, allow_text=allow_text)
        _check_support(where, dist, check)
        return dist
    if isinstance(value, dict):
        raise ConfigError(
            f"{where} must be a number or a distribution table with a 'dist' key, got {_fmt(value)}"
        )
    return check(where, value)


def _check_support(where: str, dist: Distribution, check: Check) -> None:
    bounds = dist.bounds()
    if bounds is None:
        # An unbounded distribution is only acceptable where any finite number is.
        try:
            check(where, -1e300)
            check(where, 1e300)
        except ConfigError as exc:
            rule = str(exc)[len(where) + 1 :].split(", got")[0]
            raise ConfigError(
                f"{where}: dist = {dist.kind!r} is unbounded, but the value {rule}; "
                f"use 'truncnormal'"
            ) from exc
        return
    for name, value in bounds:
        check(f"{where}.{name}", value)


def leaf_extent(leaf: Leaf) -> tuple[float, float]:
    """Smallest and largest value a numeric leaf can take."""
    if isinstance(leaf, Normal):
        return (-math.inf, math.inf)
    if isinstance(leaf, Choice):
        values = [float(v) for v in leaf.values]  # a numeric choice
        return (min(values), max(values))
    if isinstance(leaf, Constant):
        return (float(leaf.value), float(leaf.value))
    if hasattr(leaf, "low"):
        return (float(leaf.low), float(leaf.high))
    return (float(leaf), float(leaf))


def leaf_median(leaf: Leaf) -> Any:
    """A representative value of a leaf (the median for a distribution), for structure checks."""
    if isinstance(leaf, DIST_TYPES):
        import numpy as np

        value = leaf.ppf(np.array([0.5]))[0]
        return value if isinstance(value, str) else float(value)
    return leaf


def _leaf_config(leaf: Leaf) -> Any:
    if isinstance(leaf, DIST_TYPES):
        return leaf.to_config()
    if isinstance(leaf, tuple):
        return [_leaf_config(x) for x in leaf]
    return leaf


# ----------------------------------------------------------------------------------- sections
@dataclass(frozen=True, slots=True, kw_only=True)
class DesignSpec:
    """Sampling design: ``kind`` a name in ``ncsverify.campaign.designs.DESIGNS``.

    ``levels`` (grid only): number of levels per sampled dimension path; a continuous dimension
    with L levels is placed at the L midpoints ``(j + 1/2)/L`` of equal-probability strata mapped
    through its inverse CDF; a ``choice`` takes each of its values once. ``default_levels`` applies
    to continuous dimensions not listed. ``scramble`` (latin-hypercube/sobol/saltelli): randomise
    the points with the design stream (always on by default). ``saltelli``: SALib's cross-sampled
    Sobol' points for Sobol' indices, ``runs = N·(d + 2)`` (``campaign/saltelli.py``).
    """

    kind: str = DESIGNS.default or ""
    levels: tuple[tuple[str, int], ...] = ()
    default_levels: int | None = None
    scramble: bool = True

    def __post_init__(self) -> None:
        entry = DESIGNS.get("design.kind", self.kind)
        for path, n in self.levels:
            check_int(f"design.levels.{path}", n, minimum=1)
        if self.default_levels is not None:
            check_int("design.default_levels", self.default_levels, minimum=1)
        if not entry.levels and (self.levels or self.default_levels is not None):
            grids = [d.name for d in DESIGNS.entries() if d.levels]
            raise ConfigError(
                f"design.levels and design.default_levels apply only to kind = "
                f"{' or '.join(map(repr, grids))}, got kind = {self.kind!r}"
            )

    def to_config(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "levels": dict(self.levels),
            "default_levels": self.default_levels,
            "scramble": self.scramble,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class PlantSpec:
    """Plant model and parameter perturbations ``parameters`` (name -> distribution)."""

    kind: str = PLANTS.default or ""
    gear: int | None = 1
    parameters: tuple[tuple[str, Distribution], ...] = ()
    #: The normalised ``[plant.model]`` table of a model kind (``lti``, ``pwa``) as canonical
    #: JSON (frozen and hashable); empty for the other kinds.
    model: str = ""

    def __post_init__(self) -> None:
        entry = PLANTS.get("plant.kind", self.kind)
        if entry.takes_model != bool(self.model):
            raise ConfigError(
                f"plant.model is {'required' if entry.takes_model else 'not accepted'} for "
                f"plant.kind = {self.kind!r}"
            )
        if entry.takes_gear:
            check_int("plant.gear", self.gear, minimum=1)
        elif self.gear is not None:
            raise ConfigError(
                f"plant.gear does not apply to kind = {self.kind!r}, got {self.gear!r}"
            )

    def leaves(self) -> Iterator[tuple[str, Leaf]]:
        for name, dist in self.parameters:
            yield f"plant.parameters.{name}", dist

    @property
    def model_table(self) -> dict[str, Any] | None:
        """The ``[plant.model]`` table (None for a kind without one)."""
        return json.loads(self.model) if self.model else None

    def to_config(self) -> dict[str, Any]:
        out = {
            "kind": self.kind,
            "gear": self.gear,
            "parameters": {k: d.to_config() for k, d in self.parameters},
        }
        if self.model:
            out["model"] = json.loads(self.model)
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class FrozenTable:
    """An immutable nested table: ``items`` are (key, value) with value a leaf (number, string,
    bool, distribution), a tuple of fixed items (a TOML array) or another FrozenTable."""

    items: tuple[tuple[str, Any], ...]

    def get(self, key: str, default: Any = None) -> Any:
        return dict(self.items).get(key, default)

    def leaves(self, prefix: str) -> Iterator[tuple[str, Leaf]]:
        """Numeric/distribution leaves with their key paths (arrays and strings are fixed)."""
        for key, value in self.items:
            if isinstance(value, FrozenTable):
                yield from value.leaves(f"{prefix}.{key}")
            elif isinstance(value, DIST_TYPES) or (
                isinstance(value, int | float) and not isinstance(value, bool)
            ):
                yield f"{prefix}.{key}", value

    def realise(self, prefix: str, value_of: Callable[[str, Leaf], Any]) -> dict[str, Any]:
        """Plain nested dict with every leaf replaced by ``value_of(path, leaf)``."""
        out: dict[str, Any] = {}
        for key, value in self.items:
            path = f"{prefix}.{key}"
            if isinstance(value, FrozenTable):
                out[key] = value.realise(path, value_of)
            elif isinstance(value, tuple):
                out[key] = list(value)
            elif isinstance(value, DIST_TYPES) or (
                isinstance(value, int | float) and not isinstance(value, bool)
            ):
                out[key] = value_of(path, value)
            else:
                out[key] = value
        return out

    def to_config(self) -> dict[str, Any]:
        return {
            k: (v.to_config() if isinstance(v, FrozenTable) else _leaf_config(v))
            for k, v in self.items
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class DelaySpec:
    """One channel's delay-process table (``ncsverify.network`` format, numbers may be sampled).

    ``kind = "choice"`` (handled here, not by the network module) picks one of ``options`` per
    run, equally likely unless ``weights``; the choice is the sampled dimension
    ``network.<channel>`` with the option labels (``labels``: each option's kind, made unique
    with ``#i``) as values. ``declared_tau_max_s``: the process's own τmax when nothing in the
    table is sampled and it is known (from the network module, or read off the table), else None.
    """

    channel: str
    table: FrozenTable | None = None
    options: tuple[FrozenTable, ...] = ()
    labels: tuple[str, ...] = ()
    weights: tuple[float, ...] | None = None
    declared_tau_max_s: float | None = None

    def __post_init__(self) -> None:
        check_choice("network channel", self.channel, CHANNELS)
        if (self.table is None) == (not self.options):
            raise ConfigError(f"network.{self.channel} needs either a table or choice options")
        if self.table is not None:
            _check_text(f"network.{self.channel}.kind", self.table.get("kind"))
        elif len(self.labels) != len(self.options):
            raise ConfigError(f"network.{self.channel}: one label per option is required")

    @property
    def kind(self) -> str:
        return "choice" if self.table is None else str(self.table.get("kind"))

    @property
    def prefix(self) -> str:
        return f"network.{self.channel}"

    def selector(self) -> Choice | None:
        """The choice among options (None for a single table)."""
        if self.table is not None:
            return None
        return Choice(values=self.labels, weights=self.weights)

    def leaves(self) -> Iterator[tuple[str, Leaf]]:
        if self.table is not None:
            yield from self.table.leaves(self.prefix)
            return
        if len(self.options) > 1:
            yield self.prefix, self.selector()
        for i, option in enumerate(self.options):
            yield from option.leaves(f"{self.prefix}.options[{i}]")

    def is_sampled(self) -> bool:
        return any(isinstance(leaf, DIST_TYPES) for _, leaf in self.leaves())

    def realise(self, value_of: Callable[[str, Leaf], Any]) -> dict[str, Any]:
        """The run's concrete table (for a choice: the chosen option's)."""
        if self.table is not None:
            return self.table.realise(self.prefix, value_of)
        label = value_of(self.prefix, self.selector()) if len(self.options) > 1 else self.labels[0]
        i = self.labels.index(label)
        return self.options[i].realise(f"{self.prefix}.options[{i}]", value_of)

    def to_config(self) -> dict[str, Any]:
        if self.table is not None:
            return self.table.to_config()
        out: dict[str, Any] = {"kind": "choice", "options": [o.to_config() for o in self.options]}
        if self.weights is not None:
            out["weights"] = list(self.weights)
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class NetworkSpec:
    """Both channels of Fig. 1 and the τmax the controller is designed for.

    ``design_tau_max_s`` (seconds) sets a = ⌈τca_max/Ts⌉ and b = ⌈τsc_max/Ts⌉ of (6) and (11) for
    both channels; None means each channel's own declared τmax (the channel must then be fixed).
    For a τ-sweep it stays fixed while the realised processes exceed it. ``base_dir`` resolves
    relative file paths in the tables (traces, bus files); it is not part of the hash.
    """

    sensor_to_controller: DelaySpec
    controller_to_actuator: DelaySpec
    design_tau_max_s: float | None = None
    base_dir: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.design_tau_max_s is not None:
            check_nonnegative("network.design_tau_max_s", self.design_tau_max_s)
        else:
            for ch in (self.sensor_to_controller, self.controller_to_actuator):
                if ch.declared_tau_max_s is None:
                    raise ConfigError(
                        f"network.design_tau_max_s is required: network.{ch.channel} has a "
                        f"sampled or unknown τmax (the controller is designed for one fixed bound)"
                    )

    def channel(self, name: str) -> DelaySpec:
        return {
            "sensor_to_controller": self.sensor_to_controller,
            "controller_to_actuator": self.controller_to_actuator,
        }[name]

    def design_bound(self, name: str) -> float:
        """The τmax (seconds) the controller assumes for channel ``name``."""
        if self.design_tau_max_s is not None:
            return self.design_tau_max_s
        value = self.channel(name).declared_tau_max_s
        assert value is not None  # checked in __post_init__
        return value

    def leaves(self) -> Iterator[tuple[str, Leaf]]:
        yield from self.sensor_to_controller.leaves()
        yield from self.controller_to_actuator.leaves()

    def to_config(self) -> dict[str, Any]:
        return {
            "sensor_to_controller": self.sensor_to_controller.to_config(),
            "controller_to_actuator": self.controller_to_actuator.to_config(),
            "design_tau_max_s": self.design_tau_max_s,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class ReferenceSpec:
    """A reference profile table (``ncsverify.sim.references.profile_from_config``) or a choice.

    For ``kind = "choice"`` the run's profile is one of ``options`` (labels ``labels``), equally
    likely unless ``weights``; the choice is the sampled dimension ``reference``.
    """

    kind: str
    params: tuple[tuple[str, Leaf], ...] = ()
    options: tuple[ReferenceSpec, ...] = ()
    labels: tuple[str, ...] = ()
    weights: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        check_choice("reference.kind", self.kind, (*REFERENCES, "choice"))
        if self.kind == "choice" and not self.options:
            raise ConfigError(
                "reference.options must list at least one profile for kind = 'choice'"
            )

    def selector(self) -> Choice | None:
        if self.kind != "choice":
            return None
        return Choice(values=self.labels, weights=self.weights)

    def leaves(self, prefix: str = "reference") -> Iterator[tuple[str, Leaf]]:
        if self.kind == "choice":
            sel = self.selector()
            assert sel is not None
            if len(self.options) > 1:
                yield prefix, sel
            for i, option in enumerate(self.options):
                yield from option.leaves(f"{prefix}.options[{i}]")
            return
        for name, leaf in self.params:
            if isinstance(leaf, tuple):
                for i, item in enumerate(leaf):
                    yield f"{prefix}.{name}[{i}]", item
            else:
                yield f"{prefix}.{name}", leaf

    def to_config(self) -> dict[str, Any]:
        if self.kind == "choice":
            out: dict[str, Any] = {
                "kind": "choice",
                "options": [o.to_config() for o in self.options],
            }
            if self.weights is not None:
                out["weights"] = list(self.weights)
            return out
        return {"kind": self.kind, **{k: _leaf_config(v) for k, v in self.params}}


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerSpec:
    """Controller kind, LP solver (docs/method.md §6.2) and settings overrides.

    ``kind`` is a name in ``ncsverify.sim.controller_node.CONTROLLERS``, or a ``choice`` of
    several (``kind = {dist = "choice", values = ["mpc", "baseline"]}``) to compare them: the
    choice is crossed with the design, not drawn from it — every scenario (design point and
    delay stream) is run once under each listed controller, in that order, so the controllers
    are compared on the same delay streams (:attr:`CampaignSpec.scenarios`). Every setting must
    be one that each listed kind takes.
    """

    kind: str | Choice = CONTROLLERS.default or ""
    solver: str = SOLVERS.default or ""
    settings: tuple[tuple[str, Leaf], ...] = ()
    feedback_set: str = FEEDBACK_SETS.default or ""

    def __post_init__(self) -> None:
        if isinstance(self.kind, Choice):
            if self.kind.weights is not None:
                raise ConfigError(
                    "controller.kind.weights: a choice of controllers runs every scenario under "
                    "each of them, so weights are meaningless; remove them"
                )
            if len(set(self.kind.values)) != len(self.kind.values):
                raise ConfigError(
                    f"controller.kind.values must be distinct, got {list(self.kind.values)}"
                )
        for kind in self.kinds:
            CONTROLLERS.get("controller.kind", kind)
        SOLVERS.get("controller.solver", self.solver)
        FEEDBACK_SETS.get("controller.feedback_set", self.feedback_set)

    @property
    def kinds(self) -> tuple[str, ...]:
        """The controller kinds every scenario is run under (one unless compared)."""
        if isinstance(self.kind, Choice):
            return tuple(str(v) for v in self.kind.values)
        return (self.kind,)

    def leaves(self) -> Iterator[tuple[str, Leaf]]:
        for name, leaf in self.settings:
            yield f"controller.settings.{name}", leaf

    def to_config(self) -> dict[str, Any]:
        out = {
            "kind": _leaf_config(self.kind),
            "solver": self.solver,
            "settings": {k: _leaf_config(v) for k, v in self.settings},
        }
        # Only a set other than the default is written, so the configuration (and the hash) of
        # a campaign that does not choose one stays what it was.
        if self.feedback_set != FEEDBACK_SETS.default:
            out["feedback_set"] = self.feedback_set
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class SimulationSpec:
    """Actuator fidelity (docs/method.md §4), sampling period ``Ts_s``, plant sub-step, duration."""

    fidelity: str | Choice = FIDELITIES.default or ""
    Ts_s: float = 0.005
    substep_s: float | None = None
    duration_s: float | None = None

    def __post_init__(self) -> None:
        check_positive("simulation.Ts_s", self.Ts_s)
        if self.substep_s is not None:
            check_positive("simulation.substep_s", self.substep_s)
            if self.substep_s > self.Ts_s:
                raise ConfigError(
                    f"simulation.substep_s must be <= simulation.Ts_s = {self.Ts_s!r}, "
                    f"got {self.substep_s!r}"
                )
        if self.duration_s is not None:
            check_positive("simulation.duration_s", self.duration_s)

    def leaves(self) -> Iterator[tuple[str, Leaf]]:
        yield "simulation.fidelity", self.fidelity

    def to_config(self) -> dict[str, Any]:
        return {
            "fidelity": _leaf_config(self.fidelity),
            "Ts_s": self.Ts_s,
            "substep_s": self.substep_s,
            "duration_s": self.duration_s,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class InvariantSpec:
    """Options of one invariant of ``ncsverify.invariants.INVARIANTS`` (docs/method.md §8).

    ``gate``: whether the campaign's verdict depends on it (``ncsverify.stats``: PASS when the
    upper confidence bound on its violation probability is below ``target_p``, FAIL when the
    lower bound is above it, else INCONCLUSIVE). ``hard``: any violation fails the gate
    (``target_p = 0`` implies it). ``tolerance``: absolute slack on the margin (None: the
    invariant's default). ``window_s`` with ``lambda_tolerance`` (I6) or ``tracking_tolerance``
    (I6_tracking): settling window at the end of each reference segment and the threshold on
    λ*_k or on the tracking error inside it. ``horizon_s`` (I10): how far past a segment's start
    the plant is simulated looking for its reference.
    """

    name: str
    enabled: bool = True
    gate: bool = True
    target_p: float = DEFAULT_TARGET_P
    hard: bool = False
    tolerance: float | None = None
    window_s: float | None = None
    lambda_tolerance: float | None = None
    tracking_tolerance: float | None = None
    horizon_s: float | None = None
    #: A user invariant's reference (``"package.module:attribute"``, a ``UserInvariant``,
    #: ``ncsverify.userinvariants``); empty for the built-in ones.
    check: str = ""

    def __post_init__(self) -> None:
        where = f"invariants.{self.name}"
        if self.check:
            load_user_invariant(f"{where}.check", self.name, self.check)
        else:
            check_choice("invariant name", self.name, INVARIANT_NAMES)
        _check_bool(f"{where}.enabled", self.enabled)
        _check_bool(f"{where}.gate", self.gate)
        _check_bool(f"{where}.hard", self.hard)
        _check_probability_open_top(f"{where}.target_p", self.target_p)
        for key in ("tolerance", "lambda_tolerance", "tracking_tolerance"):
            if getattr(self, key) is not None:
                check_nonnegative(f"{where}.{key}", getattr(self, key))
        for key in ("window_s", "horizon_s"):
            if getattr(self, key) is not None:
                check_positive(f"{where}.{key}", getattr(self, key))

    @property
    def gated(self) -> bool:
        """Whether this invariant decides the campaign verdict."""
        return self.enabled and self.gate

    def to_config(self) -> dict[str, Any]:
        # ``check`` only for a user invariant: the built-ins' options (and campaign hashes)
        # stay as they were.
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "name" and (f.name != "check" or self.check)
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class LatencySpec:
    """The controller-latency measurement, taken after the runs (``[invariants] I7_latency``).

    Wall time is not evidence about the runs (it depends on the machine and its load), so it
    never enters the results table: the runner re-solves, unbatched, the steps with the largest
    deterministic solver work (``worst_runs`` runs × ``worst_steps`` steps) plus a seeded random
    sample (``random_runs`` × ``random_steps``), each ``repeats`` times, and reports the median
    of each step's repeats beside the verdict. With ``gate = true`` the largest of them must be
    within ``budget_s`` (the paper: < 2 ms per sample).
    """

    enabled: bool = True
    gate: bool = False
    budget_s: float = DEFAULT_I7_BUDGET_S
    worst_runs: int = 2
    random_runs: int = 1
    worst_steps: int = 5
    random_steps: int = 5
    repeats: int = 15

    def __post_init__(self) -> None:
        where = f"invariants.{LATENCY_KEY}"
        _check_bool(f"{where}.enabled", self.enabled)
        _check_bool(f"{where}.gate", self.gate)
        check_positive(f"{where}.budget_s", self.budget_s)
        for key in ("worst_runs", "random_runs", "worst_steps", "random_steps"):
            check_int(f"{where}.{key}", getattr(self, key), minimum=0)
        check_int(f"{where}.repeats", self.repeats, minimum=1)
        if self.repeats > 1000:
            raise ConfigError(f"{where}.repeats must be <= 1000, got {self.repeats}")

    def to_config(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True, slots=True, kw_only=True)
class KeepSpec:
    """Which full traces the runner keeps: the K worst runs per invariant and N random runs."""

    worst_per_invariant: int = 3
    random_sample: int = 5

    def __post_init__(self) -> None:
        check_int("keep.worst_per_invariant", self.worst_per_invariant, minimum=0)
        check_int("keep.random_sample", self.random_sample, minimum=0)

    def to_config(self) -> dict[str, Any]:
        return {
            "worst_per_invariant": self.worst_per_invariant,
            "random_sample": self.random_sample,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class StatisticsSpec:
    """How runs become decisions (``ncsverify.stats``).

    ``confidence``, ``sided``: the Clopper–Pearson bounds of a fixed-size campaign. ``stopping =
    "sequential"``: runs are added ``batch_runs`` at a time (up to the campaign's ``runs``)
    until every gate is decided by Wald's SPRT with α = 1 − confidence, ``beta`` and the
    alternative ``target_p / indifference``.
    """

    confidence: float = 0.95
    sided: str = "one-sided"
    stopping: str = "fixed"
    beta: float = 0.05
    indifference: float = 4.0
    batch_runs: int = 200

    def __post_init__(self) -> None:
        check_in_range("statistics.confidence", self.confidence, 0.0, 1.0, closed=False)
        check_choice("statistics.sided", self.sided, SIDED)
        check_choice("statistics.stopping", self.stopping, STOPPING)
        check_in_range("statistics.beta", self.beta, 0.0, 1.0, closed=False)
        check_finite("statistics.indifference", self.indifference)
        if not self.indifference > 1.0:
            raise ConfigError(
                f"statistics.indifference must be > 1 (the alternative is target_p / "
                f"indifference), got {_fmt(self.indifference)}"
            )
        check_int("statistics.batch_runs", self.batch_runs, minimum=1)

    def to_config(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True, slots=True, kw_only=True)
class CampaignSpec:
    """A validated campaign. Build with :func:`parse_campaign` or :func:`load_campaign`.

    ``runs`` is the number of runs (for a grid, the product of the levels). ``source`` names
    the file it came from and ``text`` is the file's text ("" when parsed from a mapping); neither
    enters the hash.
    """

    name: str
    seed: int
    runs: int
    network: NetworkSpec
    reference: ReferenceSpec
    description: str = ""
    design: DesignSpec = field(default_factory=DesignSpec)
    plant: PlantSpec = field(default_factory=PlantSpec)
    controller: ControllerSpec = field(default_factory=ControllerSpec)
    simulation: SimulationSpec = field(default_factory=SimulationSpec)
    invariants: tuple[InvariantSpec, ...] = tuple(
        InvariantSpec(
            name=n, gate=invariant_defaults(n)["gate"], hard=invariant_defaults(n)["hard"]
        )
        for n in INVARIANT_NAMES
    )
    latency: LatencySpec = field(default_factory=LatencySpec)
    keep: KeepSpec = field(default_factory=KeepSpec)
    statistics: StatisticsSpec = field(default_factory=StatisticsSpec)
    source: str = "<mapping>"
    text: str = field(default="", compare=False, repr=False)

    def __post_init__(self) -> None:
        check_campaign_name("name", self.name)
        check_int("seed", self.seed, minimum=0)
        check_runs("runs", self.runs)
        if self.statistics.stopping == "sequential" and not DESIGNS[self.design.kind].sequential:
            # A space-filling design's run i depends on the total number of runs; sequential
            # stopping needs runs that are a function of (campaign, index) alone.
            ok = " or ".join(repr(d.name) for d in DESIGNS.entries() if d.sequential)
            raise ConfigError(
                f"statistics.stopping = 'sequential' needs design.kind = {ok}, got "
                f"{self.design.kind!r}"
            )
        compared = len(self.controller.kinds)
        if self.runs % compared:
            raise ConfigError(
                f"runs must be a multiple of the {compared} compared controllers "
                f"{list(self.controller.kinds)} (each scenario runs under every one), got "
                f"{self.runs}"
            )
        names = tuple(i.name for i in self.invariants if not i.check)
        if names != INVARIANT_NAMES:
            raise ConfigError(
                f"invariants must be {list(INVARIANT_NAMES)} in order, got {list(names)}"
            )

    @property
    def scenarios(self) -> int:
        """Design points (each with its own delay stream): ``runs`` divided by the number of
        compared controllers; run i is scenario ``i // k`` under controller ``i % k``."""
        return self.runs // len(self.controller.kinds)

    def sampled_paths(self) -> tuple[str, ...]:
        """The results table's input columns: the sampled dimensions, then ``controller.kind``
        when controllers are compared."""
        paths = tuple(p for p, _ in self.dimensions())
        return (*paths, "controller.kind") if len(self.controller.kinds) > 1 else paths

    def invariant(self, name: str) -> InvariantSpec:
        """Options of invariant ``name`` (one of ``INVARIANT_NAMES``)."""
        check_choice("invariant", name, INVARIANT_NAMES)
        return self.invariants[INVARIANT_NAMES.index(name)]

    def leaves(self) -> Iterator[tuple[str, Leaf]]:
        """Every parametric leaf (fixed or distribution) with its key path, in a fixed order."""
        yield from self.plant.leaves()
        yield from self.network.leaves()
        yield from self.reference.leaves()
        yield from self.controller.leaves()
        yield from self.simulation.leaves()

    def dimensions(self) -> tuple[tuple[str, Distribution], ...]:
        """The sampled dimensions ``(path, distribution)`` (non-constant distributions)."""
        return tuple(
            (path, leaf)
            for path, leaf in self.leaves()
            if isinstance(leaf, DIST_TYPES) and not isinstance(leaf, Constant)
        )

    def to_config(self) -> dict[str, Any]:
        """Canonical plain-data form of the validated spec, defaults filled in."""
        return {
            "name": self.name,
            "description": self.description,
            "seed": self.seed,
            "runs": self.runs,
            "design": self.design.to_config(),
            "plant": self.plant.to_config(),
            "network": self.network.to_config(),
            "reference": self.reference.to_config(),
            "controller": self.controller.to_config(),
            "simulation": self.simulation.to_config(),
            "invariants": {i.name: i.to_config() for i in self.invariants},
            "latency": self.latency.to_config(),
            "keep": self.keep.to_config(),
            "statistics": self.statistics.to_config(),
        }

    def canonical_json(self) -> str:
        """Sorted-key compact JSON of :meth:`to_config` (NaN impossible: values are validated)."""
        return json.dumps(
            self.to_config(),
            sort_keys=True,
            separators=(",", ":"),
            allow_nan=False,
            ensure_ascii=True,
        )

    def campaign_hash(self) -> str:
        """sha256 hex digest of :meth:`canonical_json`: equal for equal validated campaigns."""
        return hashlib.sha256(self.canonical_json().encode("ascii")).hexdigest()


# ----------------------------------------------------------------------------------- parsing
_TOP_KEYS = (
    "name",
    "description",
    "seed",
    "runs",
    "design",
    "plant",
    "network",
    "reference",
    "controller",
    "simulation",
    "invariants",
    "keep",
    "statistics",
)


def load_campaign(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign TOML file.

    The file must be UTF-8 text of at most :data:`MAX_CAMPAIGN_FILE_BYTES`, nested at most
    ``ncsverify._textfile.MAX_TOML_DEPTH`` levels; a syntax error names the line (tomllib).
    Relative paths inside it (delay traces, bus files) are resolved against its folder.
    """
    path = Path(path)
    text = read_text_file(path, what="campaign file", max_bytes=MAX_CAMPAIGN_FILE_BYTES)
    mapping = parse_toml(text, label=str(path))
    return parse_campaign(mapping, source=str(path), text=text)


def parse_campaign(
    mapping: Mapping[str, Any], *, source: str = "<mapping>", text: str = ""
) -> CampaignSpec:
    """Validate a campaign mapping (as read from TOML) into a :class:`CampaignSpec`.

    Raises
    ------
    ConfigError
        naming the full key path and the offending value.
    """
    top = _table("campaign", dict(mapping))
    for key in top:
        if key not in _TOP_KEYS:
            shown = key if isinstance(key, str) and key.isprintable() else repr(key)
            raise ConfigError(f"unknown key {shown}{_hint(key, list(_TOP_KEYS))}")
    for key in ("name", "seed", "network", "reference"):
        if key not in top:
            raise ConfigError(f"{key} is required")
    name = check_campaign_name("name", top["name"])
    description = top.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"description must be a string, got {_fmt(description)}")
    seed = check_int("seed", top["seed"], minimum=0)
    if seed >= 2**63:  # stored as int64 in the results table
        raise ConfigError(f"seed must be < 2**63, got {seed}")
    base_dir = str(Path(source).resolve().parent) if source != "<mapping>" else None

    design = _parse_design(top.get("design", {}))
    plant = _parse_plant(top.get("plant", {}))
    network = _parse_network(top["network"], base_dir)
    reference = _parse_reference("reference", top["reference"])
    controller = _parse_controller(top.get("controller", {}))
    simulation = _parse_simulation(top.get("simulation", {}))
    invariants, latency = _parse_invariants(top.get("invariants", {}))
    keep = _parse_simple(KeepSpec, "keep", top.get("keep", {}))
    statistics = _parse_simple(StatisticsSpec, "statistics", top.get("statistics", {}))

    probe = dict(
        name=name,
        seed=seed,
        network=network,
        reference=reference,
        description=description,
        design=design,
        plant=plant,
        controller=controller,
        simulation=simulation,
        invariants=invariants,
        latency=latency,
        keep=keep,
        statistics=statistics,
        source=source,
        text=text,
    )
    compared = len(controller.kinds)
    runs = _resolve_runs(
        top, design, CampaignSpec(runs=compared, **probe).dimensions(), compared
    )
    spec = CampaignSpec(runs=runs, **probe)
    _check_plant_parameters(spec)
    from ncsverify.campaign.limits import check_not_degenerate

    check_not_degenerate(spec)
    return spec


def _parse_simple(cls: Any, where: str, value: Any) -> Any:
    table = _table(where, value)
    check_known_keys(where, table, [f.name for f in dataclasses.fields(cls)])
    return cls(**table)


def _parse_design(value: Any) -> DesignSpec:
    table = _table("design", value)
    check_known_keys("design", table, ("kind", "levels", "default_levels", "scramble"))
    kind = DESIGNS.get("design.kind", table.get("kind", DESIGNS.default)).name
    levels = _table("design.levels", table.get("levels", {}))
    pairs = tuple(
        (str(k), check_int(f"design.levels.{k}", v, minimum=1)) for k, v in levels.items()
    )
    default = table.get("default_levels")
    if default is not None:
        default = check_int("design.default_levels", default, minimum=1)
    scramble = _check_bool("design.scramble", table.get("scramble", True))
    return DesignSpec(kind=kind, levels=pairs, default_levels=default, scramble=scramble)


def _resolve_runs(
    top: Mapping[str, Any],
    design: DesignSpec,
    dims: tuple[tuple[str, Distribution], ...],
    compared: int = 1,
) -> int:
    """``runs``: given, or the grid's size; times ``compared`` controllers per scenario."""
    entry = DESIGNS[design.kind]
    per = f" ({compared} compared controllers per scenario)" if compared > 1 else ""
    if not entry.levels:
        if "runs" not in top:
            raise ConfigError(f"runs is required for design.kind = {design.kind!r}")
        runs = check_int("runs", top["runs"])
        if runs < 1:
            raise ConfigError(
                f"runs must be >= 1 (an empty design has nothing to verify), got {runs}"
            )
        if runs % compared:
            raise ConfigError(f"runs must be a multiple of {compared}{per}, got {runs}")
        scenarios = runs // compared
        if entry.check_runs is not None:
            entry.check_runs(scenarios, len(dims))
        if entry.power_of_two and scenarios & (scenarios - 1):
            lower = (1 << (scenarios.bit_length() - 1)) * compared
            raise ConfigError(
                f"runs{' / ' + str(compared) if compared > 1 else ''} must be a power of 2 for "
                f"design.kind = {design.kind!r} (its balance properties), got {runs}{per}; use "
                f"{lower} or {lower * 2}"
            )
        return runs
    from ncsverify.campaign.designs import grid_levels

    counts = grid_levels(design, dims)
    runs = math.prod(counts) * compared
    if "runs" in top:
        given = check_int("runs", top["runs"], minimum=0)
        if given != runs:
            raise ConfigError(
                f"runs must equal the grid size {' x '.join(map(str, counts))}"
                f"{' x ' + str(compared) if compared > 1 else ''} = {runs} for "
                f"design.kind = {design.kind!r}{per} (or be omitted), got {given}"
            )
    return runs


def _parse_plant(value: Any) -> PlantSpec:
    table = _table("plant", value)
    check_known_keys("plant", table, ("kind", "gear", "parameters", "model"))
    entry = PLANTS.get("plant.kind", table.get("kind", PLANTS.default))
    kind = entry.name
    model = ""
    if entry.check_model is not None:
        if "model" not in table:
            raise ConfigError(f"plant.model is required for plant.kind = {kind!r} (a table)")
        model = json.dumps(entry.check_model("plant.model", table["model"]), sort_keys=True)
    elif "model" in table:
        raise ConfigError(f"plant.model does not apply to kind = {kind!r}")
    settings = {s.key: s for s in entry.settings}
    if "gear" in settings:
        gear = settings["gear"].check("plant.gear", table.get("gear", settings["gear"].default))
    else:
        if "gear" in table:
            raise ConfigError(f"plant.gear does not apply to kind = {kind!r}")
        gear = None
    params = _table("plant.parameters", table.get("parameters", {}))
    parsed = []
    for pname, dist in params.items():
        where = f"plant.parameters.{pname}"
        d = parse_distribution(where, dist, allow_relative=True)
        parsed.append((pname, d))
    return PlantSpec(kind=kind, gear=gear, parameters=tuple(parsed), model=model)


def _parse_delay_table(where: str, value: Any) -> FrozenTable:
    table = _table(where, value)
    items: list[tuple[str, Any]] = []
    for key, raw in table.items():
        path = f"{where}.{key}"
        if key == "kind":
            items.append((key, _check_text(path, raw)))
        elif is_distribution_table(raw):
            items.append((key, _parse_leaf(path, raw, setting_check(key))))
        elif isinstance(raw, dict):
            items.append((key, _parse_delay_table(path, raw)))
        elif isinstance(raw, list):
            fixed = []
            for i, x in enumerate(raw):
                if isinstance(x, dict | list):
                    raise ConfigError(f"{path}[{i}] must be a number or a string, got {_fmt(x)}")
                fixed.append(x if isinstance(x, str) else check_finite(f"{path}[{i}]", x))
            items.append((key, tuple(fixed)))
        elif isinstance(raw, bool | str):
            items.append((key, raw))
        elif isinstance(raw, int):
            setting_check(key)(path, raw)
            items.append((key, raw))  # ints stay ints (CAN ids, byte counts)
        else:
            items.append((key, setting_check(key)(path, raw)))
    return FrozenTable(items=tuple(items))


def corner_value(leaf: Leaf, u: float) -> Any:
    """A leaf's value at quantile ``u`` (a fixed value is returned as is)."""
    if isinstance(leaf, DIST_TYPES):
        import numpy as np

        value = leaf.ppf(np.array([u]))[0]
        return value if isinstance(value, str) else float(value)
    return leaf


def at_quantile(u: float) -> Callable[[str, Leaf], Any]:
    """A ``value_of`` for ``realise``: every leaf at quantile ``u`` (:func:`corner_value`)."""

    def value_of(_path: str, leaf: Leaf) -> Any:
        return corner_value(leaf, u)

    return value_of


# The quantiles at which every sampled leaf is probed together: the median, then both ends.
CORNERS = (0.5, 0.0, 1.0)


def corner_overrides(plant: PlantSpec, nominal: Any, u: float) -> dict[str, float]:
    """Absolute plant parameter overrides with every distribution at quantile ``u``."""
    overrides = {}
    for name, dist in plant.parameters:
        value = float(corner_value(dist, u))
        relative = dist.kind == "uniform-relative"
        base = nominal[name] if isinstance(nominal, Mapping) else getattr(nominal, name)
        overrides[name] = base * (1 + value) if relative else value
    return overrides


def _parse_channel(channel: str, value: Any, base_dir: str | None) -> DelaySpec:
    where = f"network.{channel}"
    table = _table(where, value)
    if "kind" not in table:
        raise ConfigError(f"{where}.kind is required (a delay process kind such as 'uniform')")
    if table["kind"] == "choice":
        check_known_keys(where, table, ("kind", "options", "weights"))
        options = table.get("options")
        if not isinstance(options, list) or not options:
            raise ConfigError(
                f"{where}.options must be a non-empty list of delay process tables, "
                f"got {_fmt(options)}"
            )
        parsed = []
        for i, option in enumerate(options):
            opt_where = f"{where}.options[{i}]"
            opt = _table(opt_where, option)
            if opt.get("kind") == "choice":
                raise ConfigError(f"{opt_where}.kind must not be 'choice' (no nested choices)")
            if "kind" not in opt:
                raise ConfigError(f"{opt_where}.kind is required")
            parsed.append(_parse_delay_table(opt_where, opt))
            _probe_delay(opt_where, DelaySpec(channel=channel, table=parsed[-1]), base_dir)
        kinds = [str(o.get("kind")) for o in parsed]
        labels = tuple(k if kinds.count(k) == 1 else f"{k}#{i}" for i, k in enumerate(kinds))
        weights = None
        if "weights" in table:
            sel = parse_distribution(
                where,
                {"dist": "choice", "values": list(labels), "weights": table["weights"]},
                allow_text=True,
            )
            weights = sel.weights if isinstance(sel, Choice) else None
        return DelaySpec(channel=channel, options=tuple(parsed), labels=labels, weights=weights)
    frozen = _parse_delay_table(where, table)
    probe = DelaySpec(channel=channel, table=frozen)
    declared = _probe_delay(where, probe, base_dir)
    return DelaySpec(
        channel=channel, table=frozen, declared_tau_max_s=None if probe.is_sampled() else declared
    )


def _probe_delay(where: str, probe: DelaySpec, base_dir: str | None) -> float | None:
    """Validate a single table with the network module (median and both corners); its τmax."""
    assert probe.table is not None
    declared: float | None = None
    for u in CORNERS:
        concrete = probe.table.realise(where, at_quantile(u))
        process = delay_process_from_config(concrete, where=where, base_dir=base_dir)
        if u == 0.5:
            declared = float(process.tau_max_s)
        if not probe.is_sampled():
            break
    return declared


def _parse_network(value: Any, base_dir: str | None) -> NetworkSpec:
    table = _table("network", value)
    check_known_keys("network", table, (*CHANNELS, "design_tau_max_s"))
    for ch in CHANNELS:
        if ch not in table:
            raise ConfigError(f"network.{ch} is required (a delay process table with a 'kind')")
    design = table.get("design_tau_max_s")
    if design is not None:
        design = check_nonnegative("network.design_tau_max_s", design)
    return NetworkSpec(
        sensor_to_controller=_parse_channel(
            "sensor_to_controller", table["sensor_to_controller"], base_dir
        ),
        controller_to_actuator=_parse_channel(
            "controller_to_actuator", table["controller_to_actuator"], base_dir
        ),
        design_tau_max_s=design,
        base_dir=base_dir,
    )


def _parse_reference(where: str, value: Any, *, nested: bool = False) -> ReferenceSpec:
    table = _table(where, value)
    kinds = tuple(REFERENCES) if nested else (*REFERENCES, "choice")
    if "kind" not in table:
        raise ConfigError(f"{where}.kind is required, one of {list(kinds)}")
    kind = check_choice(f"{where}.kind", table["kind"], kinds)
    if kind == "choice":
        check_known_keys(where, table, ("kind", "options", "weights"))
        options = table.get("options")
        if not isinstance(options, list) or not options:
            raise ConfigError(
                f"{where}.options must be a non-empty list of profile tables, got {_fmt(options)}"
            )
        parsed = tuple(
            _parse_reference(f"{where}.options[{i}]", o, nested=True) for i, o in enumerate(options)
        )
        labels = tuple(_reference_label(o, i) for i, o in enumerate(parsed))
        if len(set(labels)) != len(labels):
            raise ConfigError(f"{where}.options must have distinct names, got {list(labels)}")
        weights = None
        if "weights" in table:
            sel = parse_distribution(
                f"{where}",
                {"dist": "choice", "values": list(labels), "weights": table["weights"]},
                allow_text=True,
            )
            weights = sel.weights if isinstance(sel, Choice) else None
        return ReferenceSpec(kind=kind, options=parsed, labels=labels, weights=weights)
    settings = REFERENCES[kind].settings
    check_known_keys(where, table, ("kind", *(s.key for s in settings)))
    params: list[tuple[str, Leaf]] = []
    for setting in settings:
        key = setting.key
        if key not in table:
            if setting.required:
                raise ConfigError(f"{where}.{key} is required for kind = {kind!r}")
            continue
        raw = table[key]
        if not setting.sampled:
            params.append((key, setting.check(f"{where}.{key}", raw)))
        elif setting.is_list:
            if not isinstance(raw, list):
                raise ConfigError(f"{where}.{key} must be a list, got {_fmt(raw)}")
            params.append(
                (
                    key,
                    tuple(
                        _parse_leaf(f"{where}.{key}[{i}]", x, setting.check)
                        for i, x in enumerate(raw)
                    ),
                )
            )
        else:
            params.append((key, _parse_leaf(f"{where}.{key}", raw, setting.check)))
    spec = ReferenceSpec(kind=kind, params=tuple(params))
    # Structure check with representative numbers (medians): counts, orderings, named profiles.
    profile_from_config(
        realise_reference_table(spec, lambda _p, leaf: leaf_median(leaf), where), where=where
    )
    return spec


def _reference_label(option: ReferenceSpec, index: int) -> str:
    name = dict(option.params).get("name")
    return name if isinstance(name, str) else f"option{index}"


def realise_reference_table(
    spec: ReferenceSpec, value_of: Callable[[str, Leaf], Any], prefix: str = "reference"
) -> dict[str, Any]:
    """A concrete reference table: each leaf replaced by ``value_of(path, leaf)``."""
    out: dict[str, Any] = {"kind": spec.kind}
    for key, leaf in spec.params:
        if isinstance(leaf, tuple):
            out[key] = [value_of(f"{prefix}.{key}[{i}]", x) for i, x in enumerate(leaf)]
        elif isinstance(leaf, str):
            out[key] = leaf
        else:
            out[key] = value_of(f"{prefix}.{key}", leaf)
    return out


def _parse_controller(value: Any) -> ControllerSpec:
    table = _table("controller", value)
    check_known_keys("controller", table, ("kind", "solver", "settings", "feedback_set"))
    raw = table.get("kind", CONTROLLERS.default)
    kind: str | Choice
    if is_distribution_table(raw):
        dist = parse_distribution("controller.kind", raw, allow_text=True)
        if not isinstance(dist, Choice):
            raise ConfigError(
                f"controller.kind must be a controller kind or a 'choice' of them, got {_fmt(raw)}"
            )
        _check_support("controller.kind", dist, lambda w, v: CONTROLLERS.get(w, v).name)
        kind = dist
    else:
        kind = CONTROLLERS.get("controller.kind", raw).name
    kinds = kind.values if isinstance(kind, Choice) else (kind,)
    entries = [CONTROLLERS[str(k)] for k in kinds]
    if "solver" in table and not any(e.solver for e in entries):
        raise ConfigError(
            f"controller.solver applies only to controllers that solve Problem 2 "
            f"({[e.name for e in CONTROLLERS.entries() if e.solver]}), got kind = {_fmt(raw)}"
        )
    solver = SOLVERS.get("controller.solver", table.get("solver", SOLVERS.default)).name
    settings = _table("controller.settings", table.get("settings", {}))
    # The keys every compared kind takes (one kind: its own settings schema).
    known: dict[str, Setting] = {s.key: s for s in entries[0].settings}
    for entry in entries[1:]:
        own = {s.key for s in entry.settings}
        for key in list(known):
            if key not in own and key in settings:
                raise ConfigError(
                    f"controller.settings.{key} is not a setting of controller kind "
                    f"{entry.name!r}, which is compared here; got {_fmt(settings[key])}"
                )
            if key not in own:
                del known[key]
    check_known_keys("controller.settings", settings, known)
    parsed: list[tuple[str, Leaf]] = []
    for key, raw_value in settings.items():
        where = f"controller.settings.{key}"
        setting = known[key]
        if setting.sampled:
            parsed.append((key, _parse_leaf(where, raw_value, setting.check)))
        else:
            parsed.append((key, setting.check(where, raw_value)))
    feedback = FEEDBACK_SETS.get(
        "controller.feedback_set", table.get("feedback_set", FEEDBACK_SETS.default)
    ).name
    return ControllerSpec(kind=kind, solver=solver, settings=tuple(parsed), feedback_set=feedback)


def _check_fidelity(name: str, value: Any) -> str:
    return FIDELITIES.get(name, value).name


def _parse_simulation(value: Any) -> SimulationSpec:
    table = _table("simulation", value)
    check_known_keys("simulation", table, ("fidelity", "Ts_s", "substep_s", "duration_s"))
    raw = table.get("fidelity", FIDELITIES.default)
    if is_distribution_table(raw):
        dist = parse_distribution("simulation.fidelity", raw, allow_text=True)
        if not isinstance(dist, Choice | Constant):
            raise ConfigError(
                f"simulation.fidelity must be a string or a 'choice', got {_fmt(raw)}"
            )
        _check_support("simulation.fidelity", dist, _check_fidelity)
        fidelity: str | Choice = dist.value if isinstance(dist, Constant) else dist  # type: ignore[assignment]
    else:
        fidelity = _check_fidelity("simulation.fidelity", raw)
    Ts = check_positive("simulation.Ts_s", table.get("Ts_s", 0.005))
    sub = table.get("substep_s")
    dur = table.get("duration_s")
    return SimulationSpec(
        fidelity=fidelity,
        Ts_s=Ts,
        substep_s=None if sub is None else check_positive("simulation.substep_s", sub),
        duration_s=None if dur is None else check_positive("simulation.duration_s", dur),
    )


def _parse_invariants(value: Any) -> tuple[tuple[InvariantSpec, ...], LatencySpec]:
    table = _table("invariants", value)
    # A key with a ``check`` reference is a user invariant (ncsverify.userinvariants).
    users = [k for k, v in table.items() if isinstance(v, dict) and "check" in v
             and k not in INVARIANT_NAMES]  # fmt: skip
    check_known_keys("invariants", table, (*INVARIANT_NAMES, LATENCY_KEY, *users))
    out = []
    for name in INVARIANT_NAMES:
        where = f"invariants.{name}"
        opts = _table(where, table.get(name, {}))
        for key in opts:
            if (name, key) in _MOVED_OPTIONS:
                target, why = _MOVED_OPTIONS[name, key]
                raise ConfigError(
                    f"{where}.{key} is an option of {target} ({why}); got {_fmt(opts[key])} "
                    f"under {name}"
                )
        check_known_keys(where, opts, (*_INVARIANT_COMMON, *option_keys(name)))
        kwargs: dict[str, Any] = invariant_defaults(name)
        kwargs.update(opts)
        for key in (
            "target_p", "tolerance", "window_s", "lambda_tolerance", "tracking_tolerance",
            "horizon_s",
        ):  # fmt: skip
            if kwargs.get(key) is not None:
                check_finite(f"{where}.{key}", kwargs[key])
        out.append(InvariantSpec(name=name, **kwargs))
    for name in users:
        where = f"invariants.{name}"
        opts = _table(where, table[name])
        check_known_keys(where, opts, (*_INVARIANT_COMMON, "check"))
        if not isinstance(opts["check"], str):
            raise ConfigError(f"{where}.check must be a 'package.module:attribute' string or an "
                              f"entry point's name, got {_fmt(opts['check'])}")  # fmt: skip
        out.append(InvariantSpec(name=name, **opts))
    latency = _parse_simple(LatencySpec, f"invariants.{LATENCY_KEY}", table.get(LATENCY_KEY, {}))
    return tuple(out), latency


# ------------------------------------------------------------------------ plant parameters
def _check_plant_parameters(spec: CampaignSpec) -> None:
    """The parameter names exist for the plant kind, and the values at the corners of the
    sampled ranges make a valid plant (the plant's own checks)."""
    entry = PLANTS[spec.plant.kind]
    model = spec.plant.model_table
    if entry.nominal is None and entry.model_nominal is None:
        if spec.plant.parameters:
            raise ConfigError(
                f"plant.parameters are not supported for plant.kind = {entry.name!r}, got "
                f"{[name for name, _ in spec.plant.parameters]}"
            )
        return
    try:
        nominal = nominal_parameters(entry, spec.plant.gear, model)
    except ConfigError as exc:
        raise ConfigError(f"plant.gear: {exc}") from exc
    names = parameter_names(entry, spec.plant.gear, model)
    check_known_keys("plant.parameters", dict(spec.plant.parameters), names)
    for u in CORNERS:
        overrides = corner_overrides(spec.plant, nominal, u)
        try:
            make_plant(entry, spec.plant.gear, model, overrides)
        except ConfigError as exc:
            raise ConfigError(
                f"plant.parameters: {exc} (at the sampled values {overrides})"
            ) from exc
