"""CAN frame lengths (docs/method.md §7) against published values and a stuffing oracle."""

from __future__ import annotations

import itertools
from functools import cache

import pytest

from ncsverify.errors import ConfigError
from ncsverify.network import frame_bits, frame_time_s


@pytest.mark.parametrize(
    ("n_bytes", "extended", "bits"),
    # Davis et al. (2007), Section 3: 55/135 bits (11-bit id, 0/8 bytes), 80/160 bits (29-bit).
    [(0, False, 55), (8, False, 135), (0, True, 80), (8, True, 160)],
)
def test_published_frame_lengths(n_bytes, extended, bits):
    assert frame_bits(n_bytes, extended=extended) == bits


def test_135_bits_is_270_us_at_500_kbit():
    assert frame_time_s(8, bitrate_bps=500_000) == pytest.approx(270e-6, rel=1e-15)


@pytest.mark.parametrize("n_bytes", range(9))
def test_linear_forms_55_plus_10s_and_80_plus_10s_bound_the_formula(n_bytes):
    # docs/method.md §7 writes the lengths as 55 + 10 s and 80 + 10 s; the floor makes them an upper
    # bound that is reached at s = 0 and s = 8.
    assert frame_bits(n_bytes, extended=False) <= 55 + 10 * n_bytes
    assert frame_bits(n_bytes, extended=True) <= 80 + 10 * n_bytes
    assert 55 + 10 * n_bytes - frame_bits(n_bytes, extended=False) <= 2


def _stuff_count(bits: tuple[int, ...]) -> int:
    """Stuff bits the CAN rule inserts: after 5 equal bits (stuff bits included) the complement."""
    count, last, run = 0, None, 0
    for b in bits:
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            count += 1
            last, run = 1 - b, 1
    return count


@cache
def _max_stuff_dp(n: int) -> int:
    """Largest number of stuff bits over all n-bit strings, by dynamic programming on (bit, run)."""
    best = {(0, 1): 0, (1, 1): 0}  # after the first bit
    for _ in range(n - 1):
        nxt: dict[tuple[int, int], int] = {}
        for (last, run), cnt in best.items():
            for b in (0, 1):
                r = run + 1 if b == last else 1
                state, c = ((1 - b, 1), cnt + 1) if r == 5 else ((b, r), cnt)
                nxt[state] = max(nxt.get(state, -1), c)
        best = nxt
    # A fifth equal bit at the very end is followed by a stuff bit too.
    return max(best.values())


@pytest.mark.parametrize("n", range(1, 15))
def test_dp_matches_exhaustive_enumeration(n):
    exhaustive = max(_stuff_count(bits) for bits in itertools.product((0, 1), repeat=n))
    assert _max_stuff_dp(n) == exhaustive


@pytest.mark.parametrize("extended", [False, True])
@pytest.mark.parametrize("n_bytes", range(9))
def test_formula_equals_worst_case_stuffing_of_the_frame_layout(n_bytes, extended):
    # Stuffed region: SOF 1 + identifier 11 (+ SRR 1, IDE 1, extension 18) + RTR 1 + IDE/r1 1 +
    # r0 1 + DLC 4 + data 8 s + CRC 15; unstuffed: CRC delimiter 1, ACK 2, EOF 7, intermission 3.
    stuffed = 1 + 11 + (20 if extended else 0) + 1 + 1 + 1 + 4 + 8 * n_bytes + 15
    assert stuffed == (54 if extended else 34) + 8 * n_bytes
    assert frame_bits(n_bytes, extended=extended) == stuffed + _max_stuff_dp(stuffed) + 13


@pytest.mark.parametrize("bad", [-1, 9, 2.0, True, "8"])
def test_invalid_payload_is_rejected_naming_the_field(bad):
    with pytest.raises(ConfigError, match="n_data_bytes"):
        frame_bits(bad, extended=False)


def test_invalid_bitrate_is_rejected():
    with pytest.raises(ConfigError, match="bitrate_bps"):
        frame_time_s(8, bitrate_bps=0)
