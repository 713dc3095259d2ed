"""I1–I9 margin formulas on small synthetic traces, each against an independent recomputation.

The recomputations below are written per run and per step with plain loops (I8: an LP solved by
HiGHS through scipy.optimize.linprog), straight from the definitions of METHOD.md §8 and the
module docstring of ncsverify.invariants, so they share no code with the vectorised invariants.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import linprog

from ncsverify.control.problem2 import Status
from ncsverify.invariants import DEFAULTS, InvariantContext, check_invariants
from ncsverify.sim.trace import BatchTrace

TS = 0.005
R, K, N = 3, 12, 3


def _trace(rng: np.random.Generator, *, wu: float = 2.0) -> tuple[BatchTrace, InvariantContext]:
    """A random but well-formed trace: every quantity away from its limits by a random amount."""
    u = rng.uniform(10.0, 90.0, (R, K))
    ud = rng.uniform(-1.5, 1.5, (R, K, 2))
    wx_lo = -rng.uniform(0.5, 2.0, (R, K, N))
    wx_hi = rng.uniform(0.5, 2.0, (R, K, N))
    lam = rng.uniform(0.0, 5.0, (R, K))
    arrays = {
        "u": u,
        "u0": rng.uniform(10.0, 90.0, R),
        "ud_lo": ud.min(axis=2),
        "ud_hi": ud.max(axis=2),
        "X": rng.uniform(-3.0, 3.0, (R, K + 1, N)),
        "xd": rng.uniform(-2.5, 2.5, (R, K, N)),
        "wx_lo": wx_lo,
        "wx_hi": wx_hi,
        "wxc_lo": wx_lo * rng.uniform(0.5, 1.5, (R, K, N)),
        "wxc_hi": wx_hi * rng.uniform(0.5, 1.5, (R, K, N)),
        "pred_error": rng.uniform(-4.0, 4.0, (R, K, N)),
        "Bd_hat": rng.uniform(-1.0, 1.0, (R, K, N)),
        "frozen": np.zeros((R, K), dtype=bool),
        "lam": lam,
        "ramp": lam + rng.uniform(-1.0, 4.0, (R, K)),
        "status": np.full((R, K), Status.OPTIMAL, dtype=np.int8),
        "reference": np.repeat(np.where(np.arange(K) < K // 2, 10.0, 20.0)[None], R, axis=0),
        "tau_sc_s": rng.uniform(0.0, 0.02, (R, K)),
        "tau_ca_s": rng.uniform(0.0, 0.02, (R, K)),
    }
    tr = BatchTrace(Ts_s=TS, fidelity="sampled", arrays=arrays, wu=wu)
    ctx = InvariantContext(
        u_min=0.0, u_max=100.0, du_max=60.0,
        x_min=np.array([-2.5, -np.inf, -np.inf]), x_max=np.array([2.9, np.inf, 2.0]),
        tau_max_sc_s=0.017, tau_max_ca_s=0.015,
        output=arrays["reference"][:, [0, *range(K)]] + rng.uniform(-2.0, 2.0, (R, K + 1)),
    )  # fmt: skip
    return tr, ctx


def _worst(step: np.ndarray) -> np.ndarray:
    """Worst margin per run of a (R, K) table with None = not applicable (+inf if never)."""
    return np.array([min([m for m in row if m is not None], default=np.inf) for row in step])


@pytest.fixture(params=[0, 1, 2])
def case(request):
    return _trace(np.random.default_rng(request.param))


def test_i1_box_and_rate_including_the_first_step(case):
    tr, ctx = case
    expect = [[None] * K for _ in range(R)]
    for r in range(R):
        for k in range(K):
            prev = tr.u0[r] if k == 0 else tr.u[r, k - 1]
            u = tr.u[r, k]
            expect[r][k] = min(u - ctx.u_min, ctx.u_max - u, ctx.du_max - abs(u - prev))
    res = check_invariants(tr, ctx, enabled=("I1",))["I1"]
    np.testing.assert_allclose(res.step_margin, np.array(expect, dtype=float), rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.margin, _worst(expect), atol=1e-12)


def test_i1_first_step_rate_is_measured_from_u0():
    tr, ctx = _trace(np.random.default_rng(5))
    tr.arrays["u"][:] = 50.0
    tr.arrays["u0"][:] = 50.0 + ctx.du_max + 7.0  # the first control jumps by uΔ + 7
    res = check_invariants(tr, ctx, enabled=("I1",))["I1"]
    np.testing.assert_allclose(res.margin, -7.0)
    np.testing.assert_array_equal(res.t_worst_s, 0.0)
    assert not res.passed.any()


def test_i2_only_finite_bounds_at_t1_to_tK(case):
    tr, ctx = case
    expect = np.empty((R, K))
    for r in range(R):
        for k in range(K):
            x = tr.X[r, k + 1]  # the state reached over interval k
            cands = [x[i] - ctx.x_min[i] for i in range(N) if np.isfinite(ctx.x_min[i])]
            cands += [ctx.x_max[i] - x[i] for i in range(N) if np.isfinite(ctx.x_max[i])]
            expect[r, k] = min(cands)
    res = check_invariants(tr, ctx, enabled=("I2",))["I2"]
    np.testing.assert_allclose(res.step_margin, expect, atol=1e-12)
    assert np.array_equal(res.passed, expect.min(axis=1) >= -DEFAULTS["I2"]["tolerance"])


def test_i3_every_applied_value_against_w(case):
    tr, ctx = case
    expect = np.array([
        [tr.wu - max(abs(tr.ud_lo[r, k]), abs(tr.ud_hi[r, k])) for k in range(K)]
        for r in range(R)
    ])  # fmt: skip
    res = check_invariants(tr, ctx, enabled=("I3",))["I3"]
    np.testing.assert_allclose(res.step_margin, expect, atol=1e-12)
    np.testing.assert_array_equal(res.passed, expect.min(axis=1) >= -1e-9)


def _box_scale(lo, hi, frozen, extra=0.0):
    """Per run and coordinate: the largest width over the run's modelled steps (frozen x1 steps
    do not count; the boxes here always open, so no floor applies)."""
    skip = frozen[..., None] & (np.arange(lo.shape[2]) == 0)
    return np.where(skip, 0.0, hi - lo + extra).max(axis=1)


def test_i4_box_margin_in_largest_widths_and_frozen_x1_ignored(case):
    tr, ctx = case
    tr.arrays["frozen"][:, ::3] = True  # open-mode steps: x1 is not modelled (METHOD.md §6.5)
    tr.arrays["xd"][:, ::3, 0] = 1e6  # ... so even an absurd x1 there must not count
    scale = _box_scale(tr.wx_lo, tr.wx_hi, tr.frozen)
    expect = np.empty((R, K))
    for r in range(R):
        for k in range(K):
            per = [
                min(tr.xd[r, k, i] - tr.wx_lo[r, k, i], tr.wx_hi[r, k, i] - tr.xd[r, k, i])
                / scale[r, i]
                for i in range(N)
                if not (tr.frozen[r, k] and i == 0)
            ]
            expect[r, k] = min(per)
    res = check_invariants(tr, ctx, enabled=("I4",))["I4"]
    np.testing.assert_allclose(res.step_margin, expect, atol=1e-12)
    # Membership and sign agree: the margin is >= 0 exactly where x^d lies in the box.
    inside = np.all(
        ((tr.xd >= tr.wx_lo) & (tr.xd <= tr.wx_hi)) | (tr.frozen[..., None] & (np.arange(N) == 0)),
        axis=2,
    )
    np.testing.assert_array_equal(res.step_margin >= 0, inside)


def test_i4_i8_degenerate_box_rounding_passes_real_excess_fails():
    """W = {0} (a = b = 0): rounding of the state's size passes, a 1e-9 relative excess fails."""
    tr, ctx = _trace(np.random.default_rng(7), wu=0.0)
    for name in ("wx_lo", "wx_hi", "wxc_lo", "wxc_hi"):
        tr.arrays[name][:] = 0.0
    tr.arrays["X"][:] = 300.0  # e.g. an engine speed, rad/s
    eps = np.finfo(float).eps
    tr.arrays["xd"][:] = 0.0
    tr.arrays["pred_error"][:] = 0.0
    tr.arrays["xd"][:, 4, 1] = 16 * eps * 300.0
    tr.arrays["pred_error"][:, 4, 1] = -16 * eps * 300.0
    res = check_invariants(tr, ctx, enabled=("I4", "I8"))
    assert res["I4"].passed.all() and res["I8"].passed.all()
    tr.arrays["xd"][:, 4, 1] = 1e-9 * 300.0
    tr.arrays["pred_error"][:, 4, 1] = -1e-9 * 300.0
    res = check_invariants(tr, ctx, enabled=("I4", "I8"))
    assert not res["I4"].passed.any() and not res["I8"].passed.any()
    np.testing.assert_allclose(res["I8"].t_worst_s, 4 * TS)


