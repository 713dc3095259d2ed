"""Load a CAN message set from a TOML bus file or a DBC database (docs/method.md §7).

TOML schema (times in seconds ``*_s`` or milliseconds ``*_ms``, exactly one of the two)::

    [bus]
    name = "drivetrain"            # optional
    bitrate_bps = 500_000          # optional here; then it must be given on use

    [[messages]]                   # one table per message
    name = "engine_speed"
    id = 0x100                     # 11-bit unless extended = true
    period_ms = 10                 # period or minimum inter-arrival time
    bytes = 8                      # 0..8
    jitter_ms = 0.2                # optional, default 0
    deadline_ms = 10               # optional, default = period
    extended = false               # optional
    node = "ECM"                   # optional: sending node

    [[chains]]                     # optional: control loops over the bus
    name = "speed_loop"
    sensor = "wheel_speed"         # sensor → controller message
    actuator = "torque_request"    # controller → actuator message
    controller_time_ms = 1.0       # optional, default 0

Errors are :class:`ConfigError` naming the file, the line where tomllib reports a syntax error
or where the offending key sits, and the field with its value.

DBC (needs the ``can`` extra, cantools): each message's period is its ``GenMsgCycleTime``
attribute (ms); the bit rate is the database's ``Baudrate`` attribute (or its declared default) if
present. Jitter is not a DBC attribute and defaults to 0. Parse errors name the file and line.
An event-driven message has no cycle time: it is refused unless the caller chooses what it is
(:data:`APERIODIC_POLICIES`): excluded (``"skip"``), or analysed as sporadic with a minimum
inter-arrival time (a number of seconds), the bound the response-time analysis needs for it
(METHOD.md §7: T is a period or a minimum inter-arrival time; its deadline is that interval).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, overload

from ncsverify._textfile import MIB, parse_toml, read_text_file
from ncsverify._validation import _fmt, check_known_keys, check_positive
from ncsverify.errors import ConfigError, EnvironmentProblem
from ncsverify.network.can_rta import Chain, Message, MessageSet

_BUS_KEYS = ["name", "bitrate_bps"]
_MESSAGE_KEYS = [
    "name",
    "id",
    "period_s",
    "period_ms",
    "bytes",
    "jitter_s",
    "jitter_ms",
    "deadline_s",
    "deadline_ms",
    "extended",
    "node",
]
_CHAIN_KEYS = ["name", "sensor", "actuator", "controller_time_s", "controller_time_ms"]
_TOP_KEYS = ["bus", "messages", "chains"]

#: What a DBC message without ``GenMsgCycleTime`` becomes: refused, excluded, or sporadic with a
#: minimum inter-arrival time (given as a number of seconds instead of a name).
APERIODIC_POLICIES = ("error", "skip", "min-interval")


@dataclass(frozen=True, slots=True, kw_only=True)
class BusFile:
    """A loaded bus file and its event-driven (aperiodic) messages.

    Attributes
    ----------
    message_set : MessageSet
        The messages analysed.
    aperiodic : tuple of str
        DBC messages without a cycle time, in file order: excluded under ``"skip"``, sporadic
        with ``min_interval_s`` otherwise (empty for TOML files, where a period is required).
    min_interval_s : float or None
        The minimum inter-arrival time given to them (None: excluded).
    """

    message_set: MessageSet
    aperiodic: tuple[str, ...] = ()
    min_interval_s: float | None = None


def load_message_set(path: str | Path, *, bitrate_bps: float | None = None) -> MessageSet:
    """Load ``path`` by its suffix: ``.toml`` or ``.dbc``; ``bitrate_bps`` overrides the file's."""
    return load_bus_file(path, bitrate_bps=bitrate_bps).message_set


