"""Compiled drivetrain sub-stepping (numba) against the numpy Propagator (docs/method.md §3).

The kernel repeats the reference's operations in its order (the dot product summed left to
right, as ``ncsverify._linalg.matvec_in_order``), so the states and pieces must be the same
bits, over piece switches and resets (launch from rest: open -> closing with the x1 reset (29);
stopping wheels), for one shared plant and for a PlantBatch of per-run parameters, and for whole
intervals plus odd remainders (the on-arrival actuator; the remainders go through expm_batch on
both paths).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify._kernels import kernels
from ncsverify.plant import Propagator, dc_servo, drivetrain
from ncsverify.plant.batch import PlantBatch
from ncsverify.plant.drivetrain import Drivetrain
from ncsverify.plant.params import load_drivetrain_params

pytest.importorskip("numba")

DT = drivetrain(gear=1)
STARTS = [DT.steady_state(v).x_ss for v in (0.0, 10.0, 20.0, 30.0)]


def _states(rng, r):
    x = np.array([STARTS[i] for i in rng.integers(0, len(STARTS), r)])
    x = x * (1 + 0.05 * rng.normal(size=x.shape))
    x[:, 0] += 0.05 * rng.normal(size=r)  # across the clutch thresholds
    x[rng.random(r) < 0.3, 4] = 0.0  # wheels at rest
    return x


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1), r=st.integers(1, 12), batch=st.booleans(),
    odd=st.booleans(), steps=st.integers(1, 30),
)  # fmt: skip
def test_numba_substeps_are_the_numpy_bits(seed, r, batch, odd, steps):
    rng = np.random.default_rng(seed)
    if batch:
        plant = PlantBatch([
            Drivetrain(params=load_drivetrain_params(gear=1, overrides={"k_s": k}))
            for k in rng.uniform(0.8, 1.2, r) * DT.params.k_s
        ])  # fmt: skip
    else:
        plant = DT
    prop = Propagator(plant, substep_s=5e-4)
    xa = xb = _states(rng, r)
    pa = pb = None
    for _ in range(steps):
        u = rng.uniform(-60.0, 160.0, r)
        dt = rng.uniform(0.0, 6e-3, r) if odd else 5e-3
        with kernels("numpy"):
            xa, pa = prop.advance(xa, u, dt, pa)
        with kernels("numba"):
            xb, pb = prop.advance(xb, u, dt, pb)
        np.testing.assert_array_equal(xb, xa)
        np.testing.assert_array_equal(pb, pa)


def test_compiled_path_applies_to_drivetrains_only():
    assert Propagator(dc_servo())._fast is None  # the numpy path for other plants
    assert Propagator(DT, locate_events=True)._fast is None
    assert Propagator(DT)._fast is not None


def test_launch_from_rest_switches_pieces_and_stays_bit_identical():
    # From idle at rest with full engine torque: open -> closing (x1 reset) -> closed/locked,
    # stuck -> breakaway -> moving; the fast path must follow every switch exactly.
    r = 8
    x = np.tile(DT.steady_state(0.0).x_ss, (r, 1))
    u = np.linspace(60.0, 160.0, r)
    prop = Propagator(DT, substep_s=5e-4)
    xa, xb, pa, pb, seen = x, x, None, None, set()
    for _ in range(400):
        with kernels("numpy"):
            xa, pa = prop.advance(xa, u, 5e-3, pa)
        with kernels("numba"):
            xb, pb = prop.advance(xb, u, 5e-3, pb)
        seen.update(pa.tolist())
        np.testing.assert_array_equal(xb, xa)
        np.testing.assert_array_equal(pb, pa)
    assert len(seen) >= 4, seen
