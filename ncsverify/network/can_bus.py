"""Discrete-event simulation of one CAN bus (TrueTime CSMA/AMP semantics, docs/method.md §7).

Semantics
---------
* Each message instance is *nominally* released at ``offset + k T`` (e.g. the sensor's sampling
  instant) and *queued* at its node ``J`` later, with ``J`` uniform on the integer ticks of
  ``[0, jitter]`` (``jitter="random"``) or 0 (``jitter="none"``).
* Transmission is non-preemptive and takes the worst-case stuffed frame time C (docs/method.md §7,
  including the 3-bit intermission), so the bus is idle again ``C`` after a frame starts.
* When the bus is idle at time ``t`` (or becomes busy again after idling, at the first queueing
  instant ``t``), every frame queued before ``t + τ_bit`` takes part in arbitration: a node that
  has a frame ready during the start-of-frame bit still joins. This one-bit window is exactly
  the ``+ τ_bit`` term of Davis et al. (2007), so the analysis bounds this simulation.
* Arbitration is won by the highest-priority (lowest identifier) *head-of-queue* frame over all
  nodes. Node queues are priority-ordered (``queue="priority"``, the assumption of the analysis)
  or FIFO (``queue="fifo"``, which can cause priority inversion the analysis does not bound).
* An optional :class:`Interferer` node queues a frame at the start of each of its periods with a
  given probability (the TrueTime example's disturbing node).

Time runs on the same integer nanoseconds as :mod:`ncsverify.network.can_rta`, so simulated and
analysed response times are compared exactly. A frame's response time is ``finish − nominal``
(queueing jitter, waiting and transmission): the quantity the analysis bounds and the network
delay a control message sees.
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ncsverify._validation import (
    check_choice,
    check_in_range,
    check_int,
    check_nonnegative,
    check_positive,
)
from ncsverify.errors import ConfigError
from ncsverify.network.can_rta import (
    TICKS_PER_S,
    Message,
    MessageSet,
    TickModel,
    as_message_set,
    resolve_bitrate,
    response_time_analysis,
    to_ticks,
)
from ncsverify.network.delays import ChannelDelays


@dataclass(frozen=True, slots=True, kw_only=True)
class Interferer:
    """A disturbing node: at ``offset_s + k period_s`` it queues one frame with ``probability``.

    Defaults follow the TrueTime example: identifier 0 (top priority), 8 data bytes.
    """

    period_s: float
    probability: float = 1.0
    can_id: int = 0
    n_bytes: int = 8
    extended: bool = False
    offset_s: float = 0.0
    name: str = "interferer"
    node: str = "interferer"

    def __post_init__(self) -> None:
        object.__setattr__(self, "period_s", check_positive("period_s", self.period_s))
        object.__setattr__(
            self, "probability", check_in_range("probability", self.probability, 0.0, 1.0)
        )
        object.__setattr__(self, "offset_s", check_nonnegative("offset_s", self.offset_s))
        self.as_message()  # validates can_id, n_bytes, extended, name, node

    def as_message(self) -> Message:
        """The interferer as a periodic message: the worst case (probability 1) for the analysis."""
        return Message(
            name=self.name,
            can_id=self.can_id,
            period_s=self.period_s,
            n_bytes=self.n_bytes,
            extended=self.extended,
            node=self.node,
        )


def with_interferer(
    messages: MessageSet | list[Message], interferer: Interferer | None
) -> MessageSet:
    """The message set plus the interferer (if any and if it can send), for the analysis."""
    message_set = as_message_set(messages)
    if interferer is None or interferer.probability == 0.0:
        return message_set
    return message_set.with_messages([interferer.as_message()])


@dataclass(frozen=True, slots=True, kw_only=True)
class BusTrace:
    """Every simulated frame instance; times are integer ticks of 1 ns (``TICKS_PER_S``).

    Arrays have shape (N,), one entry per transmitted instance, ordered by message (priority
    order of ``names``) and then by instance number.
    """

    names: tuple[str, ...]
    message_index: np.ndarray
    nominal_ticks: np.ndarray
    release_ticks: np.ndarray
    start_ticks: np.ndarray
    finish_ticks: np.ndarray
    bitrate_bps: float
    duration_s: float
    _slices: dict = field(repr=False, compare=False)

    @property
    def n_frames(self) -> int:
        return int(self.message_index.size)

    def _slice(self, name: str) -> slice:
        if name not in self._slices:
            raise ConfigError(f"no message named {name!r} in the trace; known: {list(self.names)}")
        return self._slices[name]

    def response_ticks(self, name: str) -> np.ndarray:
        """Response times (finish − nominal release) of every instance of ``name``, ticks, (n,)."""
        s = self._slice(name)
        return self.finish_ticks[s] - self.nominal_ticks[s]

    def response_s(self, name: str) -> np.ndarray:
        """Response times of every instance of ``name``, seconds, shape (n,)."""
        return self.response_ticks(name) / TICKS_PER_S

    def nominal_s(self, name: str) -> np.ndarray:
        """Nominal release instants of ``name``'s instances, seconds, shape (n,)."""
        return self.nominal_ticks[self._slice(name)] / TICKS_PER_S

    def worst_response_s(self) -> dict[str, float]:
        """Largest simulated response time per message, seconds (nan if it never sent)."""
        out = {}
        for name in self.names:
            r = self.response_ticks(name)
            out[name] = float(r.max()) / TICKS_PER_S if r.size else float("nan")
        return out


