"""CAN message sets and their worst-case response-time analysis (docs/method.md §7).

The analysis is the revised one of Davis, Burns, Bril and Lukkien, "Controller Area Network (CAN)
schedulability analysis: Refuted, revisited and revised", Real-Time Systems 35 (2007), Section 5:
blocking ``B_m = max_{k ∈ lp(m)} C_k``; level-m busy period
``t = B_m + Σ_{k ∈ hep(m)} ⌈(t + J_k)/T_k⌉ C_k``; ``Q_m = ⌈(t_m + J_m)/T_m⌉`` instances in it;
for ``q < Q_m`` the queueing delay
``w(q) = B_m + q C_m + Σ_{k ∈ hp(m)} ⌈(w + J_k + τ_bit)/T_k⌉ C_k``; and
``R_m = max_q (J_m + w(q) − q T_m + C_m)``. The original analysis (Tindell, Burns and Wellings
1994/95) only checks q = 0; :func:`response_time_analysis_tindell` keeps it for the refutation.

Exact integer arithmetic
------------------------
All recursions run on integers of 1 ns (``TICKS_PER_S``), so that ceilings of exact multiples never
flip by floating-point noise; the bus simulation (:mod:`ncsverify.network.can_bus`) uses the same
integers. Inputs are rounded in the conservative direction: frame times, jitters and τ_bit up,
periods and deadlines down (values within 1e-3 ns of an integer are taken as that integer).
Priority: a lower identifier wins arbitration; an 11-bit identifier beats a 29-bit one whose top
11 bits equal it (its RTR bit is dominant where the extended frame sends the recessive SRR bit).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction

from ncsverify._validation import check_int, check_nonnegative, check_positive
from ncsverify.errors import ConfigError
from ncsverify.network.can_frames import frame_bits

TICKS_PER_S = 1_000_000_000
_MAX_ITERATIONS = 1_000_000
_STANDARD_ID_MAX = 0x7FF
_EXTENDED_ID_MAX = 0x1FFFFFFF


def to_ticks(value_s: float, *, round_up: bool) -> int:
    """Seconds to integer ns, rounded up (``round_up``) or down (unless within 1e-3 ns of one)."""
    scaled = value_s * TICKS_PER_S
    nearest = round(scaled)
    if abs(scaled - nearest) <= 1e-3:
        return int(nearest)
    return math.ceil(scaled) if round_up else math.floor(scaled)


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


@dataclass(frozen=True, slots=True, kw_only=True)
class Message:
    """One periodic (or sporadic, minimum inter-arrival ``period_s``) CAN message.

    Parameters
    ----------
    name : str
        Unique name within its set.
    can_id : int
        Identifier, 0..0x7FF (11-bit) or 0..0x1FFFFFFF (``extended``). Lower wins arbitration.
    period_s : float
        Period or minimum inter-arrival time T, seconds (> 0).
    n_bytes : int
        Payload, 0..8 bytes.
    jitter_s : float
        Queuing jitter J, seconds: an instance is queued within ``[0, J]`` after its nominal
        release (e.g. sampling instant).
    extended : bool
        29-bit identifier.
    node : str
        Sending node (ECU); messages of one node share its transmit queue in the bus simulation.
    deadline_s : float or None
        Deadline D relative to the nominal release, seconds; None means ``D = T``.
    """

    name: str
    can_id: int
    period_s: float
    n_bytes: int
    jitter_s: float = 0.0
    extended: bool = False
    node: str = ""
    deadline_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.extended, bool):
            raise ConfigError(f"extended must be true or false, got {self.extended!r}")
        limit = _EXTENDED_ID_MAX if self.extended else _STANDARD_ID_MAX
        can_id = check_int("can_id", self.can_id, minimum=0)
        if can_id > limit:
            kind = "29-bit" if self.extended else "11-bit"
            raise ConfigError(
                f"can_id must be <= {limit:#x} for a {kind} identifier, got {can_id:#x}"
            )
        object.__setattr__(self, "can_id", can_id)
        object.__setattr__(self, "period_s", check_positive("period_s", self.period_s))
        n_bytes = check_int("n_bytes", self.n_bytes, minimum=0)
        if n_bytes > 8:
            raise ConfigError(f"n_bytes must be <= 8 for CAN 2.0, got {n_bytes}")
        object.__setattr__(self, "n_bytes", n_bytes)
        object.__setattr__(self, "jitter_s", check_nonnegative("jitter_s", self.jitter_s))
        if not isinstance(self.node, str):
            raise ConfigError(f"node must be a string, got {self.node!r}")
        if self.deadline_s is not None:
            object.__setattr__(self, "deadline_s", check_positive("deadline_s", self.deadline_s))

    @property
    def priority_key(self) -> tuple[int, int, int]:
        """Sort key, smaller wins: base id, then 11-bit before 29-bit, then the id extension."""
        if self.extended:
            return (self.can_id >> 18, 1, self.can_id & 0x3FFFF)
        return (self.can_id, 0, 0)

    @property
    def effective_deadline_s(self) -> float:
        """D, seconds (the period when no deadline is given)."""
        return self.period_s if self.deadline_s is None else self.deadline_s

    @property
    def frame_bits(self) -> int:
        """Worst-case stuffed frame length, bits (docs/method.md §7)."""
        return frame_bits(self.n_bytes, extended=self.extended)


@dataclass(frozen=True, slots=True, kw_only=True)
class Chain:
    """A control loop over the bus: sensor message → controller → actuator message.

    ``controller_time_s`` is the controller's worst-case time from receiving the sensor message to
    queueing the actuator message (computation), seconds.
    """

    name: str
    sensor: str
    actuator: str
    controller_time_s: float = 0.0

    def __post_init__(self) -> None:
        for label in ("name", "sensor", "actuator"):
            value = getattr(self, label)
            if not isinstance(value, str) or not value:
                raise ConfigError(f"{label} must be a non-empty string, got {value!r}")
        object.__setattr__(
            self,
            "controller_time_s",
            check_nonnegative("controller_time_s", self.controller_time_s),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class MessageSet:
    """The messages on one bus, optionally its bit rate and the control chains over it.

    ``messages`` are stored in priority order (highest first). Names and arbitration keys must be
    unique (two frames with the same identifier on one bus would collide in arbitration).
    """

    messages: tuple[Message, ...]
    bitrate_bps: float | None = None
    chains: tuple[Chain, ...] = ()
    name: str = ""

    def __post_init__(self) -> None:
        messages = tuple(self.messages)
        if not messages:
            raise ConfigError("messages must contain at least one message, got none")
        for i, msg in enumerate(messages):
            if not isinstance(msg, Message):
                raise ConfigError(f"messages[{i}] must be a Message, got {msg!r}")
        names: dict[str, Message] = {}
        keys: dict[tuple[int, int, int], Message] = {}
        for msg in messages:
            if msg.name in names:
                raise ConfigError(f"messages: duplicate name {msg.name!r}")
            if msg.priority_key in keys:
                other = keys[msg.priority_key]
                raise ConfigError(
                    f"messages: {msg.name!r} and {other.name!r} share can_id {msg.can_id:#x}"
                )
            names[msg.name] = msg
            keys[msg.priority_key] = msg
        object.__setattr__(self, "messages", tuple(sorted(messages, key=lambda m: m.priority_key)))
        if self.bitrate_bps is not None:
            object.__setattr__(self, "bitrate_bps", check_positive("bitrate_bps", self.bitrate_bps))
        chains = tuple(self.chains)
        for i, chain in enumerate(chains):
            if not isinstance(chain, Chain):
                raise ConfigError(f"chains[{i}] must be a Chain, got {chain!r}")
            for label in ("sensor", "actuator"):
                ref = getattr(chain, label)
                if ref not in names:
                    raise ConfigError(
                        f"chains[{i}].{label} names unknown message {ref!r}; known: {sorted(names)}"
                    )
        object.__setattr__(self, "chains", chains)

    def message(self, name: str) -> Message:
        """The message called ``name``."""
        for msg in self.messages:
            if msg.name == name:
                return msg
        raise ConfigError(f"no message named {name!r}; known: {[m.name for m in self.messages]}")

    def with_messages(self, extra: Sequence[Message]) -> MessageSet:
        """A copy with ``extra`` messages added (e.g. an interferer as a top-priority message)."""
        return MessageSet(
            messages=(*self.messages, *extra),
            bitrate_bps=self.bitrate_bps,
            chains=self.chains,
            name=self.name,
        )


def resolve_bitrate(messages: MessageSet | Sequence[Message], bitrate_bps: float | None) -> float:
    """The explicit ``bitrate_bps`` if given, else the message set's; error if neither."""
    if bitrate_bps is not None:
        return check_positive("bitrate_bps", bitrate_bps)
    if isinstance(messages, MessageSet) and messages.bitrate_bps is not None:
        return messages.bitrate_bps
    raise ConfigError("bitrate_bps must be given (the message set does not declare one)")


