"""The campaign's unit cube: every supported delay process mapped from uniforms has the law of
its own ``sample`` (KS against the exact CDF, loss rates and bursts against the chains), and a
campaign's runs carry their delay sequences explicitly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from ncsverify.campaign import parse_campaign
from ncsverify.errors import ConfigError
from ncsverify.estimate.inputs import (
    InputModel,
    chain_from_uniforms,
    delays_from_uniforms,
    uniforms_per_message,
)
from ncsverify.network import delay_process_from_config
from ncsverify.network.delays import two_state_chain

UNIFORM = {"kind": "uniform", "tau_max_s": 0.017}
CONTINUOUS = [
    UNIFORM,
    {"kind": "uniform", "tau_max_s": 0.02, "low_s": 0.004},
    {"kind": "truncated_exponential", "scale_s": 0.004, "tau_max_s": 0.017, "offset_s": 0.001},
    {"kind": "truncated_gamma", "shape": 2.0, "scale_s": 0.003, "tau_max_s": 0.017},
]


def _draw(config: dict, n: int = 400, k: int = 50, seed: int = 0) -> np.ndarray:
    process = delay_process_from_config(config)
    slots = uniforms_per_message(process)
    u = np.random.default_rng(seed).random((n, k, max(slots, 1)))
    return delays_from_uniforms(process, u)


@pytest.mark.parametrize("config", CONTINUOUS, ids=lambda c: c["kind"])
def test_continuous_delays_follow_the_process_cdf(config: dict) -> None:
    process = delay_process_from_config(config)
    d = _draw(config).ravel()
    assert np.all((d >= process.tau_min_s) & (d <= process.tau_max_s))
    assert stats.kstest(d[:5000], process.cdf).pvalue > 1e-3


def test_losses_and_bursts_have_the_rates_of_the_process() -> None:
    bern = {"kind": "bernoulli_loss", "p_loss": 0.2, "inner": UNIFORM}
    d = _draw(bern, n=200, k=200)
    assert np.mean(np.isinf(d)) == pytest.approx(0.2, abs=0.01)
    ge = {"kind": "gilbert_elliott_loss", "p_gb": 0.05, "p_bg": 0.3, "inner": UNIFORM}
    process = delay_process_from_config(ge)
    d = _draw(ge, n=200, k=400)
    ref = process.sample(np.random.default_rng(1), 200, 400)
    assert np.mean(np.isinf(d)) == pytest.approx(process.stationary_loss_rate, abs=0.01)

    # Bursts: P(lost | previous lost) of the mapped sequences equals the sampled ones'.
    def sticky(x: np.ndarray) -> float:
        lost = np.isinf(x)
        return float(np.mean(lost[:, 1:][lost[:, :-1]]))

    assert sticky(d) == pytest.approx(sticky(ref), abs=0.03)


def test_chain_from_uniforms_has_the_law_of_two_state_chain() -> None:
    u = np.random.default_rng(2).random((3000, 30))
    mine = chain_from_uniforms(u, p_gb=0.1, p_bg=0.4, initial="stationary")
    ref = two_state_chain(np.random.default_rng(3), 3000, 30, p_gb=0.1, p_bg=0.4)
    assert mine.mean() == pytest.approx(0.2, abs=0.01)
    assert mine.mean() == pytest.approx(ref.mean(), abs=0.01)
    both = np.mean(mine[:, 1:] & mine[:, :-1])
    assert both == pytest.approx(np.mean(ref[:, 1:] & ref[:, :-1]), abs=0.01)
    assert not chain_from_uniforms(u, p_gb=0.0, p_bg=0.5, initial="good").any()


def test_markov_modulated_delays_mix_both_states() -> None:
    mm = {
        "kind": "markov_modulated", "p_gb": 0.1, "p_bg": 0.4,
        "good": {"kind": "uniform", "tau_max_s": 0.002},
        "bad": {"kind": "uniform", "tau_max_s": 0.017, "low_s": 0.01},
    }  # fmt: skip
    d = _draw(mm, n=300, k=100)
    assert np.mean(d >= 0.01) == pytest.approx(0.2, abs=0.015)
    assert np.all((d <= 0.002) | (d >= 0.01))


def _campaign(network: dict, **extra: object) -> dict:
    base = {
        "name": "estimate-inputs", "seed": 3, "runs": 10,
        "plant": {"kind": "dc-servo", "parameters": {}},
        "network": {"design_tau_max_s": 0.009, **network},
        "reference": {"kind": "step", "name": "s", "start": 0.0, "end": 1.0, "at_s": 0.05,
                      "duration_s": 0.25},
        "controller": {"kind": "mpc", "solver": "exact"},
        "simulation": {"fidelity": "sampled", "Ts_s": 0.005},
    }  # fmt: skip
    base.update(extra)
    return base


def test_a_campaign_cube_builds_runs_with_explicit_delays() -> None:
    loss = {
        "kind": "bernoulli_loss",
        "p_loss": 0.1,
        "inner": {"kind": "uniform", "tau_max_s": 0.009},
    }
    spec = parse_campaign(
        _campaign({"sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.009},
                   "controller_to_actuator": loss},
                  simulation={"fidelity": {"dist": "choice", "values": ["sampled", "on-arrival"]},
                              "Ts_s": 0.005}),
        source="test",
    )  # fmt: skip
    model = InputModel.from_campaign(spec, segments=4)
    assert model.n_messages == 50 and model.slots == (1, 2) and model.n_design == 1
    assert model.dim == 1 + 50 * 3
    groups = model.groups()
    assert groups.shape == (model.dim,) and groups.max() + 1 == len(model.describe_groups())
    u = np.random.default_rng(0).random((3, model.dim))
    u[0, 1:51] = 1.0  # every sensor delay at its τmax
    u[1, 101:151] = 0.0  # every actuator message lost (the loss uniform below p_loss)
    runs = model.runs(u, 7)
    assert [r.index for r in runs] == [7, 8, 9]
    sc = runs[0].network["sensor_to_controller"]
    assert sc["kind"] == "trace" and sc["random_start"] is False
    assert sc["delays_s"] == [0.009] * 50
    assert runs[1].network["controller_to_actuator"]["delays_s"] == ["lost"] * 50
    assert {r.sampled["simulation.fidelity"] for r in runs} <= {"sampled", "on-arrival"}
    # The explicit table is a delay process the runner reads back: the same delays.
    again = delay_process_from_config(runs[2].network["controller_to_actuator"])
    stored = runs[2].network["controller_to_actuator"]["delays_s"]
    back = again.sample(np.random.default_rng(9), 1, 50)[0]
    assert [math.inf if x == "lost" else x for x in stored] == list(back)


def test_a_recorded_trace_is_refused_naming_the_channel() -> None:
    trace = {"kind": "trace", "delays_s": [0.001, 0.002]}
    spec = parse_campaign(
        _campaign({"sensor_to_controller": trace,
                   "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.009}}),
        source="test",
    )  # fmt: skip
    with pytest.raises(ConfigError, match=r"network\.sensor_to_controller.*TraceReplay"):
        InputModel.from_campaign(spec)


def test_every_shipped_campaign_has_a_cube_whose_runs_are_valid_runs() -> None:
    from pathlib import Path

    from ncsverify.campaign import load_campaign
    from ncsverify.runner import n_steps

    root = Path(__file__).resolve().parents[2] / "campaigns"
    for path in sorted(root.glob("*.toml")):
        spec = load_campaign(path)
        model = InputModel.from_campaign(spec)
        u = np.random.default_rng(0).random((4, model.dim))
        u[0] = 1.0 - 1e-12  # every delay at its largest, every loss uniform above its rate
        for run in model.runs(u, 0):
            for name in ("sensor_to_controller", "controller_to_actuator"):
                table = run.network[name]
                # The trace process checks every delivered delay against the declared support.
                delay_process_from_config(table)
                assert len(table["delays_s"]) == n_steps(run), (path.name, name)
