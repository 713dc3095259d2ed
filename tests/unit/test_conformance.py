"""The conformance checkers accept the shipped extensions and catch broken ones precisely."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ncsverify.errors import ConformanceError
from ncsverify.network.delays import BernoulliLoss, UniformDelay
from ncsverify.plant import dc_servo, double_integrator, drivetrain
from ncsverify.plant.pwa import pwa_from_config
from ncsverify.testing import check_delay_process, check_plant


class Wrapped:
    """A plant that forwards to ``inner`` except for what a test overrides."""

    def __init__(self, inner, **overrides):
        self._inner = inner
        self.__dict__.update(overrides)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def test_shipped_plants_conform():
    check_plant(dc_servo(), references=(0.0, 0.5))
    check_plant(double_integrator(), references=(1.0,))
    check_plant(drivetrain(gear=1), references=(10.0, 30.0), scale=50.0)


def test_a_pwa_table_conforms():
    table = {
        "C": [1.0, 0.0], "u_min": -1.0, "u_max": 1.0,
        "pieces": [
            {"A": [[0.0, 1.0], [0.0, -1.0]], "B": [0.0, 1.0], "G": [[1.0, 0.0]], "h": [0.0]},
            {"A": [[0.0, 1.0], [0.0, -2.0]], "B": [0.0, 1.0], "G": [[-1.0, 0.0]], "h": [0.0]},
        ],
    }  # fmt: skip
    check_plant(pwa_from_config(table), references=(-1.0, 2.0))


def _batch_dependent_output(inner):
    def output(x):
        x = np.asarray(x)
        # a result that depends on the other rows of the batch
        return x @ inner.C + 1e-9 * x.shape[0]

    return Wrapped(inner, output=output)


def _nondeterministic_output(inner):
    calls = {"n": 0}

    def output(x):
        calls["n"] += 1
        return np.asarray(x) @ inner.C + (calls["n"] % 2) * 1e-12

    return Wrapped(inner, output=output)


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda p: Wrapped(p, output=lambda x: np.asarray(x)[:, :1]), "must be (64,) floats"),
        (lambda p: Wrapped(p, piece_of=lambda x: np.zeros(len(x))), "must return integers"),
        (lambda p: Wrapped(p, piece_of=lambda x: np.ones(len(x), dtype=int)),
         "not an index into 1 pieces"),
        (lambda p: Wrapped(p, mode_of=lambda x: np.full(len(x), 2)), "has mode 1"),
        (_batch_dependent_output, "must not depend on the batch"),
        (_nondeterministic_output, "nondeterministic"),
        (lambda p: Wrapped(p, n_u=2), "n_u must be 1"),
        (lambda p: Wrapped(p, state_names=("x",)), "state_names must have n_x = 2"),
        (lambda p: Wrapped(p, reset=lambda x, a, b: np.asarray(x)[:, :1]),
         "reset must return finite states of shape (64, 2)"),
        (lambda p: Wrapped(p, steady_state=lambda r: dataclasses.replace(
            p.steady_state(r), u_ss=0.3)), "not an equilibrium"),
        (lambda p: Wrapped(p, steady_state=lambda r: dataclasses.replace(
            p.steady_state(r), x_ss=np.array([r + 1.0, 0.0]))), "has output"),
    ],
)  # fmt: skip
def test_check_plant_catches_a_broken_plant(make, words):
    with pytest.raises(ConformanceError, match="check_plant") as info:
        check_plant(make(dc_servo()), references=(0.5,))
    assert words in str(info.value)
    assert isinstance(info.value, AssertionError)  # pytest shows it as a failed assertion


def test_check_plant_catches_an_unreachable_steady_input():
    plant = dataclasses.replace(double_integrator(), constraints=dataclasses.replace(
        double_integrator().constraints, u_min=0.5, u_max=1.0))  # fmt: skip
    with pytest.raises(ConformanceError, match=r"u_ss = 0.0 is outside the input box"):
        check_plant(plant, references=(1.0,))


def test_shipped_delay_processes_conform():
    check_delay_process(UniformDelay(tau_max_s=0.017))
    check_delay_process(BernoulliLoss(p_loss=0.2, inner=UniformDelay(tau_max_s=0.01)))


@dataclasses.dataclass(frozen=True)
class _Broken:
    """A uniform delay process with one rule broken at a time."""

    flaw: str
    tau_min_s: float = 0.0
    tau_max_s: float = 0.01

    def sample(self, rng, n_runs, n_messages):
        if self.flaw == "shape":
            return rng.uniform(0, 0.01, size=(n_messages, n_runs))
        if self.flaw == "global":
            return np.random.uniform(0, 0.01, size=(n_runs, n_messages))  # noqa: NPY002
        if self.flaw == "bounds":
            return rng.uniform(0, 0.02, size=(n_runs, n_messages))
        if self.flaw == "nan":
            d = rng.uniform(0, 0.01, size=(n_runs, n_messages))
            d[0, 0] = np.nan
            return d
        if self.flaw == "int":
            return np.zeros((n_runs, n_messages), dtype=int)
        raise AssertionError(self.flaw)


@pytest.mark.parametrize(
    ("flaw", "words"),
    [
        ("shape", "must have shape (8, 200), got (200, 8)"),
        ("global", "other delays for the same seed"),
        ("bounds", "outside the declared [tau_min_s, tau_max_s]"),
        ("nan", "NaN"),
        ("int", "must be floats"),
    ],
)
def test_check_delay_process_catches_a_broken_process(flaw, words):
    with pytest.raises(ConformanceError, match="check_delay_process") as info:
        check_delay_process(_Broken(flaw))
    assert words in str(info.value)
