"""Degenerate campaigns refused at validation (``ncsverify.campaign.limits``), each limit pinned."""

from __future__ import annotations

import dataclasses
import json
import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from ncsverify._textfile import MAX_TOML_DEPTH, parse_toml
from ncsverify.campaign import expand, limits, load_campaign, parse_campaign
from ncsverify.campaign.schema import MAX_RUNS
from ncsverify.campaign.strategies import minimal_campaign
from ncsverify.errors import ConfigError
from ncsverify.plant import drivetrain

ROOT = Path(__file__).parents[2]
CAMPAIGNS = sorted((ROOT / "campaigns").glob("*.toml"))


def _campaign(**sections) -> dict:
    m = minimal_campaign()
    for path, value in sections.items():
        node = m
        keys = path.split("__")
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
    return m


@pytest.mark.parametrize("path", CAMPAIGNS, ids=lambda p: p.stem)
def test_shipped_campaigns_resolve_their_plant_at_5_ms(path):
    spec = load_campaign(path)
    # The drivetrain campaigns run at the paper's 5 ms; a user plant at its own Ts, checked
    # against its own fastest mode below.
    assert spec.simulation.Ts_s == 0.005 or spec.plant.kind != "drivetrain"
    mode = limits.binding_mode(spec)
    samples = 2 * math.pi / (abs(mode.lam) * spec.simulation.Ts_s)
    assert samples >= limits.MIN_SAMPLES_PER_PERIOD


def test_every_drivetrain_mode_is_resolved_or_stiff_at_5_ms_by_the_discrete_model():
    """Oracle independent of the eigen-decomposition used by limits: the exact ZOH map
    e^{A Ts} (scipy's expm). A mode that needs resolving (not stiff) turns by at most
    2π/4 per sample, so its discrete eigenvalue μ has |arg μ| <= π/2; a stiff one has |μ| <= 1/e."""
    Ts = 0.005
    plant = drivetrain(gear=1)
    for piece in plant.pieces:
        mu = np.linalg.eigvals(scipy.linalg.expm(np.asarray(piece.A) * Ts))
        for m in mu:
            assert abs(np.angle(m)) <= math.pi / 2 + 1e-9 or abs(m) <= math.exp(-1) + 1e-9, (
                piece.name,
                m,
            )


def test_the_sampling_limit_is_sharp_at_the_binding_mode():
    spec = parse_campaign(minimal_campaign())
    mode = limits.binding_mode(spec)
    # Binding in 1st gear: the lightly damped open-clutch mode (~217 rad/s, ζ ≈ 0.1).
    assert mode.damping < limits.STIFF_DAMPING_RATIO and 200 < abs(mode.lam) < 240
    limit = mode.max_Ts()
    assert limit == pytest.approx(2 * math.pi / (4 * abs(mode.lam)))
    # Just below the limit the campaign validates (with a reference on whole samples).
    parse_campaign(_campaign(simulation__Ts_s=limit * 0.999, reference__at_s=0.25))
    with pytest.raises(ConfigError, match=r"simulation\.Ts_s = .* does not resolve the plant"):
        parse_campaign(_campaign(simulation__Ts_s=limit * 1.01, reference__at_s=0.25))


def test_dc_servo_limit_is_the_closed_form_of_its_mode():
    """ẋ2 = −x2 + k u: λ = −1 (real, ζ = 1). Resolved below Ts = 2π/4 = π/2 s, stiff (decayed
    by e within a sample) from Ts = 1 s on, so it never refuses; λ = 0 is no time scale."""
    m = _campaign(plant={"kind": "dc-servo"})
    m["plant"].pop("parameters", None)
    spec = parse_campaign(m)
    mode = limits.binding_mode(spec)
    assert mode.lam == pytest.approx(-1.0) and mode.max_Ts() == pytest.approx(math.pi / 2)
    assert limits.Mode(lam=-1.0 + 0j, piece="p").is_stiff(1.0)
    assert not limits.Mode(lam=-1.0 + 0j, piece="p").is_stiff(0.99)
    assert not limits.Mode(lam=-0.3 + 16.4j, piece="p").is_stiff(10.0)  # lightly damped


