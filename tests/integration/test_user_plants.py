"""User plants in campaigns: matrices, a python-control object and a PWA table run with the
paper's MPC designed for them; the method's assumptions are checked when the campaign is read."""

from __future__ import annotations

import copy
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from ncsverify.campaign import expand, parse_campaign
from ncsverify.errors import ConfigError
from ncsverify.invariants import INVARIANTS
from ncsverify.runner import simulate_runs

MOTOR = {
    "A": [[-2.0, 4.0], [-0.5, -10.0]],  # speed (rad/s), current (A)
    "B": [0.0, 5.0],
    "C": [1.0, 0.0],
    "u_min": -12.0,
    "u_max": 12.0,
    "du_max_per_s": 400.0,
    "state_names": ["speed", "current"],
    "input_name": "voltage",
    "input_unit": "V",
    "output_name": "speed",
    "output_unit": "rad/s",
}


def _campaign(model: dict, *, kind: str = "lti", runs: int = 2, **plant) -> dict:
    return {
        "name": "user-plant",
        "seed": 3,
        "runs": runs,
        "plant": {"kind": kind, "model": copy.deepcopy(model), **plant},
        "network": {
            "design_tau_max_s": 0.009,
            "sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.009},
            "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.009},
        },
        "reference": {"kind": "step", "name": "s", "start": 0.0, "end": 2.0, "at_s": 0.05,
                      "duration_s": 0.3},
        "controller": {"kind": "mpc", "solver": "exact"},
        "simulation": {"Ts_s": 0.005},
    }


def _rows(mapping: dict) -> list[dict]:
    runs = expand(parse_campaign(mapping, source="user-plant test"))
    rows = simulate_runs(list(runs), {name: {} for name in INVARIANTS})
    for row in rows:
        assert row["error"] is None, row["error"]
    return rows


def test_a_matrix_plant_runs_with_the_mpc_designed_for_it():
    mapping = _campaign(MOTOR, parameters={"A[1,1]": {"dist": "uniform-relative",
                                                      "low": -0.05, "high": 0.05}})  # fmt: skip
    rows = _rows(mapping)
    assert len(rows) == 2
    assert all(row["I1_margin"] >= 0 for row in rows)  # the box holds by construction
    assert all(row["solver_work_max"] > 0 for row in rows)  # Problem 2 was solved


