"""A user invariant in the report like a built-in one: its margin histogram, its row in the
failing runs' drilldown, its diagnosis drawn from its per-step margin (a user invariant
declares margins, not a signal), and the margins of the input and state bounds in the user
plant's units."""

from __future__ import annotations

import numpy as np
import pytest

from ncsverify.campaign import parse_campaign
from ncsverify.report import figures as F
from ncsverify.report import render as render_module
from ncsverify.report.data import load_results_set
from ncsverify.report.diagnosis import diagnoses, drilldown, quantity
from ncsverify.runner import run_campaign

MODULE = '''
import numpy as np
from ncsverify.userinvariants import user_invariant


@user_invariant(unit="V", label="input headroom of 0.9 V")
def headroom(trace, context):
    """Violated whenever the computed input is within 0.9 V of the box."""
    return np.minimum(trace.u - context.u_min, context.u_max - trace.u) - 0.9
'''


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("user-inv-report")
    (tmp / "user_report_inv.py").write_text(MODULE)
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(tmp))
    spec = parse_campaign({
        "name": "user-inv-report", "seed": 4, "runs": 3,
        "plant": {"kind": "lti", "model": {
            "A": [[0.0, 1.0], [0.0, -1.0]], "B": [0.0, 1000.0], "C": [1.0, 0.0],
            "u_min": -1.0, "u_max": 1.0, "x_min": [-1.0, -200.0], "x_max": [1.0, 200.0],
            "state_names": ["angle", "rate"], "state_units": ["rad", "rad"],
            "input_name": "voltage", "input_unit": "V", "output_name": "angle",
            "output_unit": "rad"}},
        "network": {"design_tau_max_s": 0.005,
                    "sensor_to_controller": {"kind": "uniform", "tau_max_s": 0.005},
                    "controller_to_actuator": {"kind": "uniform", "tau_max_s": 0.005}},
        "reference": {"kind": "step", "name": "s", "start": 0.0, "end": 0.5, "at_s": 0.06,
                      "duration_s": 0.3},
        "controller": {"kind": "baseline"},
        "invariants": {"headroom": {"check": "user_report_inv:headroom"}},
        "keep": {"worst_per_invariant": 1, "random_sample": 3},
    })  # fmt: skip
    out = tmp / "out"
    run_campaign(spec, out_dir=out)
    yield out
    mp.undo()


def test_the_margins_are_in_the_user_plants_units(folder):
    rs = load_results_set(folder)
    units = {name: rs.invariant(name).unit for name in ("I1", "I2", "I3", "headroom")}
    assert units == {"I1": "V", "I2": "rad", "I3": "V", "headroom": "V"}
    assert {name: rs.info(name).unit for name in units} == units


def test_the_user_invariant_has_its_histogram(folder, monkeypatch):
    drawn: list[list[str]] = []
    original = F.plot_margin_histograms

    def spy(series, **kwargs):
        drawn.append([s.name for s in series])
        return original(series, **kwargs)

    monkeypatch.setattr(render_module.F, "plot_margin_histograms", spy)
    render_module.render_report(folder, folder / "again.html")
    assert len(drawn) == 1 and drawn[0][-1] == "headroom" and "I1" in drawn[0]


def test_the_drilldown_and_diagnosis_show_the_user_invariant(folder):
    rs = load_results_set(folder)
    table = rs.table.set_index("run_index")
    violating = sorted(int(r) for r in table.index[table["headroom_pass"] == False])  # noqa: E712
    assert violating  # the campaign is made to violate it
    frames = rs.kept_frames()
    entries = {e["run"]: e for e in drilldown(rs, frames, str(folder))}
    worst = rs.invariant("headroom").first_violating.run
    entry = entries[worst]
    assert "headroom" in entry["violated"] and "headroom" in entry["heading"]
    row = next(m for m in entry["margins"] if m["name"] == "headroom")
    assert row["status"] == "violated" and row["unit"] == "V"

    (diag,) = [d for d in diagnoses(rs, frames) if d.name == "headroom"]
    assert diag.figure is not None and diag.unit == "V"
    frame = frames[worst]
    k = int(np.argmin(frame["margin_headroom"].to_numpy()))
    q = quantity(rs, "headroom", frame, worst, k)
    # oracle: the drawing is the recorded per-step margin against minus the tolerance (0)
    assert np.array_equal(q.value, frame["margin_headroom"].to_numpy(float))
    assert np.all(q.lo == 0.0) and np.all(np.isnan(q.hi))
    assert q.value[k] == pytest.approx(float(table.loc[worst, "headroom_margin"]))
    # a trace kept without the per-step margin: the run's worst margin at its worst time
    old = quantity(rs, "headroom", frame.drop(columns="margin_headroom"), worst, k)
    assert old.value[k] == float(table.loc[worst, "headroom_margin"])
    assert int(np.isfinite(old.value).sum()) == 1
    # a built-in invariant without a drawing of its own is still not drawn by its margin
    assert quantity(rs, "I10", frame, worst, k) is None


def test_a_free_state_of_a_user_plant_is_no_binding_coordinate_and_no_warning():
    from ncsverify.report.diagnosis import _binding

    # a speed without bounds (NaN bounds in every row) beside a bounded current
    value = np.array([[5.0, 9.0], [6.0, 9.5]])
    lo = np.array([[np.nan, -10.0], [np.nan, -10.0]])
    hi = np.array([[np.nan, 10.0], [np.nan, 10.0]])
    assert _binding(value, lo, hi, 1) == 1  # filterwarnings = error: no All-NaN warning