@pytest.mark.parametrize("Ts", [5, 10])
def test_seconds_for_milliseconds_is_refused(Ts):
    with pytest.raises(ConfigError, match=rf"simulation\.Ts_s = {Ts} .*5 ms is 0\.005"):
        parse_campaign(_campaign(simulation__Ts_s=Ts))


def test_reference_segments_and_duration():
    with pytest.raises(ConfigError, match=r"segment \[0 s, 0\.04 s\] lasts 8 samples.*at least 10"):
        parse_campaign(_campaign(reference__at_s=0.04))
    parse_campaign(_campaign(reference__at_s=0.05))  # exactly 10 samples
    # The floor rises with the delay windows: a = b = 10 needs 21 samples per segment.
    with pytest.raises(ConfigError, match=r"at least 21 \(max\(10, a \+ b \+ 1\) with a = 10"):
        parse_campaign(
            _campaign(
                network__design_tau_max_s=0.05, reference__at_s=0.1, reference__duration_s=1.0
            )
        )
    with pytest.raises(ConfigError, match=r"simulation\.duration_s = 0\.5 s is shorter than"):
        parse_campaign(_campaign(simulation__duration_s=0.5))
    parse_campaign(_campaign(simulation__duration_s=2.0))  # longer: the reference is held
    with pytest.raises(ConfigError, match=r"changes at t = 1 s, not before the simulation ends"):
        parse_campaign(_campaign(reference__at_s=1.0))


def test_sampled_reference_is_checked_at_its_corners():
    at = {"dist": "uniform", "low": 0.01, "high": 0.5}
    with pytest.raises(ConfigError, match=r"segment \[0 s, 0\.01 s\]"):
        parse_campaign(_campaign(reference__at_s=at))


def test_simulation_of_a_few_samples_is_refused():
    m = _campaign(
        plant={"kind": "double-integrator"},
        reference={"kind": "step", "start": 0.0, "end": 1.0, "at_s": 0.0, "duration_s": 0.045},
    )
    with pytest.raises(ConfigError, match=r"9 sample\(s\); a simulation needs at least 10"):
        parse_campaign(m)


def test_delay_windows_are_capped():
    parse_campaign(_campaign(network__design_tau_max_s=0.25, reference__duration_s=2.0,
                             reference__at_s=0.6))  # a = b = 50: the limit  # fmt: skip
    with pytest.raises(ConfigError, match=r"design_tau_max_s = 0\.251 s is 51 samples.*at most 50"):
        parse_campaign(_campaign(network__design_tau_max_s=0.251))
    # Without a design bound the channel's own τmax sets the window, and the key names it.
    m = _campaign(network={
        "sensor_to_controller": {"kind": "constant", "delay_s": 0.3},
        "controller_to_actuator": {"kind": "constant", "delay_s": 0.001},
    })  # fmt: skip
    with pytest.raises(ConfigError, match=r"network\.sensor_to_controller\.tau_max_s = 0\.3 s"):
        parse_campaign(m)


def test_design_for_no_delay_only_when_the_network_does_not_delay():
    with pytest.raises(ConfigError, match=r"design_tau_max_s = 0 .*sensor_to_controller delays"):
        parse_campaign(_campaign(network__design_tau_max_s=0.0))
    # A sampled τmax: the refusal is found at a corner of its range.
    sampled = {"kind": "uniform", "tau_max_s": {"dist": "uniform", "low": 0.001, "high": 0.01}}
    with pytest.raises(ConfigError, match=r"delays messages by up to 0\.01 s"):
        parse_campaign(
            _campaign(
                network__design_tau_max_s=0.0,
                network__sensor_to_controller=sampled,
                network__controller_to_actuator=sampled,
            )
        )
    zero = {"kind": "constant", "delay_s": 0.0}
    parse_campaign(_campaign(network={
        "design_tau_max_s": 0.0, "sensor_to_controller": zero, "controller_to_actuator": zero,
    }))  # fmt: skip