def _offsets_ticks(
    offsets: str | Mapping[str, float], message_set: MessageSet, model: TickModel, rng
) -> list[int]:
    if isinstance(offsets, str):
        check_choice("offsets", offsets, ["random", "zero"])
        if offsets == "zero":
            return [0] * len(model.t)
        return [int(rng.integers(0, t)) for t in model.t]
    known = set(model.names)
    for key in offsets:
        if key not in known:
            raise ConfigError(f"offsets names unknown message {key!r}; known: {sorted(known)}")
    return [
        to_ticks(check_nonnegative(f"offsets[{name!r}]", offsets.get(name, 0.0)), round_up=False)
        for name in model.names
    ]


def simulate_bus(
    messages: MessageSet | list[Message],
    duration_s: float,
    rng: np.random.Generator,
    *,
    bitrate_bps: float | None = None,
    offsets: str | Mapping[str, float] = "random",
    jitter: str = "random",
    interferer: Interferer | None = None,
    queue: str = "priority",
) -> BusTrace:
    """Simulate the bus and record every frame's nominal, queueing, start and finish time.

    Parameters
    ----------
    messages : MessageSet or list of Message
        The periodic messages (nodes from ``Message.node``).
    duration_s : float
        Instances nominally released in ``[0, duration_s)`` are simulated until all are sent.
    rng : numpy.random.Generator
        Source of offsets, jitters and interferer draws (in that order).
    bitrate_bps : float, optional
        Defaults to the set's.
    offsets : {"random", "zero"} or mapping name -> seconds
        First nominal release of each message: uniform on ``[0, T)``, all 0 (synchronous start),
        or given (missing names: 0).
    jitter : {"random", "none"}
        Queueing jitter per instance: uniform on ``[0, J]`` ticks, or 0.
    interferer : Interferer, optional
        A disturbing node (not part of ``messages``); its frames appear in the trace too.
    queue : {"priority", "fifo"}
        Order of each node's transmit queue.

    Returns
    -------
    BusTrace
    """
    message_set = as_message_set(messages)
    bitrate = resolve_bitrate(messages, bitrate_bps)
    duration = check_positive("duration_s", duration_s)
    check_choice("jitter", jitter, ["random", "none"])
    check_choice("queue", queue, ["priority", "fifo"])
    full = with_interferer(message_set, interferer)
    model = TickModel.build(full, bitrate)
    horizon = to_ticks(duration, round_up=True)

    base_model = TickModel.build(message_set, bitrate)
    base_offsets = _offsets_ticks(offsets, message_set, base_model, rng)
    offset_of = dict(zip(base_model.names, base_offsets, strict=True))
    if interferer is not None and interferer.name in offset_of:
        raise ConfigError(f"interferer.name {interferer.name!r} is also a message name")

    per_msg_nominal: list[np.ndarray] = []
    per_msg_release: list[np.ndarray] = []
    for idx, name in enumerate(model.names):
        period = model.t[idx]
        if interferer is not None and name == interferer.name:
            first = to_ticks(interferer.offset_s, round_up=False)
        else:
            first = offset_of[name]
        nominal = np.arange(first, horizon, period, dtype=np.int64)
        rel = nominal
        if jitter == "random" and model.j[idx] > 0:
            rel = nominal + rng.integers(0, model.j[idx] + 1, size=nominal.size, dtype=np.int64)
        per_msg_nominal.append(nominal)
        per_msg_release.append(rel)
    if interferer is not None and interferer.probability > 0.0:
        k = model.names.index(interferer.name)
        keep = rng.random(per_msg_nominal[k].size) < interferer.probability
        per_msg_nominal[k] = per_msg_nominal[k][keep]
        per_msg_release[k] = per_msg_release[k][keep]

    counts = [a.size for a in per_msg_nominal]
    nominal = np.concatenate(per_msg_nominal)
    release = np.concatenate(per_msg_release)
    rank = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    nodes = [m.node for m in full.messages]
    node_ids = {n: i for i, n in enumerate(dict.fromkeys(nodes))}
    node_of_rank = [node_ids[n] for n in nodes]
    start, finish = _run_events(
        release, rank, model.c, model.tau_bit, node_of_rank, len(node_ids), queue
    )
    bounds = np.concatenate([[0], np.cumsum(counts)])
    slices = {name: slice(int(bounds[i]), int(bounds[i + 1])) for i, name in enumerate(model.names)}
    return BusTrace(
        names=model.names,
        message_index=rank,
        nominal_ticks=nominal,
        release_ticks=release,
        start_ticks=start,
        finish_ticks=finish,
        bitrate_bps=bitrate,
        duration_s=duration,
        _slices=slices,
    )


