"""The compiled closed loop (ncsverify.sim._loop_numba) gives the numpy loop's bits.

Every array of the trace (the loop's record and the verifier's box (11) and prediction error)
is compared with ``assert_array_equal`` against the numpy reference (``NCSVERIFY_KERNELS=numpy``:
the engine's loop over samples with the numpy Problem 2 solver, box, support and propagation),
on random small batches of the drivetrain (one plant and per-run parameters) and of linear
plants, with random delays (losses, exact multiples of Ts, ties), reference steps (ramp
re-initialisations), piece switches and resets (a launch from rest), and ramp fallbacks (a
small Δ) and infeasible steps (a rate bound that cannot follow). Each test also checks that the
compiled path was taken (so it cannot pass by comparing the reference with itself), and the
capability predicate keeps the numpy loop where the compiled one does not apply.
"""

from __future__ import annotations

import dataclasses
from contextlib import contextmanager

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify._kernels import kernels
from ncsverify.plant import Propagator, dc_servo, double_integrator, drivetrain
from ncsverify.plant.batch import PlantBatch
from ncsverify.plant.drivetrain import Drivetrain
from ncsverify.plant.params import load_drivetrain_params
from ncsverify.sim import _loop_numba
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.engine import LoopSettings, simulate, simulate_loop
from ncsverify.testing import loop_delays

TS = 0.005
TAU = 0.017  # a = b = 4
DT = drivetrain(gear=1)
DT_DESIGNS = {
    delta: design_controller(DT, Ts_s=TS, design_reference=30.0, tau_max_sc_s=TAU,
                             tau_max_ca_s=TAU, settings={"Delta": delta})
    for delta in (15000.0, 50.0)
}  # fmt: skip
LINEAR = {
    "dc-servo": dc_servo(),
    "double-integrator": double_integrator(du_max_per_s=0.2 / TS),
}
LINEAR_DESIGNS = {
    name: design_controller(plant, Ts_s=TS, design_reference=0.0, tau_max_sc_s=TAU,
                            tau_max_ca_s=TAU)
    for name, plant in LINEAR.items()
}  # fmt: skip


@contextmanager
def counting_compiled_calls():
    """Counts the compiled loop's calls, by batch size (a test asserts the path it tests)."""
    calls: list[int] = []
    run_loop = _loop_numba.run_loop

    def spy(*args):
        calls.append(args[0].shape[0])
        return run_loop(*args)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_loop_numba, "run_loop", spy)
        yield calls


def _assert_same_traces(got, want):
    assert got.arrays.keys() == want.arrays.keys()
    for name, value in want.arrays.items():
        np.testing.assert_array_equal(got.arrays[name], value, err_msg=name, strict=True)


def _both(design, propagator, **kwargs):
    with kernels("numpy"):
        want = simulate(design, propagator, **kwargs)
    with kernels("numba"):
        got = simulate(design, propagator, **kwargs)
    return got, want


def _drivetrain_inputs(draw, r, k):
    starts = draw(st.lists(st.sampled_from([0.0, 10.0, 15.0, 25.0]), min_size=r, max_size=r))
    states = [DT.steady_state(v) for v in starts]
    # Reference steps at random samples: each re-initialises the ramp (18).
    levels = draw(st.lists(st.sampled_from([0.0, 10.0, 20.0, 30.0]), min_size=3, max_size=3))
    cut1 = draw(st.integers(1, k - 1))
    cut2 = draw(st.integers(cut1, k))
    ref = np.empty(k)
    ref[:cut1], ref[cut1:cut2], ref[cut2:] = levels
    return {
        "x0": np.stack([s.x_ss for s in states]), "u0": np.array([s.u_ss for s in states]),
        "reference": np.tile(ref, (r, 1)),
        "tau_sc_s": draw(loop_delays(n_runs=r, n_steps=k, Ts_s=TS, max_samples=5)),
        "tau_ca_s": draw(loop_delays(n_runs=r, n_steps=k, Ts_s=TS, max_samples=5)),
    }  # fmt: skip


@settings(max_examples=12, deadline=None)
@given(data=st.data(), r=st.integers(1, 4), k=st.integers(2, 60), per_run=st.booleans(),
       small_delta=st.booleans())  # fmt: skip
def test_drivetrain_loop_is_the_numpy_bits(data, r, k, per_run, small_delta):
    inputs = _drivetrain_inputs(data.draw, r, k)
    if per_run:
        scales = data.draw(st.lists(st.floats(0.8, 1.2), min_size=r, max_size=r))
        target = PlantBatch([
            Drivetrain(params=load_drivetrain_params(gear=1, overrides={"k_s": s * DT.params.k_s}))
            for s in scales
        ])  # fmt: skip
    else:
        target = DT
    design = DT_DESIGNS[50.0 if small_delta else 15000.0]
    propagator = Propagator(target, substep_s=5e-4)
    with counting_compiled_calls() as calls:
        got, want = _both(design, propagator, settings=LoopSettings(), **inputs)
    assert calls == [r]
    _assert_same_traces(got, want)


