"""Malformed campaign files, table-driven: ``validate F`` and ``run F --out TMP/out`` both exit 2
with one line on stderr naming the key (or the file), no traceback, and nothing written.

Each case is a campaign file (text or raw bytes) and the text its error must contain. One
interpreter runs the CLI entry point on every case (an interpreter per call would cost ~2 s of
imports each); stdout and stderr of each call are captured separately.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from ncsverify.campaign import limits
from ncsverify.campaign.schema import MAX_RUNS
from ncsverify.campaign.strategies import minimal_campaign, to_toml

ROOT = Path(__file__).parents[2]
SECRET = "SECRET-CONTENT-7f3a"  # planted in referenced files: no message may echo it

_DRIVER = r"""
import contextlib, io, json, sys, traceback
from ncsverify.cli import main
cases = json.loads(sys.argv[1])
out = []
for case in cases:
    result = {}
    for name, argv in (("validate", ["validate", case["file"]]),
                       ("run", ["run", case["file"], "--out", case["out"], "--no-report"])):
        so, se = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code
            except BaseException:
                code = "raised"
                traceback.print_exc()
        result[name] = {"code": code, "stdout": so.getvalue(), "stderr": se.getvalue()}
    out.append(result)
print(json.dumps(out))
"""


def _with(path: tuple[Any, ...], value: Any, base: dict | None = None) -> dict:
    m = minimal_campaign() if base is None else base
    node = m
    for key in path[:-1]:
        node = node.setdefault(key, {})
    node[path[-1]] = value
    return m


def _without(*path: str) -> dict:
    m = minimal_campaign()
    node = m
    for key in path[:-1]:
        node = node[key]
    node.pop(path[-1])
    return m


S2C = ("network", "sensor_to_controller")
CA = ("network", "controller_to_actuator")


def _linear(Ts: float, duration_s: float) -> dict:
    m = minimal_campaign()
    m["plant"] = {"kind": "double-integrator"}
    m["reference"] = {
        "kind": "step", "start": 0.0, "end": 1.0, "at_s": 0.0, "duration_s": duration_s,
    }  # fmt: skip
    m["simulation"]["Ts_s"] = Ts
    m["network"] = {
        "design_tau_max_s": Ts,
        "sensor_to_controller": {"kind": "uniform", "tau_max_s": Ts},
        "controller_to_actuator": {"kind": "uniform", "tau_max_s": Ts},
    }
    return m


def _toml(m: dict) -> str:
    return to_toml(m)


GOOD = _toml(minimal_campaign())

# (label, file content: str (UTF-8 text) or bytes, text the one-line error must contain).
# "{file}" in the expected text stands for the case's file name.
CASES: list[tuple[str, str | bytes, str]] = [
    # --- the file itself
    ("binary file", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + SECRET.encode(), "binary"),
    ("not UTF-8", ("name = 'caf\xe9'\n" + GOOD).encode("latin-1"), "not UTF-8"),
    ("deeply nested array", "x = " + "[" * 3000 + "]" * 3000 + "\n", "nested deeper"),
    (
        "deeply nested tables",
        "name = 'x'\nseed = 1\n["
        + ".".join(["network", "sensor_to_controller", *["good"] * 60])
        + "]\nkind = 'uniform'\n",
        "nested deeper",
    ),
    ("too large", GOOD + ("#" * 1023 + "\n") * 1025, "larger than 1 MiB"),
    ("empty file", "", "name is required"),
    ("TOML syntax", GOOD + "seed = = 1\n", "TOML syntax error"),
    ("duplicated key", GOOD + "seed = 8\n", "TOML syntax error"),
    ("duplicated table", "[plant]\nkind = 'drivetrain'\n[plant]\ngear = 1\n", "TOML syntax error"),
    ("unterminated string", 'name = "smoke\n', "TOML syntax error"),
    # --- name: a slug for reports/<name>
    ("name climbs out", _toml(_with(("name",), "../../x")), "name must be"),
    ("name absolute", _toml(_with(("name",), "/tmp/evil")), "name must be"),
    ("name with separator", _toml(_with(("name",), "a/b")), "name must be"),
    ("name with backslash", _toml(_with(("name",), "a\\b")), "name must be"),
    ("name empty", _toml(_with(("name",), "")), "name must be"),
    ("name dot-dot", _toml(_with(("name",), "..")), "name must be"),
    ("name control char", GOOD.replace('"minimal"', '"a\\u0007b"'), "name must be"),
    ("name newline", GOOD.replace('"minimal"', '"a\\nb"'), "name must be"),
    ("name too long", _toml(_with(("name",), "x" * 65)), "name must be"),
    ("name not a string", _toml(_with(("name",), 5)), "name must be"),
    ("name option-like", _toml(_with(("name",), "-rf")), "name must be"),
    # --- degenerate campaigns
    ("Ts in ms", _toml(_with(("simulation", "Ts_s"), 5)), "simulation.Ts_s = 5 does not resolve"),
    ("Ts of 10 s", _toml(_with(("simulation", "Ts_s"), 10)), "simulation.Ts_s = 10"),
    ("Ts coarse", _toml(_with(("simulation", "Ts_s"), 0.01)), "simulation.Ts_s = 0.01"),
    ("Ts negative", _toml(_with(("simulation", "Ts_s"), -0.005)), "simulation.Ts_s must be > 0"),
    ("Ts NaN", _toml(_with(("simulation", "Ts_s"), float("nan"))), "simulation.Ts_s must be"),
    ("Ts inf", _toml(_with(("simulation", "Ts_s"), float("inf"))), "simulation.Ts_s must be"),
    ("Ts a string", _toml(_with(("simulation", "Ts_s"), "5ms")), "simulation.Ts_s must be"),
    (
        "simulation shorter than reference",
        _toml(_with(("simulation", "duration_s"), 0.5)),
        "simulation.duration_s = 0.5",
    ),
    ("reference segment short", _toml(_with(("reference", "at_s"), 0.02)), "reference segment"),
    ("reference after the end", _toml(_with(("reference", "at_s"), 1.5)), "changes at t = 1.5"),
    ("simulation of few samples", _toml(_linear(1.0, 5.0)), "simulation.Ts_s = 1 leaves"),
    (
        "design for no delay",
        _toml(_with(("network", "design_tau_max_s"), 0.0)),
        "network.design_tau_max_s = 0",
    ),
    (
        "delay windows explode",
        _toml(_with(("network", "design_tau_max_s"), 1.0)),
        "network.design_tau_max_s = 1 s is 200 samples",
    ),
    ("runs 10**12", _toml(_with(("runs",), 10**12)), "runs must be <= 10000000"),
    # --- types and values
    ("runs a string", _toml(_with(("runs",), "ten")), "runs must be an integer"),
    ("runs negative", _toml(_with(("runs",), -1)), "runs must be >= 1"),
    ("runs zero", _toml(_with(("runs",), 0)), "runs must be >= 1"),
    ("runs fractional", _toml(_with(("runs",), 1.5)), "runs must be an integer"),
    ("seed negative", _toml(_with(("seed",), -1)), "seed must be >= 0"),
    ("seed a string", _toml(_with(("seed",), "x")), "seed must be an integer"),
    ("unknown top key", _toml(_with(("seeds",), 3)), "unknown key seeds (did you mean 'seed'?)"),
    ("unknown network key", _toml(_with((*S2C, "tau_maxs"), 0.01)), "tau_maxs"),
    ("tau_max negative", _toml(_with((*S2C, "tau_max_s"), -0.001)), "tau_max_s must be > 0"),
    ("tau_max NaN", _toml(_with((*CA, "tau_max_s"), float("nan"))), "tau_max_s must be finite"),
    ("tau_max inf", _toml(_with((*CA, "tau_max_s"), float("inf"))), "tau_max_s must be finite"),
    ("delay kind unknown", _toml(_with((*S2C, "kind"), "uniformm")), "sensor_to_controller.kind"),
    ("network channel a number", _toml(_with(S2C, 0.017)), "network.sensor_to_controller"),
    ("missing channel", _toml(_without(*S2C)), "network.sensor_to_controller is required"),
    ("missing network", _toml(_without("network")), "network is required"),
    (
        "empty delay choice",
        _toml(_with(S2C, {"kind": "choice", "options": []})),
        "network.sensor_to_controller.options",
    ),
    (
        "unknown distribution",
        _toml(_with(("plant", "parameters", "k_s", "dist"), "uniformm")),
        "plant.parameters.k_s.dist",
    ),
    (
        "distribution low >= high",
        _toml(_with(("plant", "parameters", "k_s", "low"), 0.2)),
        "plant.parameters.k_s.low",
    ),
    (
        "distribution NaN bound",
        _toml(_with(("plant", "parameters", "k_s", "high"), float("nan"))),
        "plant.parameters.k_s.high",
    ),
    (
        "empty choice list",
        _toml(_with(("simulation", "fidelity"), {"dist": "choice", "values": []})),
        "simulation.fidelity",
    ),
    (
        "unbounded tau distribution",
        _toml(_with((*S2C, "tau_max_s"), {"dist": "normal", "mean": 0.01, "std": 0.001})),
        "network.sensor_to_controller.tau_max_s",
    ),
    ("design kind", _toml(_with(("design", "kind"), "montecarlo")), "design.kind"),
    (
        "sobol not a power of 2",
        _toml(_with(("runs",), 6, _with(("design",), {"kind": "sobol"}))),
        "power of 2",
    ),
    ("fidelity", _toml(_with(("simulation", "fidelity"), "on_arrival")), "simulation.fidelity"),
    ("substep > Ts", _toml(_with(("simulation", "substep_s"), 0.01)), "simulation.substep_s"),
    ("gear 9", _toml(_with(("plant", "gear"), 9)), "gear"),
    ("gear 0", _toml(_with(("plant", "gear"), 0)), "plant.gear must be >= 1"),
    ("gear a string", _toml(_with(("plant", "gear"), "first")), "plant.gear"),
    ("plant kind", _toml(_with(("plant", "kind"), "drivetrane")), "plant.kind"),
    (
        "unknown plant parameter",
        _toml(_with(("plant", "parameters", "k_ss"), {"dist": "constant", "value": 1.0})),
        "k_ss",
    ),
    ("controller rho", _toml(_with(("controller",), {"settings": {"rho": 1.5}})), "rho"),
    ("controller solver", _toml(_with(("controller",), {"solver": "gurobi"})), "solver"),
    ("unknown invariant", _toml(_with(("invariants",), {"I11": {}})), "invariants.I11"),
    ("target_p", _toml(_with(("invariants",), {"I3": {"target_p": 1.5}})), "I3.target_p"),
    ("gate not bool", _toml(_with(("invariants",), {"I3": {"gate": "yes"}})), "I3.gate"),
    ("confidence 1", _toml(_with(("statistics",), {"confidence": 1.0})), "confidence"),
    ("sided", _toml(_with(("statistics",), {"sided": "three-sided"})), "statistics.sided"),
    ("keep negative", _toml(_with(("keep",), {"random_sample": -1})), "keep.random_sample"),
    ("reference kind", _toml(_with(("reference", "kind"), "stepp")), "reference.kind"),
    (
        "reference name",
        _toml(_with(("reference",), {"kind": "named", "name": "accel"})),
        "reference.name must be one of ['acceleration', 'tip-in-out'], got 'accel'",
    ),
    (
        "empty reference choice",
        _toml(_with(("reference",), {"kind": "choice", "options": []})),
        "reference.options",
    ),
    # --- files the campaign references (resolved next to the campaign file)
    (
        "trace CSV missing",
        _toml(_with(S2C, {"kind": "trace", "csv": "absent.csv"})),
        "absent.csv': no such file",
    ),
    (
        "trace CSV binary",
        _toml(_with(S2C, {"kind": "trace", "csv": "binary.csv"})),
        "binary.csv' is a binary file",
    ),
    (
        "trace CSV wrong header",
        _toml(_with(S2C, {"kind": "trace", "csv": "header.csv", "delay_column": "delay_s"})),
        "no column 'delay_s'",
    ),
    (
        "trace CSV bad cell",
        _toml(_with(S2C, {"kind": "trace", "csv": "cell.csv", "delay_column": "delay_s"})),
        "line 3: delay_s must be a number",
    ),
    (
        "trace CSV is a folder",
        _toml(_with(S2C, {"kind": "trace", "csv": "folder.csv"})),
        "folder.csv' is a folder",
    ),
    (
        "bus file missing",
        _toml(_with(S2C, {"kind": "can_bus", "bus": "absent_bus.toml", "message": "m"})),
        "absent_bus.toml': no such file",
    ),
    (
        "bus file binary",
        _toml(_with(S2C, {"kind": "can_bus", "bus": "binary_bus.toml", "message": "m"})),
        "binary_bus.toml' is a binary file",
    ),
]


def _write_referenced_files(folder: Path) -> None:
    (folder / "binary.csv").write_bytes(b"delay_s\n\x00\x01" + SECRET.encode())
    (folder / "header.csv").write_text(f"{SECRET},other\n0.001,2\n", encoding="utf-8")
    (folder / "cell.csv").write_text(f"delay_s\n0.001\n{SECRET}\n", encoding="utf-8")
    (folder / "folder.csv").mkdir()
    (folder / "binary_bus.toml").write_bytes(b"\x00\xff" + SECRET.encode())


def _run_cases(tmp_path: Path, files: list[Path]) -> list[dict]:
    cases = [{"file": str(f), "out": str(tmp_path / f"out{i}")} for i, f in enumerate(files)]
    res = subprocess.run(
        [sys.executable, "-c", _DRIVER, json.dumps(cases)],
        cwd=ROOT,  # not the campaigns' folder: referenced files must resolve next to the campaign
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    return json.loads(res.stdout)


def _assert_refused(label: str, expected: str, result: dict, out: Path) -> None:
    for command in ("validate", "run"):
        r = result[command]
        both = r["stdout"] + r["stderr"]
        assert r["code"] == 2, (label, command, r)
        assert "Traceback" not in both, (label, command, both)
        assert SECRET not in both, (label, command, both)
        lines = r["stderr"].strip().splitlines()
        assert len(lines) == 1, (label, command, r["stderr"])
        assert lines[0].startswith(f"ncsverify {command}: error: "), (label, lines[0])
        assert expected in lines[0], (label, command, lines[0])
        assert r["stdout"] == "", (label, command, r["stdout"])
    assert not out.exists(), (label, "wrote", sorted(out.rglob("*")))


def test_at_least_fifty_malformed_campaigns():
    assert len(CASES) >= 50
    assert len({label for label, _, _ in CASES}) == len(CASES)


def test_every_malformed_campaign_exits_2_naming_the_key_and_writes_nothing(tmp_path):
    folder = tmp_path / "campaigns"
    folder.mkdir()
    _write_referenced_files(folder)
    files = []
    for i, (_label, content, _expected) in enumerate(CASES):
        path = folder / f"case{i:02d}.toml"
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content, encoding="utf-8")
        files.append(path)
    files += [folder / "absent.toml", folder / "a-folder.toml"]
    (folder / "a-folder.toml").mkdir()
    expected = [e for _, _, e in CASES] + ["absent.toml': no such file", "is a folder"]
    labels = [label for label, _, _ in CASES] + ["missing file", "folder as campaign"]
    results = _run_cases(tmp_path, files)
    for i, (label, want, result) in enumerate(zip(labels, expected, results, strict=True)):
        _assert_refused(label, want, result, tmp_path / f"out{i}")


def test_memory_beyond_the_machine_is_refused(tmp_path):
    runs = MAX_RUNS
    machine = limits.machine_memory_bytes()
    if machine is None or machine > runs * limits.BYTES_PER_RUN:
        pytest.skip("this machine could hold 10**7 runs")
    path = tmp_path / "huge.toml"
    path.write_text(_toml(_with(("runs",), runs)), encoding="utf-8")
    (result,) = _run_cases(tmp_path, [path])
    _assert_refused("memory", f"runs = {runs} needs about", result, tmp_path / "out0")


def test_referenced_trace_resolves_next_to_the_campaign(tmp_path):
    folder = tmp_path / "elsewhere"
    folder.mkdir()
    (folder / "trace.csv").write_text("delay_s\n0.001\n0.004\n0.002\n", encoding="utf-8")
    m = _with(S2C, {"kind": "trace", "csv": "trace.csv", "delay_column": "delay_s"})
    path = folder / "trace-campaign.toml"
    path.write_text(_toml(m), encoding="utf-8")
    res = subprocess.run(
        [sys.executable, "-m", "ncsverify", "validate", str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert "sensor_to_controller: trace" in res.stdout