def load_bus_file(
    path: str | Path, *, bitrate_bps: float | None = None, aperiodic: str | float = "error"
) -> BusFile:
    """Load ``path`` by its suffix; ``aperiodic`` is the policy for DBC event messages:
    ``"error"``, ``"skip"`` or a minimum inter-arrival time in seconds."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return BusFile(message_set=load_toml(path, bitrate_bps=bitrate_bps))
    if suffix == ".dbc":
        return read_dbc(path, bitrate_bps=bitrate_bps, aperiodic=aperiodic)
    raise ConfigError(f"{path}: unknown bus file type {suffix!r}; expected .toml or .dbc")


# A DBC of a whole vehicle is a few MiB; this bound only stops a wrong file from being read.
MAX_BUS_FILE_BYTES = 16 * MIB


def _read(path: Path) -> str:
    return read_text_file(path, what="bus file", max_bytes=MAX_BUS_FILE_BYTES)


class _Locator:
    """Finds the line of ``[[array]]`` number i's key (tomllib gives no positions for values)."""

    _header = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\"' -]+?)\s*\]\]?")

    def __init__(self, text: str) -> None:
        self.lines = text.splitlines()

    def line(self, table: str, index: int | None, key: str | None) -> int | None:
        count = -1
        inside = False
        header_line = None
        for no, raw in enumerate(self.lines, start=1):
            match = self._header.match(raw)
            if match:
                if inside:
                    break
                if match.group(1) == table:
                    count += 1
                    if index is None or count == index:
                        inside, header_line = True, no
                continue
            if inside and key is not None and re.match(rf"^\s*{re.escape(key)}\s*=", raw):
                return no
        return header_line


@overload
def _time(table: dict, base: str, where: str, *, required: Literal[True]) -> float: ...


@overload
def _time(table: dict, base: str, where: str, *, required: Literal[False]) -> float | None: ...


def _time(table: dict, base: str, where: str, *, required: bool) -> float | None:
    in_s, in_ms = f"{base}_s", f"{base}_ms"
    given = [k for k in (in_s, in_ms) if k in table]
    if len(given) > 1:
        raise ConfigError(f"{where}: give {in_s} or {in_ms}, not both")
    if not given:
        if required:
            raise ConfigError(f"{where}.{in_ms} is required (or {in_s})")
        return None
    value = table[given[0]]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}.{given[0]} must be a number, got {_fmt(value)}")
    return float(value) * (1e-3 if given[0] == in_ms else 1.0)


def _problem_key(text: str, keys: list[str]) -> str | None:
    """The field a validation message starts with, mapped back to the file's key names."""
    first = text.split(" ", 1)[0]
    mapping = {"can_id": "id", "n_bytes": "bytes"}
    for suffix in ("period", "jitter", "deadline", "controller_time"):
        mapping[f"{suffix}_s"] = f"{suffix}_s"
    name = mapping.get(first, first)
    if name in keys:
        return name
    if name.endswith("_s") and name[:-2] + "_ms" in keys:
        return name[:-2] + "_ms"
    return None