def _run_events(
    release: np.ndarray,
    rank: np.ndarray,
    c: tuple[int, ...],
    tau: int,
    node_of_rank: list[int],
    n_nodes: int,
    queue: str,
) -> tuple[np.ndarray, np.ndarray]:
    """The event loop: returns start and finish ticks per instance (same order as ``release``)."""
    n = release.size
    order = np.lexsort((rank, release))  # queueing order; ties by priority
    rel_sorted = release[order].tolist()
    rank_sorted = rank[order].tolist()
    idx_sorted = order.tolist()
    start = np.empty(n, dtype=np.int64)
    finish = np.empty(n, dtype=np.int64)
    now = 0
    ptr = 0
    done = 0
    if queue == "priority":
        # Priority-ordered node queues: the global winner is the global highest-priority frame,
        # so one heap of (rank, instance) is exact and O(log n) per frame.
        pending: list[tuple[int, int]] = []
        while done < n:
            if not pending and rel_sorted[ptr] > now:
                now = rel_sorted[ptr]  # bus idle: the next frame starts when it is queued
            window = now + tau
            while ptr < n and rel_sorted[ptr] < window:
                heapq.heappush(pending, (rank_sorted[ptr], idx_sorted[ptr]))
                ptr += 1
            r, i = heapq.heappop(pending)
            start[i] = now
            now += c[r]
            finish[i] = now
            done += 1
        return start, finish
    fifos: list[deque[tuple[int, int]]] = [deque() for _ in range(n_nodes)]
    n_pending = 0
    while done < n:
        if not n_pending and rel_sorted[ptr] > now:
            now = rel_sorted[ptr]
        window = now + tau
        while ptr < n and rel_sorted[ptr] < window:
            fifos[node_of_rank[rank_sorted[ptr]]].append((rank_sorted[ptr], idx_sorted[ptr]))
            ptr += 1
            n_pending += 1
        best = min((q[0][0], k) for k, q in enumerate(fifos) if q)[1]
        r, i = fifos[best].popleft()
        n_pending -= 1
        start[i] = now
        now += c[r]
        finish[i] = now
        done += 1
    return start, finish


