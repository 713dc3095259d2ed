"""Encodings of a candidate as a short vector z in [0, 1]^dim (thousands of messages × 2 channels
are too many dimensions to search raw).

Every encoding starts with the design coordinates (:attr:`SearchSpace.dims`) and then encodes
the two channels' delay and loss sequences:

* :class:`Segments` (``segments``): each channel's horizon is cut into S equal segments with one
  delay coordinate each (piecewise-constant delays) and, where the channel can lose messages, one
  loss coordinate each: the whole segment is lost when it is below the process's loss rate (so a
  uniformly drawn z loses a segment as often as the process loses a message). Refined coarse to
  fine, S = 4 → 8 → … → 64, each level's start point the previous level's best, exactly
  (:meth:`Segments.refine` repeats each coordinate: the decoded sequences are equal).
* :class:`Bursts` (``bursts``): the nominal sequence (zero delay, nothing lost) with B delay
  bursts per channel, each (start, length, level), and, where the channel can lose messages, B
  loss bursts (start, length, on; lost where on < 1/2). Lengths are log-scaled from 1 message to
  the whole horizon; overlapping delay bursts take the larger level.
* :func:`iid` (the random baseline): one coordinate per message, i.e. ``Segments`` with S = the
  number of messages; a uniform z then draws every message's delay i.i.d. uniformly over the
  support (the campaign's own process for uniform delays) and loses it with the process's rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ncsverify.errors import ConfigError
from ncsverify.falsify.space import Candidate, SearchSpace

ENCODINGS = ("segments", "bursts")
SEGMENT_LEVELS = (4, 8, 16, 32, 64)
DEFAULT_BURSTS = 3


def _bounds(n: int, segments: int) -> np.ndarray:
    """Segment boundaries 0 = b_0 < … < b_S = n, b_i = ⌊i n / S⌋: level 2S contains level S's."""
    return (np.arange(segments + 1) * n) // segments


@dataclass(frozen=True, slots=True, kw_only=True)
class Segments:
    """Piecewise-constant delays and losses on ``segments`` equal segments per channel."""

    space: SearchSpace
    segments: int

    def __post_init__(self) -> None:
        if not 1 <= self.segments <= self.space.n_messages:
            raise ConfigError(
                f"segments must be in 1..{self.space.n_messages}, got {self.segments}"
            )

    def _loss_channels(self) -> list[int]:
        return [c for c in range(2) if any(s.can_lose for s in self.space.supports[c])]

    @property
    def dim(self) -> int:
        return self.space.n_dims + self.segments * (2 + len(self._loss_channels()))

    def decode(self, z: np.ndarray) -> Candidate:
        z = np.clip(np.asarray(z, dtype=float), 0.0, 1.0)
        if z.shape != (self.dim,):
            raise ConfigError(f"z must have shape ({self.dim},), got {z.shape}")
        n, S, nd = self.space.n_messages, self.segments, self.space.n_dims
        design = z[:nd]
        lengths = np.diff(_bounds(n, S))
        delay = np.stack([np.repeat(z[nd + c * S : nd + (c + 1) * S], lengths) for c in range(2)])
        lost = np.zeros((2, n), dtype=bool)
        offset = nd + 2 * S
        for c in self._loss_channels():
            rate = self.space.support(design, c).loss_rate
            lost[c] = np.repeat(z[offset : offset + S] < rate, lengths)
            offset += S
        return Candidate(design_u=design, delay_u=delay, lost=lost)

    def refine(self, z: np.ndarray) -> tuple[Segments, np.ndarray]:
        """The encoding with twice the segments and the point decoding to the same candidate."""
        finer = Segments(space=self.space, segments=min(2 * self.segments, self.space.n_messages))
        if finer.segments != 2 * self.segments:
            raise ConfigError("cannot refine beyond one segment per message")
        nd, S = self.space.n_dims, self.segments
        parts = [z[:nd]]
        for k in range(2 + len(self._loss_channels())):
            parts.append(np.repeat(z[nd + k * S : nd + (k + 1) * S], 2))
        return finer, np.concatenate(parts)


def iid(space: SearchSpace) -> Segments:
    """One coordinate per message: the random baseline's encoding."""
    return Segments(space=space, segments=space.n_messages)


@dataclass(frozen=True, slots=True, kw_only=True)
class Bursts:
    """Nominal sequences with ``bursts`` delay bursts (and loss bursts) per channel."""

    space: SearchSpace
    bursts: int = DEFAULT_BURSTS

    def _loss_channels(self) -> list[int]:
        return [c for c in range(2) if any(s.can_lose for s in self.space.supports[c])]

    @property
    def dim(self) -> int:
        return self.space.n_dims + 3 * self.bursts * (2 + len(self._loss_channels()))

    def _span(self, start: float, length: float) -> slice:
        n = self.space.n_messages
        first = min(int(start * n), n - 1)
        count = max(1, round(float(np.exp(length * np.log(n)))))
        return slice(first, min(n, first + count))

    def decode(self, z: np.ndarray) -> Candidate:
        z = np.clip(np.asarray(z, dtype=float), 0.0, 1.0)
        if z.shape != (self.dim,):
            raise ConfigError(f"z must have shape ({self.dim},), got {z.shape}")
        n, nd, B = self.space.n_messages, self.space.n_dims, self.bursts
        delay = np.zeros((2, n))
        lost = np.zeros((2, n), dtype=bool)
        k = nd
        for c in range(2):
            for _ in range(B):
                start, length, level = z[k : k + 3]
                span = self._span(start, length)
                delay[c, span] = np.maximum(delay[c, span], level)
                k += 3
        for c in self._loss_channels():
            for _ in range(B):
                start, length, on = z[k : k + 3]
                if on < 0.5:
                    lost[c, self._span(start, length)] = True
                k += 3
        return Candidate(design_u=z[:nd], delay_u=delay, lost=lost)


Encoding = Segments | Bursts
