"""User plants: LTI from matrices (continuous/discrete), from python-control, PWA from a table.

Oracles: scipy.signal.cont2discrete and python-control's c2d for the ZOH, closed-form
equilibria, and the LinearPlant the same matrices give for the PWA table.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from ncsverify.errors import ConfigError
from ncsverify.plant.affine import discretize_zoh
from ncsverify.plant.lti import from_statespace, lti_from_config, lti_nominal, lti_plant
from ncsverify.plant.propagate import Propagator
from ncsverify.plant.pwa import pwa_from_config

A = np.array([[-0.1, 10.0], [-0.5, -20.0]])  # DC motor: speed, current
B = np.array([0.0, 10.0])
C = np.array([1.0, 0.0])
BOX = {"u_min": -12.0, "u_max": 12.0}


def _zoh(plant, ts):
    d = discretize_zoh(plant.piece.A, plant.piece.B, plant.piece.f, ts)
    return d.Ad, d.Bd[:, 0]


def test_continuous_matrices_discretise_like_scipy():
    plant = lti_plant(A, B, C, **BOX)
    Ad, Bd = _zoh(plant, 0.005)
    ref = scipy.signal.cont2discrete((A, B[:, None], C[None, :], 0.0), 0.005, method="zoh")
    assert np.allclose(Ad, ref[0], rtol=0, atol=1e-12)
    assert np.allclose(Bd, ref[1][:, 0], rtol=0, atol=1e-12)
    ss = plant.steady_state(3.0)  # closed form: x2 = 0.1·0.3 /... solve A x + B u = 0, x1 = 3
    x2 = 0.1 * 3.0 / 10.0
    assert np.allclose(ss.x_ss, [3.0, x2]) and ss.u_ss == pytest.approx((0.5 * 3 + 20 * x2) / 10)


def test_a_discrete_model_becomes_the_continuous_plant_whose_zoh_it_is():
    ad, bd, *_ = scipy.signal.cont2discrete((A, B[:, None], C[None, :], 0.0), 0.02, method="zoh")
    plant = lti_plant(ad, bd[:, 0], C, dt_s=0.02, **BOX)
    assert np.allclose(plant.piece.A, A, atol=1e-9) and np.allclose(plant.piece.B[:, 0], B)
    # resampled at another period it equals the true continuous plant's ZOH there
    Ad, Bd = _zoh(plant, 0.005)
    ref = scipy.signal.cont2discrete((A, B[:, None], C[None, :], 0.0), 0.005, method="zoh")
    assert np.allclose(Ad, ref[0], atol=1e-10) and np.allclose(Bd, ref[1][:, 0], atol=1e-10)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"A": np.diag([-0.5, 0.9]), "B": [1.0, 1.0], "dt_s": 0.1}, "negative real axis"),
        ({"A": np.diag([0.0, 0.9]), "B": [1.0, 1.0], "dt_s": 0.1}, "negative real axis"),
        ({"A": A, "B": np.ones((3, 2))}, r"B must have shape \(2,\) or \(2, 1\)"),
        ({"A": A, "B": np.ones((2, 2)), "input_names": ["a"]}, "input_names must list 2"),
        ({"A": A, "B": np.ones((2, 2)), "u_min": [-1.0, -1.0, -1.0]}, "list of 2 entries"),
        ({"A": A, "B": B, "input_units": ["V"]}, "input_units is for several inputs"),
        ({"A": A, "B": B, "C": np.eye(2)}, "2 rows"),
        ({"A": np.ones((2, 3)), "B": B}, "square"),
        ({"A": A, "B": B, "u_min": 13.0}, "u_max must exceed"),
        ({"A": A, "B": B, "state_units": ["rad/s"]}, "state_units must list 2 unit strings"),
        ({"A": A, "B": B, "state_units": ["rad/s", 3]}, "state_units must list 2 unit strings"),
    ],
)
def test_models_outside_what_the_simulator_takes_are_refused(kwargs, words):
    args = {"C": C, **BOX, **kwargs}
    with pytest.raises(ConfigError, match=words):
        lti_plant(args.pop("A"), args.pop("B"), args.pop("C"), **args)


def test_missing_input_box_names_the_key():
    with pytest.raises(ConfigError, match=r"plant\.model\.u_max is required"):
        lti_plant(A, B, C, u_min=-1.0)


def test_python_control_statespace_gives_the_same_plant():
    control = pytest.importorskip("control")
    sys = control.ss(A, B[:, None], C[None, :], 0.0, states=["speed", "current"],
                     inputs=["voltage"], outputs=["speed"])  # fmt: skip
    plant = from_statespace(sys, **BOX)
    assert plant.state_names == ("speed", "current") and plant.input_name == "voltage"
    assert np.array_equal(plant.piece.A, A) and np.array_equal(plant.C, C)
    # a discrete python-control model, c2d'd by python-control itself, converts back
    dsys = control.c2d(sys, 0.01, "zoh")
    back = from_statespace(dsys, **BOX)
    assert np.allclose(back.piece.A, A, atol=1e-9) and np.allclose(back.piece.B[:, 0], B)
    with pytest.raises(ConfigError, match="D must be zero"):
        from_statespace(control.ss(A, B[:, None], C[None, :], 1.0), **BOX)
    two = from_statespace(control.ss(A, np.ones((2, 2)), C[None, :], np.zeros((1, 2)),
                                     inputs=["left", "right"]), **BOX)  # fmt: skip
    assert two.n_u == 2 and two.input_names == ("left", "right")
    assert np.array_equal(two.piece.B, np.ones((2, 2)))


def test_matrix_entries_are_the_sampled_parameters():
    model = {"A": A.tolist(), "B": B.tolist(), "C": C.tolist(), **BOX}
    nominal = lti_nominal(model)
    assert set(nominal) == {"A[0,0]", "A[0,1]", "A[1,0]", "A[1,1]", "B[0]", "B[1]"}
    assert nominal["A[1,1]"] == -20.0
    plant = lti_from_config(model, {"A[1,1]": -22.0, "B[1]": 9.0})
    assert plant.piece.A[1, 1] == -22.0 and plant.piece.B[1, 0] == 9.0 and A[1, 1] == -20.0
    for bad in ("A[2,0]", "C[0]"):
        with pytest.raises(ConfigError, match=r"plant\.parameters"):
            lti_from_config(model, {bad: 1.0})


# --------------------------------------------------------------------------- PWA tables
def _two_pieces(h2=0.0):
    return {
        "C": [1.0, 0.0], **BOX,
        "pieces": [
            {"A": [[0.0, 1.0], [0.0, -1.0]], "B": [0.0, 1.0], "G": [[1.0, 0.0]], "h": [0.0],
             "name": "left"},
            {"A": [[0.0, 1.0], [0.0, -2.0]], "B": [0.0, 1.0], "G": [[-1.0, 0.0]], "h": [h2],
             "mode": 5, "name": "right"},
        ],
    }  # fmt: skip


def test_pwa_table_assigns_pieces_by_guard_and_the_boundary_to_the_first():
    plant = pwa_from_config(_two_pieces())
    x = np.array([[-1.0, 3.0], [1.0, -3.0], [0.0, 7.0]])
    assert plant.piece_of(x).tolist() == [0, 1, 0]
    assert plant.mode_of(x).tolist() == [1, 5, 1]
    ss = plant.steady_state(2.0)
    assert ss.piece == 1 and ss.mode == 5 and np.allclose(ss.x_ss, [2.0, 0.0])


def test_pwa_gap_and_overlap_are_found_on_samples():
    with pytest.raises(ConfigError, match="not total"):
        pwa_from_config(_two_pieces(h2=-1.0))  # x1 in (0, 1) in no piece
    with pytest.raises(ConfigError, match=r"pieces \[0, 1\] overlap"):
        pwa_from_config(_two_pieces(h2=1.0))  # x1 in (-1, 0) in both
    with pytest.raises(ConfigError, match=r"pieces\[1\]\.A must be 2x2"):
        bad = _two_pieces()
        bad["pieces"][1]["A"] = [[1.0]]
        pwa_from_config(bad)


def test_pwa_with_equal_pieces_propagates_like_the_linear_plant():
    table = _two_pieces()
    table["pieces"][1]["A"] = table["pieces"][0]["A"]
    pwa = pwa_from_config(table)
    lin = lti_plant(np.array(table["pieces"][0]["A"]), [0.0, 1.0], [1.0, 0.0], **BOX)
    x0 = np.array([[-0.3, 1.0], [0.2, -0.5]])
    u = np.array([0.4, -0.7])
    h = np.array([0.05, 0.05])
    (x_pwa, piece), (x_lin, _) = (
        Propagator(p, substep_s=0.005).advance(x0, u, h) for p in (pwa, lin)
    )
    assert np.allclose(x_pwa, x_lin, rtol=0, atol=1e-12)
    assert piece.tolist() == pwa.piece_of(x_pwa).tolist()


def test_the_bounded_states_name_the_unit_of_the_state_bound_margin():
    from ncsverify.invariants import shown_unit

    units = {"state_units": ["rad/s", "A"]}
    current = lti_plant(A, B, C, **BOX, x_min=[-np.inf, -10.0], x_max=[np.inf, 10.0], **units)
    assert current.signals.bound_unit == "A" and shown_unit("I2", current.signals) == "A"
    both = lti_plant(A, B, C, **BOX, x_min=[-5.0, -10.0], x_max=[5.0, 10.0], **units)
    assert both.signals.bound_unit == "" and shown_unit("I2", both.signals) == "state units"
    bare = lti_plant(A, B, C, **BOX, input_unit="V")
    assert shown_unit("I2", bare.signals) == "state units" and shown_unit("I1", bare.signals) == "V"
    assert shown_unit("I1") == "input units"  # no plant known: the generic unit