def test_python_control_object_gives_the_matrix_plants_bits(tmp_path, monkeypatch):
    pytest.importorskip("control")
    (tmp_path / "user_motor.py").write_text(textwrap.dedent(f"""
        import control
        SYS = control.ss({MOTOR["A"]}, [[0.0], [5.0]], [[1.0, 0.0]], 0.0,
                         states=["speed", "current"], inputs=["voltage"], outputs=["speed"])
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    model = {k: v for k, v in MOTOR.items() if k not in ("A", "B", "C")}
    model["statespace"] = "user_motor:SYS"
    from_object = _rows(_campaign(model))
    from_matrices = _rows(_campaign(MOTOR))
    for a, b in zip(from_object, from_matrices, strict=True):
        for key in a:
            if key.endswith("_margin") and a[key] is not None and a[key] == a[key]:
                assert a[key] == b[key], key


@pytest.mark.parametrize(
    ("reference", "words"),
    [
        ("no_such_module_xyz:SYS", "module 'no_such_module_xyz' not found"),
        ("user_broken:SYS", "importing 'user_broken' failed (ZeroDivisionError"),
        ("user_motor_ok:NOPE", "has no attribute 'NOPE'"),
        ("not a reference", "must be a reference 'package.module:attribute'"),
    ],
)
def test_a_bad_statespace_reference_names_the_key(tmp_path, monkeypatch, reference, words):
    (tmp_path / "user_broken.py").write_text("1 / 0\n")
    (tmp_path / "user_motor_ok.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    model = {k: v for k, v in MOTOR.items() if k not in ("A", "B", "C")}
    model["statespace"] = reference
    with pytest.raises(ConfigError, match=r"plant\.model\.statespace") as info:
        parse_campaign(_campaign(model))
    assert words in str(info.value)


def test_a_pwa_table_runs_with_the_mpc():
    table = {
        "C": [1.0, 0.0], "u_min": -12.0, "u_max": 12.0, "du_max_per_s": 400.0,
        "pieces": [
            {"A": MOTOR["A"], "B": MOTOR["B"], "G": [[1.0, 0.0]], "h": [1.0]},
            {"A": [[-2.5, 4.0], [-0.5, -10.0]], "B": MOTOR["B"], "f": [0.5, 0.0],
             "G": [[-1.0, 0.0]], "h": [-1.0]},
        ],
    }  # fmt: skip
    rows = _rows(_campaign(table, kind="pwa"))
    assert all(row["I1_margin"] >= 0 for row in rows)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"end": 50.0}, "outside the input box"),
        ({"A": [[1e-2, 0.0], [0.0, -10.0]], "B": [0.0, 5.0], "C": [0.0, 1.0]},
         "not reachable from the input"),
    ],
)  # fmt: skip
def test_the_method_is_refused_where_its_assumptions_fail(change, words):
    mapping = _campaign({**MOTOR, **{k: v for k, v in change.items() if k != "end"}})
    if "end" in change:
        mapping["reference"]["end"] = change["end"]
    with pytest.raises(ConfigError, match=words):
        parse_campaign(mapping)


def test_cli_refuses_an_unknown_model_key_with_exit_2(tmp_path):
    text = textwrap.dedent("""
        name = "bad-model"
        seed = 1
        runs = 1
        [plant]
        kind = "lti"
        [plant.model]
        A = [[-1.0]]
        B = [1.0]
        C = [1.0]
        u_min = -1.0
        u_max = 1.0
        u_maxx = 2.0
        [network]
        design_tau_max_s = 0.005
        sensor_to_controller = { kind = "uniform", tau_max_s = 0.005 }
        controller_to_actuator = { kind = "uniform", tau_max_s = 0.005 }
        [reference]
        kind = "step"
        name = "s"
        start = 0.0
        end = 0.5
        at_s = 0.1
        duration_s = 0.5
    """)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    proc = subprocess.run(
        [sys.executable, "-m", "ncsverify", "validate", str(path)],
        capture_output=True, text=True, cwd=Path(__file__).parents[2],
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "plant.model.u_maxx" in proc.stderr and "u_max" in proc.stderr
    assert "Traceback" not in proc.stderr


MOTOR_MODULE = '''
from ncsverify.plant.lti import lti_plant


def motor(k: float = 5.0, tau: float = 0.5):
    """A DC motor speed loop: speed (rad/s), current (A); input voltage (V)."""
    return lti_plant([[-1.0 / tau, 4.0], [-0.5, -10.0]], [0.0, k], [1.0, 0.0],
                     u_min=-12.0, u_max=12.0, du_max_per_s=400.0, output_name="speed",
                     output_unit="rad/s", input_name="voltage", input_unit="V")
'''


def test_a_user_plant_factory_named_by_reference_runs_with_sampled_parameters(
    tmp_path, monkeypatch
):
    (tmp_path / "user_plants_mod.py").write_text(MOTOR_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    mapping = _campaign(MOTOR)
    mapping["plant"] = {"kind": "user_plants_mod:motor",
                        "parameters": {"k": {"dist": "uniform-relative", "low": -0.1,
                                             "high": 0.1}}}  # fmt: skip
    rows = _rows(mapping)
    assert all(row["I1_margin"] >= 0 for row in rows)
    # the parameters are the factory's numeric keywords
    mapping["plant"]["parameters"] = {"kk": {"dist": "uniform", "low": 1.0, "high": 2.0}}
    with pytest.raises(ConfigError, match=r"plant\.parameters\.kk.*did you mean 'k'"):
        parse_campaign(mapping)


@pytest.mark.parametrize(
    ("kind", "words"),
    [
        ("missing_user_mod:motor", "plant.kind = 'missing_user_mod:motor': module "),
        ("user_plants_mod:nope", "has no attribute 'nope'"),
        ("no-such-entry-point", "plant.kind must be one of"),
    ],
)
def test_a_missing_user_plant_names_the_key(tmp_path, monkeypatch, kind, words):
    (tmp_path / "user_plants_mod.py").write_text(MOTOR_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    mapping = _campaign(MOTOR)
    mapping["plant"] = {"kind": kind}
    with pytest.raises(ConfigError) as info:
        parse_campaign(mapping)
    assert words in str(info.value)


CONTROLLER_MODULE = '''
import numpy as np
from ncsverify.control.base import ControllerState
from ncsverify.usercontrol import CallableController, decision_record


def hold_step(view, memory):
    """Per-run: u_ss plus a proportional term, within the box."""
    e = view.reference - float(view.x_hat[0])
    return min(max(view.u_ss + 0.5 * e, view.u_min), view.u_max), memory + 1


def callable_p(gain: float = 0.5):
    return CallableController(fn=hold_step, init=lambda: 0)


class BatchedP:
    """Batched: u = u_ss + gain (r - y), clipped to the box."""

    def __init__(self, gain: float = 0.5, design=None):
        self.gain = gain
        self.ts = design.Ts_s

    def initial_state(self, n_runs, u0):
        r = n_runs
        return ControllerState(u_prev=np.broadcast_to(np.asarray(u0, float), (r,)).copy(),
                               lam_prev=np.full(r, np.nan), k=np.ones(r, dtype=np.int64))

    def step(self, state, inputs):
        u = inputs.u_ss + self.gain * (inputs.reference - inputs.x_hat[:, 0])
        u = np.clip(u, inputs.u_min, inputs.u_max)
        k = np.where(inputs.reference_changed, 1, state.k)
        return (ControllerState(u_prev=u, lam_prev=state.lam_prev, k=k + 1),
                decision_record(u, k))


def broken(gain: float = 1.0):
    raise RuntimeError("no licence")


def not_a_controller():
    return 42
'''


@pytest.mark.parametrize("kind", ["user_ctrl_mod:callable_p", "user_ctrl_mod:BatchedP"])
def test_a_user_controller_runs_beside_the_mpc(tmp_path, monkeypatch, kind):
    (tmp_path / "user_ctrl_mod.py").write_text(CONTROLLER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    mapping = _campaign(MOTOR, runs=4)
    mapping["controller"] = {"kind": {"dist": "choice", "values": ["mpc", kind]},
                             "settings": {"P_scale": 100.0}}  # fmt: skip
    runs = list(expand(parse_campaign(mapping, source="user controller test")))
    assert [r.controller["kind"] for r in runs] == ["mpc", kind] * 2
    rows = simulate_runs(runs, {name: {} for name in INVARIANTS})
    for run, row in zip(runs, rows, strict=True):
        assert row["error"] is None, row["error"]
        (alone,) = simulate_runs([run], {name: {} for name in INVARIANTS})
        for key, value in row.items():  # the same bits alone and in the batch
            if key.endswith("_margin") and value is not pd.NA:
                assert value == alone[key] or (value != value and alone[key] != alone[key]), key
        if run.controller["kind"] == kind:
            assert row["I5_margin"] is pd.NA or row["I5_margin"] != row["I5_margin"]
            assert row["solver_work_max"] == 0
        else:
            assert row["solver_work_max"] > 0


@pytest.mark.parametrize(
    ("kind", "words"),
    [
        ("user_ctrl_mod:nothing", "controller.kind = 'user_ctrl_mod:nothing': 'user_ctrl_mod' "
                                  "has no attribute 'nothing'"),
        ("user_ctrl_mod:broken", "building the controller raised RuntimeError: no licence"),
        ("user_ctrl_mod:not_a_controller", "int has no method 'initial_state'"),
        ("user_ctrl_mod:np", "expected a ControllerEntry or a controller factory, got module"),
    ],
)
def test_a_bad_user_controller_names_the_key(tmp_path, monkeypatch, kind, words):
    (tmp_path / "user_ctrl_mod.py").write_text(CONTROLLER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    mapping = _campaign(MOTOR)
    mapping["controller"] = {"kind": kind}
    with pytest.raises(ConfigError) as info:
        parse_campaign(mapping)
    assert words in str(info.value)
