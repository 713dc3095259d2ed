"""Bus simulation specifics: arbitration, queues, interferer, determinism, BusDelayProcess."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from ncsverify.errors import ConfigError
from ncsverify.network import (
    BusDelayProcess,
    DelayProcess,
    Interferer,
    Message,
    MessageSet,
    bus_channel_delays,
    delay_process_from_config,
    load_toml,
    response_time_analysis,
    simulate_bus,
    with_interferer,
)
from ncsverify.network.can_rta import TICKS_PER_S

EXAMPLE = Path(__file__).parents[2] / "ncsverify" / "network" / "data" / "drivetrain_bus.toml"
RATE = 500_000
C8 = 270_000  # ticks (ns) of an 8-byte standard frame at 500 kbit/s


def test_non_preemptive_and_priority_arbitration_by_hand():
    # "lo" is alone at t = 0 and starts; "hi" and "mid" come 10 µs later and must wait for it
    # (non-preemptive); at its end "hi" wins over "mid" (lower id); "mid" goes last.
    msgs = MessageSet(
        messages=(
            Message(name="lo", can_id=0x300, period_s=1.0, n_bytes=8, node="n1"),
            Message(name="mid", can_id=0x200, period_s=1.0, n_bytes=8, node="n2"),
            Message(name="hi", can_id=0x100, period_s=1.0, n_bytes=8, node="n3"),
        ),
        bitrate_bps=RATE,
    )
    offsets = {"lo": 0.0, "mid": 10e-6, "hi": 10e-6}
    trace = simulate_bus(msgs, 0.5, np.random.default_rng(0), offsets=offsets, jitter="none")
    start = {n: int(trace.start_ticks[trace._slice(n)][0]) for n in trace.names}
    assert start == {"lo": 0, "hi": C8, "mid": 2 * C8}
    assert trace.response_ticks("mid")[0] == 3 * C8 - 10_000


def test_frame_queued_during_start_of_frame_bit_joins_arbitration():
    # docs/method.md §7 / Davis et al.: the + τ_bit window. "hi" queued 1 µs (half a bit) after "lo"
    # started its SOF still wins; queued exactly one bit later it waits.
    for delay_ns, hi_first in [(1_000, True), (2_000, False)]:
        msgs = [
            Message(name="lo", can_id=0x300, period_s=1.0, n_bytes=8, node="a"),
            Message(name="hi", can_id=0x100, period_s=1.0, n_bytes=8, node="b"),
        ]
        trace = simulate_bus(
            msgs,
            0.5,
            np.random.default_rng(0),
            bitrate_bps=RATE,
            offsets={"lo": 0.0, "hi": delay_ns / TICKS_PER_S},
            jitter="none",
        )
        hi_start = int(trace.start_ticks[trace._slice("hi")][0])
        assert (hi_start == 0) is hi_first
        if hi_first:  # it shares lo's SOF bit: its response is C − 1 µs, above C − τ_bit
            response = int(trace.response_ticks("hi")[0])
            assert response == C8 - delay_ns
            proc = BusDelayProcess(
                message_set=MessageSet(messages=tuple(msgs), bitrate_bps=RATE), message="hi"
            )
            assert proc.tau_min_s * TICKS_PER_S <= response


def test_fifo_node_queue_causes_priority_inversion_beyond_the_bound():
    # One node queues a low-priority frame and then a high-priority one; FIFO makes the
    # high-priority frame wait behind it, which priority queues (the analysis's assumption) avoid.
    msgs = MessageSet(
        messages=(
            Message(name="hi", can_id=0x010, period_s=2e-3, n_bytes=8, node="ecu"),
            Message(name="lo", can_id=0x700, period_s=2e-3, n_bytes=8, node="ecu"),
            Message(name="other", can_id=0x300, period_s=2e-3, n_bytes=8, node="x"),
        ),
        bitrate_bps=RATE,
    )
    offsets = {"other": 0.0, "lo": 10e-6, "hi": 20e-6}
    bound = response_time_analysis(msgs).wcrt_s("hi")
    prio = simulate_bus(msgs, 0.02, np.random.default_rng(0), offsets=offsets, jitter="none")
    fifo = simulate_bus(
        msgs, 0.02, np.random.default_rng(0), offsets=offsets, jitter="none", queue="fifo"
    )
    assert prio.response_s("hi").max() <= bound
    assert fifo.response_s("hi").max() > bound


def test_interferer_sends_with_its_probability_and_at_top_priority():
    bus = load_toml(EXAMPLE)
    interferer = Interferer(period_s=1e-3, probability=0.3)
    trace = simulate_bus(bus, 2.0, np.random.default_rng(4), interferer=interferer)
    n_slots = 2000
    sent = trace.response_ticks("interferer").size
    assert stats.binomtest(sent, n_slots, 0.3).pvalue > 1e-3
    assert trace.names[0] == "interferer"
    # It only ever waits for a frame already on the bus (no higher priority exists).
    longest = max(m.frame_bits for m in bus.messages) / RATE
    assert trace.response_s("interferer").max() <= longest + 270e-6 + 1e-12
    bound = response_time_analysis(with_interferer(bus, interferer))
    for name, worst in trace.worst_response_s().items():
        assert worst <= bound.wcrt_s(name) + 1e-15


def test_same_seed_same_trace():
    bus = load_toml(EXAMPLE)
    a = simulate_bus(bus, 0.2, np.random.default_rng(9))
    b = simulate_bus(bus, 0.2, np.random.default_rng(9))
    np.testing.assert_array_equal(a.finish_ticks, b.finish_ticks)
    c = simulate_bus(bus, 0.2, np.random.default_rng(10))
    assert not np.array_equal(a.finish_ticks, c.finish_ticks)


def test_every_frame_is_sent_once_and_the_bus_never_overlaps():
    bus = load_toml(EXAMPLE)
    trace = simulate_bus(bus, 0.5, np.random.default_rng(1), interferer=Interferer(period_s=2e-3))
    order = np.argsort(trace.start_ticks)
    starts, finishes = trace.start_ticks[order], trace.finish_ticks[order]
    assert np.all(starts[1:] >= finishes[:-1])  # one frame at a time, non-preemptive
    assert np.all(trace.start_ticks >= trace.release_ticks - 2_000)  # at most the 1-bit window
    assert np.all(trace.release_ticks >= trace.nominal_ticks)


def test_bus_delay_process_support_and_determinism():
    bus = load_toml(EXAMPLE)
    proc = BusDelayProcess(
        message_set=bus,
        message="wheel_speed",
        interferer=Interferer(period_s=1e-3, probability=0.5),
    )
    assert isinstance(proc, DelayProcess)
    analysis = response_time_analysis(with_interferer(bus, proc.interferer))
    assert proc.tau_max_s == analysis.wcrt_s("wheel_speed")
    assert proc.tau_min_s == pytest.approx(270e-6 - 2e-6)  # C − τ_bit
    x = proc.sample(np.random.default_rng(3), 5, 300)
    assert x.shape == (5, 300)
    assert np.all((x >= proc.tau_min_s) & (x <= proc.tau_max_s))
    np.testing.assert_array_equal(x, proc.sample(np.random.default_rng(3), 5, 300))
    assert not np.array_equal(x[0], x[1])  # runs are independent simulations


def test_bus_channel_delays_and_factory():
    bus = load_toml(EXAMPLE)
    ch = bus_channel_delays(bus, "wheel_speed_loop")
    assert ch.sc.message == "wheel_speed" and ch.ca.message == "torque_request"
    sc, ca = ch.sample(np.random.default_rng(0), 2, 50)
    assert sc.shape == ca.shape == (2, 50)
    with pytest.raises(ConfigError, match="chain 'nope' is not defined"):
        bus_channel_delays(bus, "nope")
    proc = delay_process_from_config(
        {
            "kind": "can_bus",
            "bus": str(EXAMPLE),
            "message": "engine_speed",
            "interferer": {"period_s": 0.001, "probability": 0.2},
        }
    )
    assert proc.interferer.probability == 0.2
    with pytest.raises(ConfigError, match=r"delay\.interferer\.probability must lie in"):
        delay_process_from_config(
            {
                "kind": "can_bus",
                "bus": str(EXAMPLE),
                "message": "engine_speed",
                "interferer": {"period_s": 0.001, "probability": 2},
            }
        )
    with pytest.raises(ConfigError, match=r"delay: no message named 'engine'"):
        delay_process_from_config({"kind": "can_bus", "bus": str(EXAMPLE), "message": "engine"})


def test_unbounded_message_is_rejected_by_bus_delay_process():
    msgs = MessageSet(
        messages=(
            Message(name="a", can_id=1, period_s=0.3e-3, n_bytes=8),
            Message(name="b", can_id=2, period_s=0.3e-3, n_bytes=8),
        ),
        bitrate_bps=RATE,
    )
    with pytest.raises(ConfigError, match="unbounded worst-case response time"):
        BusDelayProcess(message_set=msgs, message="b")


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"jitter": "some"}, "jitter"),
        ({"queue": "lifo"}, "queue"),
        ({"offsets": "rand"}, "offsets"),
        ({"offsets": {"zz": 0.0}}, "offsets"),
    ],
)
def test_simulate_bus_validates_options(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        simulate_bus(load_toml(EXAMPLE), 0.01, np.random.default_rng(0), **kwargs)