def test_i5_min_of_lambda_and_ramp_gap(case):
    tr, ctx = case
    tr.arrays["lam"][0, 3] = -0.25  # a negative λ* violates λ* ≥ 0 by 0.25
    expect = np.minimum(tr.lam, tr.ramp - tr.lam)
    res = check_invariants(tr, ctx, enabled=("I5",))["I5"]
    np.testing.assert_allclose(res.step_margin, expect, atol=1e-12)
    assert res.margin[0] <= -0.25
    np.testing.assert_array_equal(res.passed, expect.min(axis=1) >= -DEFAULTS["I5"]["tolerance"])


def test_i5_baseline_has_no_ramp_but_nan_lambda_under_a_ramp_fails(case):
    tr, ctx = case
    tr.arrays["lam"][0] = np.nan
    tr.arrays["ramp"][0] = np.nan  # run 0: the baseline (no λ*, no ramp): not applicable
    tr.arrays["lam"][1, 5] = np.nan  # run 1: the MPC lost its λ*: a violation of unknown size
    res = check_invariants(tr, ctx, enabled=("I5",))["I5"]
    assert np.isinf(res.margin[0]) and res.margin[0] > 0 and res.passed[0]
    assert res.margin[1] == -np.inf and not res.passed[1]
    np.testing.assert_allclose(res.t_worst_s[1], 5 * TS)


