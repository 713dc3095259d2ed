"""Network-delay processes: where the closed loop's τsc_k and τca_k come from (docs/method.md §4).

Every process satisfies the small :class:`DelayProcess` protocol: a declared support
``[tau_min_s, tau_max_s]`` and ``sample(rng, n_runs, n_messages)`` returning an array of shape
``(n_runs, n_messages)`` of delays in seconds, one row per Monte Carlo run, one column per message
(in sending order). A lost message is ``np.inf`` (never delivered, docs/method.md §4) and is not
part of the support. Randomness comes only from the generator passed in, so a seed reproduces the
samples.

Truncation at ``tau_max_s`` is by *conditioning* (inverse CDF of the distribution restricted to
its support, never clipping), so a truncated process has no atom at ``tau_max_s`` and its exact
CDF is ``(F(t) − F(lo)) / (F(hi) − F(lo))``; the KS tests use that CDF.
"""

from __future__ import annotations

import csv
import dataclasses
import inspect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy import special

from ncsverify._textfile import MIB, read_text_file
from ncsverify._validation import (
    check_array,
    check_choice,
    check_finite,
    check_in_range,
    check_int,
    check_known_keys,
    check_nonnegative,
    check_positive,
)
from ncsverify.errors import ConfigError, ConformanceError
from ncsverify.registry import Entry, Registry, Setting
from ncsverify.usercode import has_entry_point, is_reference, load_entry_point, load_object

_INITIAL_STATES = ("stationary", "good", "bad")
# A trace of 10**6 messages is ~20 MiB of CSV; the bound only stops a wrong file from being read.
MAX_TRACE_FILE_BYTES = 64 * MIB


@runtime_checkable
class DelayProcess(Protocol):
    """A source of per-message network delays.

    Attributes
    ----------
    tau_min_s, tau_max_s : float
        Declared support of the delivered (finite) delays, seconds.
    """

    @property
    def tau_min_s(self) -> float: ...

    @property
    def tau_max_s(self) -> float: ...

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        """Delays, seconds, shape (n_runs, n_messages); ``np.inf`` marks a lost message."""
        ...


def _fail(what: str, message: str) -> None:
    raise ConformanceError(f"{what}: {message}")


def check_delay_process(
    process: Any, *, n_runs: int = 8, n_messages: int = 200, seed: int = 0
) -> None:
    """Raise :class:`~ncsverify.errors.ConformanceError` unless ``process`` keeps the
    :class:`DelayProcess` protocol: the members, a finite declared support ``0 <= tau_min_s <=
    tau_max_s``, ``sample`` of shape ``(n_runs, n_messages)`` (also for 0 messages), floats
    without NaN, every delivered delay inside the declared support (``inf`` = lost), and the
    same delays for the same seed whatever numpy's global state (randomness only from the
    Generator passed in, docs/develop.md rule 6).

    Re-exported by ``ncsverify.testing``; a user delay process named by a campaign is checked
    with it when it is first built (:func:`delay_entry_of`).
    """
    what = f"check_delay_process({type(process).__name__})"
    for name in ("tau_min_s", "tau_max_s", "sample"):
        if not hasattr(process, name):
            _fail(what, f"missing the DelayProcess member {name!r}")
    lo, hi = float(process.tau_min_s), float(process.tau_max_s)
    if not (0.0 <= lo <= hi < np.inf):
        _fail(what, f"needs 0 <= tau_min_s <= tau_max_s < inf, got {lo}, {hi}")
    d = np.asarray(process.sample(np.random.default_rng(seed), n_runs, n_messages))
    if d.shape != (n_runs, n_messages):
        _fail(what, f"sample(rng, {n_runs}, {n_messages}) must have shape "
                    f"({n_runs}, {n_messages}), got {d.shape}")  # fmt: skip
    if not np.issubdtype(d.dtype, np.floating):
        _fail(what, f"delays must be floats (seconds; inf = lost), got dtype {d.dtype}")
    if np.isnan(d).any():
        _fail(what, "delays contain NaN (use inf for a lost message)")
    delivered = d[np.isfinite(d)]
    if (d == -np.inf).any() or (delivered < lo).any() or (delivered > hi).any():
        bad = d[(d == -np.inf) | (np.isfinite(d) & ((d < lo) | (d > hi)))][0]
        _fail(what, f"the delay {bad} s is outside the declared [tau_min_s, tau_max_s] = "
                    f"[{lo}, {hi}]")  # fmt: skip
    # The legacy global state is moved on purpose: a process that draws from it (instead of
    # the Generator passed in) then gives other delays for the same seed.
    state = np.random.get_state()  # noqa: NPY002
    try:
        np.random.seed((seed + 1) % 2**32)  # noqa: NPY002 (the legacy seed is 32-bit)
        again = np.asarray(process.sample(np.random.default_rng(seed), n_runs, n_messages))
    finally:
        np.random.set_state(state)  # noqa: NPY002
    if not np.array_equal(again, d):
        _fail(what, f"sample gave other delays for the same seed {seed}: draw only from the "
                    f"Generator passed in")  # fmt: skip
    empty = np.asarray(process.sample(np.random.default_rng(seed), n_runs, 0))
    if empty.shape != (n_runs, 0):
        _fail(what, f"sample(rng, {n_runs}, 0) must have shape ({n_runs}, 0), got {empty.shape}")