def load_toml(path: str | Path, *, bitrate_bps: float | None = None) -> MessageSet:
    """Load a TOML bus file (schema in the module docstring)."""
    path = Path(path)
    text = _read(path)
    data = parse_toml(text, label=str(path))
    where_file = str(path)
    locate = _Locator(text)

    def fail(table: str, index: int | None, key: str | None, message: str) -> ConfigError:
        line = locate.line(table, index, key)
        at = f" line {line}" if line is not None else ""
        return ConfigError(f"{where_file}{at}: {message}")

    def entry(kind: str, i: int, table, keys, required, *, named: bool = False) -> str:
        """Shape checks of the ``[[kind]]`` table ``i``; returns its label for messages."""
        label = f"{kind}[{i}]"
        if not isinstance(table, dict):
            raise fail(kind, i, None, f"{label} must be a table, got {_fmt(table)}")
        if named and isinstance(table.get("name"), str):
            label += f" ({table['name']!r})"
        try:
            check_known_keys("", table, keys)
        except ConfigError as exc:
            bad = next(k for k in table if k not in keys)
            raise fail(kind, i, bad, f"{label}: {exc}".replace(" .", " ")) from None
        for key in required:
            if key not in table:
                raise fail(kind, i, None, f"{label}.{key} is required")
        return label

    def entry_error(kind: str, i: int, label: str, table, exc: ConfigError) -> ConfigError:
        """A value error inside the ``[[kind]]`` table ``i``, located at its key's line."""
        text_ = str(exc)
        prefix = "" if text_.startswith(label) else f"{label}."
        return fail(kind, i, _problem_key(text_, list(table)), f"{prefix}{text_}")

    try:
        check_known_keys("", data, _TOP_KEYS)
    except ConfigError as exc:
        raise ConfigError(f"{where_file}: {exc} (top-level tables: {_TOP_KEYS})") from None
    bus = data.get("bus", {})
    if not isinstance(bus, dict):
        raise fail("bus", None, None, f"bus must be a table, got {_fmt(bus)}")
    try:
        check_known_keys("bus", bus, _BUS_KEYS)
    except ConfigError as exc:
        raise fail("bus", None, None, str(exc)) from None
    file_rate = bus.get("bitrate_bps")
    if file_rate is not None and (
        isinstance(file_rate, bool) or not isinstance(file_rate, int | float)
    ):
        raise fail(
            "bus", None, "bitrate_bps", f"bus.bitrate_bps must be a number, got {_fmt(file_rate)}"
        )

    raw_messages = data.get("messages")
    if not isinstance(raw_messages, list) or not raw_messages:
        raise fail("messages", None, None, "messages: need at least one [[messages]] table")
    messages = []
    for i, table in enumerate(raw_messages):
        label = entry("messages", i, table, _MESSAGE_KEYS, ("name", "id", "bytes"), named=True)
        try:
            period = _time(table, "period", label, required=True)
            jitter = _time(table, "jitter", label, required=False)
            deadline = _time(table, "deadline", label, required=False)
            messages.append(
                Message(
                    name=table["name"],
                    can_id=table["id"],
                    period_s=period,
                    n_bytes=table["bytes"],
                    jitter_s=0.0 if jitter is None else jitter,
                    deadline_s=deadline,
                    extended=table.get("extended", False),
                    node=table.get("node", ""),
                )
            )
        except ConfigError as exc:
            raise entry_error("messages", i, label, table, exc) from None

    chains = []
    raw_chains = data.get("chains", [])
    if not isinstance(raw_chains, list):
        raise fail("chains", None, None, "chains must be an array of [[chains]] tables")
    for i, table in enumerate(raw_chains):
        label = entry("chains", i, table, _CHAIN_KEYS, ("name", "sensor", "actuator"))
        try:
            ctrl = _time(table, "controller_time", label, required=False)
            chains.append(
                Chain(
                    name=table["name"],
                    sensor=table["sensor"],
                    actuator=table["actuator"],
                    controller_time_s=0.0 if ctrl is None else ctrl,
                )
            )
        except ConfigError as exc:
            raise entry_error("chains", i, label, table, exc) from None
    try:
        return MessageSet(
            messages=tuple(messages),
            bitrate_bps=bitrate_bps if bitrate_bps is not None else file_rate,
            chains=tuple(chains),
            name=str(bus.get("name", path.stem)),
        )
    except ConfigError as exc:
        match = re.match(r"chains\[(\d+)\]\.(\w+)", str(exc))
        if match:
            raise fail("chains", int(match.group(1)), match.group(2), str(exc)) from None
        key = "bitrate_bps" if str(exc).startswith("bitrate_bps") else None
        raise fail("bus" if key else "messages", None, key, str(exc)) from None


def _dbc_line(text: str, frame_id_raw: int, name: str) -> int | None:
    pattern = re.compile(rf"^\s*BO_\s+{frame_id_raw}\s+{re.escape(name)}\s*:")
    for no, raw in enumerate(text.splitlines(), start=1):
        if pattern.match(raw):
            return no
    return None


def load_dbc(
    path: str | Path, *, bitrate_bps: float | None = None, skip_aperiodic: bool = False
) -> MessageSet:
    """Load a DBC file via cantools; periods from ``GenMsgCycleTime`` (ms).

    Parameters
    ----------
    bitrate_bps : float, optional
        Overrides the ``Baudrate`` attribute.
    skip_aperiodic : bool
        Drop messages without a positive cycle time instead of failing on them
        (:func:`read_dbc` can analyse them as sporadic instead).
    """
    policy = "skip" if skip_aperiodic else "error"
    return read_dbc(path, bitrate_bps=bitrate_bps, aperiodic=policy).message_set


def _aperiodic_policy(aperiodic: str | float) -> tuple[str, float | None]:
    """(policy name of :data:`APERIODIC_POLICIES`, minimum interval in seconds or None)."""
    if isinstance(aperiodic, str):
        if aperiodic not in APERIODIC_POLICIES[:2]:
            raise ConfigError(
                f"aperiodic must be 'error', 'skip' or a minimum interval in seconds, got "
                f"{aperiodic!r}"
            )
        return aperiodic, None
    return "min-interval", check_positive("aperiodic minimum interval (s)", aperiodic)