def _i6_expected(tr, ctx, window_s, lam_tol, track_tol):
    window = max(1, round(window_s / TS))
    out = [[None] * K for _ in range(R)]
    for r in range(R):
        ref = tr.reference[r]
        for k in range(K):
            end = k  # the last sample of k's segment
            while end < K - 1 and ref[end + 1] == ref[end]:
                end += 1
            start = k  # its first sample
            while start > 0 and ref[start - 1] == ref[start]:
                start -= 1
            # Only segments at least a window long have a settled part to check.
            if end - k < window and end - start + 1 >= window:
                track = (track_tol - abs(ctx.output[r, k + 1] - ref[k])) / track_tol
                lam = (lam_tol - tr.lam[r, k]) / lam_tol
                out[r][k] = min(track, lam)
    return out


@pytest.mark.parametrize("window_s", [TS, 3 * TS, 100.0])
def test_i6_windows_at_every_segment_end(case, window_s):
    tr, ctx = case
    opts = {"window_s": window_s, "lambda_tolerance": 2.0, "tracking_tolerance": 1.5}
    expect = _i6_expected(tr, ctx, window_s, 2.0, 1.5)
    res = check_invariants(tr, ctx, options={"I6": opts}, enabled=("I6",))["I6"]
    got = res.step_margin
    for r in range(R):
        for k in range(K):
            if expect[r][k] is None:
                assert np.isnan(got[r, k]), (r, k)
            else:
                assert got[r, k] == pytest.approx(expect[r][k], abs=1e-12), (r, k)
    np.testing.assert_allclose(res.margin, _worst(expect), atol=1e-12)