def _check_process(name: str, value: Any) -> None:
    if not isinstance(value, DelayProcess):
        raise ConfigError(f"{name} must be a DelayProcess, got {value!r}")


def _check_counts(n_runs: int, n_messages: int) -> tuple[int, int]:
    return check_int("n_runs", n_runs, minimum=0), check_int("n_messages", n_messages, minimum=0)


@dataclass(frozen=True, slots=True, kw_only=True)
class ConstantDelay:
    """Every message takes exactly ``delay_s`` seconds."""

    delay_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "delay_s", check_nonnegative("delay_s", self.delay_s))

    @property
    def tau_min_s(self) -> float:
        return self.delay_s

    @property
    def tau_max_s(self) -> float:
        return self.delay_s

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        """P(delay ≤ t)."""
        return (np.asarray(t_s, dtype=float) >= self.delay_s).astype(float)

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        n_runs, n_messages = _check_counts(n_runs, n_messages)
        return np.full((n_runs, n_messages), self.delay_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class UniformDelay:
    """i.i.d. uniform delays on ``[low_s, tau_max_s]`` (the paper's case: low 0, τmax = 3.4 Ts)."""

    tau_max_s: float
    low_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "tau_max_s", check_positive("tau_max_s", self.tau_max_s))
        object.__setattr__(self, "low_s", check_nonnegative("low_s", self.low_s))
        if self.low_s > self.tau_max_s:
            raise ConfigError(f"low_s must be <= tau_max_s={self.tau_max_s}, got {self.low_s}")

    @property
    def tau_min_s(self) -> float:
        return self.low_s

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        """P(delay ≤ t)."""
        width = self.tau_max_s - self.low_s
        t = np.asarray(t_s, dtype=float)
        if width == 0:
            return (t >= self.low_s).astype(float)
        return np.clip((t - self.low_s) / width, 0.0, 1.0)

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        n_runs, n_messages = _check_counts(n_runs, n_messages)
        return rng.uniform(self.low_s, self.tau_max_s, size=(n_runs, n_messages))


