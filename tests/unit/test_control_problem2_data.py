"""Problem2Data's packed storage and the ordered products both exact-solver paths use.

docs/method.md §6.2."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncsverify._kernels import kernels
from ncsverify._linalg import rows_dot_in_order
from ncsverify.control.problem2 import PER_RUN, VECTORS, ExactSolver
from ncsverify.errors import ConfigError
from ncsverify.testing import problem2_data, problem2_instances


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 6), st.integers(1, 8), st.integers(1, 20), st.integers(0, 2**32 - 1))
def test_rows_dot_in_order_is_the_matrix_product_summed_left_to_right(r, n, q, seed):
    rng = np.random.default_rng(seed)
    x, m = rng.normal(size=(r, n)) * 1e3, rng.normal(size=(q, n))
    got = rows_dot_in_order(x, m)
    # Oracle 1: BLAS, to rounding.
    scale = np.abs(x) @ np.abs(m).T
    assert np.all(np.abs(got - x @ m.T) <= 4 * n * np.finfo(float).eps * scale)
    # Oracle 2: the documented order, written out in Python floats: the same bits.
    for i in range(r):
        for k in range(q):
            acc = float(x[i, 0] * m[k, 0])
            for j in range(1, n):
                acc = acc + float(x[i, j] * m[k, j])
            assert got[i, k] == acc


@settings(max_examples=50, deadline=None)
@given(problem2_instances(n_runs=3))
def test_named_views_read_the_packed_tables(kw):
    data = problem2_data(**kw)
    # Every named view is the given (or derived) input, broadcast per run.
    for name in ("u_min", "u_max", "du_max", "u_prev", "u_ss", "alpha3"):
        np.testing.assert_array_equal(getattr(data, name), np.broadcast_to(kw[name], (3,)))
    np.testing.assert_array_equal(data.x_min, np.broadcast_to(kw["x_min"], data.x_min.shape))
    np.testing.assert_array_equal(data.b, np.broadcast_to(kw["Bd"], data.b.shape))
    x_pred0 = np.einsum("rij,rj->ri", kw["Ad"], kw["x_hat"]) + kw["fd"]
    np.testing.assert_array_equal(data.x_pred0, x_pred0)
    np.testing.assert_array_equal(data.z0, x_pred0 - kw["x_ss"])
    p = data.P.shape[0]
    np.testing.assert_array_equal(np.hstack((data.h_plus, data.h_minus)), data.w_support)
    assert data.h_plus.shape == (3, p)
    for i, name in enumerate(PER_RUN):
        assert np.shares_memory(getattr(data, name), data.per_run)
        np.testing.assert_array_equal(getattr(data, name), data.per_run[:, i])
    for k, name in enumerate(VECTORS):
        np.testing.assert_array_equal(getattr(data, name), data.vectors[:, k])


def _small():
    return dict(
        x_hat=np.zeros((2, 2)), Ad=np.eye(2), Bd=[1.0, 0.0], fd=[0.0, 0.0], x_ss=np.zeros(2),
        u_ss=0.0, P=np.eye(2), px=np.eye(2), qx=np.eye(2), r_weight=1.0, lam_weight=1.0,
        lam_bar_weight=1.0, alpha3=0.0, u_min=-1.0, u_max=1.0, du_max=0.5, u_prev=0.0,
    )  # fmt: skip


def test_bad_inputs_name_the_field():
    with pytest.raises(
        ConfigError, match=r"u_prev must be numbers broadcasting to \(2,\), got shape \(3,\)"
    ):
        problem2_data(**{**_small(), "u_prev": [0.0, 0.0, 0.0]})
    with pytest.raises(ConfigError, match="x_max must be numbers broadcasting"):
        problem2_data(**{**_small(), "x_max": np.zeros(5)})
    data = problem2_data(**_small())
    with pytest.raises(ConfigError, match=r"Problem2Data.per_run must be .* \(2, 9\)"):
        dataclasses.replace(data, per_run=data.per_run[:, :4].copy())
    with pytest.raises(ConfigError, match=r"Problem2Data.vectors must be a C-contiguous"):
        dataclasses.replace(data, vectors=np.asfortranarray(data.vectors))
    with pytest.raises(ConfigError, match="u_min and u_max must be finite"):
        problem2_data(**{**_small(), "u_min": -np.inf})


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_solution_is_a_frozen_record(backend):
    if backend == "numba":
        pytest.importorskip("numba")
    with kernels(backend):
        sol = ExactSolver().solve(problem2_data(**_small()))
    assert sol.u.shape == sol.solve_time_s.shape == sol.status.shape == (2,)
    assert sol.status.dtype == np.int8 and np.all(sol.solve_time_s > 0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.u = np.zeros(2)
