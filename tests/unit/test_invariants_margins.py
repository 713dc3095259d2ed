"""Every invariant's margins on small synthetic traces, each against an independent recomputation.

The recomputations below are written per run and per step with plain loops (I8: an LP solved by
HiGHS through scipy.optimize.linprog), straight from the definitions of docs/method.md §8 and the
module docstring of ncsverify.invariants, so they share no code with the vectorised invariants.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import linprog

from ncsverify.control.problem2 import Status
from ncsverify.invariants import DEFAULTS, InvariantContext, check_invariants
from ncsverify.sim.trace import BatchTrace

TS = 0.005
R, K, N = 3, 12, 3


def _newest_received(tau: np.ndarray) -> np.ndarray:
    """Per run and sample: the newest message j with j Ts + τ_j ≤ t_k (−1 before any), by loops."""
    out = np.full(tau.shape, -1)
    for r in range(tau.shape[0]):
        for k in range(tau.shape[1]):
            got = [j for j in range(k + 1) if j * TS + tau[r, j] <= k * TS + 1e-12]
            out[r, k] = max(got, default=-1)
    return out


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
    arrays["meas_index"] = _newest_received(arrays["tau_sc_s"])
    arrays["ctrl_index"] = _newest_received(arrays["tau_ca_s"])
    # Arrays no invariant reads: NaN or -1, so that a use would show.
    for name in ("u_applied", "u_ss", "lam_w", "cost"):
        arrays[name] = np.full((R, K), np.nan)
    for name in ("fallback", "ramp_k", "solver_work", "meas_of_ctrl", "piece_hat", "piece"):
        arrays[name] = np.full((R, K), -1)
    for name in ("x_hat", "x_ss"):
        arrays[name] = np.full((R, K, N), np.nan)
    tr = BatchTrace.from_arrays(Ts_s=TS, fidelity="sampled", wu=wu, arrays=arrays)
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
    tr.u[:] = 50.0
    tr.u0[:] = 50.0 + ctx.du_max + 7.0  # the first control jumps by uΔ + 7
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
    tr.frozen[:, ::3] = True  # open-mode steps: x1 is not modelled (docs/method.md §6.5)
    tr.xd[:, ::3, 0] = 1e6  # ... so even an absurd x1 there must not count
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
    tr.X[:] = 300.0  # e.g. an engine speed, rad/s
    eps = np.finfo(float).eps
    tr.xd[:] = 0.0
    tr.pred_error[:] = 0.0
    tr.xd[:, 4, 1] = 16 * eps * 300.0
    tr.pred_error[:, 4, 1] = -16 * eps * 300.0
    res = check_invariants(tr, ctx, enabled=("I4", "I8"))
    assert res["I4"].passed.all() and res["I8"].passed.all()
    tr.xd[:, 4, 1] = 1e-9 * 300.0
    tr.pred_error[:, 4, 1] = -1e-9 * 300.0
    res = check_invariants(tr, ctx, enabled=("I4", "I8"))
    assert not res["I4"].passed.any() and not res["I8"].passed.any()
    np.testing.assert_allclose(res["I8"].t_worst_s, 4 * TS)


def test_i5_min_of_lambda_and_ramp_gap(case):
    tr, ctx = case
    tr.lam[0, 3] = -0.25  # a negative λ* violates λ* ≥ 0 by 0.25
    expect = np.minimum(tr.lam, tr.ramp - tr.lam)
    res = check_invariants(tr, ctx, enabled=("I5",))["I5"]
    np.testing.assert_allclose(res.step_margin, expect, atol=1e-12)
    assert res.margin[0] <= -0.25
    np.testing.assert_array_equal(res.passed, expect.min(axis=1) >= -DEFAULTS["I5"]["tolerance"])


def test_i5_baseline_has_no_ramp_but_nan_lambda_under_a_ramp_fails(case):
    tr, ctx = case
    tr.lam[0] = np.nan
    tr.ramp[0] = np.nan  # run 0: the baseline (no λ*, no ramp): not applicable
    tr.lam[1, 5] = np.nan  # run 1: the MPC lost its λ*: a violation of unknown size
    res = check_invariants(tr, ctx, enabled=("I5",))["I5"]
    assert np.isinf(res.margin[0]) and res.margin[0] > 0 and res.passed[0]
    assert res.margin[1] == -np.inf and not res.passed[1]
    np.testing.assert_allclose(res.t_worst_s[1], 5 * TS)


def _settled(tr, window_s):
    """Per run and sample: whether k lies in the last ``window_s`` of a segment that long."""
    window = max(1, round(window_s / TS))
    out = np.zeros((R, K), dtype=bool)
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
            out[r, k] = end - k < window and end - start + 1 >= window
    return out


def _i6_expected(tr, ctx, window_s, lam_tol, track_tol):
    """(λ part, tracking part) per run and sample, None outside the settled windows."""
    settled = _settled(tr, window_s)
    lam = [[None] * K for _ in range(R)]
    track = [[None] * K for _ in range(R)]
    for r in range(R):
        for k in range(K):
            if settled[r, k]:
                lam[r][k] = (lam_tol - tr.lam[r, k]) / lam_tol
                error = abs(ctx.output[r, k + 1] - tr.reference[r, k])
                track[r][k] = (track_tol - error) / track_tol
    return lam, track


def _assert_steps(got, expect):
    for r in range(R):
        for k in range(K):
            if expect[r][k] is None:
                assert np.isnan(got[r, k]), (r, k)
            else:
                assert got[r, k] == pytest.approx(expect[r][k], abs=1e-12), (r, k)


@pytest.mark.parametrize("window_s", [TS, 3 * TS, 100.0])
def test_i6_and_tracking_windows_at_every_segment_end(case, window_s):
    tr, ctx = case
    options = {
        "I6": {"window_s": window_s, "lambda_tolerance": 2.0},
        "I6_tracking": {"window_s": window_s, "tracking_tolerance": 1.5},
    }
    lam, track = _i6_expected(tr, ctx, window_s, 2.0, 1.5)
    res = check_invariants(tr, ctx, options=options, enabled=("I6", "I6_tracking"))
    _assert_steps(res["I6"].step_margin, lam)
    _assert_steps(res["I6_tracking"].step_margin, track)
    np.testing.assert_allclose(res["I6"].margin, _worst(lam), atol=1e-12)
    np.testing.assert_allclose(res["I6_tracking"].margin, _worst(track), atol=1e-12)


def test_lambda_to_zero_is_checked_apart_from_tracking():
    """λ* → 0 with a large tracking error: I6 holds, I6_tracking fails; and the other way round."""
    tr, ctx = _trace(np.random.default_rng(12))
    options = {
        "I6": {"window_s": 2 * TS, "lambda_tolerance": 1.0},
        "I6_tracking": {"window_s": 2 * TS, "tracking_tolerance": 1.0},
    }
    tr.lam[:] = 0.0
    ctx.output[:, 1:] = tr.reference + 3.0  # 3 units off everywhere
    res = check_invariants(tr, ctx, options=options, enabled=("I6", "I6_tracking"))
    assert res["I6"].passed.all() and not res["I6_tracking"].passed.any()
    np.testing.assert_allclose(res["I6_tracking"].margin, (1.0 - 3.0) / 1.0)
    tr.lam[:] = 5.0
    ctx.output[:, 1:] = tr.reference
    res = check_invariants(tr, ctx, options=options, enabled=("I6", "I6_tracking"))
    assert not res["I6"].passed.any() and res["I6_tracking"].passed.all()
    np.testing.assert_allclose(res["I6"].margin, (1.0 - 5.0) / 1.0)


def test_i6_bad_value_before_a_change_counts_after_it_does_not():
    tr, ctx = _trace(np.random.default_rng(11))
    change = K // 2  # the reference changes at sample `change`
    tr.lam[:] = 0.0
    ctx.output[:, 1:] = tr.reference  # perfect tracking everywhere...
    opts = {"I6": {"window_s": 2 * TS, "lambda_tolerance": 1.0}}
    tr.lam[0, change - 1] = 3.0  # ... but λ* is high at the first segment's end
    tr.lam[1, change] = 3.0  # ... or right after the change (a transient)
    res = check_invariants(tr, ctx, options=opts, enabled=("I6",))["I6"]
    assert res.margin[0] == pytest.approx(-2.0) and not res.passed[0]
    np.testing.assert_allclose(res.t_worst_s[0], (change - 1) * TS)
    assert res.passed[1] and res.passed[2]


def test_i6_does_not_apply_to_a_controller_without_the_ramp(case):
    tr, ctx = case
    tr.lam[0] = np.nan
    tr.ramp[0] = np.nan  # run 0: the baseline
    options = {"I6": {"window_s": 2 * TS}, "I6_tracking": {"window_s": 2 * TS}}
    res = check_invariants(tr, ctx, options=options, enabled=("I6", "I6_tracking"))
    assert not res["I6"].applies[0] and res["I6"].applies[1:].all()
    assert res["I6_tracking"].applies.all()  # tracking applies to every controller


def _reach(tr, need_first, need_second):
    """reach_time_s with the two segments' times needed at their first samples."""
    out = np.full((R, K), np.nan)
    out[:, 0] = need_first
    out[:, K // 2] = need_second
    return out


def test_i10_margin_is_duration_minus_time_needed_at_each_segment_start(case):
    tr, ctx = case
    duration = (K // 2) * TS  # both segments of the fixture are K/2 samples long
    need = np.array([[0.0, duration + 0.01], [0.02, np.inf], [duration, 0.0]])
    ctx = dataclasses.replace(ctx, reach_time_s=_reach(tr, need[:, 0], need[:, 1]))
    res = check_invariants(tr, ctx, enabled=("I10",))["I10"]
    assert np.isnan(res.step_margin[:, 1 : K // 2]).all()
    np.testing.assert_allclose(res.step_margin[:, 0], duration - need[:, 0])
    np.testing.assert_allclose(res.step_margin[:, K // 2], duration - need[:, 1])
    np.testing.assert_allclose(res.margin, [-0.01, -np.inf, 0.0])
    np.testing.assert_array_equal(res.passed, [False, False, True])
    np.testing.assert_allclose(res.t_worst_s, [K // 2 * TS, K // 2 * TS, 0.0])  # 2: a tie, first
    # Without reachability data I10 is not checked at all.
    res = check_invariants(tr, dataclasses.replace(ctx, reach_time_s=None), enabled=("I10",))
    assert not res["I10"].applies.any()


def test_unreachable_segments_are_skipped_by_i6_and_tracking(case):
    tr, ctx = case
    duration = (K // 2) * TS
    options = {"I6": {"window_s": 2 * TS}, "I6_tracking": {"window_s": 2 * TS}}
    plain = check_invariants(tr, ctx, options=options, enabled=("I6", "I6_tracking"))
    # The second segment needs more than its duration: unreachable, so not judged.
    ctx_u = dataclasses.replace(ctx, reach_time_s=_reach(tr, 0.0, duration + TS))
    res = check_invariants(tr, ctx_u, options=options, enabled=("I6", "I6_tracking"))
    for name in ("I6", "I6_tracking"):
        got, before = res[name].step_margin, plain[name].step_margin
        assert np.isnan(got[:, K // 2 :]).all()
        np.testing.assert_array_equal(got[:, : K // 2], before[:, : K // 2])
    # ... unless the I10 tolerance covers the shortfall; a segment needing exactly its duration
    # is reachable.
    for reach_s, tol in ((duration + TS, 2 * TS), (duration, 0.0)):
        ctx_r = dataclasses.replace(ctx, reach_time_s=_reach(tr, 0.0, reach_s))
        opts = {**options, "I10": {"tolerance": tol}}
        res = check_invariants(tr, ctx_r, options=opts, enabled=("I6", "I6_tracking"))
        for name in ("I6", "I6_tracking"):
            np.testing.assert_array_equal(res[name].step_margin, plain[name].step_margin)


def test_i7_is_the_solver_status_only(case):
    tr, ctx = case
    tr.status[2, 4] = Status.INFEASIBLE
    tr.status[1, 0] = Status.INACCURATE  # "inaccurate" is never success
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
    tr.frozen[:, 1::4] = True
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
    tr.pred_error = z + tr.Bd_hat * s[..., None]
    res = check_invariants(tr, ctx, enabled=("I8",))["I8"]
    assert (res.step_margin >= -1e-12).all()
    # Outside: beyond the support of W in coordinate 2 (h = w|Bd_2| + hi_2).
    support = tr.wu * np.abs(tr.Bd_hat[:, :, 2]) + tr.wxc_hi[:, :, 2]
    tr.pred_error[:, :, 2] = support + 1e-3
    res = check_invariants(tr, ctx, enabled=("I8",))["I8"]
    assert (res.step_margin < 0).all()


def _i9_expected(tr, ctx):
    """min over both channels of (design samples − age in samples)·Ts, from the delays."""
    a = math.ceil(ctx.tau_max_ca_s / TS - 1e-9)
    b = math.ceil(ctx.tau_max_sc_s / TS - 1e-9)
    ctrl = _newest_received(tr.tau_ca_s)
    meas = _newest_received(tr.tau_sc_s)
    return np.array([
        [min((a - (k - ctrl[r, k])) * TS, (b - (k - meas[r, k])) * TS) for k in range(K)]
        for r in range(R)
    ])  # fmt: skip


def test_i9_ages_of_what_the_loop_uses(case):
    tr, ctx = case
    expect = _i9_expected(tr, ctx)
    res = check_invariants(tr, ctx, enabled=("I9",))["I9"]
    np.testing.assert_allclose(res.step_margin, expect, atol=1e-15)
    np.testing.assert_array_equal(res.passed, expect.min(axis=1) >= 0)


def test_i9_counts_lost_and_late_messages():
    tr, ctx = _trace(np.random.default_rng(8))
    tr.tau_sc_s[:] = 0.001
    tr.tau_ca_s[:] = 0.001  # every message well within both bounds...
    tr.tau_ca_s[0, 2:9] = np.inf  # ... but run 0 loses 7 controls in a row
    tr.tau_sc_s[1, 3] = 0.5  # ... and run 1 gets one measurement far too late
    for name, tau in (("ctrl_index", "tau_ca_s"), ("meas_index", "tau_sc_s")):
        setattr(tr, name, _newest_received(getattr(tr, tau)))
    res = check_invariants(tr, ctx, enabled=("I9",))["I9"]
    # Run 0 holds u_1 until u_9 arrives at t_10: at t_9 it is 8 samples old, a = 3.
    assert res.margin[0] == pytest.approx((3 - 8) * TS) and not res.passed[0]
    np.testing.assert_allclose(res.t_worst_s[0], 9 * TS)
    # Run 1: measurement 3 is late but measurement 4 arrives in time: the age never exceeds 1.
    assert res.passed[1] and res.passed[2]
    np.testing.assert_allclose(res.step_margin, _i9_expected(tr, ctx), atol=1e-15)


def test_i9_all_lost_fails_once_the_pre_start_messages_are_too_old():
    tr, ctx = _trace(np.random.default_rng(2))
    tr.tau_sc_s[:] = np.inf
    tr.tau_ca_s[:] = np.inf
    tr.ctrl_index[:] = -1
    tr.meas_index[:] = -1
    res = check_invariants(tr, ctx, enabled=("I9",))["I9"]
    # The pre-start input (index −1) is k + 1 samples old at t_k; a = 3 covers it to k = 2.
    want = np.tile((2 - np.arange(K)) * TS, (R, 1))
    np.testing.assert_allclose(res.step_margin, want, atol=1e-15)
    np.testing.assert_allclose(res.margin, (3 - K) * TS)
    assert not res.passed.any()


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
    opts = {
        "I6": {"window_s": 2 * TS, "lambda_tolerance": 1e9},
        "I6_tracking": {"window_s": 2 * TS, "tracking_tolerance": 1e9},
    }
    before = check_invariants(tr, ctx, options=opts, enabled=(name,))[name]
    tr.arrays[array][index] = np.nan
    after = check_invariants(tr, ctx, options=opts, enabled=(name,))[name]
    assert after.margin[1] == -np.inf and not after.passed[1]
    np.testing.assert_array_equal(after.margin[[0, 2]], before.margin[[0, 2]])


def test_nan_output_is_a_tracking_violation():
    tr, ctx = _trace(np.random.default_rng(4))
    opts = {"I6_tracking": {"window_s": 2 * TS, "tracking_tolerance": 1e9}}
    ctx.output[1, K] = np.nan  # the output at the run's last instant could not be computed
    res = check_invariants(tr, ctx, options=opts, enabled=("I6_tracking",))["I6_tracking"]
    assert res.margin[1] == -np.inf and not res.passed[1] and res.passed[[0, 2]].all()


def test_nan_set_half_width_fails_i3():
    tr, ctx = _trace(np.random.default_rng(6))
    tr.wu = float("nan")
    res = check_invariants(tr, ctx, enabled=("I3",))["I3"]
    assert not res.passed.any()


def test_worst_margin_and_time_per_run(case):
    tr, ctx = case
    ctx = dataclasses.replace(ctx, du_max=1e3)  # rate margins ≥ 1e3 − 104: never the worst
    tr.u[1, 9] = -4.0  # below u_min = 0 by 4; every other box margin is ≥ 10
    res = check_invariants(tr, ctx, enabled=("I1",))["I1"]
    step = res.step_margin
    np.testing.assert_array_equal(res.margin, step.min(axis=1))
    np.testing.assert_allclose(res.t_worst_s, step.argmin(axis=1) * TS)
    assert res.t_worst_s[1] == pytest.approx(9 * TS)
