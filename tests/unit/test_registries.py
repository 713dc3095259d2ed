"""One registry per extension point (docs/develop.md rule 11).

* The package names no kind or invariant anywhere but in its registry's entries: an AST scan of
  every module of ``ncsverify/`` for tuple/list/set literals (and dict keys) holding two or more
  registered names of one extension point, and for ``==``/``!=``/``in`` comparisons against a
  registered name, outside the module that declares that point's entries. The scan is shown to
  catch planted violations in a synthetic source.
* A new entry appears everywhere at once: a dummy plant, controller, delay process and design,
  registered temporarily, are accepted by the campaign schema, offered by the CLI's choices and
  named by the report's labels.
* The controller's settings schema is one: ``design_controller`` and the campaign schema accept
  and reject the same keys (``lqr_output_tolerance`` included).
"""

from __future__ import annotations

import ast
import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ncsverify.campaign import expand, parse_campaign
from ncsverify.campaign.design import sample_design
from ncsverify.campaign.designs import DESIGNS, DesignEntry
from ncsverify.campaign.distributions import DIST_KINDS
from ncsverify.control.problem2 import SOLVERS
from ncsverify.disturbance_pwa import FEEDBACK_SETS
from ncsverify.errors import ConfigError
from ncsverify.invariants import INVARIANTS
from ncsverify.network.delays import DELAY_PROCESSES, UniformDelay
from ncsverify.plant import dc_servo
from ncsverify.plant.registry import PLANTS, PlantEntry
from ncsverify.registry import Entry, Registry, Setting
from ncsverify.sim.controller_node import (
    CLF_DESIGNS,
    CONTROLLERS,
    ControllerEntry,
    design_controller,
)
from ncsverify.sim.engine import FIDELITIES
from ncsverify.sim.references import REFERENCES

PACKAGE = Path(__file__).resolve().parents[2] / "ncsverify"


@dataclass(frozen=True)
class Point:
    """An extension point for the scan: its names and the module declaring its entries."""

    name: str
    names: frozenset[str]
    home: str  # path relative to ncsverify/
    checked: bool = True  # False: only its home's own tables are exempt (see points())


def points() -> tuple[Point, ...]:
    return (
        Point("plant", frozenset(PLANTS), "plant/registry.py"),
        Point("controller", frozenset(CONTROLLERS), "sim/controller_node.py"),
        Point("solver", frozenset(SOLVERS), "control/problem2.py"),
        Point("delay process", frozenset(DELAY_PROCESSES), "network/delays.py"),
        Point("reference", frozenset(REFERENCES), "sim/references.py"),
        Point("fidelity", frozenset(FIDELITIES), "sim/engine.py"),
        Point("design", frozenset(DESIGNS), "campaign/designs.py"),
        Point("invariant", frozenset(INVARIANTS), "invariants.py"),
        Point("feedback set", frozenset(FEEDBACK_SETS), "disturbance_pwa.py"),
        Point("CLF design", frozenset(CLF_DESIGNS), "sim/controller_node.py"),
        # The distribution tags ({dist = ...}) are syntax, not an extension point, but their
        # names overlap the delay kinds ("constant", "uniform"): their own table is no delay
        # list. They are not scanned for.
        Point("distribution", frozenset(DIST_KINDS), "campaign/distributions.py", checked=False),
    )


def _strings(nodes: list[ast.expr | None]) -> set[str]:
    return {n.value for n in nodes if isinstance(n, ast.Constant) and isinstance(n.value, str)}


def scan(source: str, module: str, pts: tuple[Point, ...]) -> list[str]:
    """Violations in ``source`` (the module at ``module`` relative to ncsverify/): lists of two
    or more names of one point, or comparisons against a name, outside the point's home."""
    own = [p for p in pts if p.home == module]
    checked = [p for p in pts if p.checked]
    found = []
    for node in ast.walk(ast.parse(source)):
        literal: set[str] | None = None
        if isinstance(node, ast.Tuple | ast.List | ast.Set):
            literal = _strings(list(node.elts))
        elif isinstance(node, ast.Dict):
            literal = _strings(list(node.keys))
        if literal:
            for p in checked:
                hit = literal & p.names
                if p.home != module and len(hit) >= 2 and not any(hit <= q.names for q in own):
                    found.append(f"{module}:{node.lineno}: {p.name} names {sorted(hit)} listed")
        if isinstance(node, ast.Compare) and any(
            isinstance(op, ast.Eq | ast.NotEq | ast.In | ast.NotIn) for op in node.ops
        ):
            sides = _strings([node.left, *node.comparators])
            for p in checked:
                hit = sides & p.names
                if p.home != module and hit and not any(hit <= q.names for q in own):
                    found.append(f"{module}:{node.lineno}: compared with {p.name} {sorted(hit)}")
    return found