@dataclass(frozen=True, slots=True, kw_only=True)
class BusDelayProcess:
    """The simulated response times of one message as a :class:`DelayProcess`.

    Each run draws an independent bus simulation (random offsets, jitters and interferer frames
    from the given generator) long enough for ``n_messages`` instances of ``message``, and returns
    that message's response times. The declared support is ``[C_m − τ_bit, R_m]``: the frame time
    less the one-bit arbitration window, and the Davis et al. (2007) WCRT of the message on the set
    plus the interferer.

    Simulations of different runs are independent; so are the sensor→controller and
    controller→actuator processes of :func:`bus_channel_delays` (their correlation through the
    shared bus is not kept).
    """

    message_set: MessageSet
    message: str
    bitrate_bps: float | None = None
    interferer: Interferer | None = None
    jitter: str = "random"
    queue: str = "priority"
    tau_min_s: float = field(init=False)
    tau_max_s: float = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.message_set, MessageSet):
            raise ConfigError(f"message_set must be a MessageSet, got {self.message_set!r}")
        msg = self.message_set.message(self.message)
        bitrate = resolve_bitrate(self.message_set, self.bitrate_bps)
        object.__setattr__(self, "bitrate_bps", bitrate)
        check_choice("jitter", self.jitter, ["random", "none"])
        check_choice("queue", self.queue, ["priority", "fifo"])
        if self.queue != "priority":
            raise ConfigError(
                "queue must be 'priority' for a BusDelayProcess: with FIFO node queues the "
                "analysis bound that declares tau_max_s does not hold"
            )
        analysis = response_time_analysis(
            with_interferer(self.message_set, self.interferer), bitrate
        )
        wcrt = analysis.wcrt_s(self.message)
        if not np.isfinite(wcrt):
            raise ConfigError(
                f"message {self.message!r} has an unbounded worst-case response time on this bus "
                f"(utilisation {analysis.utilisation:.3f}); no finite tau_max_s"
            )
        # Shortest response: a frame queued up to one bit after another node's start-of-frame
        # bit joins that arbitration and finishes C after the shared SOF, i.e. C − τ_bit after
        # its own release (the one-bit window of the module docstring).
        model = TickModel.build(as_message_set([msg]), bitrate)
        object.__setattr__(self, "tau_min_s", max(0, model.c[0] - model.tau_bit) / TICKS_PER_S)
        object.__setattr__(self, "tau_max_s", wcrt)

    def sample(self, rng: np.random.Generator, n_runs: int, n_messages: int) -> np.ndarray:
        """Response times of n_messages consecutive instances per run, s, (n_runs, n_messages)."""
        n_runs = check_int("n_runs", n_runs, minimum=0)
        n_messages = check_int("n_messages", n_messages, minimum=0)
        out = np.empty((n_runs, n_messages))
        if n_messages == 0:
            return out
        period = self.message_set.message(self.message).period_s
        duration = (n_messages + 1) * period  # offsets < T, so >= n_messages instances
        for run in range(n_runs):
            trace = simulate_bus(
                self.message_set,
                duration,
                rng,
                bitrate_bps=self.bitrate_bps,
                offsets="random",
                jitter=self.jitter,
                interferer=self.interferer,
                queue=self.queue,
            )
            out[run] = trace.response_s(self.message)[:n_messages]
        return out


def bus_channel_delays(
    message_set: MessageSet,
    chain: str,
    *,
    bitrate_bps: float | None = None,
    interferer: Interferer | None = None,
    jitter: str = "random",
) -> ChannelDelays:
    """Sensor→controller and controller→actuator delay processes of a named chain of the set.

    The controller's computation time is *not* added: the closed loop's timing model
    (docs/method.md §4) accounts for when the controller runs.
    """
    for c in message_set.chains:
        if c.name == chain:
            return ChannelDelays(
                sc=BusDelayProcess(
                    message_set=message_set, message=c.sensor, bitrate_bps=bitrate_bps,
                    interferer=interferer, jitter=jitter,
                ),
                ca=BusDelayProcess(
                    message_set=message_set, message=c.actuator, bitrate_bps=bitrate_bps,
                    interferer=interferer, jitter=jitter,
                ),
            )  # fmt: skip
    raise ConfigError(
        f"chain {chain!r} is not defined; known chains: {[c.name for c in message_set.chains]}"
    )
