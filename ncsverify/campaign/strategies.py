"""Hypothesis strategies for campaign files (re-exported by ``ncsverify.testing``).

* :func:`distributions` draws valid tagged distribution tables;
* :func:`campaign_specs` draws valid campaign mappings (small: a few runs, short references);
* :func:`bad_campaign_mutations` draws ``(label, mutate, key)``: ``mutate(mapping)`` returns a
  copy of a valid campaign made invalid in one place, and ``key`` is the key path the ConfigError
  must name;
* :func:`minimal_campaign` and :func:`to_toml` help write campaign files in tests.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

from hypothesis import strategies as st

from ncsverify.campaign.designs import DESIGNS
from ncsverify.campaign.distributions import Constant
from ncsverify.sim.engine import FIDELITIES


def _finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


@st.composite
def _ordered(draw: Any, lo: float, hi: float, min_gap: float) -> tuple[float, float]:
    a = draw(_finite(lo, hi - min_gap))
    b = draw(_finite(a + min_gap, hi))
    return a, b


def distributions(
    *, low: float = -100.0, high: float = 100.0, positive: bool = False
) -> st.SearchStrategy[dict[str, Any]]:
    """Valid numeric distribution tables whose support lies inside [low, high].

    ``positive`` forces the support into (0, high] (and allows ``loguniform``); an unbounded
    ``normal`` is only drawn when neither restriction matters (``positive`` False).
    """
    lo = max(low, 1e-6) if positive else low
    gap = (high - lo) * 1e-3
    ordered = _ordered(lo, high, gap)
    uniform = ordered.map(lambda ab: {"dist": "uniform", "low": ab[0], "high": ab[1]})
    constant = _finite(lo, high).map(lambda v: {"dist": "constant", "value": v})
    trunc = st.tuples(ordered, st.floats(0.01, 10.0)).map(
        lambda t: {
            "dist": "truncnormal",
            "mean": (t[0][0] + t[0][1]) / 2,
            "std": t[1] * (t[0][1] - t[0][0]),
            "low": t[0][0],
            "high": t[0][1],
        }
    )
    choice = st.lists(_finite(lo, high), min_size=1, max_size=4, unique=True).map(
        lambda v: {"dist": "choice", "values": v}
    )
    options: list[st.SearchStrategy[dict[str, Any]]] = [uniform, constant, trunc, choice]
    if positive:
        options.append(
            _ordered(lo, high, gap).map(
                lambda ab: {"dist": "loguniform", "low": ab[0], "high": ab[1]}
            )
        )
    else:
        options.append(
            st.tuples(_finite(low, high), st.floats(1e-3, 10.0)).map(
                lambda t: {"dist": "normal", "mean": t[0], "std": t[1]}
            )
        )
    return st.one_of(options)


def minimal_campaign() -> dict[str, Any]:
    """A small valid campaign mapping (fresh copy each call) used as the base of mutations."""
    return {
        "name": "minimal",
        "seed": 7,
        "runs": 4,
        "design": {"kind": "monte-carlo"},
        "plant": {
            "kind": "drivetrain",
            "gear": 1,
            "parameters": {"k_s": {"dist": "uniform-relative", "low": -0.1, "high": 0.1}},
        },
        "network": {
            "design_tau_max_s": 0.017,
            "sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.017},
            "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.017},
        },
        "reference": {"kind": "step", "start": 10.0, "end": 15.0, "at_s": 0.2, "duration_s": 1.0},
        "simulation": {"fidelity": "sampled", "Ts_s": 0.005},
    }


@st.composite
def campaign_specs(draw: Any) -> dict[str, Any]:
    """Valid campaign mappings: random designs, plant perturbations, delays, references."""
    m = minimal_campaign()
    m["seed"] = draw(st.integers(0, 2**32 - 1))
    kind = draw(st.sampled_from(DESIGNS.names))
    m["design"] = {"kind": kind}
    params = {}
    for name in draw(
        st.lists(st.sampled_from(["k_s", "c_s", "je_kgm2", "mass_kg"]), unique=True, max_size=2)
    ):
        lo, hi = draw(_ordered(-0.3, 0.3, 1e-3))
        params[name] = {"dist": "uniform-relative", "low": lo, "high": hi}
    m["plant"]["parameters"] = params
    for ch in ("sensor_to_controller", "controller_to_actuator"):
        tau = draw(
            st.one_of(_finite(1e-4, 0.05), distributions(low=1e-4, high=0.05, positive=True))
        )
        m["network"][ch] = {"kind": "uniform", "tau_max_s": tau}
    # > 0: a design for no delay is refused while the channels delay (campaign.limits).
    m["network"]["design_tau_max_s"] = draw(_finite(1e-3, 0.05))
    if draw(st.booleans()):
        m["reference"] = {
            "kind": "choice",
            "options": [
                {"kind": "named", "name": "acceleration"},
                {"kind": "named", "name": "tip-in-out"},
            ],
        }
    else:
        m["reference"]["end"] = draw(
            st.one_of(_finite(0.0, 40.0), distributions(low=0.0, high=40.0))
        )
    every_fidelity = {"dist": "choice", "values": list(FIDELITIES.names)}
    m["simulation"]["fidelity"] = draw(st.sampled_from([*FIDELITIES.names, every_fidelity]))
    if DESIGNS[kind].power_of_two:
        m["runs"] = draw(st.sampled_from([1, 2, 4, 8, 16]))
    elif DESIGNS[kind].levels:
        m.pop("runs")
        m["design"]["default_levels"] = draw(st.integers(1, 3))
        if not _has_dimension(m):
            m["simulation"]["fidelity"] = every_fidelity
    else:
        m["runs"] = draw(st.integers(1, 12))
    return m


def _has_dimension(m: dict[str, Any]) -> bool:
    def sampled(x: Any) -> bool:
        return isinstance(x, dict) and "dist" in x and x["dist"] != Constant.kind

    if m["plant"]["parameters"] or m["reference"]["kind"] == "choice":
        return True
    if any(sampled(v) for v in m["reference"].values()) or sampled(m["simulation"]["fidelity"]):
        return True
    return any(
        sampled(m["network"][ch]["tau_max_s"])
        for ch in ("sensor_to_controller", "controller_to_actuator")
    )


def _set(path: tuple[str, ...], value: Any) -> Callable[[dict[str, Any]], dict[str, Any]]:
    def mutate(m: dict[str, Any]) -> dict[str, Any]:
        m = copy.deepcopy(m)
        node = m
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        return m

    return mutate


def _drop(path: tuple[str, ...]) -> Callable[[dict[str, Any]], dict[str, Any]]:
    def mutate(m: dict[str, Any]) -> dict[str, Any]:
        m = copy.deepcopy(m)
        node = m
        for key in path[:-1]:
            node = node[key]
        node.pop(path[-1])
        return m

    return mutate


def _chain(
    *fs: Callable[[dict[str, Any]], dict[str, Any]],
) -> Callable[
    [
        dict,
    ],
    dict,
]:
    def mutate(m: dict[str, Any]) -> dict[str, Any]:
        for f in fs:
            m = f(m)
        return m

    return mutate


S2C = ("network", "sensor_to_controller")
# (label, mutation, key path the error must name)
BAD_CAMPAIGN_MUTATIONS: tuple[tuple[str, Callable[[dict], dict], str], ...] = (
    ("unknown top-level key", _set(("seeds",), 3), "seeds"),
    ("unknown network key", _set((*S2C, "tau_maxs"), 0.01), "network.sensor_to_controller"),
    (
        "unknown distribution key",
        _set(("plant", "parameters", "k_s", "hi"), 0.2),
        "plant.parameters.k_s",
    ),
    ("unknown invariant", _set(("invariants",), {"I11": {"gate": False}}), "invariants.I11"),
    ("moved invariant option", _set(("invariants",), {"I6": {"tracking_tolerance": 0.5}}),
     "invariants.I6.tracking_tolerance"),
    ("unknown invariant option", _set(("invariants",), {"I3": {"targetp": 0.1}}), "invariants.I3"),
    ("wrong type runs", _set(("runs",), "ten"), "runs"),
    ("wrong type Ts", _set(("simulation", "Ts_s"), "fast"), "simulation.Ts_s"),
    ("wrong type gate", _set(("invariants",), {"I3": {"gate": "yes"}}), "invariants.I3.gate"),
    ("wrong type network table", _set(S2C, 0.017), "network.sensor_to_controller"),
    (
        "tau_max negative",
        _set((*S2C, "tau_max_s"), -0.001),
        "network.sensor_to_controller.tau_max_s",
    ),
    ("tau_max zero", _set((*S2C, "tau_max_s"), 0.0), "network.sensor_to_controller.tau_max_s"),
    (
        "tau_max distribution reaching 0",
        _set((*S2C, "tau_max_s"), {"dist": "uniform", "low": 0.0, "high": 0.01}),
        "network.sensor_to_controller.tau_max_s.low",
    ),
    (
        "tau_max unbounded distribution",
        _set((*S2C, "tau_max_s"), {"dist": "normal", "mean": 0.01, "std": 0.001}),
        "network.sensor_to_controller.tau_max_s",
    ),
    ("empty design", _set(("runs",), 0), "runs"),
    (
        "empty grid",
        _chain(
            _set(("design",), {"kind": "grid"}), _drop(("runs",)), _set(("plant", "parameters"), {})
        ),
        "design",
    ),
    (
        "grid runs disagree",
        _chain(_set(("design",), {"kind": "grid", "default_levels": 3})),
        "runs",
    ),
    (
        "sobol not a power of 2",
        _chain(_set(("design",), {"kind": "sobol"}), _set(("runs",), 6)),
        "runs",
    ),
    ("NaN tau_max", _set((*S2C, "tau_max_s"), math.nan), "network.sensor_to_controller.tau_max_s"),
    (
        "NaN in distribution",
        _set(("plant", "parameters", "k_s", "high"), math.nan),
        "plant.parameters.k_s.high",
    ),
    ("NaN confidence", _set(("statistics",), {"confidence": math.nan}), "statistics.confidence"),
    ("NaN design tau", _set(("network", "design_tau_max_s"), math.nan), "network.design_tau_max_s"),
    (
        "distribution low >= high",
        _set(("plant", "parameters", "k_s"), {"dist": "uniform-relative", "low": 0.1, "high": 0.1}),
        "plant.parameters.k_s.low",
    ),
    (
        "unknown distribution",
        _set(("plant", "parameters", "k_s"), {"dist": "uniformm", "low": 0.0, "high": 0.1}),
        "plant.parameters.k_s.dist",
    ),
    (
        "bare number as plant distribution",
        _set(("plant", "parameters", "k_s"), 7000.0),
        "plant.parameters.k_s",
    ),
    ("unknown fidelity", _set(("simulation", "fidelity"), "on_arrival"), "simulation.fidelity"),
    ("substep larger than Ts", _set(("simulation", "substep_s"), 0.01), "simulation.substep_s"),
    (
        "target_p out of range",
        _set(("invariants",), {"I3": {"target_p": 1.5}}),
        "invariants.I3.target_p",
    ),
    ("unknown reference kind", _set(("reference", "kind"), "stepp"), "reference.kind"),
    ("missing network", _drop(("network",)), "network"),
    ("missing channel", _drop(S2C), "network.sensor_to_controller"),
    (
        "controller rho out of range",
        _set(("controller",), {"settings": {"rho": 1.5}}),
        "controller.settings.rho",
    ),
    (
        "controller unknown setting",
        _set(("controller",), {"settings": {"roh": 0.9}}),
        "controller.settings",
    ),
    ("negative keep", _set(("keep",), {"worst_per_invariant": -1}), "keep.worst_per_invariant"),
    ("negative seed", _set(("seed",), -1), "seed"),
    # Degenerate campaigns (ncsverify.campaign.limits).
    ("Ts in milliseconds", _set(("simulation", "Ts_s"), 5), "simulation.Ts_s"),
    ("Ts of 10 s", _set(("simulation", "Ts_s"), 10), "simulation.Ts_s"),
    ("Ts too coarse for the plant", _set(("simulation", "Ts_s"), 0.01), "simulation.Ts_s"),
    ("simulation shorter than reference", _set(("simulation", "duration_s"), 0.5), "duration_s"),
    ("reference segment too short", _set(("reference", "at_s"), 0.02), "reference"),
    ("reference changes after the end", _set(("reference", "at_s"), 1.5), "reference"),
    ("design for no delay", _set(("network", "design_tau_max_s"), 0.0), "design_tau_max_s"),
    ("delay window explodes", _set(("network", "design_tau_max_s"), 1.0), "design_tau_max_s"),
    ("too many runs", _set(("runs",), 10**12), "runs"),
    ("name is a path", _set(("name",), "../../x"), "name"),
    ("name is absolute", _set(("name",), "/tmp/x"), "name"),
    ("empty name", _set(("name",), ""), "name"),
)


def bad_campaign_mutations() -> st.SearchStrategy[tuple[str, Callable[[dict], dict], str]]:
    """``(label, mutate, key)`` triples; see :data:`BAD_CAMPAIGN_MUTATIONS`."""
    return st.sampled_from(BAD_CAMPAIGN_MUTATIONS)


# ----------------------------------------------------------------------------- TOML writing
def _toml_key(key: str) -> str:
    bare = key.replace("_", "").replace("-", "").isalnum() and key.isascii()
    return key if bare else '"' + key.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(mapping: dict[str, Any]) -> str:
    """A TOML document for a campaign mapping (one ``key = value`` line per top-level key)."""
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in mapping.items())
