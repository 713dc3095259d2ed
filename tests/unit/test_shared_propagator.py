"""``shared_propagator``: one Propagator per set of plant objects and sub-step, reused, with the
same propagation as a fresh one."""

from __future__ import annotations

import numpy as np

from ncsverify.plant import drivetrain
from ncsverify.plant.propagate import Propagator, shared_propagator


def test_the_same_plants_and_substep_give_the_same_propagator():
    a, b = drivetrain(gear=1), drivetrain(gear=2)
    one = shared_propagator([a, a], substep_s=5e-4)
    assert shared_propagator([a, a, a], substep_s=5e-4) is one  # one plant for every run
    assert shared_propagator([a], substep_s=1e-4) is not one  # another sub-step
    batch = shared_propagator([a, b], substep_s=5e-4)
    assert batch is not one and shared_propagator([a, b], substep_s=5e-4) is batch
    assert shared_propagator([b, a], substep_s=5e-4) is not batch  # runs in another order


def test_a_reused_propagator_propagates_as_a_fresh_one():
    a, b = drivetrain(gear=1), drivetrain(gear=2)
    rng = np.random.default_rng(3)
    x = np.stack([a.steady_state(20.0).x_ss, b.steady_state(25.0).x_ss])
    u = rng.uniform(20.0, 80.0, 2)
    shared = shared_propagator([a, b], substep_s=5e-4)
    for _ in range(2):  # the second time through the maps it has kept
        got, got_piece = shared.advance(x, u, np.array([0.005, 0.0037]), shared.plant.piece_of(x))
        fresh = Propagator(shared.plant, substep_s=5e-4)
        want, want_piece = fresh.advance(x, u, np.array([0.005, 0.0037]), fresh.plant.piece_of(x))
        assert got.tobytes() == want.tobytes()
        np.testing.assert_array_equal(got_piece, want_piece)