def test_i6_bad_value_before_a_change_counts_after_it_does_not():
    tr, ctx = _trace(np.random.default_rng(11))
    change = K // 2  # the reference changes at sample `change`
    tr.arrays["lam"][:] = 0.0
    ctx.output[:, 1:] = tr.reference  # perfect tracking everywhere...
    opts = {"I6": {"window_s": 2 * TS, "lambda_tolerance": 1.0, "tracking_tolerance": 1.0}}
    tr.arrays["lam"][0, change - 1] = 3.0  # ... but λ* is high at the first segment's end
    tr.arrays["lam"][1, change] = 3.0  # ... or right after the change (a transient)
    res = check_invariants(tr, ctx, options=opts, enabled=("I6",))["I6"]
    assert res.margin[0] == pytest.approx(-2.0) and not res.passed[0]
    np.testing.assert_allclose(res.t_worst_s[0], (change - 1) * TS)
    assert res.passed[1] and res.passed[2]


def test_i7_is_the_solver_status_only(case):
    tr, ctx = case
    tr.arrays["status"][2, 4] = Status.INFEASIBLE
    tr.arrays["status"][1, 0] = Status.INACCURATE  # "inaccurate" is never success
    expect = np.where(tr.status == Status.OPTIMAL, 1.0, -1.0)
    res = check_invariants(tr, ctx, enabled=("I7",))["I7"]
    np.testing.assert_array_equal(res.step_margin, expect)
    np.testing.assert_array_equal(res.passed, (tr.status == Status.OPTIMAL).all(axis=1))
    assert not res.passed[1] and not res.passed[2]


def _i8_lp(e, lo, hi, bd, w, scale, skip):
    """max t s.t. t·scale_l ≤ (e − Bd s − lo)_l and t·scale_l ≤ (hi − e + Bd s)_l, |s| ≤ w."""
    rows, rhs = [], []
    for i in range(len(e)):
        if skip[i]:
            continue
        rows.append([bd[i], scale[i]])  # t scale + Bd s <= e − lo
        rhs.append(e[i] - lo[i])
        rows.append([-bd[i], scale[i]])  # t scale − Bd s <= hi − e
        rhs.append(hi[i] - e[i])
    sol = linprog(
        [0.0, -1.0], A_ub=np.array(rows), b_ub=np.array(rhs),
        bounds=[(-w, w), (None, None)], method="highs",
    )  # fmt: skip
    assert sol.status == 0
    return -sol.fun


@pytest.mark.parametrize("block_elements", [None, 1, 500])
@pytest.mark.parametrize("wu", [0.0, 0.7, 3.0])
def test_i8_exact_maximin_over_s_against_highs(case, wu, block_elements, monkeypatch):
    # The margin is evaluated in blocks of steps (memory): one step per block, a few, all.
    if block_elements is not None:
        monkeypatch.setattr("ncsverify.invariants._I8_BLOCK_ELEMENTS", block_elements)
    tr, ctx = case
    tr.wu = wu
    tr.arrays["frozen"][:, 1::4] = True
    lo, hi, bd = tr.wxc_lo, tr.wxc_hi, tr.Bd_hat
    scale = _box_scale(lo, hi, tr.frozen, 2 * wu * np.abs(bd))
    res = check_invariants(tr, ctx, enabled=("I8",))["I8"]
    for r in range(R):
        for k in range(K):
            skip = [tr.frozen[r, k] and i == 0 for i in range(N)]
            want = _i8_lp(tr.pred_error[r, k], lo[r, k], hi[r, k], bd[r, k], wu, scale[r], skip)
            assert res.step_margin[r, k] == pytest.approx(want, abs=1e-9), (r, k)


def test_i8_membership_in_w_matches_sign():
    """e built inside W = Bd·Wu ⊕ box reads ≥ 0; pushed just outside every s, it reads < 0."""
    rng = np.random.default_rng(3)
    tr, ctx = _trace(rng)
    s = rng.uniform(-tr.wu, tr.wu, (R, K))
    z = rng.uniform(tr.wxc_lo, tr.wxc_hi)
    tr.arrays["pred_error"] = z + tr.Bd_hat * s[..., None]
    res = check_invariants(tr, ctx, enabled=("I8",))["I8"]
    assert (res.step_margin >= -1e-12).all()
    # Outside: beyond the support of W in coordinate 2 (h = w|Bd_2| + hi_2).
    support = tr.wu * np.abs(tr.Bd_hat[:, :, 2]) + tr.wxc_hi[:, :, 2]
    tr.arrays["pred_error"][:, :, 2] = support + 1e-3
    res = check_invariants(tr, ctx, enabled=("I8",))["I8"]
    assert (res.step_margin < 0).all()


