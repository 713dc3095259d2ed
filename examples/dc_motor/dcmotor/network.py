"""The project's own delay process: messages on a loaded CAN link.

A message waits for the frame on the wire to finish (uniform in ``[0, frame_s]``), then behind
the higher-priority frames queued before it (each of ``max_queued`` others is queued with
probability ``p_busy``, independently per message), then takes ``frame_s`` itself. So every
delay lies in ``[frame_s, (max_queued + 2) frame_s]``, the support it declares. The campaign
names it ``kind = "dcmotor.network:CanLink"`` (or ``"can-link"``, its ``ncsverify.delays``
entry point, once the package is installed); its fields are the channel table's keys.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True, kw_only=True)
class CanLink:
    """Delays of one message stream on a loaded CAN link (module docstring), seconds."""

    frame_s: float = 0.00025  # a 125-bit frame at 500 kbit/s
    max_queued: int = 16
    p_busy: float = 0.5

    def __post_init__(self) -> None:
        if not self.frame_s > 0:
            raise ValueError(f"frame_s must be > 0, got {self.frame_s}")
        if int(self.max_queued) != self.max_queued or self.max_queued < 0:
            raise ValueError(f"max_queued must be a whole number >= 0, got {self.max_queued}")
        object.__setattr__(self, "max_queued", int(self.max_queued))

    @property
    def tau_min_s(self) -> float:
        return self.frame_s

    @property
    def tau_max_s(self) -> float:
        return (self.max_queued + 2) * self.frame_s

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        """(n_runs, n_messages) delays, seconds, from ``rng`` only."""
        size = (n_runs, n_messages)
        residual = rng.uniform(0.0, self.frame_s, size=size)
        queued = rng.binomial(self.max_queued, self.p_busy, size=size)
        return self.frame_s * (1.0 + queued) + residual
