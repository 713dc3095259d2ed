"""Bus files: the shipped TOML example, a DBC with cycle times, and errors naming line/field."""

from __future__ import annotations

from pathlib import Path

import pytest

from ncsverify.errors import ConfigError
from ncsverify.network import load_dbc, load_message_set, load_toml, response_time_analysis

EXAMPLE = Path(__file__).parents[2] / "ncsverify" / "network" / "data" / "drivetrain_bus.toml"
DBC = Path(__file__).parents[1] / "data" / "network_drivetrain.dbc"


def _line_of(text: str, needle: str, *, after: str | None = None) -> int:
    lines = text.splitlines()
    start = 0 if after is None else next(i for i, s in enumerate(lines) if after in s)
    return next(i for i, s in enumerate(lines) if i >= start and needle in s) + 1


def test_example_bus_loads_with_chains_and_is_schedulable():
    bus = load_toml(EXAMPLE)
    assert bus.bitrate_bps == 500_000
    assert {"engine_speed", "wheel_speed", "torque_request"} <= {m.name for m in bus.messages}
    assert [c.name for c in bus.chains] == ["wheel_speed_loop", "engine_speed_loop"]
    wheel = bus.message("wheel_speed")
    assert (wheel.can_id, wheel.period_s, wheel.n_bytes, wheel.node) == (0x0D0, 5e-3, 8, "ABS")
    assert wheel.jitter_s == pytest.approx(0.2e-3)
    assert bus.message("diagnostics").extended
    assert response_time_analysis(bus).schedulable


def test_dbc_with_cycle_times_and_baudrate_loads():
    bus = load_dbc(DBC)
    assert bus.bitrate_bps == 500_000  # BA_ "Baudrate"
    by_name = {m.name: m for m in bus.messages}
    assert by_name["TorqueRequest"].period_s == pytest.approx(5e-3)  # GenMsgCycleTime 5
    assert by_name["EngineSpeed"].period_s == pytest.approx(10e-3)
    assert by_name["TorqueRequest"].n_bytes == 4
    assert by_name["TorqueRequest"].node == "TCU"
    gw = by_name["GatewayStatus"]
    assert gw.extended and gw.can_id == 0x18FF0500
    assert load_message_set(DBC, bitrate_bps=250_000).bitrate_bps == 250_000


def test_dbc_without_cycle_time_names_message_and_line(tmp_path):
    text = DBC.read_text().replace('BA_ "GenMsgCycleTime" BO_ 288 10;\n', "")
    path = tmp_path / "nocycle.dbc"
    path.write_text(text)
    line = _line_of(text, "BO_ 288 WheelSpeed")
    with pytest.raises(ConfigError, match=rf"nocycle.dbc line {line}: message 'WheelSpeed'"):
        load_dbc(path)
    assert "WheelSpeed" not in {m.name for m in load_dbc(path, skip_aperiodic=True).messages}


def test_malformed_dbc_names_file_and_line(tmp_path):
    text = DBC.read_text().replace(
        "BO_ 160 TorqueRequest: 4 TCU", "BO_ 160 TorqueRequest: four TCU"
    )
    path = tmp_path / "broken.dbc"
    path.write_text(text)
    line = _line_of(text, "TorqueRequest: four")
    with pytest.raises(ConfigError, match=rf"broken.dbc: DBC parse error at line {line},"):
        load_dbc(path)


def test_malformed_toml_syntax_names_line(tmp_path):
    text = EXAMPLE.read_text().replace("period_ms = 10\n", "period_ms = = 10\n", 1)
    path = tmp_path / "syntax.toml"
    path.write_text(text)
    line = _line_of(text, "period_ms = = 10")
    with pytest.raises(ConfigError, match=rf"syntax.toml: TOML syntax error: .*line {line}"):
        load_toml(path)


@pytest.mark.parametrize(
    ("old", "new", "after", "pattern"),
    [
        (
            "bytes = 4",
            "bytes = 9",
            "torque_request",
            r"messages\[1\] \('torque_request'\)\.n_bytes must be <= 8",
        ),
        ("period_ms = 5", "period_ms = -5", "torque_request", r"period_s must be > 0, got -0.005"),
        ("id = 0x0D0", "id = 0x800", "wheel_speed", r"can_id must be <= 0x7ff"),
        ("id = 0x0D0", "idd = 0x0D0", "wheel_speed", r"unknown key idd \(did you mean 'id'\?\)"),
        (
            "bitrate_bps = 500_000",
            'bitrate_bps = "fast"',
            None,
            r"bus.bitrate_bps must be a number",
        ),
        (
            'actuator = "torque_request"',
            'actuator = "torque_reqest"',
            "wheel_speed_loop",
            r"chains\[0\]\.actuator names unknown message 'torque_reqest'",
        ),
    ],
)
def test_semantic_toml_errors_name_line_and_field(tmp_path, old, new, after, pattern):
    text = EXAMPLE.read_text()
    start = 0 if after is None else text.index(after)
    text = text[:start] + text[start:].replace(old, new, 1)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    line = _line_of(text, new, after=after)
    with pytest.raises(ConfigError, match=rf"bad.toml line {line}: .*{pattern}"):
        load_toml(path)


def test_missing_keys_and_files(tmp_path):
    path = tmp_path / "nobytes.toml"
    path.write_text(
        '[bus]\nbitrate_bps = 500000\n\n[[messages]]\nname = "a"\nid = 1\nperiod_ms = 5\n'
    )
    with pytest.raises(ConfigError, match=r"line 4: messages\[0\] \('a'\)\.bytes is required"):
        load_toml(path)
    with pytest.raises(ConfigError, match="no such file"):
        load_message_set(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match=r"unknown bus file type '\.json'"):
        load_message_set(tmp_path / "bus.json")
