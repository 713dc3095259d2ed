"""User delay processes named by a campaign (``kind = "module:Attr"`` or an ``ncsverify.delays``
entry point): built from the channel table, checked with check_delay_process when first built,
and every refusal is one ConfigError naming the key."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from ncsverify.campaign import parse_campaign
from ncsverify.errors import ConfigError
from ncsverify.network import DelayProcess, delay_process_from_config
from ncsverify.network.delays import DELAY_PROCESSES

MODULE = textwrap.dedent('''
    from dataclasses import dataclass

    import numpy as np

    from ncsverify.errors import ConfigError
    from ncsverify.registry import Entry


    @dataclass(frozen=True, kw_only=True)
    class Jitter:
        """Delays uniform on [base_s, base_s + jitter_s]."""

        jitter_s: float
        base_s: float = 0.001

        def __post_init__(self):
            if self.jitter_s > 0.1:
                raise ConfigError(f"jitter_s must be <= 0.1, got {self.jitter_s}")

        @property
        def tau_min_s(self):
            return self.base_s

        @property
        def tau_max_s(self):
            return self.base_s + self.jitter_s

        def sample(self, rng, n_runs, n_messages):
            return self.base_s + rng.uniform(0.0, self.jitter_s, size=(n_runs, n_messages))


    def jitter(jitter_s, base_s=0.001):
        """The same process from a factory function."""
        return Jitter(jitter_s=jitter_s, base_s=base_s)


    ENTRY = Entry(name="anything", label="jitter as an Entry", factory=lambda c, w, b: Jitter(
        jitter_s=c["jitter_s"]))


    @dataclass(frozen=True, kw_only=True)
    class TooLate(Jitter):
        """Declares base_s + jitter_s but delivers up to twice that."""

        def sample(self, rng, n_runs, n_messages):
            return 2 * Jitter.sample(self, rng, n_runs, n_messages)


    @dataclass(frozen=True, kw_only=True)
    class GlobalState(Jitter):
        """Draws from numpy's global state instead of the Generator passed in."""

        def sample(self, rng, n_runs, n_messages):
            return self.base_s + np.random.uniform(0.0, self.jitter_s, (n_runs, n_messages))


    @dataclass(frozen=True, kw_only=True)
    class Raises(Jitter):
        def sample(self, rng, n_runs, n_messages):
            raise RuntimeError("the bus is down")


    def crashes(jitter_s):
        raise ZeroDivisionError("division by zero")


    NOT_A_PROCESS = 3
''')


@pytest.fixture
def user_delays(tmp_path, monkeypatch):
    (tmp_path / "user_delays_mod.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    before = set(DELAY_PROCESSES)
    yield
    for name in set(DELAY_PROCESSES) - before:  # resolved entries stay for the process
        DELAY_PROCESSES.unregister(name)


@pytest.mark.parametrize("attr", ["Jitter", "jitter", "ENTRY"])
def test_a_user_process_is_built_from_its_table_and_draws_from_the_generator(user_delays, attr):
    table = {"kind": f"user_delays_mod:{attr}", "jitter_s": 0.004}
    process = delay_process_from_config(table, where="network.sensor_to_controller")
    assert isinstance(process, DelayProcess)
    assert process.tau_max_s == pytest.approx(0.005)
    d = process.sample(np.random.default_rng(3), 4, 1000)
    # oracle: the same uniform draws made by hand from the same seed
    assert np.array_equal(d, 0.001 + np.random.default_rng(3).uniform(0.0, 0.004, (4, 1000)))
    entry = DELAY_PROCESSES[f"user_delays_mod:{attr}"]
    if attr != "ENTRY":  # its settings are the class's fields / the factory's keywords
        assert {s.key: s.required for s in entry.settings} == {"jitter_s": True, "base_s": False}


def _campaign(kind_table):
    return {
        "name": "user-delays", "seed": 1, "runs": 2,
        "plant": {"kind": "dc-servo"},
        "network": {"design_tau_max_s": 0.005, "sensor_to_controller": kind_table,
                    "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.005}},
        "reference": {"kind": "step", "start": 0.0, "end": 0.5, "at_s": 0.05, "duration_s": 0.3},
        "controller": {"kind": "baseline"},
        "simulation": {"Ts_s": 0.005},
    }  # fmt: skip


def test_a_campaign_samples_a_user_process_like_a_built_in_one(user_delays):
    spec = parse_campaign(_campaign({"kind": "user_delays_mod:Jitter",
                                     "jitter_s": {"dist": "uniform", "low": 0.001,
                                                  "high": 0.003}}))  # fmt: skip
    assert spec.network.sensor_to_controller.is_sampled()


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ({"kind": "user_delays_mod:Jitter"},
         "network.sensor_to_controller.jitter_s is required (kind 'user_delays_mod:Jitter')"),
        ({"kind": "user_delays_mod:Jitter", "jitter_s": 0.004, "jiter": 1.0},
         "unknown key network.sensor_to_controller.jiter (did you mean 'jitter_s'?)"),
        ({"kind": "user_delays_mod:Jitter", "jitter_s": 0.5},
         "network.sensor_to_controller: jitter_s must be <= 0.1, got 0.5"),
        ({"kind": "user_delays_mod:Jitter", "jitter_s": -0.5},
         "network.sensor_to_controller.jitter_s must be"),
        ({"kind": "user_delays_mod:crashes", "jitter_s": 0.004},
         "network.sensor_to_controller.kind = 'user_delays_mod:crashes': building the delay "
         "process raised ZeroDivisionError"),
        ({"kind": "user_delays_mod:TooLate", "jitter_s": 0.004},
         "network.sensor_to_controller.kind = 'user_delays_mod:TooLate': "
         "check_delay_process(TooLate): the delay"),
        ({"kind": "user_delays_mod:GlobalState", "jitter_s": 0.004},
         "other delays for the same seed"),
        ({"kind": "user_delays_mod:Raises", "jitter_s": 0.004},
         "sampling the delay process raised RuntimeError: the bus is down"),
        ({"kind": "user_delays_mod:NOT_A_PROCESS"},
         "expected a delay process class, a factory or an Entry, got int"),
        ({"kind": "user_delays_mod:Missing"}, "has no attribute 'Missing'"),
        ({"kind": "no_such_pkg_xyz:Jitter"}, "module 'no_such_pkg_xyz' not found"),
        ({"kind": "not-installed-delay"}, "network.sensor_to_controller.kind"),
    ],
)
def test_a_broken_user_process_is_one_config_error_naming_the_key(user_delays, table, words):
    with pytest.raises(ConfigError) as info:
        parse_campaign(_campaign(table))
    text = str(info.value)
    assert words in text and "\n" not in text


def test_estimate_and_falsify_refuse_a_user_process_naming_the_key(user_delays):
    from ncsverify.estimate.inputs import uniforms_per_message
    from ncsverify.falsify.space import process_support

    table = {"kind": "user_delays_mod:Jitter", "jitter_s": 0.004}
    process = delay_process_from_config(table, where="network.sensor_to_controller")
    with pytest.raises(ConfigError, match=r"network\.sensor_to_controller: estimate needs"):
        uniforms_per_message(process, "network.sensor_to_controller")
    with pytest.raises(ConfigError, match=r"network\.sensor_to_controller.kind = "
                                          r"'user_delays_mod:Jitter': falsify searches only"):
        process_support(table, "network.sensor_to_controller")
