"""CAN 2.0 frame lengths with worst-case bit stuffing (docs/method.md §7).

Davis, Burns, Bril and Lukkien (Real-Time Systems 35, 2007), eq. (1)–(2): of a data frame's
``g + 8 s`` bits from the start-of-frame bit to the end of the CRC, bit stuffing may insert up to
``⌊(g + 8 s − 1)/4⌋`` stuff bits; 13 further bits (CRC delimiter, ACK slot and delimiter, 7-bit
end of frame, 3-bit intermission) are not stuffed. ``g = 34`` for an 11-bit identifier and
``g = 54`` for a 29-bit one, so a frame takes at most ``55 + 10 s`` or ``80 + 10 s`` bit times
(up to the stuffing floor; exactly these numbers for s = 0 and s = 8).
"""

from __future__ import annotations

from ncsverify._validation import check_int, check_positive
from ncsverify.errors import ConfigError

#: Stuffable control bits before the data field (SOF, arbitration, control, and the 15-bit CRC).
STUFFED_OVERHEAD_BITS = {False: 34, True: 54}
#: Bits after the CRC that are never stuffed (CRC delimiter, ACK, EOF, 3-bit intermission).
UNSTUFFED_TRAILER_BITS = 13
MAX_DATA_BYTES = 8


def frame_bits(n_data_bytes: int, *, extended: bool = False) -> int:
    """Worst-case length of a CAN 2.0 data frame, in bit times, including the intermission.

    Parameters
    ----------
    n_data_bytes : int
        Payload length s, 0..8 bytes.
    extended : bool
        True for a 29-bit identifier (CAN 2.0B), False for an 11-bit one.

    Returns
    -------
    int
        ``g + 8 s + 13 + ⌊(g + 8 s − 1)/4⌋`` with g = 34 or 54 (docs/method.md §7).
    """
    s = check_int("n_data_bytes", n_data_bytes, minimum=0)
    if s > MAX_DATA_BYTES:
        raise ConfigError(f"n_data_bytes must be <= {MAX_DATA_BYTES} for CAN 2.0, got {s}")
    g = STUFFED_OVERHEAD_BITS[bool(extended)]
    stuffable = g + 8 * s
    return stuffable + UNSTUFFED_TRAILER_BITS + (stuffable - 1) // 4


def frame_time_s(n_data_bytes: int, *, extended: bool = False, bitrate_bps: float) -> float:
    """Worst-case transmission time C of one frame in seconds: ``frame_bits · τ_bit``."""
    rate = check_positive("bitrate_bps", bitrate_bps)
    return frame_bits(n_data_bytes, extended=extended) / rate


def bit_time_s(bitrate_bps: float) -> float:
    """τ_bit = 1 / bit rate, in seconds."""
    return 1.0 / check_positive("bitrate_bps", bitrate_bps)
