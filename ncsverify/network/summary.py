"""Text report of a bus's response-time bounds (the ``can-bound`` command, docs/method.md §7)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ncsverify.errors import ConfigError
from ncsverify.network.can_config import load_bus_file
from ncsverify.network.can_rta import Chain, MessageSet, chain_bound, response_time_analysis


@dataclass(frozen=True, slots=True, kw_only=True)
class BoundReport:
    """The printed table and whether every message meets its deadline."""

    text: str
    schedulable: bool


def parse_chain(spec: str, *, controller_time_s: float = 0.0) -> Chain:
    """``"SENSOR,ACTUATOR"`` (a command-line chain) → :class:`Chain` named ``SENSOR->ACTUATOR``."""
    parts = [p.strip() for p in spec.split(",")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--chain must be SENSOR,ACTUATOR (two message names), got {spec!r}")
    return Chain(
        name=f"{parts[0]}->{parts[1]}",
        sensor=parts[0],
        actuator=parts[1],
        controller_time_s=controller_time_s,
    )


def _ms(value_s: float) -> str:
    return f"{value_s * 1e3:10.3f}" if value_s != float("inf") else f"{'inf':>10}"


def can_bound_report(
    path: str | Path,
    *,
    bitrate_bps: float | None = None,
    chains: Sequence[str] = (),
    controller_time_s: float = 0.0,
    aperiodic: str | float = "error",
) -> BoundReport:
    """Analyse the bus file ``path`` (TOML or DBC) and format the per-message table and chains.

    ``aperiodic``: what a DBC message without a cycle time is (``ncsverify.network.can_config.
    read_dbc``); the excluded or sporadic ones are named in the text.
    """
    bus = load_bus_file(path, bitrate_bps=bitrate_bps, aperiodic=aperiodic)
    message_set = bus.message_set
    if message_set.bitrate_bps is None:
        raise ConfigError(
            f"{path}: bitrate_bps is not given in the file (TOML bus.bitrate_bps, DBC Baudrate "
            "attribute); pass --bitrate BPS"
        )
    extra = [parse_chain(c, controller_time_s=controller_time_s) for c in chains]
    if extra:
        message_set = MessageSet(
            messages=message_set.messages,
            bitrate_bps=message_set.bitrate_bps,
            chains=(*message_set.chains, *extra),
            name=message_set.name,
        )
    result = response_time_analysis(message_set)
    lines = [
        f"bus {message_set.name or Path(path).stem}: {len(message_set.messages)} messages, "
        f"{message_set.bitrate_bps:.0f} bit/s, utilisation {100 * result.utilisation:.1f}%, "
        "WCRT by Davis et al. (2007)",
        f"{'name':<24}{'id':>11}{'period_ms':>10}{'bytes':>6}{'frame_ms':>10}{'jitter_ms':>10}"
        f"{'wcrt_ms':>10}{'deadline_ms':>12}  ok",
    ]
    for row in result.responses:
        ident = f"{row.can_id:#010x}" if row.extended else f"{row.can_id:#05x}"
        n_bytes = message_set.message(row.name).n_bytes
        lines.append(
            f"{row.name:<24}{ident:>11}{_ms(row.period_s)}{n_bytes:>6}{_ms(row.frame_time_s)}"
            f"{_ms(row.jitter_s)}{_ms(row.wcrt_s)}{_ms(row.deadline_s):>12}"
            f"  {'yes' if row.schedulable else 'NO'}"
        )
    if bus.aperiodic and bus.min_interval_s is None:
        lines.append(
            f"excluded: {len(bus.aperiodic)} event messages without GenMsgCycleTime, neither "
            "analysed nor counted as interference, so the response times above hold only while "
            f"they are not sent (bound them with --aperiodic min-interval=MS instead): "
            f"{', '.join(bus.aperiodic)}"
        )
    elif bus.aperiodic and bus.min_interval_s is not None:
        lines.append(
            f"sporadic: {len(bus.aperiodic)} event messages without GenMsgCycleTime analysed with "
            f"a minimum inter-arrival time (period_ms) and deadline of "
            f"{bus.min_interval_s * 1e3:g} ms: {', '.join(bus.aperiodic)}"
        )
    for chain in message_set.chains:
        b = chain_bound(result, chain)
        lines.append(
            f"chain {chain.name}: {chain.sensor} -> controller -> {chain.actuator}: "
            f"tau_sc_max = {b.tau_sc_max_s * 1e3:.3f} ms, "
            f"tau_ca_max = {b.tau_ca_max_s * 1e3:.3f} ms "
            f"(incl. controller {chain.controller_time_s * 1e3:.3f} ms), "
            f"tau_max = {b.tau_max_s * 1e3:.3f} ms"
        )
    if result.unschedulable:
        lines.append(f"UNSCHEDULABLE (WCRT > deadline): {', '.join(result.unschedulable)}")
    return BoundReport(text="\n".join(lines), schedulable=result.schedulable)
