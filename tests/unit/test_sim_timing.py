"""Message bookkeeping of the loop (ncsverify.sim.timing) against a brute-force reference.

The reference is written here from docs/method.md §4 alone, per message and per instant, in the time
domain: message ``j`` is sent at ``j Ts`` and has arrived by time ``t`` iff ``j Ts + τ_j ≤ t``
(within 1e-9 Ts, so that a delay of exactly ``m Ts`` arrives *at* ``t_{j+m}``); a lost message
(``inf``) never arrives. The time-driven receivers (controller, ``sampled`` actuator) take at each
``t_k`` the newest message that has arrived; the ``on-arrival`` actuator is simulated event by
event: arrivals in time order, each switching the input only if it is newer than the one held.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ncsverify.sim.timing import arrival_sample, intra_sample_switches, newest_index
from ncsverify.testing import loop_delays

TS = 0.005
TOL = 1e-9 * TS  # the timing convention's tolerance on "exactly at a sampling instant"


def _arrived(j: int, tau: float, t: float) -> bool:
    return bool(np.isfinite(tau)) and j * TS + tau <= t + TOL


def _reference_arrival_sample(tau: np.ndarray) -> np.ndarray:
    """First instant k with message j arrived, scanning instants one by one; -1 if lost."""
    R, K = tau.shape
    out = np.full((R, K), -1, dtype=np.int64)
    for r in range(R):
        for j in range(K):
            if not np.isfinite(tau[r, j]):
                continue
            k = j
            while not _arrived(j, tau[r, j], k * TS):
                k += 1
            out[r, j] = k
    return out


def _reference_newest(tau: np.ndarray) -> np.ndarray:
    """Held index at each t_k of a receiver that keeps the newest message and drops stale ones."""
    R, K = tau.shape
    out = np.empty((R, K), dtype=np.int64)
    for r in range(R):
        held = -1
        for k in range(K):
            for j in range(K):  # every message, every instant: arrivals at t_k in any order
                if _arrived(j, tau[r, j], k * TS) and j > held:
                    held = j
            out[r, k] = held
    return out


def _reference_segments(tau_row: np.ndarray, K: int) -> list[list[tuple[float, int]]]:
    """On-arrival actuator, event-driven: per interval k the (start offset, index) segments.

    Consecutive segments with the same index are merged; arrivals closer than TOL are one event.
    """
    events = sorted(
        (j * TS + tau_row[j], j) for j in range(len(tau_row)) if np.isfinite(tau_row[j])
    )
    # Held input as a function of time: (switch time, index) for every arrival that is newer.
    switches: list[tuple[float, int]] = [(-np.inf, -1)]
    for t, j in events:
        if j > switches[-1][1]:
            switches.append((t, j))
    out = []
    for k in range(K):
        t0, t1 = k * TS, (k + 1) * TS
        held_at_start = max(j for t, j in switches if t <= t0 + TOL)
        segs = [(0.0, held_at_start)]
        for t, j in switches:
            if t0 + TOL < t < t1 - TOL and j != segs[-1][1]:
                if t - t0 - segs[-1][0] <= TOL:  # simultaneous with the previous switch
                    segs[-1] = (segs[-1][0], j)
                else:
                    segs.append((t - t0, j))
        out.append(segs)
    return out


def _engine_segments(offsets: np.ndarray, index: np.ndarray) -> list[tuple[float, int]]:
    """Canonical form of one interval's engine segments: positive length, equal indices merged."""
    ends = np.r_[offsets[1:], TS]
    segs: list[tuple[float, int]] = []
    for start, end, j in zip(offsets, ends, index, strict=True):
        if end - start <= 0 and segs:
            continue
        if segs and segs[-1][1] == j:
            continue
        segs.append((float(start), int(j)))
    return segs


@st.composite
def _channel(draw, *, max_runs: int = 3, max_steps: int = 12, max_samples: int = 4):
    R = draw(st.integers(1, max_runs))
    K = draw(st.integers(1, max_steps))
    return draw(loop_delays(n_runs=R, n_steps=K, Ts_s=TS, max_samples=max_samples))


@given(_channel())
def test_arrival_sample_is_first_instant_received(tau):
    np.testing.assert_array_equal(arrival_sample(tau, TS), _reference_arrival_sample(tau))


