"""Plants with several inputs in campaigns (docs/method.md §6.1.2), against independent oracles:
the propagation against scipy's ``expm`` of the augmented matrix built here, the closed loop
against the one-input path on the same plant (a second input with a zero column of B), the
per-input invariants on hand-broken traces, I8's LP against a grid search, the realised u^d
inside the box Wu of every input under drawn delays, the refusals of what is not derived, and
the shipped two-input campaign taken to a report, the same for --jobs 1 and 2."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.linalg
from hypothesis import HealthCheck, given, settings

from ncsverify.invariants import InvariantContext, check_invariants
from ncsverify.plant.base import INPUT_RANGE_UNIT, input_margin_scale
from ncsverify.plant.lti import lti_plant
from ncsverify.plant.propagate import Propagator
from ncsverify.sim.controller_node import design_controller
from ncsverify.sim.engine import LoopSettings, simulate
from ncsverify.testing import delay_sequences

ROOT = Path(__file__).resolve().parents[2]
CAMPAIGN = ROOT / "campaigns" / "user-lti-two-inputs.toml"

# Two carts coupled by springs, one motor each (the shipped campaign's plant).
CARTS_A = np.array([[0.0, 1.0, 0.0, 0.0], [-8.0, -0.5, 4.0, 0.0], [0.0, 0.0, 0.0, 1.0],
                    [4.0, 0.0, -4.0, -0.5]])  # fmt: skip
CARTS_B = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
CARTS_C = np.array([0.0, 0.0, 1.0, 0.0])
TAU = 0.03
TS = 0.02


def _carts(**kw):
    box = {"u_min": -5.0, "u_max": 5.0, "du_max_per_s": 50.0, **kw}
    return lti_plant(CARTS_A, CARTS_B, CARTS_C, **box)


def _context(plant, design, trace, **kw) -> InvariantContext:
    c = plant.constraints
    return InvariantContext(
        u_min=c.u_min, u_max=c.u_max, du_max=design.du_max, x_min=c.x_min, x_max=c.x_max,
        tau_max_sc_s=TAU, tau_max_ca_s=TAU, output=trace.X @ CARTS_C,
        input_scale=input_margin_scale(plant.signals, c), **kw,
    )  # fmt: skip


def _simulate(design, plant, tau_sc, tau_ca, reference):
    ss = plant.steady_state(0.0)
    R = reference.shape[0]
    return simulate(
        design, Propagator(plant, substep_s=5e-4), x0=np.tile(ss.x_ss, (R, 1)),
        u0=np.tile(np.atleast_1d(ss.u_ss), (R, 1)).reshape(R, *np.shape(ss.u_ss)),
        reference=reference, tau_sc_s=tau_sc, tau_ca_s=tau_ca, settings=LoopSettings(),
    )  # fmt: skip


@pytest.fixture(scope="module")
def carts_design():
    plant = _carts()
    design = design_controller(plant, Ts_s=TS, design_reference=0.5, tau_max_sc_s=TAU,
                               tau_max_ca_s=TAU, solver="cvxpy", settings={"R": 25.0})
    return plant, design


# --------------------------------------------------------------------------- propagation
@pytest.mark.parametrize("seed", range(4))
def test_propagation_with_two_inputs_is_the_exponential_of_the_augmented_matrix(seed):
    rng = np.random.default_rng(seed)
    plant = _carts()
    x = rng.normal(size=(5, 4))
    u = rng.uniform(-5, 5, size=(5, 2))
    dt = rng.uniform(0.0, 0.03, size=5)  # whole sub-steps and a remainder
    got, _ = Propagator(plant, substep_s=1e-3).advance(x, u, dt)
    for r in range(5):
        M = np.zeros((6, 6))  # [[A, B], [0, 0]] of ẋ = A x + B u, built here
        M[:4, :4], M[:4, 4:] = CARTS_A, CARTS_B
        E = scipy.linalg.expm(M * dt[r])
        want = E[:4, :4] @ x[r] + E[:4, 4:] @ u[r]
        assert np.allclose(got[r], want, rtol=1e-12, atol=1e-12)
    # superposition: the response to (u1, u2) is the sum of the one-input responses
    one = [lti_plant(CARTS_A, CARTS_B[:, j], CARTS_C, u_min=-5.0, u_max=5.0) for j in range(2)]
    parts = [Propagator(p, substep_s=1e-3).advance(x if j == 0 else 0 * x, u[:, j], dt)[0]
             for j, p in enumerate(one)]  # fmt: skip
    assert np.allclose(got, parts[0] + parts[1], rtol=1e-12, atol=1e-12)


def test_the_entries_of_a_two_column_b_are_sampled_parameters():
    from ncsverify.errors import ConfigError
    from ncsverify.plant.lti import lti_from_config, lti_nominal

    model = {"A": CARTS_A.tolist(), "B": CARTS_B.tolist(), "C": CARTS_C.tolist(),
             "u_min": -5.0, "u_max": [5.0, 4.0]}  # fmt: skip
    nominal = lti_nominal(model)
    assert {"B[1,0]", "B[3,1]"} <= set(nominal) and "B[1]" not in nominal
    plant = lti_from_config(model, {"B[3,1]": 1.2, "A[1,1]": -0.6})
    assert plant.piece.B[3, 1] == 1.2 and plant.piece.A[1, 1] == -0.6 and plant.n_u == 2
    assert np.array_equal(plant.constraints.u_max, [5.0, 4.0])
    with pytest.raises(ConfigError, match=r"plant\.parameters\.B\[1\]: expected 'A\[i,j\]' or "
                                          r"'B\[i,j\]'"):
        lti_from_config(model, {"B[1]": 1.0})


# --------------------------------------------------------------------------- loop oracle
def test_a_second_input_that_does_nothing_gives_the_one_input_loop():
    """A DC servo with a second input whose column of B is 0 and whose box is tiny, through the
    several-input path (cvxpy/Clarabel), against the same servo through the scalar path (the
    exact LP). Problem 2 is the same LP in u1 (u2 = 0 is optimal: it enters only
    ``R·max|u − u_ss|`` with u_ss,2 = 0), so the loops agree up to Clarabel's tolerances:
    1e-10 on feasibility and gap, times 1e3 for the LP's conditioning and the accumulation over
    150 steps of a stable loop, on inputs and states of scale 1."""
    A = [[0.0, 1.0], [0.0, -1.0]]
    options = {"lqr_x_scale": [0.1, 1.0], "lqr_u_scale": 1.0}
    one = lti_plant(A, [0.0, 50.0], [1.0, 0.0], u_min=-1.0, u_max=1.0, du_max_per_s=20.0)
    two = lti_plant(A, [[0.0, 0.0], [50.0, 0.0]], [1.0, 0.0], u_min=[-1.0, -1e-6],
                    u_max=[1.0, 1e-6], du_max_per_s=20.0)  # fmt: skip
    kw = {"Ts_s": 0.01, "design_reference": 1.0, "tau_max_sc_s": 0.015, "tau_max_ca_s": 0.015,
          "settings": options}  # fmt: skip
    d1 = design_controller(one, solver="exact", **kw)
    d2 = design_controller(two, solver="cvxpy", **kw)
    rng = np.random.default_rng(2)
    R, K = 3, 150
    tau_sc, tau_ca = rng.uniform(0, 0.015, (R, K)), rng.uniform(0, 0.015, (R, K))
    reference = np.full((R, K), 1.0)
    reference[:, :20] = 0.0
    t1 = _simulate(d1, one, tau_sc, tau_ca, reference)
    t2 = _simulate(d2, two, tau_sc, tau_ca, reference)
    tol = 1e3 * 1e-10
    assert t2.u.shape == (R, K, 2) and t2.wu.shape == (2,)
    assert np.max(np.abs(t1.u - t2.u[..., 0])) < tol
    assert np.max(np.abs(t1.X - t2.X)) < tol * max(1.0, float(np.abs(t1.X).max()))
    assert np.max(np.abs(t2.u[..., 1])) <= 1e-6 + 1e-9
    assert np.array_equal(t1.status, t2.status)
    assert np.max(np.abs(t1.u)) > 0.5  # the loop did move (not a trivial agreement)


# --------------------------------------------------------------------------- invariants
def test_i1_and_i3_are_checked_per_input_and_catch_a_broken_trace(carts_design):
    plant, design = carts_design
    rng = np.random.default_rng(0)
    R, K = 2, 40
    reference = np.full((R, K), 0.5)
    reference[:, :10] = 0.0
    trace = _simulate(design, plant, rng.uniform(0, TAU, (R, K)), rng.uniform(0, TAU, (R, K)),
                      reference)  # fmt: skip
    ctx = _context(plant, design, trace)
    clean = check_invariants(trace, ctx, enabled=("I1", "I3"))
    assert clean["I1"].passed.all() and clean["I3"].passed.all()
    # the second input beyond its box at one step of run 1; the first input untouched
    broken = dataclasses.replace(trace, u=trace.u.copy(), ud_hi=trace.ud_hi.copy())
    broken.u[1, 25, 1] = 5.0 + 0.3
    broken.ud_hi[1, 30, 1] = design.wu[1] + 0.2
    res = check_invariants(broken, ctx, enabled=("I1", "I3"))
    assert res["I1"].passed.tolist() == [True, False]
    # the jump also breaks the rate bound (5) into and out of step 25, by more than the box
    u2 = broken.u[1, :, 1]
    rate = design.du_max[1] - max(abs(u2[25] - u2[24]), abs(u2[26] - u2[25]))
    assert res["I1"].margin[1] == pytest.approx(min(-0.3, rate), abs=1e-12)
    assert res["I1"].t_worst_s[1] in (pytest.approx(25 * TS), pytest.approx(26 * TS))
    assert res["I3"].passed.tolist() == [True, False]
    assert res["I3"].margin[1] == pytest.approx(-0.2, abs=1e-12)
    # inputs in different units: each margin is a fraction of its own input's range (10 N)
    mixed = _carts(input_names=["force", "torque"], input_units=["N", "Nm"])
    assert mixed.signals.input_unit == INPUT_RANGE_UNIT
    scaled = check_invariants(broken, _context(mixed, design, broken), enabled=("I1", "I3"))
    assert scaled["I1"].margin[1] == pytest.approx(min(-0.3, rate) / 10.0, abs=1e-12)
    assert scaled["I3"].margin[1] == pytest.approx(-0.2 / 10.0, abs=1e-12)


def _i8_trace(e, lo, hi, Bd, wu):
    from ncsverify.sim.trace import BatchTrace

    R, K, n = e.shape
    m = wu.size
    arrays = {name: np.zeros((R, K, m)) for name in ("u", "u_applied", "ud_lo", "ud_hi", "u_ss")}
    arrays.update({name: np.zeros((R, K)) for name in ("lam", "ramp", "lam_w", "cost")})
    arrays.update({name: np.zeros((R, K), dtype=int) for name in (
        "status", "fallback", "ramp_k", "solver_work", "meas_index", "ctrl_index",
        "meas_of_ctrl", "piece_hat", "piece")})  # fmt: skip
    arrays["frozen"] = np.zeros((R, K), dtype=bool)
    arrays.update({name: np.zeros((R, K, n)) for name in ("x_hat", "xd", "x_ss", "wx_lo",
                                                          "wx_hi")})  # fmt: skip
    arrays.update(wxc_lo=lo, wxc_hi=hi, Bd_hat=Bd, pred_error=e, X=np.ones((R, K + 1, n)),
                  reference=np.zeros((R, K)), tau_sc_s=np.zeros((R, K)),
                  tau_ca_s=np.zeros((R, K)), u0=np.zeros((R, m)))  # fmt: skip
    return BatchTrace.from_arrays(Ts_s=0.01, fidelity="sampled", wu=wu, arrays=arrays)


def test_i8_with_two_inputs_is_the_max_over_the_box_found_by_a_grid():
    """I8's LP margin against a brute-force maximum over a 401 × 401 grid of the box Wu (the
    grid's value is below the LP's by at most its spacing times the slopes)."""
    from ncsverify.invariants import _i8_inputs, _Shared

    rng = np.random.default_rng(5)
    R, K, n = 2, 6, 3
    wu = np.array([0.4, 1.0])
    lo = -rng.uniform(0.05, 0.5, (R, K, n))
    hi = rng.uniform(0.05, 0.5, (R, K, n))
    Bd = rng.normal(size=(R, K, n, 2))
    e = rng.normal(scale=0.5, size=(R, K, n))
    tr = _i8_trace(e, lo, hi, Bd, wu)
    got = _i8_inputs(tr, _Shared(tr))
    s1, s2 = np.meshgrid(np.linspace(-wu[0], wu[0], 401), np.linspace(-wu[1], wu[1], 401))
    s = np.stack([s1.ravel(), s2.ravel()], axis=1)  # (G, 2)
    from ncsverify.invariants import _STATE_FLOOR, _WIDTH_FLOOR

    for r in range(R):
        extent = hi[r] - lo[r] + 2 * np.abs(Bd[r]) @ wu
        mag = np.abs(e[r]).max(axis=0)
        c = np.maximum(extent.max(axis=0), np.maximum(_WIDTH_FLOOR * (1 + mag), _STATE_FLOOR))
        for k in range(K):
            shifted = e[r, k][None, :] - s @ Bd[r, k].T  # e − B_d s, (G, n)
            faces = np.minimum(shifted - lo[r, k], hi[r, k] - shifted) / c
            brute = faces.min(axis=1).max()
            slope = np.abs(Bd[r, k] / c[:, None]).sum(axis=1).max()
            spacing = 2 * wu.max() / 400
            assert brute - 1e-9 <= got[r, k] <= brute + slope * spacing + 1e-9


@settings(max_examples=6, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sc=delay_sequences(30, TAU, allow_loss=False),
       ca=delay_sequences(30, TAU, allow_loss=False))
def test_the_realised_input_disturbance_stays_in_every_inputs_box(carts_design, sc, ca):
    """(4)/(6) per input: with every delay within the design bound, |u^d_i| ≤ w_i for each
    input i at every step (I9 holds), checked on the trace's own u^d, not through I3."""
    plant, design = carts_design
    reference = np.full((1, 30), 0.5)
    reference[:, :10] = 0.0
    trace = _simulate(design, plant, sc[None], ca[None], reference)
    worst = np.maximum(np.abs(trace.ud_lo), np.abs(trace.ud_hi))  # (1, K, 2)
    assert np.all(worst <= design.wu + 1e-9), (worst.max(axis=(0, 1)), design.wu)
    res = check_invariants(trace, _context(plant, design, trace), enabled=("I3", "I9"))
    assert res["I9"].passed.all() and res["I3"].passed.all()