@settings(max_examples=10, deadline=None)
@given(data=st.data(), name=st.sampled_from(sorted(LINEAR)), r=st.integers(1, 4),
       k=st.integers(2, 80))  # fmt: skip
def test_linear_plant_loop_is_the_numpy_bits(data, name, r, k):
    x0 = np.array(data.draw(st.lists(
        st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)), min_size=r, max_size=r
    )))  # fmt: skip
    ref = np.repeat(data.draw(st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2)),
                    [k // 2, k - k // 2])  # fmt: skip
    inputs = {
        "x0": x0, "u0": np.zeros(r), "reference": np.tile(ref, (r, 1)),
        "tau_sc_s": data.draw(loop_delays(n_runs=r, n_steps=k, Ts_s=TS, max_samples=5)),
        "tau_ca_s": data.draw(loop_delays(n_runs=r, n_steps=k, Ts_s=TS, max_samples=5)),
    }  # fmt: skip
    propagator = Propagator(LINEAR[name], substep_s=5e-4)
    with counting_compiled_calls() as calls:
        got, want = _both(LINEAR_DESIGNS[name], propagator, settings=LoopSettings(), **inputs)
    assert calls == [r]
    _assert_same_traces(got, want)


def _launch(r, k, seed):
    rng = np.random.default_rng(seed)
    start = DT.steady_state(0.0)
    tau_sc = rng.uniform(0.0, TAU, (r, k))
    tau_ca = rng.uniform(0.0, TAU, (r, k))
    tau_sc[rng.random((r, k)) < 0.05] = np.inf
    tau_ca[rng.random((r, k)) < 0.05] = np.inf
    return {
        "x0": np.tile(start.x_ss, (r, 1)), "u0": np.full(r, start.u_ss),
        "reference": np.tile(np.r_[np.full(k // 2, 30.0), np.full(k - k // 2, 10.0)], (r, 1)),
        "tau_sc_s": tau_sc, "tau_ca_s": tau_ca,
    }  # fmt: skip


def test_launch_with_fallbacks_is_the_numpy_bits_and_exercises_them():
    # From rest to 30 km/h and back to 10: open -> closing (x1 reset), stuck -> moving, the
    # open-mode reading, and with Δ = 50 the ramp (18) binds (NO_RAMP fallbacks).
    with counting_compiled_calls() as calls:
        got, want = _both(DT_DESIGNS[50.0], Propagator(DT, substep_s=5e-4),
                          settings=LoopSettings(), **_launch(3, 400, 1))  # fmt: skip
    assert calls == [3]
    _assert_same_traces(got, want)
    assert want.frozen.any() and not want.frozen.all()
    assert len(np.unique(want.piece)) >= 4
    assert (want.fallback == 1).any() and (want.fallback == 0).any()


def test_infeasible_steps_hold_the_steady_input_bit_identically():
    # A double integrator whose rate bound cannot follow, with state bounds it must leave:
    # Problem 2 is infeasible with and without the ramp (HOLD_SS) on some steps.
    plant = double_integrator(du_max_per_s=0.01 / TS)
    plant = dataclasses.replace(plant, constraints=dataclasses.replace(
        plant.constraints, x_min=np.array([-0.2, -0.05]), x_max=np.array([0.2, 0.05])))  # fmt: skip
    design = design_controller(plant, Ts_s=TS, design_reference=0.0, tau_max_sc_s=TAU,
                               tau_max_ca_s=TAU)  # fmt: skip
    r, k = 3, 120
    rng = np.random.default_rng(3)
    inputs = {
        "x0": np.array([[0.15, 0.04], [-0.1, 0.05], [0.0, -0.04]]), "u0": np.zeros(r),
        "reference": np.tile(np.r_[np.zeros(60), np.full(60, 0.1)], (r, 1)),
        "tau_sc_s": rng.uniform(0.0, TAU, (r, k)), "tau_ca_s": rng.uniform(0.0, TAU, (r, k)),
    }  # fmt: skip
    with counting_compiled_calls() as calls:
        got, want = _both(design, Propagator(plant, substep_s=5e-4), settings=LoopSettings(),
                          **inputs)  # fmt: skip
    assert calls == [r]
    _assert_same_traces(got, want)
    assert (want.fallback == 2).any()


def test_a_run_alone_is_its_bits_in_a_batch():
    inputs = _launch(5, 200, 7)
    propagator = Propagator(DT, substep_s=5e-4)
    with kernels("numba"), counting_compiled_calls() as calls:
        batch = simulate(DT_DESIGNS[15000.0], propagator, settings=LoopSettings(), **inputs)
        alone = simulate(
            DT_DESIGNS[15000.0], propagator, settings=LoopSettings(),
            **{key: value[3:4] for key, value in inputs.items()},
        )  # fmt: skip
    assert calls == [5, 1]
    _assert_same_traces(alone, batch.select([3]))


def test_on_arrival_without_arrivals_inside_a_sample_is_compiled():
    # Delays that are whole samples: the on-arrival actuator holds one control per sample,
    # the same loop as sampled (the capability is the data's, not the fidelity's name).
    inputs = _launch(2, 60, 2)
    for name in ("tau_sc_s", "tau_ca_s"):
        inputs[name] = np.where(np.isfinite(inputs[name]), 2 * TS, np.inf)
    with counting_compiled_calls() as calls:
        got, want = _both(DT_DESIGNS[15000.0], Propagator(DT, substep_s=5e-4),
                          settings=LoopSettings(fidelity="on-arrival"), **inputs)  # fmt: skip
    assert calls == [2]
    _assert_same_traces(got, want)


@pytest.mark.parametrize("case", ["on-arrival", "cvxpy", "wrapper", "events", "remainder"])
def test_the_numpy_loop_is_kept_where_the_compiled_one_does_not_apply(case):
    design = DT_DESIGNS[15000.0]
    propagator = Propagator(DT, substep_s=5e-4)
    fidelity = "sampled"
    if case == "on-arrival":  # controls arriving inside a sample switch the input there
        fidelity = "on-arrival"
    elif case == "cvxpy":
        design = dataclasses.replace(design, controller=dataclasses.replace(
            design.controller, solver="cvxpy"))  # fmt: skip
    elif case == "wrapper":  # e.g. the latency pass's recorder

        class Wrapper:
            def __init__(self, inner):
                self.inner = inner

            def initial_state(self, n_runs, u0):
                return self.inner.initial_state(n_runs, u0)

            def step(self, state, inputs):
                return self.inner.step(state, inputs)

        design = dataclasses.replace(design, controller=Wrapper(design.controller))
    elif case == "events":
        propagator = Propagator(DT, substep_s=5e-4, locate_events=True)
    else:  # a sample that is not a whole number of sub-steps
        propagator = Propagator(DT, substep_s=3e-4)
    kwargs = _launch(2, 8 if case == "cvxpy" else 30, 4)
    with kernels("numba"), counting_compiled_calls() as calls:
        simulate_loop(design, propagator, settings=LoopSettings(fidelity=fidelity), **kwargs)
    assert calls == []


def test_numpy_einsum_order_is_the_kernels_here():
    # The engine checks it before taking the compiled path; on the machines the project runs
    # on it holds (else the compiled loop would never be tested above).
    assert _loop_numba.einsum_order_holds(5)
    assert _loop_numba.einsum_order_holds(2)
    assert not _loop_numba.einsum_order_holds(8)  # the kernel's order is for fewer terms


def test_compiled_loop_is_off_with_numpy_kernels():
    with kernels("numpy"), counting_compiled_calls() as calls:
        simulate_loop(DT_DESIGNS[15000.0], Propagator(DT, substep_s=5e-4),
                      settings=LoopSettings(), **_launch(1, 10, 0))  # fmt: skip
    assert calls == []


@pytest.mark.parametrize("kind", ["mpc", "baseline"])
def test_compiled_verification_of_a_numpy_loop_is_the_numpy_bits(kind):
    # On-arrival switches (and the baseline controller) keep the numpy loop; the verifier's
    # pass (the box (11) from the true history, the prediction error) is compiled for any
    # trace and gives the reference's bits.
    design = DT_DESIGNS[15000.0]
    if kind == "baseline":
        design = design_controller(DT, Ts_s=TS, design_reference=30.0, tau_max_sc_s=TAU,
                                   tau_max_ca_s=TAU, kind="baseline")  # fmt: skip
    verified = []
    with pytest.MonkeyPatch.context() as mp:
        verify = _loop_numba.verify
        mp.setattr(_loop_numba, "verify", lambda *a: (verified.append(1), verify(*a)))
        with counting_compiled_calls() as calls:
            got, want = _both(design, Propagator(DT, substep_s=5e-4),
                              settings=LoopSettings(fidelity="on-arrival"),
                              **_launch(3, 150, 5))  # fmt: skip
    assert calls == [] and verified == [1]
    _assert_same_traces(got, want)
