"""Response-time analysis (docs/method.md §7): the published refutation example and cross-checks."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given

from ncsverify.errors import ConfigError
from ncsverify.network import (
    Chain,
    Message,
    MessageSet,
    chain_bound,
    end_to_end_tau_max,
    frame_bits,
    response_time_analysis,
    response_time_analysis_tindell,
    simulate_bus,
)
from ncsverify.testing import can_message_sets

# Davis, Burns, Bril, Lukkien (2007), Section 4 (docs/method.md §7 oracle): τ_bit = 8 µs (125
# kbit/s), J = 0, priorities A > B > C, T = 2.5 / 3.5 / 3.5 ms, C = 1 ms each (125 bits: a 7-byte
# frame).
REFUTATION_BITRATE = 125_000
REFUTATION = [
    Message(name="A", can_id=1, period_s=2.5e-3, n_bytes=7),
    Message(name="B", can_id=2, period_s=3.5e-3, n_bytes=7),
    Message(name="C", can_id=3, period_s=3.5e-3, n_bytes=7),
]


def test_refutation_example_frames_take_one_millisecond():
    assert frame_bits(7, extended=False) / REFUTATION_BITRATE == pytest.approx(1e-3, rel=1e-15)


def test_refutation_example_revised_analysis_gives_published_values():
    result = response_time_analysis(REFUTATION, REFUTATION_BITRATE)
    assert [r.wcrt_s for r in result.responses] == pytest.approx(
        [2.0e-3, 3.0e-3, 3.5e-3], abs=1e-15
    )
    assert result.schedulable  # R_C = 3.5 ms = D_C: just schedulable
    assert result.response("C").n_instances == 2  # the second instance of C is the worst


def test_original_analysis_is_refuted_by_simulation():
    original = response_time_analysis_tindell(REFUTATION, REFUTATION_BITRATE)
    assert original.wcrt_s("C") == pytest.approx(3.0e-3, abs=1e-15)  # the published wrong value
    # Synchronous release (the critical instant of the lowest-priority message, no blocking).
    trace = simulate_bus(
        REFUTATION,
        0.035,
        np.random.default_rng(0),
        bitrate_bps=REFUTATION_BITRATE,
        offsets="zero",
        jitter="none",
    )
    r_c = trace.response_s("C")
    worst = int(np.argmax(r_c))
    assert r_c[worst] == pytest.approx(3.5e-3, abs=1e-15)
    assert r_c[worst] > original.wcrt_s("C")  # the original bound is exceeded: it is wrong
    # It is the second instance (released at 3.5 ms), as in Davis et al.'s explanation.
    assert trace.nominal_s("C")[worst] == pytest.approx(3.5e-3, abs=1e-15)
    # ... and the revised bound is met exactly.
    for name, bound in zip("ABC", [2.0e-3, 3.0e-3, 3.5e-3], strict=True):
        assert trace.response_s(name).max() <= bound + 1e-15


def _reference_rta(message_set: MessageSet) -> list[Fraction | None]:
    """docs/method.md §7 transcribed literally in exact rationals (inputs: whole ns here)."""
    rate = Fraction(message_set.bitrate_bps).limit_denominator(1)
    tau = 1 / rate
    msgs = list(message_set.messages)  # priority order
    c = [Fraction(m.frame_bits) / rate for m in msgs]
    t = [Fraction(round(m.period_s * 1e9), 10**9) for m in msgs]
    j = [Fraction(round(m.jitter_s * 1e9), 10**9) for m in msgs]
    out: list[Fraction | None] = []
    for i in range(len(msgs)):
        if sum(c[k] / t[k] for k in range(i + 1)) >= 1:
            out.append(None)
            continue
        b = max(c[i + 1 :], default=Fraction(0))
        busy = c[i]
        while True:
            nxt = b + sum(math.ceil((busy + j[k]) / t[k]) * c[k] for k in range(i + 1))
            if nxt == busy:
                break
            busy = nxt
        q_count = math.ceil((busy + j[i]) / t[i])
        worst = Fraction(0)
        for q in range(q_count):
            w = b + q * c[i]
            while True:
                nxt = (
                    b + q * c[i] + sum(math.ceil((w + j[k] + tau) / t[k]) * c[k] for k in range(i))
                )
                if nxt == w:
                    break
                w = nxt
            worst = max(worst, j[i] + w - q * t[i] + c[i])
        out.append(worst)
    return out


@given(message_set=can_message_sets(max_utilisation=0.99))
def test_integer_analysis_equals_exact_rational_transcription(message_set):
    result = response_time_analysis(message_set)
    reference = _reference_rta(message_set)
    for row, ref in zip(result.responses, reference, strict=True):
        if ref is None:
            assert math.isinf(row.wcrt_s)
        else:
            # Integer ns vs exact rationals: equal up to the conservative rounding of C (< 1 ns
            # per frame); here bit times are whole ns, so they agree exactly.
            assert row.wcrt_s == pytest.approx(float(ref), abs=1e-12)
            assert row.wcrt_s >= float(ref) - 1e-15


def test_overload_gives_infinite_wcrt_and_unschedulable_status():
    msgs = [
        Message(name="hi", can_id=1, period_s=1e-3, n_bytes=8),  # 270 µs of each ms
        Message(name="lo", can_id=2, period_s=0.3e-3, n_bytes=8),  # 270 µs of each 300 µs
    ]
    result = response_time_analysis(msgs, 500_000)
    assert result.wcrt_s("hi") == pytest.approx(270e-6 + 270e-6)  # blocked once by lo
    assert math.isinf(result.wcrt_s("lo"))
    assert result.unschedulable == ("lo",)
    assert result.utilisation > 1


def test_deadline_miss_is_a_status_not_an_exception():
    msgs = [
        Message(name="a", can_id=1, period_s=1e-3, n_bytes=8),
        Message(name="b", can_id=2, period_s=1e-3, n_bytes=8, deadline_s=0.4e-3),
    ]
    result = response_time_analysis(msgs, 500_000)
    assert result.wcrt_s("b") == pytest.approx(540e-6)
    assert result.unschedulable == ("b",)
    assert not result.schedulable


def test_standard_identifier_beats_extended_with_same_base():
    std = Message(name="std", can_id=0x100, period_s=0.01, n_bytes=8)
    ext = Message(name="ext", can_id=0x100 << 18, period_s=0.01, n_bytes=8, extended=True)
    higher_ext = Message(
        name="ext0", can_id=(0x0FF << 18) | 0x3FFFF, period_s=0.01, n_bytes=8, extended=True
    )
    ordered = MessageSet(messages=(ext, std, higher_ext)).messages
    assert [m.name for m in ordered] == ["ext0", "std", "ext"]


def test_chain_bounds_add_wcrts_and_controller_time():
    msgs = [*REFUTATION]
    result = response_time_analysis(msgs, REFUTATION_BITRATE)
    chain = Chain(name="loop", sensor="B", actuator="A", controller_time_s=0.5e-3)
    expected = result.wcrt_s("B") + 0.5e-3 + result.wcrt_s("A")
    assert end_to_end_tau_max(result, chain) == pytest.approx(expected)
    assert end_to_end_tau_max(result, ["B", REFUTATION[0]], controller_time_s=0.5e-3) == (
        pytest.approx(expected)
    )
    bound = chain_bound(result, chain)
    assert bound.tau_sc_max_s == result.wcrt_s("B")
    assert bound.tau_ca_max_s == pytest.approx(0.5e-3 + result.wcrt_s("A"))
    assert bound.tau_max_s == pytest.approx(expected)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"can_id": 0x800}, "can_id"),
        ({"can_id": -1}, "can_id"),
        ({"period_s": 0.0}, "period_s"),
        ({"n_bytes": 9}, "n_bytes"),
        ({"jitter_s": -1e-3}, "jitter_s"),
        ({"extended": 1}, "extended"),
        ({"name": ""}, "name"),
    ],
)
def test_message_validation_names_the_field(kwargs, field):
    base = {"name": "m", "can_id": 1, "period_s": 0.01, "n_bytes": 8}
    with pytest.raises(ConfigError, match=field):
        Message(**{**base, **kwargs})


def test_message_set_rejects_duplicates_and_unknown_chain_members():
    a = Message(name="a", can_id=1, period_s=0.01, n_bytes=8)
    with pytest.raises(ConfigError, match="share can_id"):
        MessageSet(messages=(a, Message(name="b", can_id=1, period_s=0.01, n_bytes=8)))
    with pytest.raises(ConfigError, match="duplicate name"):
        MessageSet(messages=(a, Message(name="a", can_id=2, period_s=0.01, n_bytes=8)))
    with pytest.raises(ConfigError, match=r"chains\[0\]\.actuator"):
        MessageSet(messages=(a,), chains=(Chain(name="c", sensor="a", actuator="zz"),))
    with pytest.raises(ConfigError, match="bitrate_bps must be given"):
        response_time_analysis([a])