def read_dbc(
    path: str | Path, *, bitrate_bps: float | None = None, aperiodic: str | float = "error"
) -> BusFile:
    """Load a DBC file via cantools, choosing what its event-driven messages are.

    Parameters
    ----------
    bitrate_bps : float, optional
        Overrides the ``Baudrate`` attribute.
    aperiodic : {"error", "skip"} or float
        A message without a positive ``GenMsgCycleTime``: refused (``"error"``, naming the first
        and how many there are), excluded (``"skip"``), or analysed as a sporadic message with
        this minimum inter-arrival time in seconds (deadline = that interval).
    """
    policy, min_interval = _aperiodic_policy(aperiodic)
    try:
        import cantools
    except ImportError as exc:  # pragma: no cover - cantools is in the 'can' extra
        raise EnvironmentProblem(
            "reading DBC files needs cantools: pip install 'ncsverify[can]'"
        ) from exc
    path = Path(path)
    text = _read(path)
    try:
        db = cantools.database.load_string(text, database_format="dbc", strict=True)
    except cantools.database.UnsupportedDatabaseFormatError as exc:
        # cantools quotes the offending line; only its position is reported (no file content).
        where = re.search(r"line \d+, column \d+", str(exc.__cause__ or exc))
        at = f" at {where.group(0)}" if where else ""
        raise ConfigError(f"{path}: DBC parse error{at} (not a valid DBC file)") from None
    except (cantools.database.Error, ValueError, KeyError) as exc:
        raise ConfigError(f"{path}: invalid DBC: {exc}") from None
    if not isinstance(db, cantools.database.can.Database):  # database_format="dbc" gives one
        raise ConfigError(f"{path}: not a CAN database (DBC)")
    file_rate = None
    attributes = getattr(db.dbc, "attributes", None) or {}
    definitions = getattr(db.dbc, "attribute_definitions", None) or {}
    if "Baudrate" in attributes:
        file_rate = attributes["Baudrate"].value
    elif "Baudrate" in definitions and definitions["Baudrate"].default_value is not None:
        file_rate = definitions["Baudrate"].default_value
    if file_rate is not None:
        try:
            file_rate = float(file_rate)
        except (TypeError, ValueError):
            raise ConfigError(
                f"{path}: Baudrate attribute must be a number, got {_fmt(file_rate)}"
            ) from None
    messages, events = [], [m.name for m in db.messages if not m.cycle_time or m.cycle_time <= 0]
    for m in db.messages:
        raw_id = m.frame_id | (0x80000000 if m.is_extended_frame else 0)
        line = _dbc_line(text, raw_id, m.name)
        at = f" line {line}" if line is not None else ""
        cycle: float | None = m.cycle_time
        if not cycle or cycle <= 0:
            if policy == "skip":
                continue
            if min_interval is None:  # the policy is "error"
                others = f" (and {len(events) - 1} more event messages)" if len(events) > 1 else ""
                raise ConfigError(
                    f"{path}{at}: message {m.name!r} ({m.frame_id:#x}) has no GenMsgCycleTime"
                    f"{others}; give it a cycle time, or choose what event messages are: "
                    "can-bound --aperiodic min-interval=MS (sporadic, at most one per MS ms) or "
                    "--aperiodic skip (excluded, listed)"
                )
            cycle = min_interval * 1e3  # the sporadic message's T (and D), ms like the attribute
        try:
            messages.append(
                Message(
                    name=m.name,
                    can_id=m.frame_id,
                    period_s=cycle * 1e-3,
                    n_bytes=m.length,
                    extended=bool(m.is_extended_frame),
                    node=m.senders[0] if m.senders else "",
                )
            )
        except ConfigError as exc:
            raise ConfigError(f"{path}{at}: message {m.name!r}: {exc}") from None
    if not messages:
        raise ConfigError(f"{path}: no periodic message (GenMsgCycleTime) in the database")
    try:
        message_set = MessageSet(
            messages=tuple(messages),
            bitrate_bps=bitrate_bps if bitrate_bps is not None else file_rate,
            name=path.stem,
        )
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return BusFile(message_set=message_set, aperiodic=tuple(events), min_interval_s=min_interval)