@dataclass(frozen=True, slots=True, kw_only=True)
class TruncatedExponentialDelay:
    """``offset_s + E`` with E exponential of mean ``scale_s``, conditioned on ≤ ``tau_max_s``.

    Sampled by the inverse of the conditioned CDF
    ``F(t) = (1 − e^{−(t−offset)/scale}) / (1 − e^{−(tau_max−offset)/scale})``.
    """

    scale_s: float
    tau_max_s: float
    offset_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale_s", check_positive("scale_s", self.scale_s))
        object.__setattr__(self, "tau_max_s", check_positive("tau_max_s", self.tau_max_s))
        object.__setattr__(self, "offset_s", check_nonnegative("offset_s", self.offset_s))
        if not self.offset_s < self.tau_max_s:
            raise ConfigError(f"offset_s must be < tau_max_s={self.tau_max_s}, got {self.offset_s}")

    @property
    def tau_min_s(self) -> float:
        return self.offset_s

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        """P(delay ≤ t) of the conditioned distribution."""
        x = np.clip(np.asarray(t_s, dtype=float), self.offset_s, self.tau_max_s) - self.offset_s
        span = (self.tau_max_s - self.offset_s) / self.scale_s
        return np.expm1(-x / self.scale_s) / np.expm1(-span)

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        n_runs, n_messages = _check_counts(n_runs, n_messages)
        u = rng.random((n_runs, n_messages))
        span = (self.tau_max_s - self.offset_s) / self.scale_s
        # 1 − u (1 − e^{−span}) = 1 + u expm1(−span); log1p keeps small spans accurate.
        x = self.offset_s - self.scale_s * np.log1p(u * np.expm1(-span))
        return np.clip(x, self.offset_s, self.tau_max_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class TruncatedGammaDelay:
    """``offset_s + G`` with G ~ Gamma(shape, scale_s), conditioned on ≤ ``tau_max_s``.

    Sampled by inverse CDF: ``G = scale · P⁻¹(shape, u · P(shape, (tau_max − offset)/scale))``
    with P the regularised lower incomplete gamma function (conditioned, not clipped).
    """

    shape: float
    scale_s: float
    tau_max_s: float
    offset_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", check_positive("shape", self.shape))
        object.__setattr__(self, "scale_s", check_positive("scale_s", self.scale_s))
        object.__setattr__(self, "tau_max_s", check_positive("tau_max_s", self.tau_max_s))
        object.__setattr__(self, "offset_s", check_nonnegative("offset_s", self.offset_s))
        if not self.offset_s < self.tau_max_s:
            raise ConfigError(f"offset_s must be < tau_max_s={self.tau_max_s}, got {self.offset_s}")
        if self._mass() < 1e-12:
            raise ConfigError(
                f"tau_max_s={self.tau_max_s} keeps less than 1e-12 of the gamma distribution's "
                f"mass (shape={self.shape}, scale_s={self.scale_s}); raise tau_max_s or lower "
                "scale_s"
            )

    def _mass(self) -> float:
        return float(special.gammainc(self.shape, (self.tau_max_s - self.offset_s) / self.scale_s))

    @property
    def tau_min_s(self) -> float:
        return self.offset_s

    def cdf(self, t_s: np.ndarray) -> np.ndarray:
        """P(delay ≤ t) of the conditioned distribution."""
        x = np.clip(np.asarray(t_s, dtype=float), self.offset_s, self.tau_max_s) - self.offset_s
        return special.gammainc(self.shape, x / self.scale_s) / self._mass()

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        n_runs, n_messages = _check_counts(n_runs, n_messages)
        u = rng.random((n_runs, n_messages)) * self._mass()
        x = self.offset_s + self.scale_s * special.gammaincinv(self.shape, u)
        return np.clip(x, self.offset_s, self.tau_max_s)


def _initial_bad_probability(p_gb: float, p_bg: float, initial: str) -> float:
    if initial == "good":
        return 0.0
    if initial == "bad":
        return 1.0
    if p_gb + p_bg == 0.0:
        raise ConfigError(
            "initial='stationary' needs p_gb + p_bg > 0 (a chain that never moves has no unique "
            "stationary law); set initial to 'good' or 'bad'"
        )
    return p_gb / (p_gb + p_bg)


def two_state_chain(
    rng: np.random.Generator,
    n_runs: int,
    n_messages: int,
    *,
    p_gb: float,
    p_bg: float,
    initial: str = "stationary",
) -> np.ndarray:
    """States of independent two-state Markov chains, one per run; True = bad.

    Parameters
    ----------
    p_gb, p_bg : float
        Per-message transition probabilities good→bad and bad→good.
    initial : {"stationary", "good", "bad"}
        Law of the first message's state; stationary is ``P(bad) = p_gb / (p_gb + p_bg)``.

    Returns
    -------
    numpy.ndarray of bool, shape (n_runs, n_messages)

    Notes
    -----
    Vectorised without a loop over messages: one uniform ``u`` per transition decides the next
    state as ``bad iff u < q(state)`` with ``q(good) = p_gb`` and ``q(bad) = 1 − p_bg``. For
    ``u < min(q)`` the next state is bad whatever the current one ("set"), for ``u ≥ max(q)`` it
    is good ("reset"), and in between it either keeps the state (``p_gb + p_bg ≤ 1``) or flips it.
    So the state is the last set/reset value XOR the parity of flips since then: a
    forward-fill and a cumulative sum, exact in distribution.
    """
    n_runs, n_messages = _check_counts(n_runs, n_messages)
    p_gb = check_in_range("p_gb", p_gb, 0.0, 1.0)
    p_bg = check_in_range("p_bg", p_bg, 0.0, 1.0)
    check_choice("initial", initial, _INITIAL_STATES)
    p_bad0 = _initial_bad_probability(p_gb, p_bg, initial)
    if n_messages == 0:
        return np.zeros((n_runs, 0), dtype=bool)
    u = rng.random((n_runs, n_messages))
    lo, hi = min(p_gb, 1.0 - p_bg), max(p_gb, 1.0 - p_bg)
    set_bad = u < lo
    reset = u >= hi
    middle = ~(set_bad | reset)
    flip = middle if p_gb > 1.0 - p_bg else np.zeros_like(middle)
    # Column 0 is the initial draw: always a set/reset event.
    set_bad[:, 0] = u[:, 0] < p_bad0
    reset[:, 0] = ~set_bad[:, 0]
    flip[:, 0] = False
    event = set_bad | reset
    cols = np.arange(n_messages)
    last = np.maximum.accumulate(np.where(event, cols, 0), axis=1)
    flips = np.cumsum(flip, axis=1)
    rows = np.arange(n_runs)[:, None]
    parity = np.bitwise_and(flips - flips[rows, last], 1)
    return set_bad[rows, last] ^ parity.astype(bool)


@dataclass(frozen=True, slots=True, kw_only=True)
class MarkovModulatedDelay:
    """Bursty delays: a two-state (good/bad) Markov chain per run picks each message's process.

    ``p_gb`` and ``p_bg`` are the per-message transition probabilities good→bad and bad→good;
    the mean burst (bad sojourn) lasts ``1/p_bg`` messages.
    """

    good: DelayProcess
    bad: DelayProcess
    p_gb: float
    p_bg: float
    initial: str = "stationary"

    def __post_init__(self) -> None:
        _check_process("good", self.good)
        _check_process("bad", self.bad)
        object.__setattr__(self, "p_gb", check_in_range("p_gb", self.p_gb, 0.0, 1.0))
        object.__setattr__(self, "p_bg", check_in_range("p_bg", self.p_bg, 0.0, 1.0))
        check_choice("initial", self.initial, _INITIAL_STATES)
        _initial_bad_probability(self.p_gb, self.p_bg, self.initial)

    @property
    def tau_min_s(self) -> float:
        return min(self.good.tau_min_s, self.bad.tau_min_s)

    @property
    def tau_max_s(self) -> float:
        return max(self.good.tau_max_s, self.bad.tau_max_s)

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        n_runs, n_messages = _check_counts(n_runs, n_messages)
        bad_state = two_state_chain(
            rng, n_runs, n_messages, p_gb=self.p_gb, p_bg=self.p_bg, initial=self.initial
        )
        return np.where(
            bad_state,
            self.bad.sample(rng, n_runs, n_messages),
            self.good.sample(rng, n_runs, n_messages),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class BernoulliLoss:
    """Each message of ``inner`` is lost independently with probability ``p_loss``."""

    inner: DelayProcess
    p_loss: float

    def __post_init__(self) -> None:
        _check_process("inner", self.inner)
        object.__setattr__(self, "p_loss", check_in_range("p_loss", self.p_loss, 0.0, 1.0))

    @property
    def tau_min_s(self) -> float:
        return self.inner.tau_min_s

    @property
    def tau_max_s(self) -> float:
        return self.inner.tau_max_s

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        n_runs, n_messages = _check_counts(n_runs, n_messages)
        delays = self.inner.sample(rng, n_runs, n_messages)
        lost = rng.random((n_runs, n_messages)) < self.p_loss
        return np.where(lost, np.inf, delays)


@dataclass(frozen=True, slots=True, kw_only=True)
class GilbertElliottLoss:
    """Bursty loss: a good/bad Markov chain per run; a message is lost with the state's probability.

    Stationary loss rate ``π_g loss_good + π_b loss_bad`` with ``π_b = p_gb / (p_gb + p_bg)``.
    """

    inner: DelayProcess
    p_gb: float
    p_bg: float
    loss_good: float = 0.0
    loss_bad: float = 1.0
    initial: str = "stationary"

    def __post_init__(self) -> None:
        _check_process("inner", self.inner)
        for name in ("p_gb", "p_bg", "loss_good", "loss_bad"):
            object.__setattr__(self, name, check_in_range(name, getattr(self, name), 0.0, 1.0))
        check_choice("initial", self.initial, _INITIAL_STATES)
        _initial_bad_probability(self.p_gb, self.p_bg, self.initial)

    @property
    def tau_min_s(self) -> float:
        return self.inner.tau_min_s

    @property
    def tau_max_s(self) -> float:
        return self.inner.tau_max_s

    @property
    def stationary_loss_rate(self) -> float:
        """Long-run fraction of lost messages."""
        pi_bad = _initial_bad_probability(self.p_gb, self.p_bg, "stationary")
        return (1.0 - pi_bad) * self.loss_good + pi_bad * self.loss_bad

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        n_runs, n_messages = _check_counts(n_runs, n_messages)
        delays = self.inner.sample(rng, n_runs, n_messages)
        bad_state = two_state_chain(
            rng, n_runs, n_messages, p_gb=self.p_gb, p_bg=self.p_bg, initial=self.initial
        )
        p = np.where(bad_state, self.loss_bad, self.loss_good)
        lost = rng.random((n_runs, n_messages)) < p
        return np.where(lost, np.inf, delays)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TraceReplay:
    """Replays a recorded delay trace (seconds; ``inf`` = lost), cyclically.

    Each run starts at an independent uniformly random index (``random_start``) or at index 0,
    and reads ``n_messages`` consecutive entries, wrapping around at the end of the trace.
    The declared support defaults to the trace's finite minimum and maximum; a wider one (e.g. the
    analysis bound of the bus the trace was recorded on) may be declared, a narrower one is an
    error.

    Constructors: :meth:`from_times` (send/receive instants), :meth:`from_csv`,
    :meth:`from_can_log` (candump ``-L`` or Vector ASC via python-can).
    """

    delays_s: np.ndarray
    tau_min_s: float = field(default=math.nan)
    tau_max_s: float = field(default=math.nan)
    random_start: bool = True

    def __post_init__(self) -> None:
        d = check_array("delays_s", self.delays_s, shape=(None,), finite=False).copy()
        if d.size == 0:
            raise ConfigError("delays_s must hold at least one delay, got an empty trace")
        if np.any(np.isnan(d)) or np.any(d == -np.inf):
            bad = int(np.flatnonzero(np.isnan(d) | (d == -np.inf))[0])
            raise ConfigError(f"delays_s[{bad}] must be a delay or inf (lost), got {d[bad]}")
        if np.any(d < 0):
            bad = int(np.flatnonzero(d < 0)[0])
            raise ConfigError(f"delays_s[{bad}] must be >= 0, got {d[bad]}")
        finite = d[np.isfinite(d)]
        if finite.size == 0:
            raise ConfigError("delays_s has no delivered message (every entry is inf)")
        d.flags.writeable = False
        object.__setattr__(self, "delays_s", d)
        lo = (
            float(finite.min())
            if math.isnan(self.tau_min_s)
            else check_nonnegative("tau_min_s", self.tau_min_s)
        )
        hi = (
            float(finite.max())
            if math.isnan(self.tau_max_s)
            else check_nonnegative("tau_max_s", self.tau_max_s)
        )
        if lo > finite.min():
            raise ConfigError(f"tau_min_s must be <= the trace minimum {finite.min()}, got {lo}")
        if hi < finite.max():
            raise ConfigError(f"tau_max_s must be >= the trace maximum {finite.max()}, got {hi}")
        object.__setattr__(self, "tau_min_s", lo)
        object.__setattr__(self, "tau_max_s", hi)
        if not isinstance(self.random_start, bool):
            raise ConfigError(f"random_start must be true or false, got {self.random_start!r}")

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        n_runs, n_messages = _check_counts(n_runs, n_messages)
        length = self.delays_s.size
        if self.random_start:
            start = rng.integers(0, length, size=(n_runs, 1))
        else:
            start = np.zeros((n_runs, 1), dtype=np.int64)
        return self.delays_s[(start + np.arange(n_messages)) % length]

    @classmethod
    def from_times(
        cls, send_s: Sequence[float], receive_s: Sequence[float], **kwargs: Any
    ) -> TraceReplay:
        """Delays ``receive − send`` per message; a NaN receive time marks a lost message."""
        send = check_array("send_s", send_s, shape=(None,))
        recv = check_array("receive_s", receive_s, shape=(send.size,), finite=False)
        lost = np.isnan(recv)
        if np.any(np.isinf(recv)):
            bad = int(np.flatnonzero(np.isinf(recv))[0])
            raise ConfigError(f"receive_s[{bad}] must be a time or NaN (lost), got {recv[bad]}")
        delays = np.where(lost, np.inf, recv - send)
        early = np.flatnonzero(~lost & (delays < 0))
        if early.size:
            i = int(early[0])
            raise ConfigError(
                f"receive_s[{i}]={recv[i]} is before send_s[{i}]={send[i]}: a message cannot "
                "arrive before it is sent"
            )
        return cls(delays_s=delays, **kwargs)

    @classmethod
    def from_csv(
        cls,
        path: str | Path,
        *,
        delay_column: str | None = None,
        send_column: str = "send_s",
        receive_column: str = "receive_s",
        **kwargs: Any,
    ) -> TraceReplay:
        """Load a CSV with a header row, times in seconds.

        Either a ``delay_column`` (an empty cell or ``inf`` = lost) or send/receive columns (an
        empty receive cell = lost). Errors name the file, line and column.
        """
        path = Path(path)
        text = read_text_file(path, what="delay trace", max_bytes=MAX_TRACE_FILE_BYTES)
        reader = csv.DictReader(text.splitlines())
        header = reader.fieldnames or []
        wanted = [delay_column] if delay_column is not None else [send_column, receive_column]
        for col in wanted:
            if col not in header:
                # The header is file content: only its size is reported, never its text.
                raise ConfigError(
                    f"{path} line 1: no column {col!r} among the header's {len(header)} columns"
                )

        def number(row: dict, col: str, line: int, *, empty: float) -> float:
            cell = (row.get(col) or "").strip()
            if not cell:
                return empty
            try:
                return float(cell)
            except ValueError:
                raise ConfigError(f"{path} line {line}: {col} must be a number") from None

        sends, recvs, delays = [], [], []
        for line, row in enumerate(reader, start=2):
            if delay_column is not None:
                delays.append(number(row, delay_column, line, empty=math.inf))
                if math.isnan(delays[-1]) or delays[-1] < 0:
                    raise ConfigError(
                        f"{path} line {line}: {delay_column} must be >= 0 or empty, "
                        f"got {delays[-1]}"
                    )
            else:
                sends.append(number(row, send_column, line, empty=math.nan))
                recvs.append(number(row, receive_column, line, empty=math.nan))
                if math.isnan(sends[-1]):
                    raise ConfigError(f"{path} line {line}: {send_column} is empty")
                if recvs[-1] < sends[-1]:
                    raise ConfigError(
                        f"{path} line {line}: {receive_column}={recvs[-1]} is before "
                        f"{send_column}={sends[-1]}"
                    )
        if delay_column is not None:
            return cls(delays_s=np.array(delays, dtype=float), **kwargs)
        return cls.from_times(sends, recvs, **kwargs)

    @classmethod
    def from_can_log(
        cls,
        path: str | Path,
        *,
        can_id: int,
        send_channel: str | int,
        receive_channel: str | int,
        **kwargs: Any,
    ) -> TraceReplay:
        """Delays of one CAN identifier logged on two channels (python-can ``LogReader``).

        The log (candump ``-L`` ``.log``, Vector ``.asc``, or any format python-can reads) must
        see the same frame twice: on ``send_channel`` where it leaves the sender (e.g. the
        sender's own tx echo, or the upstream side of a gateway) and on ``receive_channel`` where
        it reaches the receiver. Definition: each send-channel frame with identifier ``can_id``
        is matched to the first later receive-channel frame with the same identifier and data
        bytes before the next send-channel frame of that identifier; delay = receive timestamp −
        send timestamp. An unmatched send-channel frame is lost (``inf``). A single-channel log
        cannot give delays (one bus sees a frame at one instant) and is rejected.
        """
        try:
            import can
        except ImportError as exc:  # pragma: no cover - python-can is in the 'can' extra
            from ncsverify.errors import EnvironmentProblem

            raise EnvironmentProblem(
                "reading CAN logs needs python-can: pip install 'ncsverify[can]'"
            ) from exc
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such CAN log file")
        send_ch, recv_ch = str(send_channel), str(receive_channel)
        if send_ch == recv_ch:
            raise ConfigError("send_channel and receive_channel must differ, got the same channel")
        try:
            frames = [
                (float(m.timestamp), str(m.channel), bytes(m.data))
                for m in can.LogReader(path)
                if m.arbitration_id == can_id and not m.is_error_frame and not m.is_remote_frame
            ]
        except (ValueError, IndexError) as exc:
            raise ConfigError(f"{path}: cannot parse CAN log: {exc}") from exc
        channels = {ch for _, ch, _ in frames}
        for label, ch in (("send_channel", send_ch), ("receive_channel", recv_ch)):
            if ch not in channels:
                raise ConfigError(
                    f"{path}: {label}={ch!r} has no frame with can_id {can_id:#x}; "
                    f"channels seen: {sorted(channels)}"
                )
        delays: list[float] = []
        open_send: tuple[float, bytes] | None = None
        for stamp, ch, data in sorted(frames, key=lambda f: f[0]):
            if ch == send_ch:
                if open_send is not None:
                    delays.append(math.inf)  # the previous one never arrived
                open_send = (stamp, data)
            elif ch == recv_ch and open_send is not None and data == open_send[1]:
                delays.append(stamp - open_send[0])
                open_send = None
        if open_send is not None:
            delays.append(math.inf)
        return cls(delays_s=np.array(delays, dtype=float), **kwargs)


@dataclass(frozen=True, slots=True, kw_only=True)
class ChannelDelays:
    """Separate sensor→controller (``sc``) and controller→actuator (``ca``) delay processes."""

    sc: DelayProcess
    ca: DelayProcess

    def __post_init__(self) -> None:
        _check_process("sc", self.sc)
        _check_process("ca", self.ca)

    def sample(
        self, rng: np.random.Generator, n_runs: int, n_messages: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(tau_sc, tau_ca)``, each (n_runs, n_messages) seconds; sc drawn first, independent."""
        return self.sc.sample(rng, n_runs, n_messages), self.ca.sample(rng, n_runs, n_messages)


# --------------------------------------------------------------------------------------------
# Factory from tagged mappings (campaign files)

_NESTED = {"good", "bad", "inner"}


def _build(cls: type, config: Mapping[str, Any], where: str, **overrides: Any) -> Any:
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    keys = {k: v for k, v in config.items() if k != "kind"}
    check_known_keys(where, keys, names)
    required = [
        f.name
        for f in dataclasses.fields(cls)
        if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    for name in required:
        if name not in keys and name not in overrides:
            raise ConfigError(f"{where}.{name} is required (kind {config.get('kind')!r})")
    keys.update(overrides)
    try:
        return cls(**keys)
    except ConfigError as exc:
        text = str(exc)
        first = text.split(" ", 1)[0].split("[", 1)[0]
        sep = "." if first in names else ": "
        raise ConfigError(f"{where}{sep}{text}") from None


def _nested(config: Mapping[str, Any], key: str, where: str, base_dir: Path | None) -> DelayProcess:
    if key not in config:
        raise ConfigError(f"{where}.{key} is required (kind {config.get('kind')!r})")
    return delay_process_from_config(config[key], where=f"{where}.{key}", base_dir=base_dir)


def _trace_from_config(config: Mapping[str, Any], where: str, base_dir: Path | None) -> TraceReplay:
    keys = dict(config)
    keys.pop("kind")
    check_known_keys(
        where,
        keys,
        [
            "delays_s",
            "csv",
            "delay_column",
            "send_column",
            "receive_column",
            "tau_min_s",
            "tau_max_s",
            "random_start",
        ],
    )
    source = [k for k in ("delays_s", "csv") if k in keys]
    if len(source) != 1:
        raise ConfigError(
            f"{where} needs exactly one of 'delays_s' or 'csv', got {source or 'none'}"
        )
    kwargs = {k: keys[k] for k in ("tau_min_s", "tau_max_s", "random_start") if k in keys}
    try:
        if "delays_s" in keys:
            values = [math.inf if v in ("inf", "lost") else v for v in keys["delays_s"]]
            # A list: TraceReplay's own check converts it and names a bad entry.
            return TraceReplay(delays_s=values, **kwargs)  # type: ignore[arg-type]
        path = Path(keys["csv"])
        if base_dir is not None and not path.is_absolute():
            path = base_dir / path
        columns = {
            k: keys[k] for k in ("delay_column", "send_column", "receive_column") if k in keys
        }
        return TraceReplay.from_csv(path, **columns, **kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _can_bus_from_config(config: Mapping[str, Any], where: str, base_dir: Path | None) -> Any:
    from ncsverify.network.can_bus import BusDelayProcess, Interferer
    from ncsverify.network.can_config import load_message_set

    keys = dict(config)
    keys.pop("kind")
    check_known_keys(where, keys, ["bus", "message", "bitrate_bps", "interferer", "jitter"])
    for name in ("bus", "message"):
        if name not in keys:
            raise ConfigError(f"{where}.{name} is required (kind 'can_bus')")
    path = Path(keys["bus"])
    if base_dir is not None and not path.is_absolute():
        path = base_dir / path
    message_set = load_message_set(path)
    interferer = None
    if "interferer" in keys:
        interferer = _build(Interferer, keys["interferer"], f"{where}.interferer")
    try:
        return BusDelayProcess(
            message_set=message_set,
            message=keys["message"],
            bitrate_bps=keys.get("bitrate_bps"),
            interferer=interferer,
            jitter=keys.get("jitter", "random"),
        )
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def setting_check(key: str) -> Any:
    """The check of a number in a delay table, by its key's name (seconds, probabilities, bit
    rates): ``tau_max_s`` > 0, other ``*_s`` >= 0, ``p_*``/``loss_*``/``probability`` in [0, 1],
    ``*_bps`` > 0, anything else finite. The campaign schema applies it to every sampled value
    of a delay table before the process itself is built."""
    if key == "tau_max_s":
        return check_positive
    if key.endswith("_s"):
        return check_nonnegative
    if key.startswith(("p_", "loss_")) or key == "probability":
        return lambda name, value: check_in_range(name, value, 0.0, 1.0)
    if key.endswith("_bps"):
        return check_positive
    return check_finite


def _field_settings(cls: type, *, nested: tuple[str, ...] = ()) -> tuple[Setting, ...]:
    """The settings schema of a process built from its dataclass fields (nested processes are
    tables of their own)."""
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        out.append(
            Setting(
                key=f.name, check=setting_check(f.name), required=required,
                default=None if required else f.default, sampled=f.name not in nested,
            )
        )  # fmt: skip
    return tuple(out)


def _simple(cls: type) -> Any:
    def build(config: Mapping[str, Any], where: str, base: Path | None) -> DelayProcess:
        return _build(cls, config, where)

    return build


def _markov(config: Mapping[str, Any], where: str, base: Path | None) -> DelayProcess:
    rest = {k: v for k, v in config.items() if k not in ("good", "bad")}
    check_known_keys(where, config, ["kind", "good", "bad", "p_gb", "p_bg", "initial"])
    return _build(
        MarkovModulatedDelay,
        rest,
        where,
        good=_nested(config, "good", where, base),
        bad=_nested(config, "bad", where, base),
    )


def _loss(cls: type) -> Any:
    def build(config: Mapping[str, Any], where: str, base: Path | None) -> DelayProcess:
        check_known_keys(where, config, ["kind", *(f.name for f in dataclasses.fields(cls))])
        rest = {k: v for k, v in config.items() if k != "inner"}
        return _build(cls, rest, where, inner=_nested(config, "inner", where, base))

    return build


def _as_given(name: str, value: Any) -> Any:
    # Files, names and nested tables: the process validates them when it is built.
    return value


_TRACE_SETTINGS = (
    Setting(key="delays_s", check=_as_given, is_list=True, sampled=False,
            doc='the delays, seconds ("inf" or "lost" = lost); or csv'),
    Setting(key="csv", check=_as_given, sampled=False, doc="a CSV file of delays"),
    Setting(key="delay_column", check=_as_given, sampled=False, doc="column of delays, s"),
    Setting(key="send_column", check=_as_given, sampled=False, doc="column of send times, s"),
    Setting(key="receive_column", check=_as_given, sampled=False,
            doc="column of receive times, s"),
    Setting(key="tau_min_s", check=check_nonnegative, doc="declared least delay, s"),
    Setting(key="tau_max_s", check=check_positive, doc="declared bound, s"),
    Setting(key="random_start", check=_as_given, default=True, sampled=False,
            doc="start each run at a random offset"),
)  # fmt: skip
_CAN_SETTINGS = (
    Setting(key="bus", check=_as_given, required=True, sampled=False,
            doc="bus file (.toml or .dbc)"),
    Setting(key="message", check=_as_given, required=True, sampled=False,
            doc="the message carrying this channel"),
    Setting(key="bitrate_bps", check=check_positive, doc="bit rate (default: the bus file's)"),
    Setting(key="interferer", check=_as_given, sampled=False,
            doc="{period_s, probability, can_id, n_bytes, …}"),
    Setting(key="jitter", check=_as_given, default="random", sampled=False,
            doc="release jitter of the senders"),
)  # fmt: skip

# Tables whose process was built and checked (check_delay_process) in this process, by kind and
# table, so the runs sharing a table pay for the check once; the oldest are forgotten beyond
# _CHECKED_MAX (runs with sampled delay parameters each have a table of their own).
_CHECKED: dict[tuple[str, str], None] = {}
_CHECKED_MAX = 4096


def _signature_settings(where: str, name: str, obj: Any) -> tuple[Setting, ...]:
    """The settings of a process factory that is not a dataclass: its keyword parameters
    (required where they have no default), each checked by its key's name
    (:func:`setting_check`)."""
    try:
        params = inspect.signature(obj).parameters.values()
    except (TypeError, ValueError) as exc:
        raise ConfigError(
            f"{where} = {name!r}: cannot read the factory's parameters ({exc})"
        ) from exc
    out = []
    for p in params:
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD, p.POSITIONAL_ONLY):
            continue
        required = p.default is inspect.Parameter.empty
        out.append(Setting(key=p.name, check=setting_check(p.name), required=required,
                           default=None if required else p.default))  # fmt: skip
    return tuple(out)


def delay_entry_of(where: str, name: str, obj: Any) -> Entry:
    """The :data:`DELAY_PROCESSES` entry named ``name`` for a user object: an :class:`Entry`
    (its factory as given), or a process class or factory whose keyword arguments are the
    channel table's keys besides ``kind`` (the fields of a dataclass class, else the keyword
    parameters). Either way the process it builds is checked with
    :func:`check_delay_process` the first time a table builds it (a failure is a ConfigError
    naming the key); its numbers are checked by their keys' names (:func:`setting_check`)."""
    if isinstance(obj, Entry):
        inner = obj.factory
        settings = obj.settings
        label = obj.label
    elif callable(obj):
        settings = (_field_settings(obj) if isinstance(obj, type) and dataclasses.is_dataclass(obj)
                    else _signature_settings(where, name, obj))  # fmt: skip
        label = f"user delay process {name}"
        keys = [s.key for s in settings]
        required = [s.key for s in settings if s.required]

        def inner(config: Mapping[str, Any], at: str, base: Path | None) -> Any:
            values = {k: v for k, v in config.items() if k != "kind"}
            check_known_keys(at, values, keys)
            for key in required:
                if key not in values:
                    raise ConfigError(f"{at}.{key} is required (kind {name!r})")
            try:
                return obj(**values)
            except ConfigError as exc:
                raise ConfigError(f"{at}: {exc}") from None
            except Exception as exc:  # the user's constructor raised
                raise ConfigError(
                    f"{at}.kind = {name!r}: building the delay process raised "
                    f"{type(exc).__name__}: {exc}"
                ) from exc
    else:
        raise ConfigError(f"{where} = {name!r}: expected a delay process class, a factory or an "
                          f"Entry, got {type(obj).__name__}")  # fmt: skip

    def factory(config: Mapping[str, Any], at: str, base: Path | None) -> DelayProcess:
        process = inner(config, at, base)
        key = (name, repr(sorted(config.items(), key=lambda kv: str(kv[0]))))
        if key not in _CHECKED:
            try:
                check_delay_process(process)
            except ConformanceError as exc:
                raise ConfigError(f"{at}.kind = {name!r}: {exc}") from None
            except Exception as exc:  # its sample raised
                raise ConfigError(
                    f"{at}.kind = {name!r}: sampling the delay process raised "
                    f"{type(exc).__name__}: {exc}"
                ) from exc
            if len(_CHECKED) >= _CHECKED_MAX:
                del _CHECKED[next(iter(_CHECKED))]
            _CHECKED[key] = None
        return process

    return Entry(name=name, label=label, unit="s", factory=factory, settings=settings)


def _user_delay(where: str, name: str) -> Entry | None:
    """The entry of a user delay process a campaign names (``ncsverify.usercode``, the trust
    boundary): a ``"package.module:attribute"`` reference or an installed ``ncsverify.delays``
    entry point; None when ``name`` is neither (then it is an unknown kind)."""
    if is_reference(name):
        obj = load_object(where, name)
    elif has_entry_point("ncsverify.delays", name):
        obj = load_entry_point(where, "ncsverify.delays", name)
    else:
        return None
    return delay_entry_of(where, name, obj)


#: Delay process kinds: what ``network.<channel>.kind`` accepts (seconds throughout);
#: ``factory(config, where, base_dir)`` -> the process.
DELAY_PROCESSES: Registry[Entry] = Registry(
    "delay process kind",
    (
        Entry(name="constant", label="constant delay", unit="s", factory=_simple(ConstantDelay),
              settings=_field_settings(ConstantDelay)),
        Entry(name="uniform", label="uniform delay", unit="s", factory=_simple(UniformDelay),
              settings=_field_settings(UniformDelay)),
        Entry(name="truncated_exponential", label="truncated exponential delay", unit="s",
              factory=_simple(TruncatedExponentialDelay),
              settings=_field_settings(TruncatedExponentialDelay)),
        Entry(name="truncated_gamma", label="truncated gamma delay", unit="s",
              factory=_simple(TruncatedGammaDelay),
              settings=_field_settings(TruncatedGammaDelay)),
        Entry(name="markov_modulated", label="Markov-modulated delay (good/bad)", unit="s",
              factory=_markov,
              settings=_field_settings(MarkovModulatedDelay, nested=("good", "bad"))),
        Entry(name="bernoulli_loss", label="Bernoulli message loss", unit="s",
              factory=_loss(BernoulliLoss),
              settings=_field_settings(BernoulliLoss, nested=("inner",))),
        Entry(name="gilbert_elliott_loss", label="Gilbert–Elliott burst loss", unit="s",
              factory=_loss(GilbertElliottLoss),
              settings=_field_settings(GilbertElliottLoss, nested=("inner",))),
        Entry(name="trace", label="recorded delay trace", unit="s", factory=_trace_from_config,
              settings=_TRACE_SETTINGS),
        Entry(name="can_bus", label="CAN bus simulation", unit="s",
              factory=_can_bus_from_config, settings=_CAN_SETTINGS),
    ),
    resolve=_user_delay,
)  # fmt: skip


def delay_process_from_config(
    config: Mapping[str, Any], *, where: str = "delay", base_dir: str | Path | None = None
) -> DelayProcess:
    """A delay process from a tagged mapping: ``{"kind": "uniform", "tau_max_s": 0.017}``.

    ``kind`` is a name in :data:`DELAY_PROCESSES`, whose entries list each kind's keys
    (``python -m ncsverify validate`` prints the choices on a wrong kind); nested processes
    (``good``, ``bad``, ``inner``) are tables of the same form. Errors are :class:`ConfigError`
    naming the key path (``where`` prefix) and the value. ``base_dir`` resolves relative file
    paths (the campaign file's folder).
    """
    if not isinstance(config, Mapping):
        raise ConfigError(f"{where} must be a table with a 'kind' key, got {config!r}")
    if "kind" not in config:
        raise ConfigError(f"{where}.kind is required; one of {list(DELAY_PROCESSES)}")
    entry = DELAY_PROCESSES.get(f"{where}.kind", config["kind"])
    base = Path(base_dir) if base_dir is not None else None
    return entry.factory(config, where, base)


def channel_delays_from_config(
    config: Mapping[str, Any], *, where: str = "delays", base_dir: str | Path | None = None
) -> ChannelDelays:
    """``{"sc": {…}, "ca": {…}}`` → :class:`ChannelDelays` (each by delay_process_from_config)."""
    if not isinstance(config, Mapping):
        raise ConfigError(f"{where} must be a table with keys 'sc' and 'ca', got {config!r}")
    check_known_keys(where, config, ["sc", "ca"])
    for key in ("sc", "ca"):
        if key not in config:
            raise ConfigError(f"{where}.{key} is required (the {key} channel's delay process)")
    return ChannelDelays(
        sc=delay_process_from_config(config["sc"], where=f"{where}.sc", base_dir=base_dir),
        ca=delay_process_from_config(config["ca"], where=f"{where}.ca", base_dir=base_dir),
    )