def test_no_kind_or_invariant_is_listed_outside_its_registry():
    pts = points()
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = path.relative_to(PACKAGE).as_posix()
        found += scan(path.read_text(encoding="utf-8"), module, pts)
    assert not found, "\n".join(found)


def test_the_scan_catches_planted_lists_and_comparisons():
    pts = points()
    planted = (
        'KINDS = ("mpc", "baseline")\n'
        'def build(kind, design, name):\n'
        '    if kind == "drivetrain":\n'
        "        return 1\n"
        '    if design in {"sobol", "grid"}:\n'
        "        return 2\n"
        '    gates = ["I1", "I8"]\n'
        '    return {"uniform": 1, "trace": 2}, name != "I10"\n'
    )
    found = scan(planted, "runner.py", pts)
    assert len(found) == 6, found
    for what in ("controller", "plant", "design", "invariant names ['I1', 'I8']", "delay process",
                 "compared with invariant ['I10']"):  # fmt: skip
        assert any(what in line for line in found), (what, found)
    # The same text is the registry's own business in the home module of each point...
    assert scan('KINDS = ("mpc", "baseline")\n', "sim/controller_node.py", pts) == []
    # ... and one name that is not compared (a default, a dict lookup) is no list.
    clean = 'def f(kind="mpc", opts=None):\n    return opts["I10"], f"{kind}"\n'
    assert scan(clean, "runner.py", pts) == []


# ------------------------------------------------------------------ a new entry is everywhere
def _campaign(**over) -> dict:
    base = {
        "name": "dummy",
        "seed": 3,
        "runs": 4,
        "network": {
            "design_tau_max_s": 0.01,
            "sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.01},
            "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.01},
        },
        "reference": {"kind": "named", "name": "acceleration"},
    }
    out = copy.deepcopy(base)
    out.update(over)
    return out


def _cli_choices(command: str, flag: str) -> tuple[str, ...]:
    from ncsverify.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    action = next(a for a in sub.choices[command]._actions if flag in a.option_strings)
    return tuple(action.choices)


def _dummy_controller() -> ControllerEntry:
    from ncsverify.control.baseline import SaturatedLqr

    return ControllerEntry(
        name="dummy-ctrl",
        label="dummy controller",
        factory=lambda clf, cfg, solver: SaturatedLqr(K=clf.K * cfg["gain"]),
        settings=(
            *CONTROLLERS["baseline"].settings,
            Setting(key="gain", check=lambda w, v: float(v), default=1.0),
        ),
    )


def test_a_new_controller_is_accepted_by_schema_cli_and_report():
    from ncsverify.report.sections import kind_label

    with CONTROLLERS.temporarily(_dummy_controller()):
        spec = parse_campaign(
            _campaign(controller={"kind": "dummy-ctrl", "settings": {"gain": 0.5}})
        )
        assert spec.controller.kinds == ("dummy-ctrl",)
        assert expand(spec)[0].controller["settings"] == {"gain": 0.5}
        with pytest.raises(ConfigError, match=r"controller.settings.rho"):
            parse_campaign(_campaign(controller={"kind": "dummy-ctrl", "settings": {"rho": 0.5}}))
        assert "dummy-ctrl" in _cli_choices("simulate", "--controller")
        assert kind_label(CONTROLLERS, "dummy-ctrl") == "dummy controller (dummy-ctrl)"
    assert "dummy-ctrl" not in CONTROLLERS
    with pytest.raises(ConfigError, match=r"controller.kind"):
        parse_campaign(_campaign(controller={"kind": "dummy-ctrl"}))


def test_a_new_plant_is_accepted_by_schema_and_report():
    from ncsverify.report.sections import kind_label
    from ncsverify.runner import build_plant

    entry = PlantEntry(name="dummy-plant", label="dummy servo", unit="rad",
                       factory=lambda gear, overrides: dc_servo(gain=10.0))  # fmt: skip
    with PLANTS.temporarily(entry):
        spec = parse_campaign(_campaign(plant={"kind": "dummy-plant"}))
        assert spec.plant.kind == "dummy-plant" and spec.plant.gear is None
        plant = build_plant(expand(spec)[0].plant)
        assert plant.pieces[0].B[1, 0] == 10.0
        with pytest.raises(ConfigError, match=r"plant.gear"):
            parse_campaign(_campaign(plant={"kind": "dummy-plant", "gear": 2}))
        assert kind_label(PLANTS, "dummy-plant") == "dummy servo (dummy-plant)"
    with pytest.raises(ConfigError, match=r"plant.kind"):
        parse_campaign(_campaign(plant={"kind": "dummy-plant"}))


