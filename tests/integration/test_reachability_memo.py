"""Reach times (I10) of equal segments are computed once and remembered: the same numbers.

A segment's time at the input bounds depends on its plant, start state, reference and the input
before it only, so ``segment_reach_times`` propagates each distinct segment once (within a call
and across the calls a process makes). Checked: a batch of equal and distinct segments gives
the times each segment gets alone with nothing remembered, bit for bit, and a repeated call
propagates nothing.
"""

from __future__ import annotations

import numpy as np

import ncsverify.sim.reachability as reachability
from ncsverify.plant import drivetrain
from ncsverify.sim.reachability import segment_reach_times

TS = 0.005


def _times(plants, X, ref, u_before):
    c = plants[0].constraints
    return segment_reach_times(
        plants, X, ref, u_before, Ts_s=TS, u_min=c.u_min, u_max=c.u_max, du_max=c.du_max(TS),
        substep_s=5e-4, min_segment_steps=20, horizon_s=5.0,
    )  # fmt: skip


def test_equal_segments_are_propagated_once_with_the_same_times(monkeypatch):
    plant, other = drivetrain(gear=1), drivetrain(gear=2)
    K = 60
    rest, ss = plant.steady_state(0.0), plant.steady_state(10.0)
    starts = [rest.x_ss, rest.x_ss, ss.x_ss, rest.x_ss]
    plants = [plant, plant, plant, other]
    X = np.stack([np.repeat(x[None], K + 1, axis=0) for x in starts])
    ref = np.full((4, K), 20.0)
    ref[:, 30:] = 5.0  # a second segment per run, from each run's own state at sample 30
    X[:, 30] += np.array([[1e-3], [1e-3], [0.0], [0.0]]) * np.arange(1, 6)
    u_before = np.full((4, K), 20.0)
    monkeypatch.setattr(reachability, "_KNOWN", {})
    alone = []
    for r in range(4):
        reachability._KNOWN.clear()
        alone.append(_times([plants[r]], X[r : r + 1], ref[r : r + 1], u_before[r : r + 1]))
    reachability._KNOWN.clear()
    calls = []
    need = reachability._need

    def counting(items, *args, **kwargs):
        calls.append(len(items))
        return need(items, *args, **kwargs)

    monkeypatch.setattr(reachability, "_need", counting)
    batch = _times(plants, X, ref, u_before)
    assert np.concatenate(alone).tobytes() == batch.tobytes()
    assert not np.isnan(batch[:, [0, 30]]).any() and np.isnan(batch[:, 1:30]).all()
    # Runs 0 and 1 start alike and reach sample 30 in the same state: 8 segments, 6 distinct
    # (at sample 0 gear 1's rest start twice, its 10 km/h start, gear 2's rest start; at
    # sample 30 runs 0 and 1 alike, 2 and 3 apart).
    assert calls == [6]
    again = _times(plants, X, ref, u_before)
    assert calls == [6] and again.tobytes() == batch.tobytes()


def test_the_memory_is_bounded(monkeypatch):
    monkeypatch.setattr(reachability, "_KNOWN", {})
    monkeypatch.setattr(reachability, "_KNOWN_MAX", 3)
    plant = drivetrain(gear=1)
    x = np.stack([np.repeat(plant.steady_state(10.0 + v).x_ss[None], 41, axis=0) for v in range(5)])
    args = ([plant] * 5, x, np.full((5, 40), 20.0), np.full((5, 40), 10.0))
    times = _times(*args)
    assert len(reachability._KNOWN) == 3
    reachability._KNOWN.clear()
    assert _times(*args).tobytes() == times.tobytes()