def test_i9_delivered_messages_only(case):
    tr, ctx = case
    tr.arrays["tau_sc_s"][0, :] = np.inf  # every sensor message of run 0 lost
    tr.arrays["tau_ca_s"][0, 2] = np.inf  # ... and one control: step 2 has nothing delivered
    tr.arrays["tau_sc_s"][1, 3] = 0.5  # a delivered but far too late message
    expect = [[None] * K for _ in range(R)]
    for r in range(R):
        for k in range(K):
            cands = []
            if np.isfinite(tr.tau_sc_s[r, k]):
                cands.append(ctx.tau_max_sc_s - tr.tau_sc_s[r, k])
            if np.isfinite(tr.tau_ca_s[r, k]):
                cands.append(ctx.tau_max_ca_s - tr.tau_ca_s[r, k])
            expect[r][k] = min(cands) if cands else None
    res = check_invariants(tr, ctx, enabled=("I9",))["I9"]
    assert np.isnan(res.step_margin[0, 2])
    np.testing.assert_allclose(res.margin, _worst(expect), atol=1e-15)
    assert res.margin[1] == pytest.approx(0.017 - 0.5) and not res.passed[1]


def test_i9_all_lost_never_applies():
    tr, ctx = _trace(np.random.default_rng(2))
    tr.arrays["tau_sc_s"][:] = np.inf
    tr.arrays["tau_ca_s"][:] = np.inf
    res = check_invariants(tr, ctx, enabled=("I9",))["I9"]
    assert np.all(res.margin == np.inf) and res.passed.all() and np.isnan(res.t_worst_s).all()


@pytest.mark.parametrize(
    ("name", "array", "index"),
    [
        ("I1", "u", (1, 6)),
        ("I2", "X", (1, 7, 0)),
        ("I3", "ud_hi", (1, 6)),
        ("I4", "xd", (1, 6, 2)),
        ("I6", "lam", (1, K - 1)),
        ("I8", "pred_error", (1, 6, 1)),
    ],
)
def test_nan_in_the_data_is_a_violation_not_a_pass(name, array, index):
    """A quantity that could not be computed must fail its invariant (module docstring)."""
    tr, ctx = _trace(np.random.default_rng(4))
    # A window of 2 samples: both reference segments are longer, so their ends are checked.
    opts = {"I6": {"window_s": 2 * TS, "lambda_tolerance": 1e9, "tracking_tolerance": 1e9}}
    before = check_invariants(tr, ctx, options=opts, enabled=(name,))[name]
    tr.arrays[array][index] = np.nan
    after = check_invariants(tr, ctx, options=opts, enabled=(name,))[name]
    assert after.margin[1] == -np.inf and not after.passed[1]
    np.testing.assert_array_equal(after.margin[[0, 2]], before.margin[[0, 2]])


def test_nan_set_half_width_fails_i3():
    tr, ctx = _trace(np.random.default_rng(6))
    tr.wu = float("nan")
    res = check_invariants(tr, ctx, enabled=("I3",))["I3"]
    assert not res.passed.any()


def test_worst_margin_and_time_per_run(case):
    tr, ctx = case
    ctx = dataclasses.replace(ctx, du_max=1e3)  # rate margins ≥ 1e3 − 104: never the worst
    tr.arrays["u"][1, 9] = -4.0  # below u_min = 0 by 4; every other box margin is ≥ 10
    res = check_invariants(tr, ctx, enabled=("I1",))["I1"]
    step = res.step_margin
    np.testing.assert_array_equal(res.margin, step.min(axis=1))
    np.testing.assert_allclose(res.t_worst_s, step.argmin(axis=1) * TS)
    assert res.t_worst_s[1] == pytest.approx(9 * TS)
