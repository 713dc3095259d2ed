"""Expansion into RunSpecs: determinism, expand_one, seed streams independent of chunking."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from ncsverify.campaign import (
    RunSpec,
    absolute_overrides,
    expand,
    expand_one,
    load_campaign,
    parse_campaign,
    run_seed_sequence,
)
from ncsverify.campaign.strategies import minimal_campaign
from ncsverify.errors import ConfigError

ROOT = Path(__file__).parents[2]


@pytest.fixture(scope="module")
def smoke():
    return load_campaign(ROOT / "campaigns" / "smoke.toml")


def test_same_seed_identical_runspecs(smoke):
    assert expand(smoke) == expand(load_campaign(ROOT / "campaigns" / "smoke.toml"))


def test_expand_one_equals_expand(smoke):
    runs = expand(smoke)
    assert [r.index for r in runs] == list(range(smoke.runs))
    for i in range(smoke.runs):
        assert expand_one(smoke, i) == runs[i]
    with pytest.raises(ConfigError, match="index must be < runs"):
        expand_one(smoke, smoke.runs)


def test_seed_stream_is_spawned_from_the_campaign_seed():
    seed, n = 1234, 9
    children = np.random.SeedSequence(seed).spawn(2)[1].spawn(n)
    for i in range(n):
        ss = run_seed_sequence(seed, i)
        assert ss.spawn_key == children[i].spawn_key
        a = np.random.default_rng(ss).random(5)
        b = np.random.default_rng(children[i]).random(5)
        np.testing.assert_array_equal(a, b)


def test_streams_independent_of_chunking_and_order():
    m = minimal_campaign()
    m["runs"] = 12
    spec = parse_campaign(m)
    runs = expand(spec)
    whole = [r.rng().random(4) for r in runs]
    # chunks of 5 processed in reverse order, each run rebuilt alone from its stored seed fields
    for start in reversed(range(0, 12, 5)):
        for i in range(start, min(start + 5, 12)):
            run = expand_one(spec, i)
            rng = np.random.default_rng(
                np.random.SeedSequence(run.seed_entropy, spawn_key=run.seed_spawn_key)
            )
            np.testing.assert_array_equal(rng.random(4), whole[i])
    # a different number of runs does not change run i's stream
    m["runs"] = 30
    longer = expand(parse_campaign(m))
    for i in range(12):
        np.testing.assert_array_equal(longer[i].rng().random(4), whole[i])
    # runs' streams differ from each other
    assert len({tuple(w) for w in whole}) == 12


def test_runspec_contents(smoke):
    run = expand(smoke)[0]
    assert run.simulation["Ts_s"] == 0.005
    assert run.simulation["duration_s"] == smoke.reference.to_config()["duration_s"]
    assert run.simulation["fidelity"] in ("sampled", "on-arrival")
    assert run.simulation["fidelity"] == run.sampled["simulation.fidelity"]
    assert run.network["sensor_to_controller"] == {"kind": "uniform", "tau_max_s": 0.017}
    assert run.network["design_tau_max_s"] == {
        "sensor_to_controller": 0.017,
        "controller_to_actuator": 0.017,
    }
    assert set(run.plant["relative"]) == {"k_s"}
    assert run.plant["relative"]["k_s"] == run.sampled["plant.parameters.k_s"]
    assert run.reference["kind"] == "step"
    assert run.campaign_hash == smoke.campaign_hash()


def test_runspec_json_roundtrip(smoke):
    for run in expand(smoke):
        back = RunSpec.from_dict(json.loads(json.dumps(run.to_dict())))
        assert back == run


def test_named_reference_duration_and_choice():
    m = minimal_campaign()
    m["runs"] = 16
    m["reference"] = {
        "kind": "choice",
        "options": [
            {"kind": "named", "name": "acceleration"},
            {"kind": "named", "name": "tip-in-out"},
        ],
    }
    runs = expand(parse_campaign(m))
    from ncsverify.sim.references import NAMED_PROFILES

    for r in runs:
        assert r.reference == {"kind": "named", "name": r.sampled["reference"]}
        assert r.simulation["duration_s"] == NAMED_PROFILES[r.sampled["reference"]].duration_s
    assert {r.sampled["reference"] for r in runs} == {"acceleration", "tip-in-out"}


def test_channel_choice_realises_the_chosen_table():
    m = minimal_campaign()
    m["runs"] = 8
    m["design"] = {"kind": "latin-hypercube"}
    m["network"]["controller_to_actuator"] = {
        "kind": "choice",
        "options": [
            {"kind": "uniform", "tau_max_s": {"dist": "uniform", "low": 0.005, "high": 0.017}},
            {"kind": "constant", "delay_s": 0.01},
        ],
    }
    runs = expand(parse_campaign(m))
    for r in runs:
        table = r.network["controller_to_actuator"]
        assert table["kind"] == r.sampled["network.controller_to_actuator"]
        if table["kind"] == "uniform":
            assert (
                table["tau_max_s"]
                == r.sampled["network.controller_to_actuator.options[0].tau_max_s"]
            )
        else:
            assert table == {"kind": "constant", "delay_s": 0.01}
    assert {r.network["controller_to_actuator"]["kind"] for r in runs} == {"uniform", "constant"}


def test_absolute_overrides():
    plant = {"overrides": {"c_s": 5.5}, "relative": {"k_s": 0.1}}
    assert absolute_overrides(plant, {"k_s": 7200.0}) == pytest.approx({"c_s": 5.5, "k_s": 7920.0})


@pytest.mark.skipif(
    importlib.util.find_spec("ncsverify.network") is None, reason="network module not present"
)
def test_realised_delay_tables_build_with_the_network_module():
    from ncsverify.network import delay_process_from_config

    spec = load_campaign(ROOT / "campaigns" / "nightly.toml")
    for i in (0, 1, 2, 3, 17, 400):
        run = expand_one(spec, i)
        for ch in ("sensor_to_controller", "controller_to_actuator"):
            process = delay_process_from_config(run.network[ch], base_dir=run.network["base_dir"])
            assert process.tau_max_s <= run.network["design_tau_max_s"][ch] + 1e-12


@pytest.mark.skipif(
    importlib.util.find_spec("ncsverify.plant") is None, reason="plant module not present"
)
def test_relative_overrides_build_with_the_plant_module():
    from ncsverify.plant import load_drivetrain_params

    spec = load_campaign(ROOT / "campaigns" / "nightly.toml")
    run = expand_one(spec, 5)
    nominal = load_drivetrain_params(gear=run.plant["gear"])
    params = load_drivetrain_params(
        gear=run.plant["gear"], overrides=absolute_overrides(run.plant, nominal)
    )
    assert params.k_s == pytest.approx(nominal.k_s * (1 + run.sampled["plant.parameters.k_s"]))