@given(_channel())
def test_newest_index_keeps_the_newest_and_discards_stale(tau):
    K = tau.shape[1]
    newest = newest_index(arrival_sample(tau, TS), K)
    np.testing.assert_array_equal(newest, _reference_newest(tau))
    # Stale messages are discarded: the held index never goes back, and never exceeds k.
    assert np.all(np.diff(newest, axis=1) >= 0)
    assert np.all(newest <= np.arange(K))


@given(_channel())
def test_on_arrival_switches_match_an_event_driven_actuator(tau):
    R, K = tau.shape
    offsets, index = intra_sample_switches(tau, TS, K)
    assert offsets.shape == index.shape and offsets.shape[:2] == (R, K)
    sampled = newest_index(arrival_sample(tau, TS), K)
    # At t_k the on-arrival actuator holds what a sampled one would apply.
    np.testing.assert_array_equal(index[:, :, 0], sampled)
    assert np.all(offsets[:, :, 0] == 0.0)
    assert np.all(np.diff(offsets, axis=2) >= 0), "segments out of time order"
    assert np.all(offsets <= TS)
    for r in range(R):
        expected = _reference_segments(tau[r], K)
        for k in range(K):
            got = _engine_segments(offsets[r, k], index[r, k])
            assert [j for _, j in got] == [j for _, j in expected[k]], (r, k, got, expected[k])
            np.testing.assert_allclose(
                [o for o, _ in got], [o for o, _ in expected[k]], rtol=0, atol=1e-12 * TS
            )


@given(_channel())
def test_no_input_is_applied_for_a_vanishing_time(tau):
    """Every engine segment of positive length lasts longer than the tolerance.

    Two arrivals at the same instant computed through different roundings must not make the
    actuator apply the older control for ~1e-18 s (it would count in the realised u^d range).
    """
    K = tau.shape[1]
    offsets, index = intra_sample_switches(tau, TS, K)
    ends = np.concatenate([offsets[:, :, 1:], np.full((*offsets.shape[:2], 1), TS)], axis=2)
    length = ends - offsets
    prev_index = np.concatenate([index[:, :, :1], index[:, :, :-1]], axis=2)
    tiny = (length > 0) & (length <= TOL) & (index != prev_index)
    nxt = np.concatenate([index[:, :, 1:], index[:, :, -1:]], axis=2)
    tiny &= index != nxt
    assert not tiny.any(), np.argwhere(tiny)


def test_exact_multiples_zero_and_loss_by_hand():
    """Hand-checked cases of the conventions (derived from docs/method.md §4, not from the code)."""
    # message 0: 0 delay (at t_0); 1: exactly 2 Ts (at t_3); 2: lost; 3: 0.5 Ts (inside [t_3, t_4))
    tau = np.array([[0.0, 2 * TS, np.inf, 0.5 * TS, 0.0]])
    np.testing.assert_array_equal(arrival_sample(tau, TS), [[0, 3, -1, 4, 4]])
    np.testing.assert_array_equal(newest_index(arrival_sample(tau, TS), 5), [[0, 0, 0, 1, 4]])
    offsets, index = intra_sample_switches(tau, TS, 5)
    # interval 3 starts holding 1 and switches to 3 at 0.5 Ts; the others do not switch
    assert _engine_segments(offsets[0, 3], index[0, 3]) == [(0.0, 1), (pytest.approx(0.5 * TS), 3)]
    for k in (0, 1, 2, 4):
        assert len(_engine_segments(offsets[0, k], index[0, k])) == 1


def test_stale_message_arriving_inside_an_interval_is_discarded():
    # message 0 is 1.5 Ts late (arrives inside [t_1, t_2)), message 1 arrives at once (t_1).
    tau = np.array([[1.5 * TS, 0.0, 0.0]])
    offsets, index = intra_sample_switches(tau, TS, 3)
    assert _engine_segments(offsets[0, 1], index[0, 1]) == [(0.0, 1)]
    np.testing.assert_array_equal(newest_index(arrival_sample(tau, TS), 3), [[-1, 1, 2]])


def test_all_lost_holds_the_pre_start_message():
    tau = np.full((2, 4), np.inf)
    np.testing.assert_array_equal(newest_index(arrival_sample(tau, TS), 4), -np.ones((2, 4)))
    _, index = intra_sample_switches(tau, TS, 4)
    assert index.shape[2] == 1 and np.all(index == -1)
