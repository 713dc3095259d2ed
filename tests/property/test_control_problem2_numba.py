"""The compiled exact Problem 2 solver (numba) against the numpy reference (docs/method.md §6.2).

Both run the same algorithm on the same lines (the caller forms ``P z``, ``P B`` with the
reference's own matmuls, and the kernel sums in numpy's order), so the answers are required to be
the *same bits* (and the same work measure): a campaign's table then does not depend on the
kernel switch (``NCSVERIFY_KERNELS``). The
looser checks come first so that a failure shows its size: statuses exactly, costs and relaxations
to 1e-12 relative to the problem's rounding scale ``Σ_t max_l (|S_tl| |u| + |C_tl|)`` (with ``P``
scaled to 1e4 the terms are ~1e4 while the optimum may be ~1), and the compiled ``u`` priced by
the reference's evaluator. A bit difference alone (a numpy release that sums in another order)
is a reason to re-check the kernel's order of operations, not a wrong answer.
Agreement with HiGHS and cvxpy is proven by tests/property/test_control_problem2.py, whose
``get_solver("exact")`` is the compiled path whenever numba is installed.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from ncsverify._kernels import kernels
from ncsverify.control.problem2 import (
    ExactSolver,
    Problem2Data,
    evaluate,
    pwl_terms,
)
from ncsverify.testing import problem2_data, problem2_instances

pytest.importorskip("numba")

SOLVER = ExactSolver()


def _solve(data, choice):
    with kernels(choice):
        return SOLVER.solve(data)
_HC = [HealthCheck.too_slow, HealthCheck.data_too_large]
RUNS = 16  # instances per example: 16 x 250 examples = 4,000 instances per test run


def _close(a, b, scale):
    return np.all((np.abs(a - b) <= 1e-12 * scale) | (a == b))


def _assert_agree(data: Problem2Data):
    ref, fast = _solve(data, "numpy"), _solve(data, "numba")
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.fallback, ref.fallback)
    assert np.all(np.isfinite(fast.u))
    S, C = pwl_terms(data)
    u_mag = np.maximum(np.maximum(np.abs(data.u_min), np.abs(data.u_max)), np.abs(ref.u))
    cost_scale = np.maximum(
        1.0, np.abs(S).max(axis=2).sum(axis=1) * u_mag + np.abs(C).max(axis=2).sum(axis=1)
    )
    assert _close(fast.cost, ref.cost, cost_scale), np.max(np.abs(fast.cost - ref.cost))
    # The compiled u achieves the reference optimum when the reference evaluator prices it.
    c_eval, _, _ = evaluate(data, fast.u)
    assert _close(c_eval, ref.cost, cost_scale)
    same_u = np.abs(fast.u - ref.u) <= 1e-12 * np.maximum(1.0, np.abs(ref.u))
    assert _close(fast.lam[same_u], ref.lam[same_u], cost_scale[same_u])
    assert _close(fast.lam_w[same_u], ref.lam_w[same_u], cost_scale[same_u])
    assert np.all(fast.lam >= 0) and np.all(fast.lam_w >= 0)
    for name in ("u", "cost", "lam", "lam_w", "work"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)


@settings(max_examples=250, deadline=None, suppress_health_check=_HC)
@given(problem2_instances(n_runs=RUNS))
def test_numba_solver_matches_numpy_reference(kw):
    kw = dict(kw)
    vertices = kw.pop("w_vertices")
    _assert_agree(problem2_data(**kw, w_vertices=vertices))


@settings(max_examples=60, deadline=None, suppress_health_check=_HC)
@given(problem2_instances(n_runs=RUNS))
def test_numba_solver_matches_reference_without_disturbance(kw):
    # W = {0}: h_W = 0, the (23) term coincides with (22) up to its weight.
    kw = dict(kw)
    kw.pop("w_vertices")
    _assert_agree(problem2_data(**kw))


@settings(max_examples=40, deadline=None, suppress_health_check=_HC)
@given(problem2_instances(n_runs=8))
def test_numba_solution_of_a_run_does_not_depend_on_its_batch(kw):
    kw = dict(kw)
    vertices = kw.pop("w_vertices")
    data = problem2_data(**kw, w_vertices=vertices)
    whole = _solve(data, "numba")
    for i in range(data.n_runs):
        one = {k: (v[i : i + 1] if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == 8
                   and k not in ("P", "px", "qx") else v) for k, v in kw.items()}  # fmt: skip
        alone = _solve(problem2_data(**one, w_vertices=vertices[i : i + 1]), "numba")
        for name in ("u", "cost", "lam", "lam_w", "status", "fallback", "work"):
            assert getattr(alone, name)[0] == getattr(whole, name)[i] or (
                np.isnan(getattr(alone, name)[0]) and np.isnan(getattr(whole, name)[i])
            )


def test_kernel_choice_is_one_switch(monkeypatch):
    from ncsverify import _kernels
    from ncsverify.errors import EnvironmentProblem

    with pytest.raises(EnvironmentProblem, match="NCSVERIFY_KERNELS"):
        with kernels("fortran"):
            pass
    monkeypatch.setattr(_kernels, "_CHOICE", None)
    monkeypatch.setenv("NCSVERIFY_KERNELS", "cuda")
    with pytest.raises(EnvironmentProblem, match="'cuda'"):
        _kernels.use_numba()
    monkeypatch.setenv("NCSVERIFY_KERNELS", "numpy")
    assert not _kernels.use_numba()
    monkeypatch.setattr(_kernels, "_CHOICE", None)
    monkeypatch.delenv("NCSVERIFY_KERNELS")
    assert _kernels.active() == "numba"  # unset: the compiled path when numba is installed
    with kernels("numpy"):
        assert _kernels.active() == "numpy" and os.environ["NCSVERIFY_KERNELS"] == "numpy"
    assert _kernels.active() == "numba" and "NCSVERIFY_KERNELS" not in os.environ