def as_message_set(messages: MessageSet | Sequence[Message]) -> MessageSet:
    """Wrap a plain sequence of messages (validating it) or return the set unchanged."""
    return messages if isinstance(messages, MessageSet) else MessageSet(messages=tuple(messages))


@dataclass(frozen=True, slots=True, kw_only=True)
class TickModel:
    """The integer (1 ns) model shared by the analysis and the bus simulation, priority order."""

    names: tuple[str, ...]
    c: tuple[int, ...]  # worst-case frame time
    t: tuple[int, ...]  # period
    j: tuple[int, ...]  # jitter
    d: tuple[int, ...]  # deadline
    tau_bit: int

    @classmethod
    def build(cls, message_set: MessageSet, bitrate_bps: float) -> TickModel:
        msgs = message_set.messages
        return cls(
            names=tuple(m.name for m in msgs),
            c=tuple(to_ticks(m.frame_bits / bitrate_bps, round_up=True) for m in msgs),
            t=tuple(max(1, to_ticks(m.period_s, round_up=False)) for m in msgs),
            j=tuple(to_ticks(m.jitter_s, round_up=True) for m in msgs),
            d=tuple(max(1, to_ticks(m.effective_deadline_s, round_up=False)) for m in msgs),
            tau_bit=max(1, to_ticks(1.0 / bitrate_bps, round_up=True)),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class MessageResponse:
    """Analysis result for one message (times in seconds; ``inf`` when unbounded)."""

    name: str
    can_id: int
    extended: bool
    period_s: float
    jitter_s: float
    deadline_s: float
    frame_bits: int
    frame_time_s: float
    blocking_s: float
    busy_period_s: float
    n_instances: int
    wcrt_s: float
    schedulable: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class RtaResult:
    """Per-message worst-case response times, in priority order (highest first).

    ``method`` is ``"davis2007"`` (the revised, sufficient analysis) or ``"tindell1994"`` (the
    original, optimistic one; kept only to show it is wrong).
    """

    method: str
    bitrate_bps: float
    bit_time_s: float
    responses: tuple[MessageResponse, ...]
    utilisation: float
    unschedulable: tuple[str, ...] = field(default=())

    @property
    def schedulable(self) -> bool:
        """Every message meets its deadline."""
        return not self.unschedulable

    def response(self, name: str) -> MessageResponse:
        for row in self.responses:
            if row.name == name:
                return row
        raise ConfigError(f"no message named {name!r}; known: {[r.name for r in self.responses]}")

    def wcrt_s(self, name: str) -> float:
        """Worst-case response time of ``name``, seconds (from nominal release to end of frame)."""
        return self.response(name).wcrt_s


def _utilisation_at_least_one(model: TickModel, indices: range) -> bool:
    return sum(Fraction(model.c[k], model.t[k]) for k in indices) >= 1


def davis_wcrt_ticks(
    model: TickModel, i: int, *, blocking: int | None = None
) -> tuple[int, int, int]:
    """Davis et al. (2007) recursion for message index ``i`` (priority order), in ticks.

    Returns ``(R, busy_period, Q)``; ``R = -1`` when the level-i utilisation is >= 1 (unbounded) or
    the iteration does not converge. ``blocking`` overrides ``B_i`` (used by tests to model the
    bus simulation's one-bit arbitration window exactly).
    """
    c, t, j, tau = model.c, model.t, model.j, model.tau_bit
    b = max(c[i + 1 :], default=0) if blocking is None else blocking
    if _utilisation_at_least_one(model, range(i + 1)):
        return -1, -1, -1
    busy = c[i]
    for _ in range(_MAX_ITERATIONS):
        nxt = b + sum(_ceil_div(busy + j[k], t[k]) * c[k] for k in range(i + 1))
        if nxt == busy:
            break
        busy = nxt
    else:
        return -1, -1, -1
    n_inst = _ceil_div(busy + j[i], t[i])
    worst = 0
    w = b
    for q in range(n_inst):
        w = max(w + (c[i] if q else 0), b + q * c[i])  # w(q) >= w(q-1) + C_i: a valid start
        for _ in range(_MAX_ITERATIONS):
            nxt = b + q * c[i] + sum(_ceil_div(w + j[k] + tau, t[k]) * c[k] for k in range(i))
            if nxt == w:
                break
            w = nxt
        else:
            return -1, -1, -1
        worst = max(worst, j[i] + w - q * t[i] + c[i])
    return worst, busy, n_inst


def _tindell_wcrt_ticks(model: TickModel, i: int) -> int:
    c, t, j, tau = model.c, model.t, model.j, model.tau_bit
    b = max(c[i + 1 :], default=0)
    if i and _utilisation_at_least_one(model, range(i)):
        return -1
    w = b
    for _ in range(_MAX_ITERATIONS):
        nxt = b + sum(_ceil_div(w + j[k] + tau, t[k]) * c[k] for k in range(i))
        if nxt == w:
            return j[i] + w + c[i]
        w = nxt
    return -1


def _result(
    method: str, message_set: MessageSet, bitrate: float, model: TickModel, rows: list[tuple]
) -> RtaResult:
    responses: list[MessageResponse] = []
    for msg, c, (r, busy, n_inst) in zip(message_set.messages, model.c, rows, strict=True):
        wcrt = math.inf if r < 0 else r / TICKS_PER_S
        idx = len(responses)
        responses.append(
            MessageResponse(
                name=msg.name,
                can_id=msg.can_id,
                extended=msg.extended,
                period_s=msg.period_s,
                jitter_s=msg.jitter_s,
                deadline_s=msg.effective_deadline_s,
                frame_bits=msg.frame_bits,
                frame_time_s=c / TICKS_PER_S,
                blocking_s=max(model.c[idx + 1 :], default=0) / TICKS_PER_S,
                busy_period_s=math.inf if busy < 0 else busy / TICKS_PER_S,
                n_instances=n_inst,
                wcrt_s=wcrt,
                schedulable=r >= 0 and r <= model.d[idx],
            )
        )
    utilisation = sum(m.frame_bits / bitrate / m.period_s for m in message_set.messages)
    return RtaResult(
        method=method,
        bitrate_bps=bitrate,
        bit_time_s=1.0 / bitrate,
        responses=tuple(responses),
        utilisation=utilisation,
        unschedulable=tuple(r.name for r in responses if not r.schedulable),
    )


def response_time_analysis(
    messages: MessageSet | Sequence[Message], bitrate_bps: float | None = None
) -> RtaResult:
    """Worst-case response times by the revised analysis (Davis et al. 2007; docs/method.md §7).

    Parameters
    ----------
    messages : MessageSet or sequence of Message
        The bus's messages (any order; priority is by identifier).
    bitrate_bps : float, optional
        Bit rate; defaults to the set's ``bitrate_bps``.

    Returns
    -------
    RtaResult
        WCRT per message from nominal release to the end of its frame (including the queuing
        jitter), the bus utilisation and the messages whose WCRT exceeds their deadline
        (unschedulable is a result, not an exception; an unbounded WCRT is ``inf``).
    """
    message_set = as_message_set(messages)
    bitrate = resolve_bitrate(messages, bitrate_bps)
    model = TickModel.build(message_set, bitrate)
    rows = [davis_wcrt_ticks(model, i) for i in range(len(model.c))]
    return _result("davis2007", message_set, bitrate, model, rows)


def response_time_analysis_tindell(
    messages: MessageSet | Sequence[Message], bitrate_bps: float | None = None
) -> RtaResult:
    """The original CAN analysis (Tindell, Burns, Wellings 1994/95): only the first instance.

    **Flawed** (Davis et al. 2007 refute it): it can under-estimate the response time of
    low-priority messages whose busy period holds several instances. Kept so a test can show the
    error; never use it for a bound.
    """
    message_set = as_message_set(messages)
    bitrate = resolve_bitrate(messages, bitrate_bps)
    model = TickModel.build(message_set, bitrate)
    rows = [(_tindell_wcrt_ticks(model, i), -1, 1) for i in range(len(model.c))]
    return _result("tindell1994", message_set, bitrate, model, rows)


@dataclass(frozen=True, slots=True, kw_only=True)
class ChainBound:
    """Delay bounds of one control chain, seconds (docs/method.md §4: τsc, τca, and their sum)."""

    name: str
    tau_sc_max_s: float  # sensor message WCRT: sampling instant to arrival at the controller
    tau_ca_max_s: float  # controller time + actuator message WCRT
    tau_max_s: float


def end_to_end_tau_max(
    analysis: RtaResult,
    chain: Chain | Sequence[str | Message],
    *,
    controller_time_s: float | None = None,
) -> float:
    """τmax of a chain: the sum of its messages' WCRTs plus the controller time, seconds.

    Parameters
    ----------
    analysis : RtaResult
        Result of :func:`response_time_analysis` on the bus carrying the chain.
    chain : Chain or sequence of message names / Messages
        E.g. ``[sensor_msg, actuator_msg]``: each hop's WCRT is added, assuming each message is
        queued when the previous hop's data arrives (event-triggered forwarding).
    controller_time_s : float, optional
        Worst-case computation between hops; defaults to the Chain's, or 0.
    """
    if isinstance(chain, Chain):
        hops: list[str] = [chain.sensor, chain.actuator]
        extra = chain.controller_time_s if controller_time_s is None else controller_time_s
    else:
        hops = [h.name if isinstance(h, Message) else h for h in chain]
        extra = 0.0 if controller_time_s is None else controller_time_s
    if not hops:
        raise ConfigError("chain must name at least one message, got none")
    extra = check_nonnegative("controller_time_s", extra)
    return sum(analysis.wcrt_s(h) for h in hops) + extra


def chain_bound(analysis: RtaResult, chain: Chain) -> ChainBound:
    """τsc_max, τca_max and τmax of ``chain`` (the controller time is counted in τca)."""
    sc = analysis.wcrt_s(chain.sensor)
    ca = chain.controller_time_s + analysis.wcrt_s(chain.actuator)
    return ChainBound(name=chain.name, tau_sc_max_s=sc, tau_ca_max_s=ca, tau_max_s=sc + ca)
