"""The conformance checkers accept the shipped extensions and catch broken ones precisely."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ncsverify.errors import ConformanceError
from ncsverify.network.delays import BernoulliLoss, UniformDelay
from ncsverify.plant import dc_servo, double_integrator, drivetrain
from ncsverify.plant.pwa import pwa_from_config
from ncsverify.testing import check_controller, check_delay_process, check_plant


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
        (lambda p: Wrapped(p, n_u=2), "constraints must bound n_u = 2 inputs"),
        (lambda p: Wrapped(p, n_u=0), "n_u must be an int >= 1"),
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


# --------------------------------------------------------------------------- controllers
def _lqr():
    from ncsverify.control.baseline import SaturatedLqr

    return SaturatedLqr(K=np.array([-0.5, -0.02]))


def test_shipped_and_callable_controllers_conform():
    from ncsverify.control.mpc import OneStepMpc
    from ncsverify.sim.controller_node import design_controller
    from ncsverify.usercontrol import CallableController

    check_controller(_lqr())
    design = design_controller(dc_servo(), Ts_s=0.005, design_reference=0.5, tau_max_sc_s=0.005,
                               tau_max_ca_s=0.005)  # fmt: skip
    assert isinstance(design.controller, OneStepMpc)
    check_controller(design.controller)
    hold = CallableController(fn=lambda view, mem: (view.u_prev, mem))
    check_controller(hold)


class _BrokenController:
    """The saturated LQR with one rule broken at a time."""

    def __init__(self, flaw):
        self.flaw = flaw
        self.inner = _lqr()
        self.calls = 0

    def initial_state(self, n_runs, u0):
        return self.inner.initial_state(n_runs, u0)

    def step(self, state, inputs):
        self.calls += 1
        new, record = self.inner.step(state, inputs)
        u = np.array(record.u)
        if self.flaw == "shape":
            return new, dataclasses.replace(record, u=u[:1])
        if self.flaw == "nan":
            u[0] = np.nan
        elif self.flaw == "hidden state":
            u = u + 1e-9 * self.calls  # memory kept outside the returned state
        elif self.flaw == "batch":
            u = u + 1e-9 * u.shape[0]  # depends on the other runs of the batch
        elif self.flaw == "box":
            u = u + 5.0
        elif self.flaw == "tuple":
            return record
        return new, dataclasses.replace(record, u=u)


@pytest.mark.parametrize(
    ("flaw", "words"),
    [
        ("shape", "DecisionRecord.u of 6 runs must have shape (6,), got (1,)"),
        ("nan", "is not finite"),
        ("hidden state", "nondeterministic"),
        ("batch", "must not depend on the other runs"),
        ("box", "outside the input box"),
        ("tuple", "step must return (state, DecisionRecord)"),
    ],
)
def test_check_controller_catches_a_broken_controller(flaw, words):
    with pytest.raises(ConformanceError, match="check_controller") as info:
        check_controller(_BrokenController(flaw))
    assert words in str(info.value)


def test_check_controller_catches_a_rate_violation():
    from ncsverify.usercontrol import CallableController

    jump = CallableController(fn=lambda view, mem: (view.u_max if view.k % 2 else view.u_min,
                                                    mem))  # fmt: skip
    plant = dc_servo(du_max_per_s=10.0)
    with pytest.raises(ConformanceError, match="beyond the rate bound"):
        check_controller(jump, plant=plant)
    check_controller(jump, plant=plant, bounds=False)  # the rest of the protocol holds
