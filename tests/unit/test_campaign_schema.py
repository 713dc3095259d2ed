"""Campaign schema: shipped files validate, bad files give key-path errors, the spec is frozen."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import pytest

from ncsverify.campaign import load_campaign, parse_campaign, schema
from ncsverify.campaign.strategies import BAD_CAMPAIGN_MUTATIONS, minimal_campaign, to_toml
from ncsverify.errors import ConfigError

CAMPAIGNS = sorted((Path(__file__).parents[2] / "campaigns").glob("*.toml"))


def test_campaign_folder_has_the_shipped_files():
    names = {p.stem for p in CAMPAIGNS}
    assert {"smoke", "paper-acceleration", "paper-tip-in-out", "nightly", "tau-sweep"} <= names


@pytest.mark.parametrize("path", CAMPAIGNS, ids=lambda p: p.stem)
def test_shipped_campaign_validates(path):
    spec = load_campaign(path)
    assert spec.name == path.stem
    assert spec.runs >= 1
    assert spec.text == path.read_text(encoding="utf-8")


def test_paper_campaigns_follow_the_paper_setup():
    for stem, ref in (("paper-acceleration", "acceleration"), ("paper-tip-in-out", "tip-in-out")):
        spec = load_campaign(Path(CAMPAIGNS[0]).parent / f"{stem}.toml")
        assert spec.runs == 1000
        assert spec.simulation.Ts_s == 0.005
        for ch in ("sensor_to_controller", "controller_to_actuator"):
            delay = spec.network.channel(ch)
            assert delay.kind == "uniform"
            # τmax = 3.4 Ts (Section 5)
            assert delay.table.get("tau_max_s") == pytest.approx(3.4 * spec.simulation.Ts_s)
            assert spec.network.design_bound(ch) == pytest.approx(3.4 * 0.005)
        assert dict(spec.reference.params)["name"] == ref


def test_tau_sweep_goes_beyond_the_design_bound():
    spec = load_campaign(Path(CAMPAIGNS[0]).parent / "tau-sweep.toml")
    design = spec.network.design_tau_max_s
    tau = spec.network.sensor_to_controller.table.get("tau_max_s")
    assert min(tau.values) <= 1 * 0.005 + 1e-12 and max(tau.values) >= 6 * 0.005 - 1e-12
    assert min(tau.values) < design < max(tau.values)
    assert not spec.invariant("I9").gate and not spec.invariant("I3").gate


@pytest.mark.parametrize(
    ("label", "mutate", "key"), BAD_CAMPAIGN_MUTATIONS, ids=[m[0] for m in BAD_CAMPAIGN_MUTATIONS]
)
def test_bad_campaign_names_the_key(label, mutate, key):
    with pytest.raises(ConfigError) as info:
        parse_campaign(mutate(minimal_campaign()))
    assert key in str(info.value), (label, str(info.value))


def test_unknown_key_gets_did_you_mean():
    m = minimal_campaign()
    m["network"]["sensor_to_controler"] = m["network"].pop("sensor_to_controller")
    with pytest.raises(
        ConfigError, match=r"network\.sensor_to_controler.*did you mean 'sensor_to_controller'"
    ):
        parse_campaign(m)


def test_error_message_names_path_and_value():
    m = minimal_campaign()
    m["network"]["sensor_to_controller"]["tau_max_s"] = -0.001
    with pytest.raises(ConfigError) as info:
        parse_campaign(m)
    assert str(info.value) == "network.sensor_to_controller.tau_max_s must be > 0, got -0.001"


def test_toml_syntax_error_names_the_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\nseed = 1\nruns = = 3\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"line 3"):
        load_campaign(path)


def test_toml_nan_is_rejected(tmp_path):
    m = minimal_campaign()
    m["network"]["controller_to_actuator"]["tau_max_s"] = math.nan
    path = tmp_path / "nan.toml"
    path.write_text(to_toml(m), encoding="utf-8")
    assert math.isnan(
        tomllib.loads(path.read_text())["network"]["controller_to_actuator"]["tau_max_s"]
    )
    with pytest.raises(
        ConfigError, match=r"network\.controller_to_actuator\.tau_max_s must be finite"
    ):
        load_campaign(path)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r"campaign file .*absent.toml.: no such file"):
        load_campaign(tmp_path / "absent.toml")


def test_spec_is_frozen_and_deeply_immutable():
    spec = parse_campaign(minimal_campaign())
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.runs = 5  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.network.sensor_to_controller.table.items = ()  # type: ignore[misc]
    assert isinstance(spec.plant.parameters, tuple)
    assert isinstance(spec.network.sensor_to_controller.table.items, tuple)


def test_parsing_does_not_touch_the_mapping():
    m = minimal_campaign()
    before = repr(m)
    parse_campaign(m)
    assert repr(m) == before


def test_hash_is_stable_and_sensitive():
    a = parse_campaign(minimal_campaign())
    b = parse_campaign(minimal_campaign(), source="elsewhere.toml", text="# comment\n")
    assert a.campaign_hash() == b.campaign_hash()
    assert len(a.campaign_hash()) == 64
    m = minimal_campaign()
    m["network"]["sensor_to_controller"]["tau_max_s"] = 0.016
    assert parse_campaign(m).campaign_hash() != a.campaign_hash()
    m = minimal_campaign()
    m["seed"] = 8
    assert parse_campaign(m).campaign_hash() != a.campaign_hash()
    # defaults filled in: spelling a default out does not change the hash
    m = minimal_campaign()
    m["statistics"] = {"confidence": 0.95}
    m["invariants"] = {"I7_latency": {"budget_s": 0.002}, "I1": {"hard": True}}
    assert parse_campaign(m).campaign_hash() == a.campaign_hash()


def test_hash_is_sha256_of_canonical_json():
    import hashlib
    import json

    spec = parse_campaign(minimal_campaign())
    text = json.dumps(spec.to_config(), sort_keys=True, separators=(",", ":"))
    assert spec.campaign_hash() == hashlib.sha256(text.encode()).hexdigest()


def test_module_docstring_example_is_a_valid_campaign():
    doc = schema.__doc__.split("Compact example::")[1]
    text = "\n".join(line[4:] for line in doc.splitlines())
    spec = parse_campaign(tomllib.loads(text))
    paths = [p for p, _ in spec.dimensions()]
    assert "network.controller_to_actuator" in paths and "reference" in paths


def test_defaults():
    spec = parse_campaign(minimal_campaign())
    assert spec.statistics.confidence == 0.95 and spec.statistics.sided == "one-sided"
    assert spec.latency.budget_s == 0.002 and not spec.latency.gate  # wall time: opt-in gate
    assert spec.statistics.stopping == "fixed"
    assert spec.invariant("I1").hard  # by construction of (20), whatever the network does
    assert not spec.invariant("I3").hard
    assert not spec.invariant("I8").gate  # docs/method.md §8: I8 is a finding, not a gate
    assert all(spec.invariant(n).gate for n in ("I1", "I2", "I3", "I4", "I5", "I6", "I7"))
    # Assumptions are reported, not gated, unless a campaign says they must hold.
    assert not spec.invariant("I9").gate and not spec.invariant("I10").gate


def test_design_tau_required_when_sampled():
    m = minimal_campaign()
    del m["network"]["design_tau_max_s"]
    assert parse_campaign(m).network.design_bound("sensor_to_controller") == 0.017
    m["network"]["sensor_to_controller"]["tau_max_s"] = {
        "dist": "uniform",
        "low": 0.01,
        "high": 0.02,
    }
    with pytest.raises(ConfigError, match=r"network\.design_tau_max_s is required"):
        parse_campaign(m)


def test_grid_requires_levels_for_continuous_dimensions():
    m = minimal_campaign()
    m["design"] = {"kind": "grid"}
    del m["runs"]
    with pytest.raises(ConfigError, match=r"design\.levels\.plant\.parameters\.k_s is required"):
        parse_campaign(m)
    m["design"]["levels"] = {"plant.parameters.k_z": 3}
    with pytest.raises(ConfigError, match=r"did you mean 'plant\.parameters\.k_s'"):
        parse_campaign(m)
    m["design"]["levels"] = {"plant.parameters.k_s": 3}
    assert parse_campaign(m).runs == 3


def test_the_i7_budget_moved_to_the_latency_measurement():
    m = minimal_campaign()
    m["invariants"] = {"I7": {"budget_s": 0.002}}
    with pytest.raises(ConfigError, match=r"invariants\.I7\.budget_s.*I7_latency"):
        parse_campaign(m)


def test_statistics_and_hard_targets():
    m = minimal_campaign()
    m["invariants"] = {"I3": {"target_p": 0.0}}
    assert parse_campaign(m).invariant("I3").target_p == 0.0  # hard: any violation fails
    m["statistics"] = {"stopping": "sequential", "batch_runs": 50, "beta": 0.1}
    assert parse_campaign(m).statistics.batch_runs == 50
    for bad, key in (
        ({"stopping": "sometimes"}, "statistics.stopping"),
        ({"indifference": 1.0}, "statistics.indifference"),
        ({"batch_runs": 0}, "statistics.batch_runs"),
        ({"beta": 1.5}, "statistics.beta"),
    ):
        m["statistics"] = bad
        with pytest.raises(ConfigError, match=key):
            parse_campaign(m)
    m["statistics"] = {"stopping": "sequential"}
    m["design"] = {"kind": "latin-hypercube"}
    with pytest.raises(ConfigError, match="monte-carlo"):
        parse_campaign(m)