# --------------------------------------------------------------------------- refusals
def _write(tmp_path: Path, change) -> Path:
    data = tomllib.loads(CAMPAIGN.read_text())
    change(data)
    lines = []

    def emit(prefix: str, table: dict) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict) or k in (
            "parameters", "sensor_to_controller", "controller_to_actuator", "I6_tracking")}
        if prefix:
            lines.append(f"[{prefix}]")
        for key, value in scalars.items():
            lines.append(f"{json.dumps(key)} = {_toml(value)}")
        for key, value in table.items():
            if key not in scalars:
                emit(f"{prefix}.{key}" if prefix else key, value)

    emit("", data)
    path = tmp_path / "campaign.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml(value) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(value)


def _pwa(data):
    model = data["plant"]["model"]
    data["plant"] = {"kind": "pwa", "model": {
        "C": model["C"], "u_min": -5.0, "u_max": 5.0,
        "pieces": [{"A": model["A"], "B": model["B"], "G": [[1.0, 0.0, 0.0, 0.0]], "h": [1.0]},
                   {"A": model["A"], "B": model["B"], "G": [[-1.0, 0.0, 0.0, 0.0]],
                    "h": [-1.0]}]}}  # fmt: skip


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda d: d["controller"].update(feedback_set="pwa"), "controller.feedback_set"),
        (lambda d: d["controller"]["settings"].update(dead_zone_band=0.05),
         "controller.settings.dead_zone_band"),
        (lambda d: d["controller"]["settings"].update(clf="switching"),
         "controller.settings.clf"),
        (lambda d: d.update(controller={"kind": "baseline"}), "controller.kind"),
        (lambda d: d["controller"].update(solver="exact"), "controller.solver"),
        (_pwa, "plant.model"),
    ],
)  # fmt: skip
def test_what_is_not_derived_for_several_inputs_is_refused_with_exit_2(tmp_path, change, words):
    path = _write(tmp_path, change)
    proc = subprocess.run([sys.executable, "-m", "ncsverify", "validate", str(path)],
                          capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


# --------------------------------------------------------------------------- the campaign
def test_the_shipped_two_input_campaign_runs_to_a_report_the_same_for_any_jobs(tmp_path):
    tables = []
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        proc = subprocess.run(
            [sys.executable, "-m", "ncsverify", "run", str(CAMPAIGN), "--out", str(out),
             "--jobs", str(jobs)],
            capture_output=True, text=True, cwd=ROOT,
        )  # fmt: skip
        assert proc.returncode in (0, 1), proc.stderr  # a verdict, not an error
        summary = json.loads((out / "summary.json").read_text())
        assert summary["verdict"] in ("pass", "fail") and summary["runs_errored"] == 0
        assert "motor 2 force" in (out / "index.html").read_text()
        table = pd.read_parquet(out / "chunks").sort_values("run_index").reset_index(drop=True)
        assert table["error"].isna().all()
        tables.append(table.drop(columns=[c for c in table.columns if "time" in c]))
    pd.testing.assert_frame_equal(tables[0], tables[1])


# --------------------------------------------------------------------------- user controllers
def _proportional(view, memory):
    """Both motors push by the output error, inside the box and the rate bound: u (2,)."""
    u = view.u_ss + 2.0 * (view.reference - view.x_hat[2])
    u = np.clip(np.clip(u, view.u_prev - view.du_max, view.u_prev + view.du_max), view.u_min,
                view.u_max)  # fmt: skip
    return u, memory


def test_a_per_run_callable_gets_and_returns_one_value_per_input(carts_design):
    from ncsverify.errors import ConfigError
    from ncsverify.testing import check_controller
    from ncsverify.usercontrol import CallableController

    plant, design = carts_design
    controller = CallableController(fn=_proportional)
    check_controller(controller, plant=plant, ts_s=TS)
    user = dataclasses.replace(design, controller=controller)
    rng = np.random.default_rng(3)
    reference = np.full((2, 40), 0.5)
    trace = _simulate(user, plant, rng.uniform(0, TAU, (2, 40)), rng.uniform(0, TAU, (2, 40)),
                      reference)  # fmt: skip
    assert trace.u.shape == (2, 40, 2) and np.isnan(trace.lam).all()
    res = check_invariants(trace, _context(plant, user, trace), enabled=("I1", "I3"))
    assert res["I1"].passed.all() and res["I3"].passed.all()
    # a callable that returns one number for two inputs is refused, naming what it returned
    with pytest.raises(ConfigError, match="must be 2 finite numbers"):
        _simulate(dataclasses.replace(design, controller=CallableController(
            fn=lambda view, memory: (float(view.u_ss[0]), memory))), plant,
            np.zeros((1, 5)), np.zeros((1, 5)), np.full((1, 5), 0.5))  # fmt: skip


def test_check_controller_takes_several_inputs_and_catches_a_wrong_shape():
    from ncsverify.control.base import DecisionRecord
    from ncsverify.errors import ConformanceError
    from ncsverify.testing import check_controller
    from ncsverify.usercontrol import CallableController

    class OneValue:
        """Sends one value per run although the plant has two inputs."""

        def __init__(self):
            self.inner = CallableController(fn=_proportional)

        def initial_state(self, n_runs, u0):
            return self.inner.initial_state(n_runs, u0)

        def step(self, state, inputs):
            state, record = self.inner.step(state, inputs)
            return state, dataclasses.replace(record, u=record.u[:, 0])

    assert isinstance(OneValue().inner, CallableController) and DecisionRecord
    with pytest.raises(ConformanceError, match=r"DecisionRecord\.u of 6 runs must have shape "
                                               r"\(6, 2\)"):
        check_controller(OneValue(), plant=_carts(), ts_s=TS)


def test_check_plant_takes_a_two_input_plant_and_its_least_norm_steady_state():
    from ncsverify.errors import ConformanceError
    from ncsverify.testing import check_plant

    check_plant(_carts(), references=(0.0, 0.5))
    # a box that cannot hold the steady state of 0.5 m (u_ss = (0.4, 0.8) N) is caught
    with pytest.raises(ConformanceError, match=r"u_ss = \[0\.4 0\.8\] is outside the input box"):
        check_plant(_carts(u_max=[5.0, 0.5]), references=(0.5,))


def test_the_report_draws_the_binding_input_of_a_violation(carts_design):
    from ncsverify.report.diagnosis import _input_disturbance, _input_in_its_box
    from ncsverify.runner.batch import verification_columns

    plant, design = carts_design
    rng = np.random.default_rng(4)
    trace = _simulate(design, plant, rng.uniform(0, TAU, (1, 40)), rng.uniform(0, TAU, (1, 40)),
                      np.full((1, 40), 0.5))  # fmt: skip
    broken = dataclasses.replace(trace, u=trace.u.copy(), ud_lo=trace.ud_lo.copy())
    broken.u[0, 20, 1] = 6.0
    broken.ud_lo[0, 30, 0] = -design.wu[0] - 1.0
    res = check_invariants(broken, _context(plant, design, broken), enabled=("I1", "I3"))
    frame = pd.concat([broken.run_frame(0, plant=plant),
                       verification_columns(broken, design, res, 0)], axis=1)  # fmt: skip
    i1 = _input_in_its_box(None, frame, 0, 20)
    assert i1.label.startswith("u2_k") and i1.value[20] == 6.0 and i1.hi[20] == 5.0
    i3 = _input_disturbance(None, frame, 0, 30)
    assert "input 1" in i3.label and i3.value[30] == -design.wu[0] - 1.0


def test_a_python_control_object_with_two_inputs_gives_the_matrix_plant(tmp_path, monkeypatch):
    """``statespace = "module:SYS"`` with two inputs resolves to the same table as the matrices
    (its input labels become ``input_names``) and builds the same plant."""
    control = pytest.importorskip("control")
    from ncsverify.plant.lti import lti_from_config, resolve_statespace

    (tmp_path / "user_carts.py").write_text(
        "import control\n"
        f"SYS = control.ss({CARTS_A.tolist()}, {CARTS_B.tolist()}, [{CARTS_C.tolist()}], 0.0,\n"
        "                 inputs=['left motor', 'right motor'])\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert control is not None
    model = resolve_statespace({"statespace": "user_carts:SYS", "u_min": -5.0, "u_max": 5.0})
    assert model["input_names"] == ["left motor", "right motor"]
    assert np.array_equal(model["B"], CARTS_B.tolist())
    plant = lti_from_config(model)
    assert plant.n_u == 2 and np.array_equal(plant.piece.B, CARTS_B)
    assert plant.signals.input_labels() == ["left motor", "right motor"]


def test_falsify_searches_the_two_input_campaign_and_its_best_run_replays(tmp_path):
    out = tmp_path / "falsify"
    proc = subprocess.run(
        [sys.executable, "-m", "ncsverify", "falsify", str(CAMPAIGN), "--invariant", "I3",
         "--budget", "8", "--population", "4", "--trials", "1", "--shrink-budget", "4",
         "--out", str(out)],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode in (0, 1), proc.stderr
    result = json.loads((out / "falsify.json").read_text())
    assert result["trials"] == 1 and len(result["per_trial"]) == 1
    replay = subprocess.run(
        [sys.executable, "-m", "ncsverify", "replay", str(out), "--run", "0", "--out",
         str(tmp_path / "replay")],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    assert "I3: stored" in replay.stdout and "DIFFERS" not in replay.stdout


def test_estimate_runs_on_the_two_input_campaign_and_its_runs_replay(tmp_path):
    out = tmp_path / "estimate"
    proc = subprocess.run(
        [sys.executable, "-m", "ncsverify", "estimate", str(CAMPAIGN), "--invariant",
         "I6_tracking", "--method", "subset", "--budget", "20", "--per-stage", "10",
         "--out", str(out)],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    # So small a budget cannot give an estimate: exit 3 (no estimate), not an error.
    assert proc.returncode in (0, 3), proc.stderr
    result = json.loads((out / "estimate.json").read_text())
    assert result["errored_runs"] == 0 and 0 < result["evaluations"] <= 20
    assert (out / "estimate.html").is_file()
    assert len(pd.read_parquet(out / "chunks")) == result["evaluations"]
    replay = subprocess.run(
        [sys.executable, "-m", "ncsverify", "replay", str(out), "--run",
         str(result["most_likely_failure"]), "--out", str(tmp_path / "replay")],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    assert "I6_tracking: stored" in replay.stdout and "DIFFERS" not in replay.stdout