def test_a_new_delay_process_is_accepted_by_the_schema():
    def factory(config, where, base):
        return UniformDelay(tau_max_s=2 * float(config["half_s"]))

    entry = Entry(name="dummy-delay", label="doubled uniform", unit="s", factory=factory,
                  settings=(Setting(key="half_s", check=lambda w, v: float(v), required=True),))
    network = {
        "design_tau_max_s": 0.01,
        "sensor_to_controller": {"kind": "dummy-delay", "half_s": 0.004},
        "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.01},
    }  # fmt: skip
    with DELAY_PROCESSES.temporarily(entry):
        spec = parse_campaign(_campaign(network=network))
        assert spec.network.sensor_to_controller.declared_tau_max_s == 0.008
    with pytest.raises(ConfigError, match=r"sensor_to_controller.kind"):
        parse_campaign(_campaign(network=network))


def test_a_new_design_is_accepted_by_the_schema_and_samples():
    from ncsverify.report.sections import kind_label

    def factory(rng, n, dims, design):
        return np.full((n, len(dims)), 0.25)

    entry = DesignEntry(name="dummy-design", label="quartile", factory=factory)
    mapping = _campaign(
        design={"kind": "dummy-design"},
        plant={"parameters": {"k_s": {"dist": "uniform-relative", "low": -0.1, "high": 0.1}}},
    )
    with DESIGNS.temporarily(entry):
        table = sample_design(parse_campaign(mapping))
        np.testing.assert_array_equal(table.unit, 0.25)
        assert kind_label(DESIGNS, "dummy-design") == "quartile (dummy-design)"
    with pytest.raises(ConfigError, match=r"design.kind"):
        parse_campaign(mapping)


def test_cli_choices_are_the_registries():
    assert _cli_choices("simulate", "--controller") == CONTROLLERS.names
    assert _cli_choices("simulate", "--fidelity") == FIDELITIES.names


def test_registry_rejects_duplicates_and_unknown_names_name_the_point():
    reg: Registry[Entry] = Registry("widget", (Entry(name="a", label="A", factory=int),))
    with pytest.raises(ValueError, match=r"widget 'a' is registered twice"):
        reg.register(Entry(name="a", label="again", factory=int))
    with pytest.raises(ConfigError, match=r"thing.kind must be one of \['a'\].*did you mean 'a'"):
        reg.get("thing.kind", "aa")
    assert list(reg) == ["a"] and "a" in reg and reg.label("zzz") == "zzz"


# ------------------------------------------------------------------ one controller settings schema
def _servo_design(kind: str, settings: dict):
    return design_controller(dc_servo(), Ts_s=0.005, design_reference=1.0, tau_max_sc_s=0.0,
                             tau_max_ca_s=0.005, kind=kind, settings=settings)  # fmt: skip


@pytest.mark.parametrize("kind", ["mpc", "baseline"])
def test_design_controller_and_schema_accept_the_same_settings(kind):
    for setting in CONTROLLERS[kind].settings:
        value = setting.default if setting.default is not None else None
        if value is None:
            continue
        # Every key of the kind's schema: accepted by the campaign and by design_controller.
        parse_campaign(_campaign(controller={"kind": kind, "settings": {setting.key: value}}))
        _servo_design(kind, {setting.key: value})
    # The disagreement that was: lqr_output_tolerance in a campaign.
    spec = parse_campaign(
        _campaign(controller={"kind": kind, "settings": {"lqr_output_tolerance": 2.0}})
    )
    assert dict(spec.controller.settings) == {"lqr_output_tolerance": 2.0}
    # A key no schema has is refused by both, naming the key.
    with pytest.raises(ConfigError, match=r"controller.settings"):
        parse_campaign(_campaign(controller={"kind": kind, "settings": {"lqr_tol": 2.0}}))
    with pytest.raises(ConfigError, match=r"controller.settings"):
        _servo_design(kind, {"lqr_tol": 2.0})


def test_baseline_refuses_mpc_only_settings_in_both_places():
    with pytest.raises(ConfigError, match=r"controller.settings.*rho"):
        parse_campaign(_campaign(controller={"kind": "baseline", "settings": {"rho": 0.9}}))
    with pytest.raises(ConfigError, match=r"controller.settings.*rho"):
        _servo_design("baseline", {"rho": 0.9})
