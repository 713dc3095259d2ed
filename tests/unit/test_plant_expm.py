"""expm_batch: the on-arrival propagator's per-run exponentials against scipy."""

import numpy as np
import scipy.linalg
from hypothesis import given
from hypothesis import strategies as st

from ncsverify.plant import drivetrain
from ncsverify.plant.affine import augmented_matrix
from ncsverify.plant.propagate import expm_batch


def _pieces():
    plant = drivetrain(gear=1)
    return np.stack([augmented_matrix(p.A, p.B, p.f) for p in plant.pieces])


@given(
    st.lists(st.tuples(st.integers(0, 17), st.floats(0.0, 5e-3)), min_size=1, max_size=20),
)
def test_matches_scipy_on_drivetrain_pieces(cases):
    M = _pieces()
    stack = np.stack([M[i] * tau for i, tau in cases])
    want = scipy.linalg.expm(stack)
    got = expm_batch(stack)
    scale = np.abs(want).max(axis=(1, 2), keepdims=True)
    # The stiff locked pieces (1-norm ~1e4 /s) need ~6 squarings at Ts: both methods lose a few
    # bits there, so the agreement is 1e-11 of the largest entry, not eps.
    np.testing.assert_array_less(np.abs(got - want) / scale, 1e-11)


@given(st.integers(1, 6), st.floats(-30.0, 30.0), st.integers(0, 2**31))
def test_matches_scipy_on_random_matrices(n, log_scale, seed):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((3, n, n)) * np.exp(log_scale / 10)
    want = scipy.linalg.expm(A)
    got = expm_batch(A)
    scale = np.maximum(np.abs(want).max(axis=(1, 2), keepdims=True), 1e-300)
    np.testing.assert_array_less(np.abs(got - want) / scale, 1e-11)


def test_each_matrix_is_independent_of_the_rest_of_the_stack():
    M = _pieces() * 3e-4
    alone = np.stack([expm_batch(M[i : i + 1])[0] for i in range(len(M))])
    assert np.array_equal(alone, expm_batch(M))
