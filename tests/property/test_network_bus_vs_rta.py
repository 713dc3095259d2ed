"""Bus simulation vs analysis (docs/method.md §7): never better, equal at the critical instant.

Both run on the same integer-nanosecond model, so comparisons are exact (no tolerance):

* Upper bound: for random message sets (random offsets, queueing jitters, and an optional
  top-priority interferer sending with probability p), every simulated response time is at most
  the Davis et al. (2007) WCRT of its message (interferer counted as a periodic message).
* Tightness: at the critical instant (J = 0; every message of priority >= m queued together one
  bit after the longest lower-priority frame started) the simulated worst response time of m
  equals the same recursion with blocking ``B_m − τ_bit``. The analysis's only pessimism against
  this bus model is that bit: with the one-bit arbitration window of the simulation, a frame queued
  during another frame's start-of-frame bit still competes, so a lower-priority frame can block
  for at most ``C − τ_bit``. For the lowest-priority message (no blocking) simulation and analysis
  are equal. What is proven per example: ``sim ≤ R_davis`` and ``sim == R(B − τ_bit)``; the gap
  ``R_davis − sim`` is then exactly ``τ_bit`` unless the extra bit of blocking lets one more
  higher-priority release into the window (both cases occur; neither is a flaw of the simulation).
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, note
from hypothesis import strategies as st

from ncsverify.network import Interferer, response_time_analysis, simulate_bus, with_interferer
from ncsverify.network.can_rta import TickModel, davis_wcrt_ticks
from ncsverify.testing import can_message_sets


def _duration_s(message_set, analysis) -> float:
    longest = max(m.period_s for m in message_set.messages)
    busy = max(r.busy_period_s for r in analysis.responses)
    return min(0.3, 3 * busy + 20 * longest)


@given(
    message_set=can_message_sets(max_utilisation=0.99),
    seed=st.integers(min_value=0, max_value=2**32 - 1),
    interferer_p=st.one_of(st.none(), st.floats(min_value=0.05, max_value=1.0)),
    queue_offsets=st.sampled_from(["random", "zero"]),
)
def test_simulated_response_never_exceeds_rta_bound(message_set, seed, interferer_p, queue_offsets):
    interferer = None
    if interferer_p is not None:
        # A top-priority disturbing node (TrueTime example); id 0 must be free in the set.
        used = {m.can_id for m in message_set.messages if not m.extended}
        period = 20 * max(m.frame_bits for m in message_set.messages) / message_set.bitrate_bps
        if 0 not in used:
            interferer = Interferer(period_s=period, probability=interferer_p)
    full = with_interferer(message_set, interferer)
    analysis = response_time_analysis(full)
    model = TickModel.build(full, full.bitrate_bps)
    bound = {name: davis_wcrt_ticks(model, i)[0] for i, name in enumerate(model.names)}
    if any(b < 0 for b in bound.values()):
        return  # level-m utilisation >= 1 with the interferer: no finite bound to check
    trace = simulate_bus(
        message_set,
        _duration_s(full, analysis),
        np.random.default_rng(seed),
        offsets=queue_offsets,
        jitter="random",
        interferer=interferer,
    )
    for name in trace.names:
        responses = trace.response_ticks(name)
        if responses.size == 0:
            continue  # an interferer with small p may send nothing
        worst = int(responses.max())
        note(f"{name}: simulated {worst} ns, bound {bound[name]} ns")
        assert worst <= bound[name]
        assert abs(analysis.wcrt_s(name) - bound[name] * 1e-9) < 1e-15


@given(message_set=can_message_sets(max_utilisation=0.99, jitter=False))
def test_critical_instant_reaches_the_bound_up_to_one_bit(message_set):
    bitrate = message_set.bitrate_bps
    model = TickModel.build(message_set, bitrate)
    tau = model.tau_bit
    analysis = response_time_analysis(message_set)
    duration = _duration_s(message_set, analysis)
    for i, name in enumerate(model.names):
        r_davis = davis_wcrt_ticks(model, i)[0]
        lower = model.c[i + 1 :]
        if lower:
            blocker = model.names[i + 1 + int(np.argmax(lower))]
            # The blocker starts at 0; everything else is queued one bit later.
            offsets = {n: tau * 1e-9 for n in model.names}
            offsets[blocker] = 0.0
            r_model = davis_wcrt_ticks(model, i, blocking=max(lower) - tau)[0]
        else:
            offsets = {n: 0.0 for n in model.names}
            r_model = r_davis
        trace = simulate_bus(
            message_set, duration, np.random.default_rng(0), offsets=offsets, jitter="none"
        )
        worst = int(trace.response_ticks(name).max())
        note(f"{name}: sim {worst}, model {r_model}, davis {r_davis}, tau_bit {tau}")
        assert worst <= r_davis
        assert worst == r_model
        if not lower:
            assert worst == r_davis
        else:
            assert r_davis - worst >= tau