def test_runs_are_capped_also_when_overridden():
    with pytest.raises(ConfigError, match=r"runs must be <= 10000000 .*got 1000000000000"):
        parse_campaign(_campaign(runs=10**12))
    spec = parse_campaign(minimal_campaign())
    with pytest.raises(ConfigError, match="runs must be <= 10000000"):
        dataclasses.replace(spec, runs=MAX_RUNS + 1)  # how `run --runs N` applies N


def test_memory_estimate_against_the_machine(monkeypatch):
    spec = parse_campaign(_campaign(runs=1000))
    runs_bytes, trace_bytes = limits.memory_estimate_bytes(spec, 200)
    assert runs_bytes == 1000 * limits.BYTES_PER_RUN
    monkeypatch.setattr(limits, "machine_memory_bytes", lambda: runs_bytes + trace_bytes - 1)
    with pytest.raises(ConfigError, match=r"runs = 1000 needs about .* more than this machine"):
        parse_campaign(_campaign(runs=1000))
    monkeypatch.setattr(limits, "machine_memory_bytes", lambda: runs_bytes + trace_bytes)
    parse_campaign(_campaign(runs=1000))
    # The same check for a runs override applied after validation (`run --runs N`).
    monkeypatch.setattr(limits, "machine_memory_bytes", lambda: runs_bytes + trace_bytes - 1)
    small = parse_campaign(_campaign(runs=4))
    limits.check_size(small)
    with pytest.raises(ConfigError, match=r"runs = 1000 needs about"):
        limits.check_size(dataclasses.replace(small, runs=1000))
    # A run too long to hold at all: 10**6 s at 5 ms is 2e8 samples (~120 GiB of trace).
    monkeypatch.setattr(limits, "machine_memory_bytes", lambda: 2**36)
    with pytest.raises(ConfigError, match=r"a run of 200000000 samples .* shorten the simulation"):
        parse_campaign(_campaign(reference__duration_s=1e6))


def test_bytes_per_run_bounds_what_a_run_holds():
    """RunSpec + the task copy sent to workers + the run spec JSON stored in the results row,
    measured with tracemalloc on the shipped campaigns, stay below BYTES_PER_RUN / 2 (the other
    half is the row's ~40 numeric cells and pandas' overhead, with room to spare). A first small
    expansion warms the caches that every campaign pays once."""
    for path in CAMPAIGNS:
        spec = load_campaign(path)
        if spec.design.kind != "grid":
            expand(dataclasses.replace(spec, runs=8))
            spec = dataclasses.replace(spec, runs=512)
        else:
            expand(spec)
        tracemalloc.start()
        runs = expand(spec)
        tasks = [r.to_dict() for r in runs]
        rows = [json.dumps(t) for t in tasks]
        held, _ = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert rows and held / spec.runs < limits.BYTES_PER_RUN / 2, (path.stem, held / spec.runs)


def test_toml_nesting_is_bounded():
    deep = "[" + ".".join(["t"] * (MAX_TOML_DEPTH + 1)) + "]\nk = 1\n"
    with pytest.raises(ConfigError, match=f"nested deeper than {MAX_TOML_DEPTH} levels"):
        parse_toml(deep, label="f.toml")
    parse_toml("[" + ".".join(["t"] * (MAX_TOML_DEPTH - 1)) + "]\nk = 1\n", label="f.toml")
    with pytest.raises(ConfigError, match=r"f\.toml: nested deeper"):
        parse_toml("x = " + "[" * 5000 + "]" * 5000, label="f.toml")


@pytest.mark.parametrize("name", ["smoke", "paper-acceleration", "a.b_c-1", "X" * 64])
def test_safe_names_are_accepted(name):
    parse_campaign(_campaign(name=name))


@pytest.mark.parametrize(
    "name", ["../../x", "/abs", "a/b", "a\\b", "", ".", "..", "-x", "a b", "a\x00b", "é", "X" * 65]
)
def test_unsafe_names_are_refused(name):
    with pytest.raises(ConfigError, match=r"name must be 1-64 characters from A-Z a-z 0-9 \. _ -"):
        parse_campaign(_campaign(name=name))
