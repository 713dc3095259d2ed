"""The dead-zone band (docs/method.md §6.6) and the CLF choice (§6.1.3) as controller settings:
the piece the controller predicts with, the refusals, and the paper's default left unchanged."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from ncsverify.campaign import expand, load_campaign, parse_campaign
from ncsverify.errors import ConfigError
from ncsverify.plant import dc_servo, drivetrain
from ncsverify.runner import invariant_options, simulate_runs
from ncsverify.sim.controller_node import CLF_DESIGNS, design_controller, switching_pieces

ROOT = Path(__file__).resolve().parents[2]
PLANT = drivetrain(gear=1)


def _design(plant=PLANT, **settings):
    return design_controller(
        plant, Ts_s=0.005, design_reference=30.0, tau_max_sc_s=0.017, tau_max_ca_s=0.017,
        settings=settings,
    )  # fmt: skip


def test_widen_piece_moves_only_the_band_below_the_design_boundary():
    p = PLANT.params
    t1 = p.theta1_drive_rad
    closed_p = PLANT.piece_index("closed+")
    x = np.tile(PLANT.steady_state(30.0).x_ss, (6, 1))
    x[:, 0] = [t1 - 0.06, t1 - 0.04, t1 - 1e-9, t1 + 0.01, -0.01, -p.theta1_coast_rad - 0.01]
    piece = PLANT.piece_of(x)
    got = PLANT.widen_piece(x, piece, closed_p, 0.05)
    names = [PLANT.pieces[i].name for i in got]
    assert names == ["closing / moving", "closed+ / moving", "closed+ / moving",
                     "closed+ / moving", "closing / moving", "closed- / moving"]  # fmt: skip
    # The wheel region is kept; a target that is not a closed piece changes nothing.
    stuck = x.copy()
    stuck[:, 4] = 0.0
    w = PLANT.wheel_of_piece(PLANT.widen_piece(stuck, PLANT.piece_of(stuck), closed_p, 0.05))
    np.testing.assert_array_equal(w, PLANT.wheel_of_piece(PLANT.piece_of(stuck)))
    np.testing.assert_array_equal(
        PLANT.widen_piece(x, piece, PLANT.piece_index("locked+"), 0.05), piece
    )
    # Coast side: the band above −θ1c goes to closed−.
    coast = PLANT.widen_piece(x, piece, PLANT.piece_index("closed-"), 0.03)
    assert PLANT.pieces[coast[4]].name == "closed- / moving"


def test_band_predicts_with_the_design_piece_and_records_the_measured_one():
    d = _design(dead_zone_band=0.05)
    x = PLANT.steady_state(30.0).x_ss.copy()[None, :]
    x[0, 0] = PLANT.params.theta1_drive_rad - 0.02
    args = dict(x_known=np.full((1, 0, 5), np.nan), u_known=np.zeros((1, 0)), k_local=0,
                x_ss=PLANT.steady_state(30.0).x_ss[None, :])  # fmt: skip
    banded = d.prediction_inputs(x_hat=x, **args)
    paper = _design().prediction_inputs(x_hat=x, **args)
    design_piece = PLANT.steady_state(30.0).piece
    assert PLANT.pieces[int(banded.piece[0])].name == "closing / moving"  # measured piece
    np.testing.assert_array_equal(banded.Ad[0], d.Ad[design_piece])
    np.testing.assert_array_equal(paper.Ad[0], d.Ad[int(paper.piece[0])])
    assert not np.array_equal(paper.Ad[0], banded.Ad[0])


def test_settings_are_checked_and_refused_where_they_cannot_apply():
    with pytest.raises(ConfigError, match=r"dead_zone_band.*no spring dead zone"):
        _design(dc_servo(), dead_zone_band=0.05)
    with pytest.raises(ConfigError, match="dead_zone_band"):
        _design(dead_zone_band=-0.1)
    with pytest.raises(ConfigError, match="clf"):
        _design(clf="swiching")
    text = (ROOT / "campaigns" / "paper-acceleration-deadzone.toml").read_text()
    spec = parse_campaign(tomllib.loads(text))
    assert dict(spec.controller.settings)["dead_zone_band"] == 0.05
    bad = tomllib.loads(text.replace("dead_zone_band = 0.05", 'clf = "best"'))
    with pytest.raises(ConfigError, match=r"controller\.settings\.clf"):
        parse_campaign(bad)
    assert CLF_DESIGNS.default == "paper"


def test_switching_family_is_the_operating_region_of_the_design_steady_state():
    ss = PLANT.steady_state(30.0)
    scales, _ = PLANT.physical_scales(1.0)
    names = {PLANT.pieces[p].name for p in switching_pieces(PLANT, ss, scales, 0.25)}
    assert names == {"closing / moving", "closed+ / moving"}
    wider = {PLANT.pieces[p].name for p in switching_pieces(PLANT, ss, scales, 0.5)}
    assert wider == names | {"closed- / moving"}


@pytest.mark.slow
def test_band_removes_the_limit_cycle_of_paper_acceleration_run_641():
    """Run 641 of paper-acceleration ends in the closed/closing limit cycle (I6 fails); the
    same run (same delays) of paper-acceleration-deadzone does not."""
    results = {}
    for name in ("paper-acceleration", "paper-acceleration-deadzone"):
        spec = load_campaign(ROOT / "campaigns" / f"{name}.toml")
        (row,) = simulate_runs(expand(spec, [641]), invariant_options(spec))
        results[name] = row
    assert not results["paper-acceleration"]["I6_pass"]
    assert results["paper-acceleration"]["I6_margin"] < -100
    assert results["paper-acceleration-deadzone"]["I6_pass"]
    assert results["paper-acceleration-deadzone"]["I6_tracking_pass"]
