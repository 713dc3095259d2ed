"""A production-sized DBC with event-driven messages (no ``GenMsgCycleTime``), written here:
refused with one message naming the first and the count, excluded with the list printed, or
analysed as sporadic with a minimum inter-arrival time (checked against the RTA of the same
messages given that period explicitly)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ncsverify.cli import main
from ncsverify.errors import ConfigError
from ncsverify.network import Message, MessageSet, read_dbc, response_time_analysis

N_MESSAGES, N_EVENTS = 331, 175  # the size of a powertrain DBC, most of its messages periodic


def _write_dbc(path: Path) -> tuple[list[str], list[str]]:
    """331 messages on 4 nodes, 175 of them event messages spread evenly over the ids."""
    nodes = ["ECM", "TCU", "ABS", "BCM"]
    lines = ['VERSION ""', "", "NS_ :", "\tBA_", "\tBA_DEF_", "\tBA_DEF_DEF_", "", "BS_:", "",
             f"BU_: {' '.join(nodes)}", ""]  # fmt: skip
    attrs, periodic, events = [], [], []
    for i in range(N_MESSAGES):
        can_id, name = 0x100 + i, f"Msg{i:03d}"
        lines += [f"BO_ {can_id} {name}: 8 {nodes[i % 4]}",
                  f' SG_ {name}_sig : 0|16@1+ (1,0) [0|65535] "" {nodes[(i + 1) % 4]}', ""]
        if (i + 1) * N_EVENTS // N_MESSAGES != i * N_EVENTS // N_MESSAGES:
            events.append(name)
        else:
            periodic.append(name)
            attrs.append(f'BA_ "GenMsgCycleTime" BO_ {can_id} {(100, 200, 500, 1000)[i % 4]};')
    lines += ['BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;', 'BA_DEF_ "Baudrate" INT 1000 1000000;',
              'BA_DEF_DEF_ "GenMsgCycleTime" 0;', 'BA_DEF_DEF_ "Baudrate" 500000;',
              'BA_ "Baudrate" 500000;', *attrs, ""]  # fmt: skip
    path.write_text("\n".join(lines), encoding="utf-8")
    return periodic, events


@pytest.fixture()
def big_dbc(tmp_path) -> tuple[Path, list[str], list[str]]:
    path = tmp_path / "powertrain.dbc"
    periodic, events = _write_dbc(path)
    assert len(periodic) + len(events) == N_MESSAGES and len(events) == N_EVENTS
    return path, periodic, events


def test_refused_once_naming_the_first_event_message_and_the_count(big_dbc, capsys):
    path, _, events = big_dbc
    with pytest.raises(ConfigError, match=rf"message '{events[0]}'.*and {N_EVENTS - 1} more"):
        read_dbc(path)
    assert main(["can-bound", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and err.count("GenMsgCycleTime") == 1
    assert "--aperiodic" in err and "skip_aperiodic" not in err


def test_skip_excludes_and_lists_every_event_message(big_dbc, capsys):
    path, periodic, events = big_dbc
    bus = read_dbc(path, aperiodic="skip")
    assert [m.name for m in bus.message_set.messages] == periodic
    assert list(bus.aperiodic) == events and bus.min_interval_s is None
    code = main(["can-bound", str(path), "--aperiodic", "skip"])
    out = capsys.readouterr().out
    excluded = next(ln for ln in out.splitlines() if ln.startswith("excluded:"))
    assert excluded.endswith(": " + ", ".join(events))
    assert f"excluded: {N_EVENTS} event messages" in excluded
    assert code == (0 if response_time_analysis(bus.message_set).schedulable else 1)


def test_min_interval_is_the_sporadic_period_of_the_analysis(big_dbc, capsys):
    path, _, events = big_dbc
    bus = read_dbc(path, aperiodic=0.05)
    by_name = {m.name: m for m in bus.message_set.messages}
    assert len(by_name) == N_MESSAGES
    assert all(by_name[e].period_s == pytest.approx(0.05) for e in events)
    # Oracle: the same messages with the interval written as their period, built by hand.
    explicit = MessageSet(
        messages=tuple(
            Message(name=m.name, can_id=m.can_id, n_bytes=m.n_bytes, node=m.node,
                    period_s=0.05 if m.name in events else m.period_s)
            for m in bus.message_set.messages
        ),
        bitrate_bps=500_000,
    )  # fmt: skip
    want = {r.name: r.wcrt_s for r in response_time_analysis(explicit).responses}
    got = {r.name: r.wcrt_s for r in response_time_analysis(bus.message_set).responses}
    assert got == want
    code = main(["can-bound", str(path), "--aperiodic", "min-interval=50"])
    out = capsys.readouterr().out
    assert f"sporadic: {N_EVENTS} event messages" in out and "50 ms" in out
    assert len([ln for ln in out.splitlines() if ln.startswith("Msg")]) == N_MESSAGES
    assert code in (0, 1)


@pytest.mark.parametrize("value", ["min-interval=0", "min-interval=-5", "min-interval=x",
                                   "every=10", "error"])  # fmt: skip
def test_bad_aperiodic_flag_is_a_usage_error(big_dbc, capsys, value):
    path, _, _ = big_dbc
    assert main(["can-bound", str(path), "--aperiodic", value]) == 2
    err = capsys.readouterr().err
    assert "--aperiodic" in err and value in err and len(err.strip().splitlines()) == 1
